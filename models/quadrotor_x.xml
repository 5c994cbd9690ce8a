<!--
  The quadrotor of Yamaguchi & Ravela in an "X" layout (the paper's vehicle is a "+").

  Parameters (the paper's): m = 2 kg, I = diag(1.2, 1.2, 2.3) kg m^2, arm l = 0.25 m from the
  centre to each rotor, lift coefficient k = 1 (a control is the rotor's thrust in N), yaw
  reaction b = 0.2 N m per N of thrust, thrust range 0..12 N per rotor, g = 9.81.
  Hover trim: m g / 4 = 4.905 per rotor.

  Layout "X": the arms point at +-45 deg from the body x axis (forward), so each rotor sits at
  (+-a, +-a, 0) with a = l / sqrt(2) = 0.1767767 m:
      u1 front_right (+a, -a),  u2 back_right (-a, -a),  u3 back_left (-a, +a),  u4 front_left (+a, +a).
  Diagonal rotors spin the same way; neighbours spin opposite ways (yaw gear -b, +b, -b, +b),
  so that with the torque about the body origin tau = sum r_i x (0, 0, u_i) + yaw reactions:
      tau_phi   = a (-u1 - u2 + u3 + u4)
      tau_theta = a (-u1 + u2 + u3 - u4)
      tau_psi   = b (-u1 + u2 - u3 + u4)
  Every rotor contributes to both roll and pitch, with lever a = l / sqrt(2) instead of l.

  Integrator: RK4 at 5 ms, as models/quadrotor.xml: the free-flight dynamics are smooth (no
  contacts, no damping), RK4 is also what the MJX forecast integrates, and 5 ms divides both
  control periods (0.25 s climb, 0.125 s waypoints), so the plant's hold covers whole steps.

  Contacts are off; the geoms are visual only (mass 0, no collisions) and the inertia is the
  explicit <inertial>. The floor sits below the flight and never touches the vehicle.
-->
<mujoco model="quadrotor_x">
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

  <default>
    <default class="visual">
      <geom mass="0" contype="0" conaffinity="0"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 5" dir="0 0 -1"/>
    <geom name="floor" type="plane" pos="0 0 -0.5" size="5 5 0.1" material="grid"
          contype="0" conaffinity="0"/>

    <body name="quad" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="2" diaginertia="1.2 1.2 2.3"/>
      <geom class="visual" name="hub" type="box" size="0.06 0.06 0.02" rgba=".2 .2 .25 1"/>
      <geom class="visual" name="arm_fr_bl" type="capsule" size="0.01"
            fromto="0.1767767 -0.1767767 0 -0.1767767 0.1767767 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="arm_br_fl" type="capsule" size="0.01"
            fromto="-0.1767767 -0.1767767 0 0.1767767 0.1767767 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="prop_front_right" type="cylinder" size="0.08 0.003"
            pos="0.1767767 -0.1767767 0.02" rgba=".85 .3 .3 .6"/>
      <geom class="visual" name="prop_back_right" type="cylinder" size="0.08 0.003"
            pos="-0.1767767 -0.1767767 0.02" rgba=".3 .3 .85 .6"/>
      <geom class="visual" name="prop_back_left" type="cylinder" size="0.08 0.003"
            pos="-0.1767767 0.1767767 0.02" rgba=".3 .3 .85 .6"/>
      <geom class="visual" name="prop_front_left" type="cylinder" size="0.08 0.003"
            pos="0.1767767 0.1767767 0.02" rgba=".85 .3 .3 .6"/>
      <site name="front_right" pos="0.1767767 -0.1767767 0"/>
      <site name="back_right" pos="-0.1767767 -0.1767767 0"/>
      <site name="back_left" pos="-0.1767767 0.1767767 0"/>
      <site name="front_left" pos="0.1767767 0.1767767 0"/>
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
    <motor name="front_right" site="front_right" gear="0 0 1 0 0 -0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="back_right" site="back_right" gear="0 0 1 0 0 0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="back_left" site="back_left" gear="0 0 1 0 0 -0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="front_left" site="front_left" gear="0 0 1 0 0 0.2" ctrllimited="true" ctrlrange="0 12"/>
  </actuator>
</mujoco>
