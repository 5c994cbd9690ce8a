"""Closed-loop acceptance runs at the paper's settings, against the paper's reported behaviour and
the numbers the README gives for this code (seed 0).

Experiment 1 (paper, "Climb, Move, Rotate, and Hover"): a critically damped approach reaching the
goal by about 15 s, no overshoot, a sharp initial rotor kick relaxing to hover without oscillation.
The authors' code gives: position error < 0.05 m for good from 14.25 s, overshoot < 2e-4 m, yaw
within 0.01 rad from 10.25 s, max tilt 0.023 rad.

Experiment 2 ("Waypoint Following"): the authors' code reaches the waypoints at 9.9, 29.4, 49.0,
68.5 and 88.1 s with cross-track RMS 5.3 mm and max 4.8 cm.

The bounds sit just outside the seed-to-seed spread of this code, so that a regression fails while
another machine's round-off (which moves a run as another seed would) passes. Seeds 0-3 (and 0-4
in docs/compare.md) measured: climb settle 14.25 s in every seed (the time is quantised to the
0.25 s cycle), overshoot 5.6e-5 .. 1.1e-4 m, final 12-variable MAE 9.3e-6 .. 2.1e-5, final yaw
error 2.5e-6 .. 5.5e-5 rad, final position error 3.0e-5 .. 6.2e-5 m, tilt 0.0303 .. 0.0304 rad
(|roll| 0.0189 .. 0.0191, |pitch| 0.0237 .. 0.0239); waypoints: 5 reached, each within one
0.125 s cycle of seed 0's 9.875, 29.375, 49.0, 68.625, 88.25 s, cross-track RMS 2.97 .. 2.99 mm
and max 9.48 .. 9.50 mm, tilt 0.0194 rad; the weakest whitened singular value >= 1.42 in both.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from reference_signature import machine_signature

from empc_mj.cli import main
from empc_mj.state import wrap_error


@pytest.fixture(scope="module")
def climb_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "climb"
    assert main(["run", "climb", "--out", str(out), "-q"]) == 0   # 100 s, E = 100, the paper's
    with np.load(out / "trajectory.npz") as f:
        traj = {k: f[k] for k in f.files}
    return traj, json.loads((out / "metrics.json").read_text())


def test_climb_reaches_and_holds_the_goal(climb_run):
    traj, m = climb_run
    t, x, g = traj["t"], traj["state"], traj["goal"]
    pos_err = np.linalg.norm(x[:, :3] - g[:, :3], axis=1)
    assert 14.0 <= m["settle_time_s"] <= 14.5               # README 14.25 s; one cycle either way
    assert np.all(pos_err[t >= 14.5] < 0.05)
    assert np.all(x[:, :3] - g[:, :3] < 2e-4)               # overshoot past the goal, each axis
    assert m["max_overshoot_m"] < 2e-4                      # README 7.9e-5 m; the authors' < 2e-4
    assert abs(wrap_error(x[-1] - g[-1])[5]) < 1e-4         # final yaw error (seeds <= 5.5e-5)
    assert m["final_pos_err_m"] < 1e-4                      # seeds <= 6.2e-5 m
    assert m["final_mae"] < 5e-5                            # README 9.3e-6; seeds <= 2.1e-5
    assert 0.029 <= m["max_tilt_rad"] <= 0.032              # README 0.030 rad
    assert m["max_abs_roll_rad"] <= 0.020 and m["max_abs_pitch_rad"] <= 0.025   # 0.019 / 0.024
    assert m["min_weakest_singular"] > 1.3                  # the gain stays healthy (>= 1.42)
    assert m["mujoco_warnings"] == 0
    assert m["dropped_members"] == 0 and not np.any(traj["dropped_members"])   # all finite


def test_climb_control_kicks_then_relaxes_to_hover(climb_run):
    traj, _ = climb_run
    u, t = traj["ctrl"], traj["t"]
    trim = 4.905
    assert np.abs(u[0] - trim).max() > 1.5                  # the sharp kick (seeds 1.83 .. 1.85 N)
    assert np.abs(u[t >= 30.0] - trim).max() < 2e-3          # back at hover (seeds <= 6.5e-4 N)
    assert np.all(np.isfinite(u)) and np.all(u >= 0) and np.all(u <= 12)
    assert np.all(traj["prior_sigma"] > 0)                  # the spread never collapsed


@pytest.fixture(scope="module")
def waypoint_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "waypoints"
    assert main(["run", "waypoints", "--out", str(out), "-q", "--no-figures",
                 "--record-every", "8"]) == 0
    with np.load(out / "trajectory.npz") as f:
        traj = {k: f[k] for k in f.files}
    return traj, json.loads((out / "metrics.json").read_text())


def test_waypoints_flies_the_square(waypoint_run):
    traj, m = waypoint_run
    assert m["waypoints_reached"] == 5
    idx = traj["waypoint_index"]
    assert np.all(np.diff(idx) >= 0) and idx[-1] == m["waypoints_reached"]   # in order
    # README 9.9, 29.4, 49.0, 68.6, 88.2 s: within two 0.125 s cycles of seed 0's times
    np.testing.assert_allclose(m["waypoint_reach_times_s"], [9.875, 29.375, 49.0, 68.625, 88.25],
                               rtol=0, atol=0.25)
    assert m["cross_track_rms_m"] <= 3.2e-3                 # README 3.0 mm (seeds 2.97 .. 2.99)
    assert m["cross_track_max_m"] <= 1.0e-2                 # README 9.5 mm (seeds 9.48 .. 9.50)
    assert np.all(np.isfinite(traj["state"])) and np.all(np.isfinite(traj["ctrl"]))
    assert m["max_tilt_rad"] <= 0.020                       # README 0.019 rad
    assert m["min_prior_sigma"] > 0 and m["min_weakest_singular"] > 1.3
    assert m["mujoco_warnings"] == 0


# --- the identical twin stays what it was --------------------------------------------------------

REFERENCE = Path(__file__).parent / "data" / "identical_twin_reference.npz"


@pytest.mark.parametrize("name", ["climb", "waypoints"])
def test_default_runs_unchanged_bit_for_bit(name, climb_run, waypoint_run):
    """Both experiments' rows against those the code flew before the world existed
    (tests/data, with the machine and versions they were flown on). Where the machine or the
    versions differ, XLA may compile other float32 roundings: the climb, a contracting loop,
    then stays within 1e-4 (m, rad, N; ~10x what a 6e-6 relative change in the commands
    grows to), and the waypoint run, whose switch times may move by a cycle, is skipped."""
    traj, _ = climb_run if name == "climb" else waypoint_run
    with np.load(REFERENCE) as ref:
        same_machine = str(ref["signature"]) == machine_signature()
        if not same_machine and name == "waypoints":
            pytest.skip(f"reference flown on {ref['signature']}, not {machine_signature()}")
        for key in ("state", "ctrl", "ctrl_std"):
            expected = ref[f"{name}_{key}"]
            if same_machine:
                np.testing.assert_array_equal(traj[key], expected, err_msg=key)
            else:
                np.testing.assert_allclose(traj[key], expected, rtol=0, atol=1e-4, err_msg=key)
    np.testing.assert_array_equal(traj["measured"], traj["state"])   # read the truth
    assert not np.any(traj["wind"])
