"""The MJX forecast against C MuJoCo and the plant, and its CPU paths (stage loop, batches,
members split over devices, unrolled loop) against the default (the cycle: test_cycle.py).

The controller's default forecast (``integrator="rk4"``: fourth-order RK4 over ``mjx.forward``)
is checked against C MuJoCo's ``mj_step`` RK4 on the same grid and against the plant. The
``integrator="mjx"`` path (``mjx.step``) is checked as follows.

References: C MuJoCo (float64) on ``forecast_model`` (same model, same dt = 0.05 s): (1) its own
``mj_step`` (RK4), which from mujoco-mjx 4.1 (pinned in pyproject.toml) is the scheme MJX
implements (orientations by Runge-Kutta-Munthe-Kaas, fourth order, as C MuJoCo 4.1), so the gap
is MJX's float32 arithmetic alone; (2) the plant (C MuJoCo, RK4 at 5 ms) for the cost of the
coarse grid.
"""

import dataclasses
import re

import jax
import mujoco
import numpy as np
import pytest

from empc_mj.forecast import ForecastSpec, forecast_model, make_forecast
from empc_mj.plant import Plant
from empc_mj.state import free_joint_to_state, state_to_free_joint, wrap_error

X0 = np.array([0.3, -0.2, 1.5, 0.2, -0.15, 0.7, 0.8, -0.4, 0.3, 0.3, -0.2, 0.25])  # tilted, moving
E = 8
def rel_err(states, ref):
    """Elementwise |diff| / max(1, |ref|): absolute below unit magnitude, relative above."""
    return np.abs(wrap_error(np.asarray(states, float) - ref)) / np.maximum(1.0, np.abs(ref))


def rollout(model, qpos, qvel, U, substeps, periods, step):
    out = np.zeros((len(U), periods, 12))
    data = mujoco.MjData(model)
    for e, u in enumerate(U):
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = qpos, qvel, u
        for k in range(periods):
            for _ in range(substeps):
                step(model, data)
            out[e, k] = free_joint_to_state(data.qpos[:7], data.qvel[:6])
    return out


@pytest.fixture(scope="module")
def case(vehicle, forecast_spec, forecast):
    rng = np.random.default_rng(7)
    U = vehicle.trim + rng.uniform(-1.5, 1.5, (E, vehicle.nu))      # 8 distinct commands
    qpos, qvel = state_to_free_joint(X0)
    model = forecast_model(vehicle, forecast_spec)
    assert model.opt.timestep == forecast_spec.dt == 0.05 and forecast_spec.substeps == 5
    args = (model, qpos, qvel, U, forecast_spec.substeps, forecast_spec.periods)
    return dict(U=U, qpos=qpos, qvel=qvel,
                mjx=np.asarray(forecast(qpos, qvel, U)),           # (E, N, 12) float32
                c_step=rollout(*args, mujoco.mj_step))


def test_rk4_forecast_matches_c_mj_step(vehicle, case, rk4_forecast):
    """The default forecast (RK4 at 0.125 s) against C MuJoCo's RK4 ``mj_step`` on the same
    grid: every per-period state of every member within 1e-5 relative (both fourth order, the
    same scheme; float32 round-off dominates, ~1e-6)."""
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)
    model = forecast_model(vehicle, spec)
    assert model.opt.timestep == spec.dt == 0.125 and spec.substeps == 2
    c_step = rollout(model, case["qpos"], case["qvel"], case["U"], spec.substeps, spec.periods,
                     mujoco.mj_step)
    out = np.asarray(rk4_forecast[0.125](case["qpos"], case["qvel"], case["U"]))
    err = rel_err(out, c_step)
    print(f"RK4 forecast (float32) vs C mj_step at dt 0.125: max rel err {err.max():.2e}")
    assert err.max() <= 1e-5


def test_rk4_forecast_default_grid_against_the_plant(vehicle, case, rk4_forecast):
    """Default forecast (RK4 at 0.125 s) against the plant (C MuJoCo, RK4 at 5 ms) for three
    members: terminal position within 2e-5 m (measured ~4e-6 m; cf. 4e-7 m for ``mjx.step``
    at 0.05 s), every variable within 1e-4 (rho = 1e-3 sets the scale that matters)."""
    out = np.asarray(rk4_forecast[0.125](case["qpos"], case["qvel"], case["U"]))
    plant = Plant(vehicle, control_period=0.25)
    for e in range(3):
        plant.reset(X0)
        for _ in range(out.shape[1]):
            plant.step(case["U"][e])
        d = np.abs(wrap_error(out[e, -1] - plant.state()))
        print(f"member {e}: terminal |RK4 forecast(0.125 s) - plant(5 ms)| "
              f"pos {d[:3].max():.1e} m, all {d.max():.1e}")
        assert d[:3].max() <= 2e-5 and d.max() <= 1e-4


