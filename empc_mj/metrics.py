"""Run metrics from the per-cycle rows: settling, overshoot, tilt, waypoint legs, cross-track."""

from __future__ import annotations

import math

import numpy as np

from .state import POS, wrap_error

SETTLE_RADIUS_M = 0.05
RMS_WINDOW_S = 20.0     # rms_pos_err_m: the run's last 20 s, where a hold is judged


def settle_time(t, pos_err, radius=SETTLE_RADIUS_M):
    """First time after which the position error stays below ``radius`` (None if never)."""
    outside = np.flatnonzero(pos_err >= radius)
    if len(outside) == 0:
        return float(t[0])
    if outside[-1] == len(t) - 1:
        return None
    return float(t[outside[-1] + 1])


def overshoot_per_axis(state, goal, start):
    """Largest excursion past the goal along each axis, in the direction of travel (m, >= 0).

    For an axis the goal does not move along, any excursion from it counts.
    """
    d = state[:, POS] - goal[:, POS]                       # (K, 3)
    direction = np.sign(goal[:, POS] - start[:, POS])       # (K, 3), 0: no travel on that axis
    past = np.where(direction != 0, direction * d, np.abs(d))
    return np.maximum(past.max(axis=0), 0.0) if len(d) else np.zeros(3)


def tilt(state):
    """Angle between the body z axis and the vertical (rad), for ZYX Euler angles."""
    return np.arccos(np.clip(np.cos(state[:, 3]) * np.cos(state[:, 4]), -1.0, 1.0))


def cross_track(pos, a, b):
    """Distance of points ``pos`` (K, 3) from the segment a-b (each (K, 3) or (3,))."""
    ab = b - a
    L2 = np.sum(ab * ab, axis=-1, keepdims=True)
    s = np.clip(np.sum((pos - a) * ab, axis=-1, keepdims=True) / np.where(L2 > 0, L2, 1), 0, 1)
    return np.linalg.norm(pos - (a + s * ab), axis=-1)


def last_window(t, control_period: float, window: float = RMS_WINDOW_S) -> np.ndarray:
    """Mask of the rows in the last ``window`` seconds of flight (all rows if it is shorter)."""
    end = t[-1] + control_period
    return t >= end - window - 1e-9 * max(1.0, end)


def _f(x):
    return None if x is None or not math.isfinite(x) else float(x)


def control_effort(ctrl, trim, control_period: float) -> float:
    """sum_k ||u_k - trim||^2 dT over the cycles (N^2 s for thrust commands)."""
    ctrl = np.asarray(ctrl, float)
    if ctrl.size == 0:
        return 0.0
    return float(np.sum((ctrl.reshape(len(ctrl), -1) - np.asarray(trim, float)) ** 2)
                 * control_period)


def compute_metrics(traj, config, *, wall_time_s: float, waypoints_reached: int,
                    trim=None) -> dict:
    """All metrics of a run as a JSON-able dict (``control_effort`` when ``trim`` is given)."""
    t, x, g = traj.t, traj.state, traj.goal
    K = len(t)
    m = {"cycles": K, "ensemble": config.ensemble, "horizon_s": config.horizon,
         "control_period_s": config.control_period, "wall_time_s": wall_time_s,
         "real_time_factor": _f(K * config.control_period / wall_time_s) if wall_time_s else None}
    if K == 0:
        return m
    pos_err = np.linalg.norm(x[:, POS] - g[:, POS], axis=1)
    err = wrap_error(x - g)
    wp = traj.waypoint_index
    # Where each leg started: the initial state for the first goal, else the previous waypoint.
    W = np.asarray(config.waypoints, float).reshape(-1, 12)
    trajectory = getattr(config, "trajectory", None)      # a config-like object may lack it
    start = x[:1] if trajectory is not None else np.asarray(config.initial_state)[None]
    prev = (np.where(wp[:, None] == 0, start, W[(wp - 1) % len(W)]) if len(W)
            else np.broadcast_to(start, x.shape))
    over = overshoot_per_axis(x, g, prev)
    m.update({
        "settle_time_s": settle_time(t, pos_err) if len(W) == 1 else None,
        "final_pos_err_m": float(pos_err[-1]),
        "final_yaw_err_rad": float(abs(err[-1, 5])),
        "final_mae": float(np.mean(np.abs(err[-1]))),
        "rms_pos_err_m": float(np.sqrt(np.mean(pos_err[last_window(t, config.control_period)]
                                               ** 2))),
        "max_overshoot_m": float(over.max()),
        "overshoot_m_per_axis": over.tolist(),
        "max_tilt_rad": float(tilt(x).max()),
        "max_abs_roll_rad": float(np.abs(x[:, 3]).max()),
        "max_abs_pitch_rad": float(np.abs(x[:, 4]).max()),
        "min_prior_sigma": float(traj.prior_sigma.min()),
        # None for a controller without an ensemble (NMPC: the column is NaN)
        "min_weakest_singular": _f(float(np.min(traj.weakest_singular))),
        # forecasts left out of the update for not being finite, over the run
        "dropped_members": int(np.sum(getattr(traj, "dropped_members", 0))),
    })
    if trim is not None:
        m["control_effort"] = control_effort(traj.ctrl, trim, config.control_period)
    if trajectory is not None:
        from .references import Reference
        m.update(tracking_metrics(t, x, g, Reference.from_dict(trajectory).period))
    if len(W) > 1:
        m.update(waypoint_metrics(t, x, wp, W, waypoints_reached, config.control_period))
    if getattr(traj, "estimate", None) is not None:
        m.update(estimation_metrics(traj, config))
    return m


