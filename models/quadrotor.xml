<!--
  The quadrotor of Yamaguchi & Ravela, "Multirotor Ensemble Model Predictive Control I".

  Parameters (paper, "Simulation Experiments"): m = 2 kg, I = diag(1.2, 1.2, 2.3) kg m^2,
  arm l = 0.25 m, lift coefficient k = 1 (a control is the rotor's thrust in N, i.e. the paper's
  squared rotor speed), drag coefficient b = 0.2 (yaw reaction torque per unit thrust), g = 9.81.
  Hover trim: m g / 4 = 4.905 per rotor.

  Layout "+" in the paper's actuator order, so that the torques are the paper's
      tau_phi = l (u4 - u2),  tau_theta = l (u3 - u1),  tau_psi = b (-u1 + u2 - u3 + u4):
  rotor 1 at (+l, 0, 0), rotor 2 at (0, -l, 0), rotor 3 at (-l, 0, 0), rotor 4 at (0, +l, 0).

  Integrator: RK4 at 5 ms. The dynamics are smooth (no contacts, no damping), so RK4's error is
  far below the controller's tolerances (rho = 1e-3) even at 10 ms; 5 ms is chosen because it
  divides both control periods of the paper (0.25 s and 0.125 s) exactly, so the plant's
  zero-order hold always covers whole steps. MJX supports RK4 too, so the forecast integrates
  the same model with the same method, on its own coarser grid (docs/forecast-accuracy.md gives
  its error against this plant).

  Contacts are off: the floor is for looks only and sits below any point the vehicle reaches
  in the shipped scenarios (which start at the origin and fly upward); it never touches the
  vehicle in flight.
-->
<mujoco model="quadrotor">
  <compiler angle="radian"/>
  <option timestep="0.005" integrator="RK4" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".25 .26 .28" rgb2=".3 .31 .33"
             width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance=".1"/>
  </asset>

  <worldbody>
    <light pos="0 0 5" dir="0 0 -1"/>
    <geom name="floor" type="plane" pos="0 0 -0.5" size="5 5 0.1" material="grid"
          contype="0" conaffinity="0"/>

    <body name="quad" pos="0 0 0">
      <freejoint name="root"/>
      <!-- Explicit inertia: the geoms below are visual and carry no mass. -->
      <inertial pos="0 0 0" mass="2" diaginertia="1.2 1.2 2.3"/>
      <geom name="hub" type="box" size="0.06 0.06 0.02" rgba=".2 .2 .25 1"
            mass="0" contype="0" conaffinity="0"/>
      <geom name="arm_x" type="capsule" fromto="-0.25 0 0 0.25 0 0" size="0.01"
            rgba=".5 .5 .55 1" mass="0" contype="0" conaffinity="0"/>
      <geom name="arm_y" type="capsule" fromto="0 -0.25 0 0 0.25 0" size="0.01"
            rgba=".5 .5 .55 1" mass="0" contype="0" conaffinity="0"/>
      <geom name="prop1" type="cylinder" pos="0.25 0 0.02" size="0.08 0.003" rgba=".85 .3 .3 .6"
            mass="0" contype="0" conaffinity="0"/>
      <geom name="prop2" type="cylinder" pos="0 -0.25 0.02" size="0.08 0.003" rgba=".3 .3 .85 .6"
            mass="0" contype="0" conaffinity="0"/>
      <geom name="prop3" type="cylinder" pos="-0.25 0 0.02" size="0.08 0.003" rgba=".3 .3 .85 .6"
            mass="0" contype="0" conaffinity="0"/>
      <geom name="prop4" type="cylinder" pos="0 0.25 0.02" size="0.08 0.003" rgba=".3 .3 .85 .6"
            mass="0" contype="0" conaffinity="0"/>
      <site name="rotor1" pos="0.25 0 0"/>
      <site name="rotor2" pos="0 -0.25 0"/>
      <site name="rotor3" pos="-0.25 0 0"/>
      <site name="rotor4" pos="0 0.25 0"/>
    </body>
  </worldbody>

  <!-- The plant's drag when a run sets `wind` (empc_mj/wind.py; models/README.md, "Drag"):
       linear rotor drag kx ky kz (N per m/s) and quadratic body drag cx cy cz (N per (m/s)^2)
       along the body axes. The controller's forecast does not model it. -->
  <custom>
    <numeric name="empc_mj_drag" data="0.5 0.5 0.2  0.03 0.03 0.15"/>
  </custom>

  <actuator>
    <!-- Thrust along the site's z axis plus the yaw reaction b per unit thrust. -->
    <motor name="rotor1" site="rotor1" gear="0 0 1 0 0 -0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="rotor2" site="rotor2" gear="0 0 1 0 0 0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="rotor3" site="rotor3" gear="0 0 1 0 0 -0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="rotor4" site="rotor4" gear="0 0 1 0 0 0.2" ctrllimited="true" ctrlrange="0 12"/>
  </actuator>
</mujoco>
