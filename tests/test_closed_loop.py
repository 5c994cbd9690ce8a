"""Closed-loop acceptance runs at the paper's settings, against the paper's reported behaviour.

Experiment 1 (paper, "Climb, Move, Rotate, and Hover"): a critically damped approach reaching the
goal by about 15 s, no overshoot, a sharp initial rotor kick relaxing to hover without oscillation.
The authors' code gives: position error < 0.05 m for good from 14.25 s, overshoot < 2e-4 m, yaw
within 0.01 rad from 10.25 s, max tilt 0.023 rad.

Experiment 2 ("Waypoint Following"): the authors' code reaches the waypoints at 9.9, 29.4, 49.0,
68.5 and 88.1 s with cross-track RMS 5.3 mm and max 4.8 cm.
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
    assert np.all(pos_err[t >= 20.0] < 0.05)               # issue: < 0.05 m by 20 s and after
    assert m["settle_time_s"] is not None and m["settle_time_s"] <= 20.0
    assert np.all(x[:, :3] - g[:, :3] < 0.01)               # overshoot past the goal, each axis
    assert m["max_overshoot_m"] < 0.01
    assert abs(wrap_error(x[-1] - g[-1])[5]) < 0.01         # final yaw error
    assert m["final_mae"] < 1e-3                            # 12 variables, angles wrapped
    assert np.abs(x[:, 3:5]).max() < 0.1                    # |roll|, |pitch| throughout


def test_climb_control_kicks_then_relaxes_to_hover(climb_run):
    traj, _ = climb_run
    u, t = traj["ctrl"], traj["t"]
    trim = 4.905
    assert np.abs(u[0] - trim).max() > 0.5                  # the sharp initial kick
    assert np.abs(u[t >= 30.0] - trim).max() < 0.01          # back at hover, no oscillation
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
    assert m["waypoints_reached"] >= 4
    idx = traj["waypoint_index"]
    assert np.all(np.diff(idx) >= 0) and idx[-1] == m["waypoints_reached"]   # in order
    assert m["cross_track_rms_m"] <= 0.01 and m["cross_track_max_m"] <= 0.06
    assert np.all(np.isfinite(traj["state"])) and np.all(np.isfinite(traj["ctrl"]))
    assert m["max_tilt_rad"] < 0.2
    assert m["min_prior_sigma"] > 0 and m["min_weakest_singular"] > 1.0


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
