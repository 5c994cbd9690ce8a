"""The forecast's RK4 (integrate.py) on a model with free, ball and hinge joints, against C
MuJoCo's RK4 (``mj_step``) on the same grid; the forecast's dynamics (dynamics.py) against C
MuJoCo's ``mj_forward``, and against ``mjx.forward`` where constraints make it fall back."""

import contextlib
import functools
import io
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from empc_mj.dynamics import has_constraints, make_qacc, smooth_qacc
from empc_mj.linalg import spd_solve
from empc_mj.integrate import TABLEAUS, JointLayout, quat_rate, rk_step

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


@functools.lru_cache(maxsize=None)
def chain():
    """The free/hinge/ball chain: (MjModel, mjx model, joint layout, jitted step ``step(dx, h,
    method)``, one ``mjx.Data`` of it), shared by the tests below so that each scheme compiles
    once. The stages run as a loop, as the CPU forecast runs them up to 2048 members; the
    unrolled stages equal the loop to round-off (test_forecast.py) and meet the plant
    (test_forecast_grid.py)."""
    m = mujoco.MjModel.from_xml_string(XML)
    mx, layout = mjx.put_model(m), JointLayout(m)
    step = jax.jit(lambda dd, h, method: rk_step(make_qacc(mx), layout, dd, h, True, method),
                   static_argnames="method")
    return m, mx, layout, step, mjx.make_data(mx)


def chain_data(qpos, qvel, ctrl):
    """The chain's ``mjx.Data`` at (qpos, qvel, ctrl), always from one ``make_data``: MJX keeps
    static arrays in the data's pytree, and a new ``make_data`` (or a step's output) carries
    them as new objects, which ``jit`` would compile again for."""
    return chain()[4].replace(qpos=np.asarray(qpos, np.float32),
                              qvel=np.asarray(qvel, np.float32),
                              ctrl=np.asarray(ctrl, np.float32))


def steps_on(dx, step, n, h, method):
    """``n`` steps from ``dx``, each from ``dx`` with the last (qpos, qvel) as host arrays: the
    input stays ``dx``'s pytree (``chain_data``) with the same kind of arrays, so that each
    scheme compiles once (a step's output, placed on a device, would be compiled for again)."""
    q, v = dx.qpos, dx.qvel
    for _ in range(n):
        out = step(dx.replace(qpos=q, qvel=v), h, method)
        q, v = np.asarray(out.qpos), np.asarray(out.qvel)
    return dx.replace(qpos=q, qvel=v)


QVEL0 = np.array([0.3, -0.1, 0.2, 0.5, -0.4, 0.8, 1.5, 2.0, -1.0, 0.5])   # spinning, swinging


def test_rk4_step_matches_c_rk4_on_free_ball_hinge():
    """40 steps of 10 ms from a spinning, swinging state: qpos and qvel within 1e-5 (relative
    above unit magnitude) of C MuJoCo's RK4 (both fourth order; float32 round-off ~1e-6)."""
    m, _, _, step, _ = chain()
    d = mujoco.MjData(m)
    d.qvel[:], d.ctrl[:] = QVEL0, 0.3
    dx = chain_data(d.qpos, d.qvel, d.ctrl)
    for _ in range(40):
        dx = steps_on(dx, step, 1, np.float32(m.opt.timestep), "rk4")
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dx.qvel), d.qvel, rtol=1e-5, atol=1e-5)


def pendulum_error(tab, h):
    """|y(1) - exact| for y'' = -sin(y), y(0) = 1, y'(0) = 0, integrated with the tableau in
    float64 NumPy (independent of ``rk_step``); exact from 1/h' = 4096 steps of the same."""
    def run(n):
        y = np.array([1.0, 0.0])
        for _ in range(n):
            ks = []
            for row in tab.a:
                yi = y + (1 / n) * sum((a * k for a, k in zip(row, ks)), np.zeros(2))
                ks.append(np.array([yi[1], -np.sin(yi[0])]))
            y = y + (1 / n) * sum(b * k for b, k in zip(tab.b, ks))
        return y
    return np.abs(run(round(1 / h)) - run(4096)).max()


