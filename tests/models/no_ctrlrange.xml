<!-- A quadrotor whose third rotor has no ctrlrange (so it is not control-limited). -->
<mujoco>
  <option><flag contact="disable"/></option>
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
    <motor name="r1" site="r1" gear="0 0 1 0 0 -0.1" ctrlrange="0 10"/>
    <motor name="r2" site="r2" gear="0 0 1 0 0 0.1" ctrlrange="0 10"/>
    <motor name="r3" site="r3" gear="0 0 1 0 0 -0.1"/>
    <motor name="r4" site="r4" gear="0 0 1 0 0 0.1" ctrlrange="0 10"/>
  </actuator>
</mujoco>
