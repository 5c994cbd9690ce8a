<!-- Malformed XML: the body element is never closed. -->
<mujoco>
  <worldbody>
    <body name="quad">
      <freejoint/>
  </worldbody>
</mujoco>
