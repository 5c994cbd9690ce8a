<!-- A quadrotor that asks for the PGS constraint solver, which MJX does not implement. -->
<mujoco>
  <option timestep="0.005" integrator="RK4" solver="PGS"/>
  <worldbody>
    <body name="quad">
      <freejoint/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.02"/>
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
