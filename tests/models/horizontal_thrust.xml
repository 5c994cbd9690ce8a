<!-- Rotors whose thrust points along the body x axis (sites turned 90 deg about y the wrong
     way round would do the same): no actuator lifts the vehicle. -->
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
    <motor site="r1" gear="1 0 0 0 0 -0.1" ctrlrange="0 10"/>
    <motor site="r2" gear="1 0 0 0 0 0.1" ctrlrange="0 10"/>
    <motor site="r3" gear="1 0 0 0 0 -0.1" ctrlrange="0 10"/>
    <motor site="r4" gear="1 0 0 0 0 0.1" ctrlrange="0 10"/>
  </actuator>
</mujoco>
