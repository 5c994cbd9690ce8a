"""The forecast's RK4 (integrate.py) on a model with free, ball and hinge joints, against C
MuJoCo's RK4 (``mj_step``) on the same grid."""

import contextlib
import io

import jax
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from empc_mj.integrate import JointLayout, quat_rate, rk4_step

XML = """
<mujoco>
  <option timestep="0.01" integrator="RK4"><flag contact="disable"/></option>
  <worldbody>
    <body name="base" pos="0 0 1">
      <freejoint/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.1 0.12 0.15"/>
      <body name="arm" pos="0.2 0 0">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.01"/>
        <inertial pos="0.1 0 0" mass="0.2" diaginertia="0.001 0.002 0.002"/>
        <body name="tip" pos="0.2 0 0">
          <joint name="ball" type="ball"/>
          <inertial pos="0 0 -0.05" mass="0.1" diaginertia="0.001 0.001 0.0005"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="hinge" ctrlrange="-1 1"/></actuator>
</mujoco>
"""


def test_quat_rate_matches_mujoco_integration():
    """q' from quat_rate against a central difference of MuJoCo's own quaternion integration
    (``mju_quatIntegrate``, what ``mj_integratePos`` applies to free and ball joints), h = 1e-4:
    truncation ~h^2, float32 ~1e-7; tolerance 1e-5."""
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    w = np.array([0.3, -1.2, 0.7])
    h, ends = 1e-4, []
    for sign in (1, -1):
        qq = q.copy()
        mujoco.mju_quatIntegrate(qq, w, sign * h)
        ends.append(qq)
    ref = (ends[0] - ends[1]) / (2 * h)
    np.testing.assert_allclose(np.asarray(quat_rate(q, w)), ref, atol=1e-5)


def test_rk4_step_matches_c_rk4_on_free_ball_hinge():
    """40 steps of 10 ms from a spinning, swinging state: qpos and qvel within 1e-5 (relative
    above unit magnitude) of
    C MuJoCo's RK4 (both fourth order; float32 round-off ~1e-6)."""
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    d.qvel[:] = np.array([0.3, -0.1, 0.2, 0.5, -0.4, 0.8, 1.5, 2.0, -1.0, 0.5])
    d.ctrl[:] = 0.3
    mx = mjx.put_model(m)
    layout = JointLayout(m)
    step = jax.jit(lambda dd: rk4_step(mjx, mx, layout, dd, m.opt.timestep))
    dx = mjx.make_data(mx).replace(qpos=d.qpos.astype(np.float32), qvel=d.qvel.astype(np.float32),
                                   ctrl=d.ctrl.astype(np.float32))
    for _ in range(40):
        dx = step(dx)
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dx.qvel), d.qvel, rtol=1e-5, atol=1e-5)