def estimation_metrics(traj, config) -> dict:
    """The filter's accuracy and consistency: the RMS of its position error (whole run and the
    last window), its final parameters, and the NIS averaged over the analyses after the first
    with its two-sided 95 % chi-square band (``estimator.nis_band``): a consistent filter's
    mean NIS falls inside it 19 times in 20."""
    from .estimation_settings import EstimationSettings
    from .estimator import nis_band
    settings = EstimationSettings.from_config(config)
    t = np.asarray(traj.t, float)
    e = np.linalg.norm(np.asarray(traj.estimate)[:, POS] - np.asarray(traj.state)[:, POS], axis=1)
    last = last_window(t, config.control_period)
    nis = np.asarray(traj.nis, float)[1:]
    band = nis_band(settings.observed, len(nis)) if len(nis) else (None, None)
    mean_nis = float(nis.mean()) if len(nis) else None
    names = settings.params.names
    return {"estimate_rms_pos_err_m": float(np.sqrt(np.mean(e ** 2))),
            "estimate_rms_pos_err_last_m": float(np.sqrt(np.mean(e[last] ** 2))),
            "nis_mean": mean_nis, "nis_band_95": list(band),
            "nis_consistent": (None if mean_nis is None
                               else bool(band[0] <= mean_nis <= band[1])),
            "params_final": dict(zip(names, np.asarray(traj.params)[-1].tolist())),
            "params_std_final": dict(zip(names, np.asarray(traj.params_std)[-1].tolist()))}


def tracking_metrics(t, x, reference, period: float) -> dict:
    """The distance from the reference at the same time, RMS and max, from the end of the
    reference's first period on (the run starts at rest on a moving reference: the first
    period is the catching up); None for a run shorter than that."""
    after = t >= period - 1e-9 * max(1.0, period)
    if not np.any(after):
        return {"tracking_rms_m": None, "tracking_max_m": None, "tracking_from_s": period}
    d = np.linalg.norm(x[after][:, POS] - reference[after][:, POS], axis=1)
    return {"tracking_rms_m": float(np.sqrt(np.mean(d ** 2))), "tracking_max_m": float(d.max()),
            "tracking_from_s": float(period)}


def waypoint_metrics(t, x, wp, W, reached, dt) -> dict:
    """Per-leg times and cross-track error against the straight track between waypoints."""
    switches = np.flatnonzero(np.diff(wp) > 0) + 1          # rows where a new goal took over
    reach_times = [float(t[k]) for k in switches]            # time each waypoint was reached
    legs = np.diff([0.0] + reach_times).tolist()
    m = {"waypoints_reached": int(reached), "waypoint_reach_times_s": reach_times,
         "leg_times_s": legs, "laps_completed": int(reached // len(W))}
    if len(switches):
        k0 = switches[0]                                      # from the first waypoint reached
        a = W[(wp[k0:] - 1) % len(W), :3]
        b = W[wp[k0:] % len(W), :3]
        ct = cross_track(x[k0:, POS], a, b)
        m.update({"cross_track_rms_m": float(np.sqrt(np.mean(ct ** 2))),
                  "cross_track_max_m": float(ct.max())})
    else:
        m.update({"cross_track_rms_m": None, "cross_track_max_m": None})
    return m
