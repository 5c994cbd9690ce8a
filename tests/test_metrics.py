"""The run metrics (empc_mj.metrics) on short trajectories whose values are worked out by hand."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from empc_mj.metrics import (compute_metrics, control_effort, cross_track, overshoot_per_axis,
                             settle_time, tilt, waypoint_metrics)

T = np.arange(6) * 0.25     # six cycles of 0.25 s: 0, 0.25, .., 1.25


def test_settle_time_is_the_first_time_inside_for_good():
    # outside at 0, 0.25; inside at 0.5; out again at 0.75; inside from 1.0 on: settles at 1.0
    err = np.array([1.0, 0.2, 0.01, 0.05, 0.049, 0.0])
    assert settle_time(T, err) == 1.0                    # 0.05 is outside: the radius is open
    assert settle_time(T, np.zeros(6)) == 0.0            # inside throughout: the first time
    assert settle_time(T, np.r_[np.zeros(5), 0.3]) is None   # out at the end: never
    assert settle_time(T, err, radius=0.5) == 0.25       # a wider radius


def test_overshoot_counts_excursions_past_the_goal_along_the_travel():
    start = np.zeros((3, 12))
    goal = np.zeros((3, 12))
    goal[:, :3] = [1.0, -2.0, 0.0]                       # +x, -y, no travel in z
    x = np.zeros((3, 12))
    x[:, 0] = [0.5, 1.2, 0.9]                            # 0.2 past +1
    x[:, 1] = [-1.0, -1.5, -1.9]                         # never past -2 (short of it)
    x[:, 2] = [0.0, -0.03, 0.01]                         # any excursion on a still axis: 0.03
    np.testing.assert_allclose(overshoot_per_axis(x, goal, start), [0.2, 0.0, 0.03], atol=1e-15)
    assert overshoot_per_axis(x[:0], goal[:0], start[:0]).tolist() == [0.0, 0.0, 0.0]


def test_tilt_is_the_body_z_angle_from_vertical():
    x = np.zeros((3, 12))
    x[1, 3] = 0.3                                        # roll alone: its angle
    x[2, 3:5] = np.arccos(np.sqrt(0.5))                  # cos(tilt) = cos r cos p = 0.5
    np.testing.assert_allclose(tilt(x), [0.0, 0.3, np.pi / 3], atol=1e-12)


def test_cross_track_is_the_distance_to_the_segment():
    a, b = np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0])
    pos = np.array([[1.0, 3.0, 4.0],                     # beside the middle: sqrt(9 + 16) = 5
                    [-3.0, 4.0, 0.0],                    # before a: distance to a, 5
                    [2.0, 0.0, 0.0],                     # on b
                    [5.0, 0.0, 4.0]])                    # past b: distance to b, 5
    np.testing.assert_allclose(cross_track(pos, a, b), [5.0, 5.0, 0.0, 5.0], atol=1e-12)
    # a zero-length leg: the distance to its point
    np.testing.assert_allclose(cross_track(pos[:1], a, a), [np.sqrt(1 + 9 + 16)], atol=1e-12)


def test_control_effort_sums_squared_offsets_times_the_period():
    ctrl = np.array([[5.0, 4.0], [4.0, 4.0]])
    assert control_effort(ctrl, trim=[4.0, 4.0], control_period=0.25) == 0.25   # 1 N^2 * 0.25
    assert control_effort(np.zeros((0, 2)), trim=[4.0, 4.0], control_period=0.25) == 0.0


def test_waypoint_legs_and_cross_track():
    """A square of two waypoints A = (0,0,1) -> B = (2,0,1) -> A: the goal switches to B at row 2
    (A reached at 0.5 s) and back to A at row 5 (B reached at 1.25 s); cross-track counts from
    row 2 on, against A-B while B is the goal and B-A after."""
    W = np.array([[0, 0, 1] + [0] * 9, [2, 0, 1] + [0] * 9], float)
    t = np.arange(7) * 0.25
    wp = np.array([0, 0, 1, 1, 1, 2, 2])
    x = np.zeros((7, 12))
    x[:, :3] = [[0, 0, 0], [0, 0, 0.9], [0.5, 0.1, 1], [1, -0.2, 1], [1.9, 0, 1.3],
                [2, 0, 1], [1, 0.4, 1]]
    m = waypoint_metrics(t, x, wp, W, reached=2, dt=0.25)
    assert m["waypoint_reach_times_s"] == [0.5, 1.25] and m["leg_times_s"] == [0.5, 0.75]
    assert m["waypoints_reached"] == 2 and m["laps_completed"] == 1
    ct = np.array([0.1, 0.2, 0.3, 0.0, 0.4])            # |y| or |z - 1| off the x axis at z = 1
    assert m["cross_track_max_m"] == pytest.approx(0.4, abs=1e-12)
    assert m["cross_track_rms_m"] == pytest.approx(np.sqrt(np.mean(ct ** 2)), abs=1e-12)
    none = waypoint_metrics(t, x, np.zeros(7, int), W, reached=0, dt=0.25)
    assert none["leg_times_s"] == [] and none["cross_track_max_m"] is None


def test_compute_metrics_of_a_single_goal_run():
    """One goal 1 m up: the run overshoots by 0.02 m at 0.5 s, drops 0.06 m short at 0.75 s
    and is inside the 0.05 m radius for good from 1.0 s."""
    goal = np.r_[0.0, 0.0, 1.0, np.zeros(9)]
    x = np.zeros((6, 12))
    x[:, 2] = [0.0, 0.8, 1.02, 0.94, 1.0, 1.0]
    x[:, 5] = [0, 0, 0, 0, 0, 0.002]                     # yaw error at the end
    traj = SimpleNamespace(t=T, state=x, goal=np.tile(goal, (6, 1)), ctrl=np.full((6, 4), 5.0),
                           prior_sigma=np.full(6, 0.01), weakest_singular=np.full(6, 3.0),
                           waypoint_index=np.zeros(6, int))
    config = SimpleNamespace(ensemble=8, horizon=1.0, control_period=0.25,
                             waypoints=(tuple(goal),), initial_state=(0.0,) * 12)
    m = compute_metrics(traj, config, wall_time_s=0.5, waypoints_reached=0, trim=[4.0] * 4)
    assert m["settle_time_s"] == 1.0 and m["real_time_factor"] == 3.0
    assert m["max_overshoot_m"] == pytest.approx(0.02, abs=1e-12)
    assert m["final_pos_err_m"] == 0.0 and m["final_yaw_err_rad"] == pytest.approx(0.002)
    assert m["final_mae"] == pytest.approx(0.002 / 12)
    assert m["control_effort"] == pytest.approx(6 * 4 * 1.0 * 0.25)
    assert "waypoints_reached" not in m                  # one goal: no legs
