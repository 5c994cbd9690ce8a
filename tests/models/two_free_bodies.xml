<!-- Two free-floating bodies, each carrying two of the actuators. -->
<mujoco>
  <option><flag contact="disable"/></option>
  <worldbody>
    <body name="left">
      <freejoint/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.02"/>
      <site name="a1" pos="0.2 0 0"/>
      <site name="a2" pos="-0.2 0 0"/>
    </body>
    <body name="right" pos="1 0 0">
      <freejoint/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.02"/>
      <site name="b1" pos="0 0.2 0"/>
      <site name="b2" pos="0 -0.2 0"/>
    </body>
  </worldbody>
  <actuator>
    <motor site="a1" gear="0 0 1 0 0 -0.1" ctrlrange="0 10"/>
    <motor site="a2" gear="0 0 1 0 0 -0.1" ctrlrange="0 10"/>
    <motor site="b1" gear="0 0 1 0 0 0.1" ctrlrange="0 10"/>
    <motor site="b2" gear="0 0 1 0 0 0.1" ctrlrange="0 10"/>
  </actuator>
</mujoco>
