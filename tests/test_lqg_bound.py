"""``scripts/lqg_bound.py``, the frontier under docs/estimation.md's `hover-wind` argument, against
an independent computation: the filter's and the regulator's gains by iterating their Riccati
recursions, and the stationary covariance of the true state and its estimate flown together."""

import numpy as np
import pytest

import script_module


@pytest.fixture(scope="module")
def bound():
    return script_module.load("lqg_bound")


@pytest.fixture(scope="module")
def hover_wind_axes(bound):
    from empc_mj.scenarios import default_config
    return bound.axes(default_config("hover-wind"), "px4", 0.025)


def reference(f, g, q, h, r, effort, cycles=20000):
    """(position variance, command variance): gains by recursion, then the joint system of the
    true state x and the filtered estimate m, z = [x; m], iterated to its stationary covariance.

        x' = F x - G K m + w,    m' = (I - L H)(F - G K) m + L (H x' + v)
    """
    n = len(f)
    p = np.eye(n)
    for _ in range(cycles):                     # the filter's forecast covariance
        gain = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
        p = f @ (p - gain @ h @ p) @ f.T + q
    gain = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    s = np.zeros((n, n))
    s[0, 0] = 1.0
    cost = s.copy()
    for _ in range(cycles):                     # the regulator's cost-to-go
        k = np.linalg.solve(g.T @ cost @ g + effort, g.T @ cost @ f)
        cost = s + f.T @ cost @ (f - g @ k)
    k = np.linalg.solve(g.T @ cost @ g + effort, g.T @ cost @ f)
    closed = f - g @ k
    lh = gain @ h
    top = np.hstack([f, -g @ k])
    bottom = np.hstack([lh @ f, (np.eye(n) - lh) @ closed - lh @ g @ k])
    a = np.vstack([top, bottom])
    noise_in = np.vstack([np.hstack([np.eye(n), np.zeros((n, len(r)))]),
                          np.hstack([lh, gain])])
    w = noise_in @ np.block([[q, np.zeros((n, len(r)))], [np.zeros((len(r), n)), r]]) @ noise_in.T
    z, power = w, a                             # the sum of A^j W A^jT, doubled 15 times
    for _ in range(15):
        z, power = z + power @ z @ power.T, power @ power
    command = np.hstack([np.zeros((1, n)), -k])
    return float(z[0, 0]), float((command @ z @ command.T)[0, 0])


@pytest.mark.parametrize("axis", [0, 2])           # the pitch chain along the wind, and height
@pytest.mark.parametrize("effort", [1e-4, 1e-1])
def test_the_bound_is_the_joint_systems_stationary_covariance(bound, hover_wind_axes, axis,
                                                             effort):
    # Both sides in float64. The slowest pole, the filter's on the attitude (which no noise
    # drives, so the filter learns it from the commands), is 0.99956 a period: covariances
    # converge as its square, to 2e-8 in 20000 cycles and far below in 2^15. The variances are
    # ~1e-4 m^2 and ~1 N^2 m^2, so 1e-6 relative is far above round-off and far below the
    # digits the script prints.
    f, g, q, h, r, per_rotor = hover_wind_axes[axis]
    weight = effort / per_rotor ** 2
    assert bound.closed_loop(f, g, q, h, r, weight) == pytest.approx(
        reference(f, g, q, h, r, weight), rel=1e-6)


def test_the_frontier_trades_chatter_for_error(bound, hover_wind_axes):
    rows = bound.frontier(hover_wind_axes, np.logspace(-6, 0, 7))
    error = [row[1] for row in rows]
    chatter = [row[2] for row in rows]
    assert np.all(np.diff(error) > 0) and np.all(np.diff(chatter) < 0)
    # However hard it works, a controller is no closer than the filter knows the vehicle: the
    # position floor at 40 Hz is 0.83 cm (position_floor.py, no attitude in its chain).
    assert min(error) > 0.0083
    assert bound.at_rotor_std(rows, 0.0) is None


def test_the_script_prints_the_frontier_and_places_a_run(bound, capsys, monkeypatch, tmp_path):
    t = np.arange(0.0, 30.0, 0.025)
    rng = np.random.default_rng(0)
    goal = np.tile([0.0, 0.0, 1.0], (len(t), 1))
    state = np.zeros((len(t), 12))
    state[:, :3] = goal + 0.01 * rng.standard_normal((len(t), 3))
    ctrl = 4.905 + 2.0 * rng.standard_normal((len(t), 4))
    np.savez(tmp_path / "trajectory.npz", t=t, state=state, goal=goal, ctrl=ctrl)
    monkeypatch.setattr("sys.argv", ["lqg_bound.py", "--rotor-std", "2", "--per-decade", "2",
                                     "--runs", str(tmp_path)])
    bound.main()
    out = capsys.readouterr().out
    # Two weights a decade, interpolated: within 0.02 cm of ten a decade's 2.23 cm.
    assert "rotor std 2 N: 2.2" in out
    line = out.strip().splitlines()[-1]
    assert line.startswith(f"{tmp_path}: 1.7") and "the bound at that std: 2.2" in line
