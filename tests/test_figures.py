"""Figures from a synthetic trajectory: four valid PNGs, also for tiny runs and saved npz files."""

from __future__ import annotations

from types import SimpleNamespace

import matplotlib.image as mpimg
import numpy as np
import pytest

from empc_mj.errors import UserError
from empc_mj.figures import FIGURE_FILES, load_trajectory, make_figures

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TRIM = np.full(4, 4.9)
NAMES = ("rotor1", "rotor2", "rotor3", "rotor4")


def synthetic(K=40, nu=4, dt=0.25):
    """A critically damped approach from hover at the origin to (1,1,1) with yaw pi/2."""
    t = np.arange(K) * dt
    target = np.zeros(12)
    target[[0, 1, 2, 5]] = 1.0, 1.0, 1.0, np.pi / 2
    s = 1 - (1 + t / 0.8) * np.exp(-t / 0.8)          # 0 -> 1
    ds = (t / 0.8**2) * np.exp(-t / 0.8)
    state = np.zeros((K, 12))
    state[:, :6] = s[:, None] * target[:6]
    state[:, 6:] = ds[:, None] * target[:6]
    ctrl = 4.9 + 0.5 * np.exp(-t / 0.5)[:, None] * (-1.0) ** np.arange(nu)
    ctrl_std = 0.01 * np.exp(-t / 3)[:, None] * np.linspace(0.8, 1.2, nu)
    ctrl_std[:, -1] = 0.0                                 # a zero series on a log axis
    return SimpleNamespace(t=t, state=state, ctrl=ctrl, ctrl_std=ctrl_std,
                           goal=np.tile(target, (K, 1)), prior_sigma=np.full(K, 0.01),
                           weakest_singular=np.ones(K), waypoint_index=np.zeros(K, int))


def check_pngs(paths, out_dir):
    assert [p.name for p in paths] == list(FIGURE_FILES)
    for p in paths:
        assert p.parent == out_dir and p.is_file()
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC
        assert 10_000 < len(data) < 400_000, (p.name, len(data))
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 500
        assert img[..., :3].std() > 0.01             # not a blank canvas


def test_four_pngs(tmp_path):
    out = tmp_path / "figures"
    check_pngs(make_figures(synthetic(), out, title="climb — quadrotor", trim=TRIM,
                            actuator_names=NAMES), out)


def test_waypoints_from_saved_npz(tmp_path):
    traj = synthetic()
    path = tmp_path / "trajectory.npz"
    np.savez(path, **traj.__dict__)
    loaded = load_trajectory(path)
    for k, v in traj.__dict__.items():
        np.testing.assert_array_equal(getattr(loaded, k), v)
    wps = np.zeros((4, 12))
    wps[:, :3] = [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
    out = tmp_path / "fig"
    check_pngs(make_figures(loaded, out, title="square — quadrotor", trim=TRIM,
                            actuator_names=NAMES, waypoints=wps), out)


def test_single_row_zero_spread_six_actuators(tmp_path):
    traj = synthetic(K=1, nu=6)
    traj.ctrl_std[:] = 0.0                              # zero series on the log axes
    traj.prior_sigma[:] = 0.0
    traj.state[:] = traj.goal                           # zero position error too
    paths = make_figures(traj, tmp_path, title="one row — hexarotor", trim=np.full(6, 4.9),
                         actuator_names=None, waypoints=np.zeros((1, 12)))
    assert [p.read_bytes()[:8] for p in paths] == [PNG_MAGIC] * 4
    assert all(mpimg.imread(p).shape[0] > 300 for p in paths)


def test_load_trajectory_errors(tmp_path):
    np.savez(tmp_path / "bad.npz", t=np.zeros(3))
    with pytest.raises(UserError, match="lacks"):
        load_trajectory(tmp_path / "bad.npz")
    with pytest.raises(UserError):
        load_trajectory(tmp_path / "missing.npz")
