<!-- Rotors with a first-order motor lag (dyntype filter): the controller has no model of the
     actuator state. -->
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
    <general name="r1" site="r1" gear="0 0 1 0 0 -0.1" ctrlrange="0 10" dyntype="filter" dynprm="0.05"/>
    <general name="r2" site="r2" gear="0 0 1 0 0 0.1" ctrlrange="0 10" dyntype="filter" dynprm="0.05"/>
    <general name="r3" site="r3" gear="0 0 1 0 0 -0.1" ctrlrange="0 10" dyntype="filter" dynprm="0.05"/>
    <general name="r4" site="r4" gear="0 0 1 0 0 0.1" ctrlrange="0 10" dyntype="filter" dynprm="0.05"/>
  </actuator>
</mujoco>
