<!-- A "+" quadrotor without yaw reaction torques: thrust, roll and pitch only, yaw is not
     controllable. -->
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
    <motor site="r1" gear="0 0 1 0 0 0" ctrlrange="0 10"/>
    <motor site="r2" gear="0 0 1 0 0 0" ctrlrange="0 10"/>
    <motor site="r3" gear="0 0 1 0 0 0" ctrlrange="0 10"/>
    <motor site="r4" gear="0 0 1 0 0 0" ctrlrange="0 10"/>
  </actuator>
</mujoco>
