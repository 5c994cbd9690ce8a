<!--
  A hexarotor of the 2.5 kg class (a 550 mm frame with 10-inch propellers).

  Parameters: m = 2.5 kg, I = diag(0.03, 0.03, 0.055) kg m^2 (a 2 kg hub box of
  0.2 x 0.2 x 0.08 m plus six 0.08 kg motor-propeller sets at the arm tips: Ixx = Iyy ~ 0.008 +
  0.022, Izz ~ 0.013 + 0.043), arm l = 0.3 m, a control is the rotor's thrust in N, range
  0..10 N per rotor (2.45 x the hover share), yaw reaction c = 0.02 N m per N of thrust (the
  drag-to-lift torque ratio of a 10-inch propeller), g = 9.81.
  Hover trim: m g / 6 = 4.0875 per rotor.

  Layout "+" hexagon: rotor i (i = 1..6) at angle (i - 1) 60 deg from the body x axis,
  r_i = l (cos, sin, 0): rotor1 (0.3, 0), rotor2 (0.15, 0.26), rotor3 (-0.15, 0.26),
  rotor4 (-0.3, 0), rotor5 (-0.15, -0.26), rotor6 (0.15, -0.26). Neighbours spin opposite
  ways (yaw gear -c, +c, -c, +c, -c, +c), three each way, so at equal thrusts the reactions
  cancel. With s = l sin 60 = 0.2598 and h = l cos 60 = 0.15:
      tau_phi   = s (u2 + u3 - u5 - u6)
      tau_theta = l (u4 - u1) + h (u3 + u5 - u2 - u6)
      tau_psi   = c (-u1 + u2 - u3 + u4 - u5 + u6)
  Six controls reach four wrench directions (thrust, roll, pitch, yaw); the min-norm hover trim
  is the equal share, and the controller perturbs only in those four directions.

  Integrator: RK4 at 5 ms: smooth free flight (no contacts, no damping), the same method as the
  MJX forecast, and 5 ms divides both control periods (0.25 s and 0.125 s).

  Contacts are off; the geoms are visual only (mass 0, no collisions) and the inertia is the
  explicit <inertial>. The floor sits below the flight and never touches the vehicle.
-->
<mujoco model="hexarotor">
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
    <default class="prop">
      <geom type="cylinder" size="0.127 0.003" mass="0" contype="0" conaffinity="0"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 5" dir="0 0 -1"/>
    <geom name="floor" type="plane" pos="0 0 -0.5" size="5 5 0.1" material="grid"
          contype="0" conaffinity="0"/>

    <body name="hex" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="2.5" diaginertia="0.03 0.03 0.055"/>
      <geom class="visual" name="hub" type="box" size="0.1 0.1 0.04" rgba=".2 .2 .25 1"/>
      <geom class="visual" name="arm1" type="capsule" size="0.012" fromto="0 0 0 0.3 0 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="arm2" type="capsule" size="0.012" fromto="0 0 0 0.15 0.2598076 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="arm3" type="capsule" size="0.012" fromto="0 0 0 -0.15 0.2598076 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="arm4" type="capsule" size="0.012" fromto="0 0 0 -0.3 0 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="arm5" type="capsule" size="0.012" fromto="0 0 0 -0.15 -0.2598076 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="arm6" type="capsule" size="0.012" fromto="0 0 0 0.15 -0.2598076 0" rgba=".5 .5 .55 1"/>
      <geom class="prop" name="prop1" pos="0.3 0 0.03" rgba=".85 .3 .3 .6"/>
      <geom class="prop" name="prop2" pos="0.15 0.2598076 0.03" rgba=".85 .3 .3 .6"/>
      <geom class="prop" name="prop3" pos="-0.15 0.2598076 0.03" rgba=".3 .3 .85 .6"/>
      <geom class="prop" name="prop4" pos="-0.3 0 0.03" rgba=".3 .3 .85 .6"/>
      <geom class="prop" name="prop5" pos="-0.15 -0.2598076 0.03" rgba=".3 .3 .85 .6"/>
      <geom class="prop" name="prop6" pos="0.15 -0.2598076 0.03" rgba=".85 .3 .3 .6"/>
      <site name="rotor1" pos="0.3 0 0"/>
      <site name="rotor2" pos="0.15 0.2598076 0"/>
      <site name="rotor3" pos="-0.15 0.2598076 0"/>
      <site name="rotor4" pos="-0.3 0 0"/>
      <site name="rotor5" pos="-0.15 -0.2598076 0"/>
      <site name="rotor6" pos="0.15 -0.2598076 0"/>
    </body>
  </worldbody>

  <!-- The plant's drag when a run sets `wind` (empc_mj/wind.py; models/README.md, "Drag"):
       linear rotor drag kx ky kz (N per m/s) and quadratic body drag cx cy cz (N per (m/s)^2)
       along the body axes. The controller's forecast does not model it. -->
  <custom>
    <numeric name="empc_mj_drag" data="0.6 0.6 0.25  0.04 0.04 0.2"/>
  </custom>

  <actuator>
    <!-- Thrust along the site's z axis plus the yaw reaction c per unit thrust. -->
    <motor name="rotor1" site="rotor1" gear="0 0 1 0 0 -0.02" ctrllimited="true" ctrlrange="0 10"/>
    <motor name="rotor2" site="rotor2" gear="0 0 1 0 0 0.02" ctrllimited="true" ctrlrange="0 10"/>
    <motor name="rotor3" site="rotor3" gear="0 0 1 0 0 -0.02" ctrllimited="true" ctrlrange="0 10"/>
    <motor name="rotor4" site="rotor4" gear="0 0 1 0 0 0.02" ctrllimited="true" ctrlrange="0 10"/>
    <motor name="rotor5" site="rotor5" gear="0 0 1 0 0 -0.02" ctrllimited="true" ctrlrange="0 10"/>
    <motor name="rotor6" site="rotor6" gear="0 0 1 0 0 0.02" ctrllimited="true" ctrlrange="0 10"/>
  </actuator>
</mujoco>
