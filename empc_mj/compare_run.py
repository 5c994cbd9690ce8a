"""One run of ``empc-mj compare``: flown into its folder, in the compare process (serial) or in a
Ray worker (``compare --engine ray``, ``ray_engine``); the same code either way."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def fly(cfg, vehicle, run_dir: Path, bar=None) -> dict:
    """Fly ``cfg`` into the new folder ``run_dir`` (config.json, trajectory.npz, metrics.json);
    returns the run's metrics. ``bar`` (a tqdm) shows the flight's time and error."""
    from .compare import _jsonable, run_quantities
    from .controllers import build_controller, compute_budget
    from .memory import out_of_memory_as_user_error
    from .mj_warnings import captured as mujoco_warnings, keep as keep_warnings
    from .rowstream import RowStream
    from .runio import write_config, write_json
    from .simulate import simulate
    from .solve_stats import Timed
    from .stopping import deferred

    stamps = []
    run_dir.mkdir()
    rows = RowStream(run_dir, vehicle)      # a killed compare keeps the run's rows

    def on_cycle(k, t, state, ctrl, goal, info, schedule, sensed):
        stamps.append(time.perf_counter())
        with deferred():
            rows.add(k, t, state, ctrl, goal, info, schedule, sensed)
        if bar is not None and k % 16 == 0:
            bar.set_postfix(t=f"{t:.1f}s", err=f"{np.linalg.norm(state[:3] - goal[:3]):.3g}m",
                            refresh=False)
            bar.update(0)                  # redraws at most every mininterval

    write_config(run_dir, cfg, vehicle)
    controller = Timed(build_controller(cfg, vehicle))
    try:                                # warnings into the run folder; OOM as one line
        with mujoco_warnings() as warned, out_of_memory_as_user_error(cfg):
            result = simulate(cfg, on_cycle=on_cycle, vehicle=vehicle, controller=controller)
    finally:
        rows.close()
    result.trajectory.save(run_dir / "trajectory.npz")
    rows.remove()
    m = run_quantities(result.trajectory, cfg, vehicle.trim, wall_time_s=result.wall_time_s,
                       waypoints_reached=result.waypoints_reached)
    m["status"] = result.status
    m["compile_time_s"] = getattr(result, "compile_time_s", None)
    m["cycle_time_ms"] = (float(np.median(np.diff(stamps))) * 1e3
                          if len(stamps) > 2 else None)
    m.update(controller.stats(len(result.trajectory.t)))
    rollouts, periods = compute_budget(cfg)
    m["rollouts_per_cycle"], m["horizon_steps"] = rollouts, periods
    keep_warnings(warned, run_dir, m)
    m = _jsonable(m)
    write_json(run_dir / "metrics.json", m)
    return m


def fly_in_worker(config_dict: dict, run_dir: str, mjx_warp: bool = True) -> dict:
    """``fly`` in a Ray worker: the process settings the command line applies, the config
    rebuilt, the model loaded; a folder a failed attempt left is moved aside first.
    ``mjx_warp``: the worker's MJX takes MuJoCo Warp (``runtime.load_mjx``)."""
    from .config import RunConfig
    from .model import analyse
    from .runtime import (enable_compilation_cache, load_mjx, single_threaded_blas,
                          use_cpu_cores)
    load_mjx(with_warp=mjx_warp)
    from .sweep import set_aside
    use_cpu_cores()
    enable_compilation_cache()
    set_aside(Path(run_dir))
    cfg = RunConfig.from_dict(config_dict)
    with single_threaded_blas():
        return fly(cfg, analyse(cfg.model), Path(run_dir))
