<!-- A quadrotor whose rotor 1 sits on a tilting (hinged) arm: not one rigid body. -->
<mujoco>
  <option><flag contact="disable"/></option>
  <worldbody>
    <body name="quad">
      <freejoint/>
      <inertial pos="0 0 0" mass="2" diaginertia="1.2 1.2 2.3"/>
      <site name="r2" pos="0 -0.25 0"/>
      <site name="r3" pos="-0.25 0 0"/>
      <site name="r4" pos="0 0.25 0"/>
      <body name="arm1" pos="0.25 0 0">
        <joint name="tilt" type="hinge" axis="1 0 0"/>
        <inertial pos="0 0 0" mass="0.01" diaginertia="1e-5 1e-5 1e-5"/>
        <site name="r1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor site="r1" gear="0 0 1 0 0 -0.2" ctrlrange="0 12"/>
    <motor site="r2" gear="0 0 1 0 0 0.2" ctrlrange="0 12"/>
    <motor site="r3" gear="0 0 1 0 0 -0.2" ctrlrange="0 12"/>
    <motor site="r4" gear="0 0 1 0 0 0.2" ctrlrange="0 12"/>
  </actuator>
</mujoco>
