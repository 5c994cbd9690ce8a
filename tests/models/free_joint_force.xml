<!-- Thrust written on the free joint: a world-frame force that never tilts with the vehicle. -->
<mujoco>
  <option><flag contact="disable"/></option>
  <worldbody>
    <body name="quad">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="0.03" diaginertia="1.4e-5 1.4e-5 2.2e-5"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="root" gear="0 0 1 0 0 0" ctrlrange="0 0.6"/>
    <motor joint="root" gear="0 0 0 1 0 0" ctrlrange="-0.01 0.01"/>
    <motor joint="root" gear="0 0 0 0 1 0" ctrlrange="-0.01 0.01"/>
    <motor joint="root" gear="0 0 0 0 0 1" ctrlrange="-0.003 0.003"/>
  </actuator>
</mujoco>
