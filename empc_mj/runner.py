"""Execute a run end to end: folder, config, closed loop with progress and recording, outputs.

Outputs already produced are never lost: config.json is written before the loop, the rows stream
to rows/ while it flies (rowstream.py), and the rows flown so far are written even when the loop
diverges or is interrupted (by Ctrl-C, SIGTERM or SIGHUP: stopping.py).
"""

from __future__ import annotations

import copy
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from tqdm import tqdm

from .config import RunConfig
from .estimation_settings import EstimationSettings
from .memory import check_memory, out_of_memory_as_user_error
from .controllers import build_controller
from .forecast import mjx_overrides
from .metrics import compute_metrics
from .mj_warnings import captured as mujoco_warnings, keep as keep_warnings
from .model import analyse
from .rowstream import RowStream, status_note
from .runio import new_run_dir, write_config, write_json
from .simulate import RunResult, simulate
from .solve_stats import Timed
from .stopping import deferred
from .world import build_world


def draw_figures(traj, config: RunConfig, vehicle, out_dir: Path, note: str = "") -> list[Path]:
    """The run's figures; ``note`` (e.g. "interrupted up to t = 3.00 s") goes in every title."""
    from .figures import make_figures
    if isinstance(traj, dict):
        traj = SimpleNamespace(**traj)
    title = f"{config.scenario} — {vehicle.name}" + (f" [{note}]" if note else "")
    estimation = EstimationSettings.from_config(config)
    from .view import reference_path      # finer than the cycles: (T, 3), or None
    reference = reference_path(config, float(np.max(traj.t, initial=0.0)) + config.control_period)
    return make_figures(traj, out_dir, title=title, reference=reference,
                        trim=vehicle.trim, actuator_names=vehicle.actuator_names,
                        waypoints=np.asarray(config.waypoints) if len(config.waypoints) > 1
                        else None, param_names=estimation.params.names,
                        observed=estimation.observed)


def execute(config: RunConfig, out: str | None = None, progress: bool = True,
            announce=print) -> tuple[RunResult, Path]:
    check_memory(config)                            # an ensemble that cannot fit, before compiling
    vehicle = analyse(config.model)
    world = build_world(config, vehicle)            # bad world settings fail here, early
    controller = Timed(build_controller(config, vehicle))  # fails on what MJX cannot handle
    run_dir = new_run_dir(config, out)
    write_config(run_dir, config, vehicle)
    announce(f"model {vehicle.path}: {vehicle.nu} actuators, mass {vehicle.mass:g} kg, "
             f"hover trim {np.round(vehicle.trim, 4).tolist()}")
    for note in mjx_overrides(copy.copy(vehicle.model)):
        announce(note)

    rows = RowStream(run_dir, vehicle)
    recorder = None
    if config.record:
        from .record import Recorder
        recorder = Recorder(run_dir / "recording.rrd", vehicle, config)
    bar = tqdm(total=config.cycles, unit="cycle", disable=not progress,
               desc=f"{config.scenario} E={config.ensemble}")

    def on_cycle(k, t, state, ctrl, goal, info, schedule, sensed):
        with deferred():             # a signal lands after the cycle's rows are handed over
            rows.add(k, t, state, ctrl, goal, info, schedule, sensed)
            if recorder is not None:
                recorder.on_cycle(k, t, state, ctrl, goal, info, schedule, sensed)
        if k % 8 == 0:
            bar.set_postfix(t=f"{t:.1f}s", pos_err=f"{np.linalg.norm(state[:3] - goal[:3]):.3g}m",
                            refresh=False)
        bar.update(1)

    try:
        # MuJoCo's warnings into the run folder, not MUJOCO_LOG.TXT; XLA's OOM as one line
        with mujoco_warnings() as warned, out_of_memory_as_user_error(config):
            result = simulate(config, on_cycle=on_cycle, vehicle=vehicle, controller=controller,
                              world=world)
    finally:
        bar.close()
        rows.close()
        if recorder is not None:
            recorder.close()

    result.trajectory.save(run_dir / "trajectory.npz")
    rows.remove()                        # trajectory.npz holds every row the parts held
    metrics = compute_metrics(result.trajectory, config, wall_time_s=result.wall_time_s,
                              waypoints_reached=result.waypoints_reached, trim=vehicle.trim)
    metrics.update(controller.stats(len(result.trajectory.t)))
    metrics["status"] = result.status
    if result.status != "ok":
        metrics["stopped"] = result.message
    metrics["compile_time_s"] = result.compile_time_s
    keep_warnings(warned, run_dir, metrics)
    metrics["events"] = [{"t": t, "text": text} for t, text in result.events]
    for t, text in result.events:
        announce(f"t = {t:.3f} s: {text}")
    write_json(run_dir / "metrics.json", metrics)
    if config.figures and len(result.trajectory.t):
        draw_figures(result.trajectory, config, vehicle, run_dir / "figures",
                     note=status_note(result.status, result.trajectory))
    announce(summary(metrics))
    return result, run_dir


def summary(m: dict) -> str:
    def f(key, fmt="{:.4g}", unit=""):
        v = m.get(key)
        return "n/a" if v is None else fmt.format(v) + unit
    lines = [f"{m['cycles']} cycles in {f('wall_time_s', '{:.1f}', ' s')} "
             f"({f('real_time_factor', '{:.1f}', 'x')} real time; compile "
             f"{f('compile_time_s', '{:.1f}', ' s')}), status {m.get('status', '?')}",
             f"settle time {f('settle_time_s', '{:.2f}', ' s')}, final position error "
             f"{f('final_pos_err_m', unit=' m')}, final yaw error {f('final_yaw_err_rad', unit=' rad')}, "
             f"final MAE {f('final_mae')}",
             f"max overshoot {f('max_overshoot_m', unit=' m')}, max tilt {f('max_tilt_rad', unit=' rad')}",
             f"solve time per cycle {f('solve_time_ms_median', '{:.3g}', ' ms')} median, "
             f"{f('solve_time_ms_p99', '{:.3g}', ' ms')} p99"
             + (f", solver failures {m['solver_failures']}" if "solver_failures" in m else "")]
    if m.get("tracking_rms_m") is not None:
        lines.append(f"tracking error from t = {m['tracking_from_s']:g} s: RMS "
                     f"{f('tracking_rms_m', unit=' m')}, max {f('tracking_max_m', unit=' m')}")
    if "waypoints_reached" in m:
        lines.append(f"waypoints reached {m['waypoints_reached']} (laps {m['laps_completed']}), "
                     f"cross-track RMS {f('cross_track_rms_m', unit=' m')}, "
                     f"max {f('cross_track_max_m', unit=' m')}")
    return "\n".join(lines)
