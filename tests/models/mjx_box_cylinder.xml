<!-- A quadrotor with collidable cylinder propellers above a box landing pad. MuJoCo and
     analyse() accept it, but MJX has no box-cylinder collision function and rejects the model,
     even with contacts disabled (it checks every collidable geom pair). -->
<mujoco>
  <option timestep="0.005" integrator="RK4"><flag contact="disable"/></option>
  <worldbody>
    <geom name="pad" type="box" pos="0 0 -0.6" size="0.5 0.5 0.05"/>
    <body name="quad">
      <freejoint/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.02"/>
      <geom name="prop1" type="cylinder" pos="0.2 0 0.02" size="0.06 0.003" mass="0"/>
      <geom name="prop3" type="cylinder" pos="-0.2 0 0.02" size="0.06 0.003" mass="0"/>
      <site name="r1" pos="0.2 0 0"/>
      <site name="r2" pos="0 -0.2 0"/>
      <site name="r3" pos="-0.2 0 0"/>
      <site name="r4" pos="0 0.2 0"/>
    </body>
  </worldbody>
  <actuator>
    <motor site="r1" gear="0 0 1 0 0 -0.1" ctrlrange="0 10"/>
    <motor site="r2" gear="0 0 1 0 0 0.1" ctrlrange="0 10"/>
    <motor site="r3" gear="0 0 1 0 0 -0.1" ctrlrange="0 10"/>
    <motor site="r4" gear="0 0 1 0 0 0.1" ctrlrange="0 10"/>
  </actuator>
</mujoco>
