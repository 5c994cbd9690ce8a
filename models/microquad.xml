<!--
  A 27 g micro quadrotor (Crazyflie 2.x class), written the way several public micro-quad models
  are: the four rotors are not modelled one by one; instead a collective thrust and three body
  moments act at one site at the body's centre of mass.

  Parameters: m = 0.027 kg, I = diag(1.4e-5, 1.4e-5, 2.2e-5) kg m^2, g = 9.81.
  Controls (all four are `motor` actuators on the site "thrust", whose frame is the body frame):
      thrust  gear "0 0 1 0 0 0"  ctrlrange 0 .. 0.6 N       (2.3 x the weight, 0.265 N)
      roll    gear "0 0 0 1 0 0"  ctrlrange -0.01 .. 0.01 N m
      pitch   gear "0 0 0 0 1 0"  ctrlrange -0.01 .. 0.01 N m
      yaw     gear "0 0 0 0 0 1"  ctrlrange -0.003 .. 0.003 N m
  The gears are unscaled, so a control is a force in N or a moment in N m. The moment bounds are
  what four 0.15 N rotors at 32.5 mm from the roll/pitch axes (and their drag torque for yaw)
  can produce: up to ~700 rad/s^2 in roll and pitch and ~140 rad/s^2 in yaw, far more than the
  paper's manoeuvres need. Public models often scale instead (e.g. a moment gear of 1e-3 with
  ctrlrange -1..1); that changes only the units of the controls, the controller reads the
  wrench per unit control from the gear.
  So B (the wrench per unit control) is diagonal:
      f_z = u_thrust, tau_phi = u_roll, tau_theta = u_pitch, tau_psi = u_yaw,
  and the hover trim is (m g, 0, 0, 0) = (0.26487, 0, 0, 0).

  Integrator: RK4 at 5 ms. The dynamics are a rigid body under a held wrench with no contacts
  or damping, so RK4's error does not grow with the small inertia (the body's rates stay those
  the controller asks for, well below 1 rad/s in the shipped scenarios); 5 ms divides both
  control periods (0.25 s and 0.125 s), and RK4 is what the MJX forecast integrates.

  Contacts are off; the geoms are visual only (mass 0, no collisions) and the inertia is the
  explicit <inertial>. The floor sits below the flight and never touches the vehicle.
-->
<mujoco model="microquad">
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

    <body name="cf" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="0.027" diaginertia="1.4e-5 1.4e-5 2.2e-5"/>
      <geom class="visual" name="board" type="box" size="0.015 0.015 0.004" rgba=".2 .2 .25 1"/>
      <geom class="visual" name="arm_a" type="capsule" size="0.002"
            fromto="0.0325 -0.0325 0 -0.0325 0.0325 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="arm_b" type="capsule" size="0.002"
            fromto="-0.0325 -0.0325 0 0.0325 0.0325 0" rgba=".5 .5 .55 1"/>
      <geom class="visual" name="prop_fr" type="cylinder" size="0.023 0.001"
            pos="0.0325 -0.0325 0.006" rgba=".85 .3 .3 .6"/>
      <geom class="visual" name="prop_br" type="cylinder" size="0.023 0.001"
            pos="-0.0325 -0.0325 0.006" rgba=".3 .3 .85 .6"/>
      <geom class="visual" name="prop_bl" type="cylinder" size="0.023 0.001"
            pos="-0.0325 0.0325 0.006" rgba=".3 .3 .85 .6"/>
      <geom class="visual" name="prop_fl" type="cylinder" size="0.023 0.001"
            pos="0.0325 0.0325 0.006" rgba=".85 .3 .3 .6"/>
      <site name="thrust" pos="0 0 0"/>
    </body>
  </worldbody>

  <!-- The plant's drag when a run sets `wind` (empc_mj/wind.py; models/README.md, "Drag"):
       linear rotor drag kx ky kz (N per m/s) and quadratic body drag cx cy cz (N per (m/s)^2)
       along the body axes. The controller's forecast does not model it. -->
  <custom>
    <numeric name="empc_mj_drag" data="0.007 0.007 0.01  0.0005 0.0005 0.001"/>
  </custom>

  <actuator>
    <motor name="thrust" site="thrust" gear="0 0 1 0 0 0" ctrllimited="true" ctrlrange="0 0.6"/>
    <motor name="roll" site="thrust" gear="0 0 0 1 0 0" ctrllimited="true" ctrlrange="-0.01 0.01"/>
    <motor name="pitch" site="thrust" gear="0 0 0 0 1 0" ctrllimited="true" ctrlrange="-0.01 0.01"/>
    <motor name="yaw" site="thrust" gear="0 0 0 0 0 1" ctrllimited="true" ctrlrange="-0.003 0.003"/>
  </actuator>
</mujoco>