@pytest.mark.parametrize("method", list(TABLEAUS))
def test_tableau_converges_at_its_order(method):
    """Each tableau is consistent (weights sum to 1, strictly lower-triangular rows) and, on a
    nonlinear pendulum, its error falls by 2^order (within a factor 1.3) when the step halves
    from 1/8 to 1/16 s: a wrong coefficient drops the order."""
    tab = TABLEAUS[method]
    assert abs(sum(tab.b) - 1) < 1e-14 and all(len(r) == i for i, r in enumerate(tab.a))
    ratio = pendulum_error(tab, 1 / 8) / pendulum_error(tab, 1 / 16)
    print(f"{method}: error ratio {ratio:.1f} (2^{tab.order} = {2 ** tab.order})")
    assert 2 ** tab.order / 1.3 <= ratio <= 2 ** tab.order * 1.3


def test_rk6_step_against_a_fine_c_rk4_reference():
    """Eight RK6 steps of 50 ms over MJX's dynamics (float32) from the spinning, swinging state
    against C MuJoCo's RK4 at 0.1 ms (float64, converged): qpos within 1e-4 (measured 2.7e-5)
    and qvel within 2e-4 relative above unit magnitude (6.6e-5); RK4 on the same grid is ~40x
    further off (1.0e-3), so this is the sixth-order scheme at work, not a lucky grid."""
    m, _, _, step, _ = chain()
    fine = mujoco.MjModel.from_xml_string(XML)
    fine.opt.timestep = 1e-4
    ref = mujoco.MjData(fine)
    ref.qvel[:], ref.ctrl[:] = QVEL0, 0.3
    mujoco.mj_step(fine, ref, nstep=4000)
    err = {}
    for method in ("rk6", "rk4"):
        dx = steps_on(chain_data(m.qpos0, QVEL0, np.full(m.nu, 0.3)), step, 8,
                      np.float32(0.05), method)
        err[method] = (np.abs(np.asarray(dx.qpos) - ref.qpos).max(),
                       (np.abs(np.asarray(dx.qvel) - ref.qvel) / np.maximum(1, np.abs(ref.qvel))).max())
    print(f"0.4 s at 50 ms steps vs C RK4 at 0.1 ms (qpos, qvel): {err}")
    assert err["rk6"][0] <= 1e-4 and err["rk6"][1] <= 2e-4
    assert err["rk4"][0] >= 10 * err["rk6"][0]


# --- the forecast's dynamics (dynamics.py) against mjx.forward ---------------------------------

# One model per kind of actuation and passive force (the X quad and the hexarotor are built like
# the paper's quadrotor: motors on rotor sites).
MODELS = [Path(__file__).resolve().parents[1] / "models" / f"{name}.xml"
          for name in ("quadrotor", "microquad", "quadrotor_fluid")]


@pytest.mark.parametrize("n, k", [(1, None), (6, None), (12, None), (12, 4)])
def test_spd_solve_matches_numpy(n, k):
    """Unrolled Cholesky solve of a random SPD system (condition ~1e3; one right-hand side or
    k of them) against NumPy's float64 solve: float32 relative error ~cond * eps ~1e-4;
    tolerance 1e-3 of max |x|."""
    rng = np.random.default_rng(n)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    M = Q @ np.diag(np.logspace(0, 3, n)) @ Q.T
    b = rng.standard_normal(n if k is None else (n, k))
    x = np.asarray(jax.jit(spd_solve)(M.astype(np.float32), b.astype(np.float32)))
    ref = np.linalg.solve(M, b)
    np.testing.assert_allclose(x, ref, atol=1e-3 * np.abs(ref).max())


def _random_data(m, seed):
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[:3] += rng.uniform(-1, 1, 3)
    q = rng.standard_normal(4)
    d.qpos[3:7] = q / np.linalg.norm(q)
    d.qvel[:] = rng.uniform(-1, 1, m.nv)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    d.ctrl[:] = rng.uniform(lo, hi)
    return d


