"""Benchmarks: one EMPC cycle (sampling + forecast + update + selection, host round trip
included) and the forecast alone, against native ``mujoco.rollout`` doing the same rollouts (same
model, integrator step, horizon and members; C MuJoCo's RK4) in the same process.

Times are medians over ``repeats`` after warm-up (compilation excluded). Not a test: the suite
checks correctness only.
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

from .controller import EMPC, EMPCParams
from .forecast import ForecastSpec, forecast_model, make_forecast
from .model import DEFAULT_MODEL, analyse


def _median_time(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def machine() -> str:
    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores; jax {jax.__version__} on {dev.platform} ({dev.device_kind})"


def bench_forecast(ensembles=(16, 100, 1024), horizon=1.0, control_period=0.25,
                   forecast_dt=0.125, repeats=20, threads=None, model=None, integrator="rk4",
                   update_method="svd") -> list[dict]:
    vehicle = analyse(model or DEFAULT_MODEL)
    periods = max(1, int(round(horizon / control_period)))
    spec = ForecastSpec(control_period=control_period, periods=periods, max_dt=forecast_dt,
                        integrator=integrator)
    mj_model = forecast_model(vehicle, spec)
    nstep = periods * spec.substeps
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
        ctl = EMPC(vehicle, spec, EMPCParams(ensemble=E, update_method=update_method))
        state = ctl.init()
        key = jax.random.key(0)
        project = _median_time(lambda: ctl.step(state, qpos, qvel, goal, key), repeats)
        fc = jax.jit(make_forecast(vehicle, spec))
        U_dev = jax.numpy.asarray(vehicle.trim + 0.01 * np.random.default_rng(1).standard_normal(
            (E, vehicle.nu)), jax.numpy.result_type(float))
        forecast_only = _median_time(lambda: fc(qpos, qvel, U_dev).block_until_ready(), repeats)
        rng = np.random.default_rng(0)
        U = vehicle.trim + 0.01 * rng.standard_normal((E, vehicle.nu))
        control = np.repeat(U[:, None, :], nstep, axis=1)            # (E, nstep, nu) held
        init = np.tile(x0, (E, 1))
        out = np.empty((E, nstep, x0.size))
        native = _median_time(lambda: rollout.rollout(mj_model, datas, init, control,
                                                      state=out), repeats)
        rows.append({"ensemble": E, "horizon_s": periods * control_period,
                     "forecast_dt_s": spec.dt, "steps": nstep, "integrator": integrator,
                     "update_method": update_method, "project_s": project,
                     "forecast_s": forecast_only, "forecast_ratio": forecast_only / native,
                     "native_s": native, "ratio": project / native, "native_threads": threads,
                     "machine": machine()})
    return rows


def print_table(rows: list[dict]) -> None:
    if not rows:
        return
    print(f"machine: {rows[0]['machine']}")
    print(f"horizon {rows[0]['horizon_s']} s, forecast dt {rows[0]['forecast_dt_s']:.4g} s "
          f"({rows[0]['steps']} steps, {rows[0]['integrator']}, update {rows[0]['update_method']}),"
          f" native threads {rows[0]['native_threads']}")
    print(f"{'E':>7} {'EMPC cycle [ms]':>16} {'forecast [ms]':>14} {'native rollout [ms]':>20} "
          f"{'cycle/native':>13} {'forecast/native':>16}")
    for r in rows:
        print(f"{r['ensemble']:>7} {1e3 * r['project_s']:>16.3f} {1e3 * r['forecast_s']:>14.3f} "
              f"{1e3 * r['native_s']:>20.3f} {r['ratio']:>13.2f} {r['forecast_ratio']:>16.2f}")