def test_forecast_shape_and_dtype(case, forecast_spec):
    assert case["mjx"].shape == (E, forecast_spec.periods, 12)
    assert case["mjx"].dtype == np.float32


def test_forecast_matches_c_mj_step_in_float32(case):
    """Every per-period state of every member within 1e-5 relative of C MuJoCo's ``mj_step``,
    the same RK4 scheme: float32 round-off (eps 1.2e-7, a few ulps a step over 20 steps;
    measured 6.5e-7). A second-order attitude update (MJX before 4.1: 7e-5) fails it."""
    err = rel_err(case["mjx"], case["c_step"])
    print(f"MJX float32 vs C mj_step: max rel err {err.max():.2e}, "
          f"per period {err.max(axis=(0, 2))}")
    assert err.max() <= 1e-5


def test_forecast_grid_cost(vehicle, case):
    """Terminal error of the 0.05 s forecast against the plant (RK4 at 5 ms) for one member,
    i.e. what the coarse grid costs the controller. C MuJoCo's own RK4 at 0.05 s, the same
    scheme, is 5e-8 m off (the grid's cost); MJX adds float32 round-off on positions of ~1.5 m
    (ulp 1.2e-7 m; measured 3.7e-7 m over 20 steps): bounded at 2e-6 m, ~16 ulps. (Before
    mujoco-mjx 4.1 its second-order attitude update cost ~3e-5 m here.)"""
    e = 0
    plant = Plant(vehicle, control_period=0.25)
    plant.reset(X0)
    for _ in range(case["mjx"].shape[1]):
        plant.step(case["U"][e])
    truth = plant.state()
    d_mjx = np.abs(wrap_error(case["mjx"][e, -1] - truth)).reshape(4, 3).max(axis=1)
    d_c = np.abs(wrap_error(case["c_step"][e, -1] - truth)).reshape(4, 3).max(axis=1)
    print(f"terminal |forecast(dt 0.05) - plant(5 ms)| [pos m, euler rad, vel m/s, rates rad/s]:"
          f" MJX {d_mjx}, C RK4 {d_c}")
    assert d_mjx[0] <= 2e-6
    assert d_c.max() <= 1e-6


def test_cpu_stage_loop_forecast_equals_unrolled(vehicle, case, rk4_forecast, monkeypatch):
    """Up to ``STAGE_LOOP_MAX_E`` members the CPU forecast loops over the RK4 stages (the shared
    forecast does); with them unrolled (as on a GPU, or above the bound) it is the same to
    float32 round-off over the 1 s horizon."""
    import empc_mj.forecast as F
    from empc_mj.runtime import jit
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)
    args = (case["qpos"], case["qvel"], case["U"])
    looped = np.asarray(rk4_forecast[0.125](*args))
    monkeypatch.setattr(F, "STAGE_LOOP_MAX_E", 0)
    unrolled = np.asarray(jit(make_forecast(vehicle, spec))(*args))
    np.testing.assert_allclose(looped, unrolled, rtol=1e-5, atol=1e-5)


def test_cpu_stage_loop_is_chosen_by_ensemble_size(vehicle, monkeypatch):
    """The CPU forecast loops over the RK4 stages exactly for ``E <= STAGE_LOOP_MAX_E``
    (``loops_stages``, a choice of speed alone), and the forecast passes that choice to
    ``rk_step``: checked at trace time on each side of the bound (nothing compiles, and the
    trace stops at the first step)."""
    import empc_mj.forecast as F
    hi = F.STAGE_LOOP_MAX_E
    assert [F.loops_stages(n) for n in (1, hi, hi + 1)] == [True, True, False]
    seen = []

    class Seen(Exception):
        pass

    def recording(qacc, layout, data, dt, loop_stages=False, method="rk4"):
        seen.append(loop_stages)
        raise Seen
    monkeypatch.setattr(F, "rk_step", recording)
    forecast = make_forecast(vehicle, ForecastSpec(control_period=0.25, periods=4, max_dt=0.125))
    qpos, qvel = state_to_free_joint(X0)
    for members in (hi, hi + 1):
        seen.clear()
        with pytest.raises(Seen):
            jax.eval_shape(forecast, qpos, qvel, np.zeros((members, vehicle.nu)))
        assert seen == [F.loops_stages(members)], members


