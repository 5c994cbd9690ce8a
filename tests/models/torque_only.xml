<!-- Four actuators on a free body that only produce torques: no thrust. -->
<mujoco>
  <option><flag contact="disable"/></option>
  <worldbody>
    <body name="quad">
      <freejoint/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.02"/>
      <site name="c"/>
    </body>
  </worldbody>
  <actuator>
    <motor site="c" gear="0 0 0 1 0 0" ctrlrange="-1 1"/>
    <motor site="c" gear="0 0 0 0 1 0" ctrlrange="-1 1"/>
    <motor site="c" gear="0 0 0 0 0 1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
