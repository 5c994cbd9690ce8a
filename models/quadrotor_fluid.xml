<!--
  The quadrotor of Yamaguchi & Ravela written as such models are often published: MuJoCo's
  implicitfast integrator and air (MuJoCo's fluid model, `density` and `viscosity`).

  Parameters: the paper's vehicle, as models/quadrotor.xml: m = 2 kg, I = diag(1.2, 1.2, 2.3)
  kg m^2, arm l = 0.25 m in the "+" layout, a control is the rotor's thrust in N (range 0..12),
  yaw reaction b = 0.2 per unit thrust, g = 9.81; hover trim m g / 4 = 4.905 per rotor.
  Rotor 1 at (+l, 0, 0), 2 at (0, -l, 0), 3 at (-l, 0, 0), 4 at (0, +l, 0):
      tau_phi = l (u4 - u2),  tau_theta = l (u3 - u1),  tau_psi = b (-u1 + u2 - u3 + u4).
  Air: density 1.225 kg/m^3, viscosity 1.8e-5 Pa s (sea level, 15 C).

  The drag is MuJoCo's default (inertia-box) fluid model: each body is replaced by the box with
  its mass and inertia, here 2.63 x 2.63 x 0.55 m (the paper's inertia is that of a large
  vehicle), and feels quadratic drag 0.5 rho A |v| v per face plus Stokes-like viscous terms.
  For this body: F = -(0.88, 0.88, 4.23) |v| v N per (m/s)^2 along the body axes, a torque of
  -(2.4, 2.4, 1.0) |w| w N m per (rad/s)^2, and viscous terms of ~3e-4 N per m/s and 4e-4 N m
  per rad/s. At the climb's speeds (up to 0.33 m/s along an axis, 0.46 rad/s in yaw) that is
  below 0.5 N and 0.25 N m, a few per cent of the weight (19.6 N); at hover it vanishes. The visual geoms do not enter the drag:
  the per-geom ellipsoid model (fluidshape="ellipsoid") is not used because the MJX forecast
  implements only the inertia-box model.

  Integrator: implicitfast at 2.5 ms in the plant. implicitfast is first order; 2.5 ms keeps its
  drift from the forecast's RK4 (see below) at ~1e-4 m over a 1 s horizon at the climb's
  accelerations, and 2.5 ms divides both control periods (0.25 s and 0.125 s).
  MJX does not implement implicitfast together with fluid drag, so the forecast integrates this
  model with RK4 (empc_mj.forecast.mjx_overrides; `empc-mj run` says so in one line); the drag
  itself is the same in both.

  Contacts are off; the geoms are visual only (mass 0, no collisions) and the inertia is the
  explicit <inertial>. The floor sits below the flight and never touches the vehicle.
-->
<mujoco model="quadrotor_fluid">
  <compiler angle="radian"/>
  <option timestep="0.0025" integrator="implicitfast" gravity="0 0 -9.81"
          density="1.225" viscosity="1.8e-5">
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
      <geom class="visual" name="arm_x" type="capsule" fromto="-0.25 0 0 0.25 0 0" size="0.01"
            rgba=".5 .5 .55 1"/>
      <geom class="visual" name="arm_y" type="capsule" fromto="0 -0.25 0 0 0.25 0" size="0.01"
            rgba=".5 .5 .55 1"/>
      <geom class="visual" name="prop1" type="cylinder" pos="0.25 0 0.02" size="0.08 0.003"
            rgba=".85 .3 .3 .6"/>
      <geom class="visual" name="prop2" type="cylinder" pos="0 -0.25 0.02" size="0.08 0.003"
            rgba=".3 .3 .85 .6"/>
      <geom class="visual" name="prop3" type="cylinder" pos="-0.25 0 0.02" size="0.08 0.003"
            rgba=".3 .3 .85 .6"/>
      <geom class="visual" name="prop4" type="cylinder" pos="0 0.25 0.02" size="0.08 0.003"
            rgba=".3 .3 .85 .6"/>
      <site name="rotor1" pos="0.25 0 0"/>
      <site name="rotor2" pos="0 -0.25 0"/>
      <site name="rotor3" pos="-0.25 0 0"/>
      <site name="rotor4" pos="0 0.25 0"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="rotor1" site="rotor1" gear="0 0 1 0 0 -0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="rotor2" site="rotor2" gear="0 0 1 0 0 0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="rotor3" site="rotor3" gear="0 0 1 0 0 -0.2" ctrllimited="true" ctrlrange="0 12"/>
    <motor name="rotor4" site="rotor4" gear="0 0 1 0 0 0.2" ctrllimited="true" ctrlrange="0 12"/>
  </actuator>
</mujoco>