def _c_qacc(m, ds, qfrc=None, xfrc=None):
    """C MuJoCo's ``mj_forward`` qacc (float64) at each state, with the applied forces given."""
    out = []
    for i, d in enumerate(ds):
        d.qfrc_applied[:] = 0 if qfrc is None else qfrc[i]
        d.xfrc_applied[:] = 0 if xfrc is None else xfrc[i]
        mujoco.mj_forward(m, d)
        out.append(d.qacc.copy())
    return np.array(out)


@pytest.mark.parametrize("path", MODELS + ["free-ball-hinge"], ids=lambda p: getattr(p, "stem", p))
def test_smooth_qacc_matches_c_mj_forward(path):
    """``smooth_qacc`` (MJX's smooth pipeline + unrolled solve, float32) against C MuJoCo's
    ``mj_forward`` qacc (float64), on shipped models (site rotors, one-site thrust and moments,
    fluid drag) and on a free/hinge/ball chain with joint damping (passive forces), at 4 random
    states and commands with random applied forces (qfrc_applied, xfrc_applied): within 1e-5
    relative to max |qacc| (float32 through the mass matrix's solve; measured 1.8e-7 to
    1.5e-6, the chain's the largest). ``applied=False`` is checked on the quadrotor's states
    without them."""
    m = (mujoco.MjModel.from_xml_string(XML) if path == "free-ball-hinge"
         else mujoco.MjModel.from_xml_path(str(path)))
    if m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4      # as forecast.mjx_overrides
    mx = mjx.put_model(m)
    assert not has_constraints(mx)
    rng = np.random.default_rng(0)
    ds = [_random_data(m, seed) for seed in range(4)]
    qfrc, xfrc = rng.standard_normal((4, m.nv)), rng.standard_normal((4, m.nbody, 6))
    stack = lambda xs: np.stack(xs).astype(np.float32)   # noqa: E731
    free = mjx.make_data(mx)
    free = jax.vmap(lambda q, v, u: free.replace(qpos=q, qvel=v, ctrl=u))(
        stack([d.qpos for d in ds]), stack([d.qvel for d in ds]), stack([d.ctrl for d in ds]))
    pushed = free.replace(qfrc_applied=stack(qfrc), xfrc_applied=stack(xfrc))
    # the default forecast has no applied forces (the estimator's wrench brings them): that
    # variant once, on the paper's quadrotor
    cases = [(pushed, True, _c_qacc(m, ds, qfrc, xfrc))]
    if getattr(path, "stem", "") == "quadrotor":
        cases.append((free, False, _c_qacc(m, ds)))
    for dx, applied, ref in cases:
        got = np.asarray(jax.jit(jax.vmap(lambda dd: smooth_qacc(mx, dd, applied)))(dx))
        np.testing.assert_allclose(got, ref, atol=1e-5 * np.abs(ref).max())


def test_make_qacc_falls_back_to_mjx_forward_with_constraints():
    """A model with contact rows (a floor, contacts on) takes ``mjx.forward`` unchanged: the
    traced computation is ``mjx.forward``'s qacc, op for op (nothing compiles), which in
    contact includes the constraint forces (C MuJoCo's: the floor pushes the sphere up)."""
    m = mujoco.MjModel.from_xml_string("""
    <mujoco><option timestep="0.005"/>
      <worldbody><geom type="plane" size="5 5 0.1"/>
        <body pos="0 0 0.09"><freejoint/><geom type="sphere" size="0.1" mass="1"/></body>
      </worldbody></mujoco>""")
    mx = mjx.put_model(m)
    assert has_constraints(mx)
    dx = mjx.make_data(mx).replace(qpos=np.asarray(m.qpos0, np.float32))
    ref = jax.make_jaxpr(lambda d: mjx.forward(mx, d).qacc)(dx)
    got = jax.make_jaxpr(make_qacc(mx))(dx)
    assert str(got) == str(ref)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert d.qacc[2] > 0 and d.ncon > 0