def test_members_split_over_cpu_devices_and_batched_equal_one_device(vehicle, case,
                                                                     rk4_forecast, monkeypatch):
    """On the CPU the forecast splits its members over the host's cores as JAX devices
    (``runtime.use_cpu_cores``, which conftest calls as the command line does; at least two
    here) in equal shares, padded, and above ``CPU_BATCH`` members a device runs its share in
    batches (lax.map). With ``CPU_BATCH`` = 20, 99 members go as two shares of 50 (one padded),
    each in batches of 20, 20 and 10. The eight reference members, placed first (on the first
    device, the first batch) and last (on the last, in the remainder beside the padding), come
    out as the one-device, one-batch forecast of them alone (``rk4_forecast``) to float32
    round-off: 1e-5 relative, as the stage loop's. Below MIN_MEMBERS_PER_DEVICE members a
    device, one device runs all."""
    import empc_mj.forecast as F
    from empc_mj import runtime
    n = len(jax.devices())
    assert n >= 2 and jax.default_backend() == "cpu"
    E_split = n * runtime.MIN_MEMBERS_PER_DEVICE + 1               # shares of 49 .., padded
    assert runtime.member_mesh(E_split - 2) is None and runtime.member_mesh(E_split).size == n
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)
    filler = vehicle.trim + 0.5 * np.random.default_rng(4).standard_normal(
        (E_split - 2 * E, vehicle.nu))
    U = np.concatenate([case["U"], filler, case["U"]])
    monkeypatch.setattr(F, "CPU_BATCH", 20)
    split = runtime.jit(make_forecast(vehicle, spec))(case["qpos"], case["qvel"], U)
    assert split.shape == (E_split, 4, 12) and len(split.sharding.device_set) == n
    assert split.sharding.is_fully_replicated      # gathered once, for the update on each device
    one = np.asarray(rk4_forecast[0.125](case["qpos"], case["qvel"], case["U"]))
    split = np.asarray(split)
    for part in (split[:E], split[-E:]):
        assert rel_err(part, one).max() <= 1e-5


def test_forecast_unrolled_loop_gives_the_reference_result(vehicle, case, rk4_forecast):
    """The forecast's loop unrolled two periods at a time (``ForecastSpec.unroll``) against the
    default forecast: every per-period state within 1e-5 relative (float32 round-off, ~1e-6).
    (The lean dynamics are checked against C MuJoCo's ``mj_forward`` in test_integrate.py,
    and the tuned XLA options by every comparison with C MuJoCo here.)"""
    from empc_mj.runtime import jit
    ref = np.asarray(rk4_forecast[0.125](case["qpos"], case["qvel"], case["U"]))
    short = ForecastSpec(0.25, 2, 0.125, unroll=2)
    out = np.asarray(jit(make_forecast(vehicle, short))(case["qpos"], case["qvel"], case["U"]))
    err = rel_err(np.concatenate([out, ref[:, 2:]], axis=1), ref)
    print(f"unrolled: max rel err {err.max():.1e}")
    assert err.max() <= 1e-5


def test_warp_forecast_matches_the_jax_forecast(vehicle, case, forecast_spec):
    """MJX's MuJoCo Warp implementation (``impl="warp"``, the optional ``warp`` extra) runs the
    same ``mjx.step`` RK4 as the JAX one: every per-period state within 1e-5 relative of C
    MuJoCo's physics integrated by that scheme (measured 9e-7) and of the JAX forecast."""
    pytest.importorskip("warp", reason="the warp extra is not installed")
    spec = dataclasses.replace(forecast_spec, impl="warp")
    out = np.asarray(jax.jit(make_forecast(vehicle, spec))(case["qpos"], case["qvel"], case["U"]))
    assert out.shape == case["mjx"].shape and out.dtype == np.float32
    for name, ref in (("C mj_step, the same scheme", case["c_step"]), ("JAX forecast", case["mjx"])):
        err = rel_err(out, ref)
        print(f"MuJoCo Warp vs {name}: max rel err {err.max():.1e}")
        assert err.max() <= 1e-5, name


def test_forecast_impl_errors(vehicle, monkeypatch):
    """Each unusable implementation setting is one ``UserError`` line, before anything compiles."""
    import importlib.util

    from empc_mj.errors import UserError
    cases = {ForecastSpec(0.25, 4, 0.125, impl="cuda"): "unknown forecast impl 'cuda'",
             ForecastSpec(0.25, 4, 0.125, impl="warp"): "use integrator 'mjx'"}
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "warp" else real_find_spec(name, *a))
    cases[ForecastSpec(0.25, 4, 0.125, integrator="mjx", impl="warp")] = \
        "needs warp-lang: pip install 'empc-mj[warp]'"
    for spec, message in cases.items():
        with pytest.raises(UserError, match=re.escape(message)):
            make_forecast(vehicle, spec)
