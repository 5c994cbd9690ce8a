<!-- The paper's quadrotor (2 kg) with rotors of 0..1 N: 4 N of thrust for 19.6 N of weight. -->
<mujoco>
  <option><flag contact="disable"/></option>
  <worldbody>
    <body name="quad">
      <freejoint/>
      <inertial pos="0 0 0" mass="2" diaginertia="1.2 1.2 2.3"/>
      <site name="r1" pos="0.25 0 0"/>
      <site name="r2" pos="0 -0.25 0"/>
      <site name="r3" pos="-0.25 0 0"/>
      <site name="r4" pos="0 0.25 0"/>
    </body>
  </worldbody>
  <actuator>
    <motor site="r1" gear="0 0 1 0 0 -0.2" ctrlrange="0 1"/>
    <motor site="r2" gear="0 0 1 0 0 0.2" ctrlrange="0 1"/>
    <motor site="r3" gear="0 0 1 0 0 -0.2" ctrlrange="0 1"/>
    <motor site="r4" gear="0 0 1 0 0 0.2" ctrlrange="0 1"/>
  </actuator>
</mujoco>
