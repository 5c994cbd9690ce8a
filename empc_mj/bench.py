"""Benchmarks: one EMPC cycle (sampling + forecast + update + selection, host round trip
included) and the forecast alone, against native ``mujoco.rollout`` doing the same rollouts (same
model, integrator step, horizon and members; C MuJoCo's RK4) in the same process.

Times are medians over ``repeats`` after warm-up (compilation excluded); the three are timed in
turn within each repeat, so that a slower spell of the machine hits them alike. Not a test: the
suite checks correctness only.
"""

from __future__ import annotations

import os
import platform
import statistics
import time

import jax
import mujoco
import numpy as np
from mujoco import rollout

from . import runtime
from .controller import EMPC, EMPCParams
from .cycle_call import result_reading
from .errors import UserError
from .forecast import ForecastSpec, forecast_model, make_forecast
from .model import DEFAULT_MODEL, analyse
from .plant import Plant
from .runtime import RuntimeOptions, jit, single_threaded_blas
from .state import state_to_free_joint, wrap_error


def median_times(fns: dict, repeats: int, warmup: int = 2) -> dict:
    """Median wall time of each callable in ``fns``, timed round-robin ``repeats`` times."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def machine() -> str:
    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores; jax {jax.__version__} on {dev.platform} ({dev.device_kind})"


def forecast_accuracy(vehicle, spec: ForecastSpec, forecast=None, members: int = 8) -> dict:
    """The forecast's error at the horizon against the plant (C MuJoCo, float64, at the model's
    own timestep), from a tilted, moving state with commands off hover by up to 1.5 units of the
    vehicle's perturbation basis in each mode (+-1.5 N a mode on the paper's quadrotor): the max
    over members of the terminal position error [m] and of the largest state error (angles
    wrapped). ``forecast``: the compiled forecast being timed (built from ``spec`` if None)."""
    x0 = np.array([0.3, -0.2, 1.5, 0.2, -0.15, 0.7, 0.8, -0.4, 0.3, 0.3, -0.2, 0.25])
    rng = np.random.default_rng(7)
    eps = rng.uniform(-1.5, 1.5, (members, vehicle.perturbation.shape[1]))
    U = np.clip(vehicle.trim + eps @ vehicle.perturbation.T, vehicle.ctrl_lo, vehicle.ctrl_hi)
    qpos, qvel = vehicle.model.qpos0.copy(), np.zeros(vehicle.model.nv)   # any other joints at rest
    qa, va = vehicle.qpos_adr, vehicle.qvel_adr
    qpos[qa:qa + 7], qvel[va:va + 6] = state_to_free_joint(x0)
    forecast = forecast or jit(make_forecast(vehicle, spec))
    out = np.asarray(forecast(qpos, qvel, U))[:, -1]                               # (members, 12)
    plant = Plant(vehicle, spec.control_period)
    err = []
    for e in range(members):
        plant.reset(x0)
        for _ in range(spec.periods):
            plant.step(U[e])
        err.append(np.abs(wrap_error(out[e] - plant.state())))
    err = np.array(err)
    return {"horizon_pos_err_m": float(err[:, :3].max()), "horizon_state_err": float(err.max()),
            "plant_dt_s": plant.timestep}


def bench_forecast(ensembles=(16, 100, 1024), horizon=1.0, control_period=0.25,
                   forecast_dt=0.125, repeats=20, threads=None, model=None, integrator="rk4",
                   update_method="svd", dynamics_kind="lean", unroll=1,
                   xla_defaults=False, impl="jax", transfers="auto") -> list[dict]:
    """One row per E. The levers of ``empc-mj bench`` are the arguments: the forecast's grid and
    integrator, its dynamics (``ForecastSpec.dynamics``), loop unrolling, MJX's implementation
    (``impl``), the update's method, ``xla_defaults`` (XLA's default CPU options instead of
    ``runtime.cpu_compiler_options``) and how the cycle's result comes back (``transfers``,
    ``cycle_call.pinned_host``): both as ``runtime.RuntimeOptions``."""
    _check(ensembles, horizon, control_period, forecast_dt, repeats, unroll, threads)
    if transfers not in runtime.TRANSFER_KINDS:
        raise UserError(f"bench: transfers must be one of {', '.join(runtime.TRANSFER_KINDS)}, "
                        f"got {transfers!r}")
    options = RuntimeOptions(host_transfers=transfers, xla_cpu_tuning=not xla_defaults)
    with single_threaded_blas():
        return _bench(ensembles, horizon, control_period, forecast_dt, repeats, threads, model,
                      integrator, update_method, dynamics_kind, unroll, options, impl)


def _check(ensembles, horizon, control_period, forecast_dt, repeats, unroll, threads) -> None:
    """One clear line for settings the benchmark cannot run with."""
    bad = []
    if min(ensembles) < 2:
        bad.append(f"ensemble sizes must be >= 2, got {list(ensembles)}")
    for name, value in (("horizon", horizon), ("control period", control_period),
                        ("forecast dt", forecast_dt)):
        if not value > 0:
            bad.append(f"{name} must be > 0, got {value}")
    for name, value in (("repeats", repeats), ("unroll", unroll),
                        ("threads", 1 if threads is None else threads)):
        if value < 1:
            bad.append(f"{name} must be >= 1, got {value}")
    if bad:
        raise UserError("bench: " + "; ".join(bad))


def _bench(ensembles, horizon, control_period, forecast_dt, repeats, threads, model, integrator,
           update_method, dynamics_kind, unroll, options: RuntimeOptions, impl) -> list[dict]:
    vehicle = analyse(model or DEFAULT_MODEL)
    periods = max(1, int(round(horizon / control_period)))
    spec = ForecastSpec(control_period=control_period, periods=periods, max_dt=forecast_dt,
                        integrator=integrator, dynamics=dynamics_kind, unroll=unroll, impl=impl)
    fc = jit(make_forecast(vehicle, spec), options)   # one trace; compiled once per E
    accuracy = forecast_accuracy(vehicle, spec, fc)
    mj_model = forecast_model(vehicle, spec)
    nstep = spec.steps
    threads = threads or os.cpu_count() or 1
    datas = [mujoco.MjData(mj_model) for _ in range(threads)]
    mujoco.mj_forward(mj_model, datas[0])
    spec_full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.empty(mujoco.mj_stateSize(mj_model, spec_full))
    mujoco.mj_getState(mj_model, datas[0], x0, spec_full)
    qpos, qvel = datas[0].qpos.copy(), datas[0].qvel.copy()
    goal = np.array([1.0, 1.0, 1.0, 0, 0, np.pi / 2] + [0.0] * 6)
    rows = []
    for E in ensembles:
        ctl = EMPC(vehicle, spec, EMPCParams(ensemble=E, update_method=update_method), options)
        state, key = ctl.init(), jax.random.key(0)
        U = vehicle.trim + 0.01 * np.random.default_rng(1).standard_normal((E, vehicle.nu))
        U_dev = jax.numpy.asarray(U, jax.numpy.result_type(float))
        control = np.repeat(U[:, None, :], nstep, axis=1)            # (E, nstep, nu) held
        init = np.tile(x0, (E, 1))
        out = np.empty((E, nstep, x0.size))
        t = median_times({
            "cycle": lambda: jax.block_until_ready(ctl.step(state, qpos, qvel, goal, key)),
            "forecast": lambda: fc(qpos, qvel, U_dev).block_until_ready(),
            "native": lambda: rollout.rollout(mj_model, datas, init, control, state=out),
        }, repeats)
        wait, read = result_reading(options)
        rows.append({"ensemble": E, "horizon_s": periods * control_period,
                     "forecast_dt_s": spec.dt, "steps": nstep, "integrator": integrator,
                     "impl": impl,
                     "dynamics": dynamics_kind, "unroll": unroll,
                     "xla_defaults": not options.xla_cpu_tuning,
                     "update_method": update_method, "transfers": options.transfers(),
                     "result_wait": wait, "result_read": read,
                     "project_s": t["cycle"],
                     "forecast_s": t["forecast"], "forecast_ratio": t["forecast"] / t["native"],
                     "native_s": t["native"], "ratio": t["cycle"] / t["native"],
                     "native_threads": threads, **accuracy, "machine": machine(),
                     "devices": len(jax.devices()),
                     "xla_flags": os.environ.get("XLA_FLAGS", "")})
    return rows


def print_table(rows: list[dict]) -> None:
    if not rows:
        return
    print(f"machine: {rows[0]['machine']}")
    print(f"horizon {rows[0]['horizon_s']} s, forecast dt {rows[0]['forecast_dt_s']:.4g} s "
          f"({rows[0]['steps']} steps, {rows[0]['integrator']} on MJX {rows[0]['impl']}, "
          f"{'dynamics ' + rows[0]['dynamics'] + ', ' if rows[0]['integrator'] == 'rk4' else ''}"
          f"unroll {rows[0]['unroll']}, update {rows[0]['update_method']}, "
          f"{rows[0]['transfers']} input and result transfer"
          f"{', XLA defaults' if rows[0]['xla_defaults'] else ''}), "
          f"native threads {rows[0]['native_threads']}")
    print(f"forecast error at the horizon vs the plant (C MuJoCo, "
          f"{rows[0]['plant_dt_s'] * 1e3:g} ms steps): "
          f"position {rows[0]['horizon_pos_err_m']:.1e} m, "
          f"any variable {rows[0]['horizon_state_err']:.1e}")
    print(f"{'E':>7} {'EMPC cycle [ms]':>16} {'forecast [ms]':>14} {'native rollout [ms]':>20} "
          f"{'cycle/native':>13} {'forecast/native':>16}")
    for r in rows:
        print(f"{r['ensemble']:>7} {1e3 * r['project_s']:>16.3f} {1e3 * r['forecast_s']:>14.3f} "
              f"{1e3 * r['native_s']:>20.3f} {r['ratio']:>13.2f} {r['forecast_ratio']:>16.2f}")
