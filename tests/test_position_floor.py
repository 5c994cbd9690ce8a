"""``scripts/position_floor.py``, the floor under docs/estimation.md's `hover-wind` argument,
against an independent computation: the closed-form transition of the gust model, its process
noise by quadrature, and the Kalman recursion iterated to its fixed point."""

import numpy as np
import pytest

import script_module


@pytest.fixture(scope="module")
def floor():
    return script_module.load("position_floor")


def transition(t: float, tau: float) -> np.ndarray:
    """exp(A t) for p' = v, v' = a, a' = -a / tau, in closed form."""
    e = np.exp(-t / tau)
    return np.array([[1.0, t, tau ** 2 * (e - 1.0 + t / tau)],
                     [0.0, 1.0, tau * (1.0 - e)],
                     [0.0, 0.0, e]])


def reference_std(period, sigma_a, tau, sigma_p, sigma_v, nodes=2001, cycles=1000):
    """The posterior position std from the Kalman recursion, Q by the trapezoid rule."""
    s = np.linspace(0.0, period, nodes)
    g = np.stack([transition(x, tau)[:, 2] for x in s])           # (nodes, 3): the noise's column
    outer = g[:, :, None] * g[:, None, :]                           # (nodes, 3, 3)
    q = 2.0 * sigma_a ** 2 / tau * np.sum((outer[1:] + outer[:-1]) / 2 * np.diff(s)[:, None, None],
                                          axis=0)
    f, h = transition(period, tau), np.eye(3)[:2]
    r = np.diag([sigma_p ** 2, sigma_v ** 2])
    p = np.diag([1.0, 1.0, sigma_a ** 2])
    for _ in range(cycles):
        p = f @ p @ f.T + q
        k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
        p = (np.eye(3) - k @ h) @ p
    return float(np.sqrt(p[0, 0]))


@pytest.mark.parametrize("period", [0.25, 0.125, 0.025])
def test_the_floor_is_the_kalman_filters_fixed_point(floor, period):
    # hover-wind's x axis: 0.34 N on 2 kg, a 3.3 s correlation, the px4 sensor's 2 cm, 5 cm/s.
    # Both sides in float64. The trapezoid's error falls as nodes^-2 (the std moves 1e-8 at
    # 201 nodes, 1e-10 at 2001), and the recursion is at its fixed point well before 1000 cycles.
    args = (period, 0.17, 10.0 / 3.0, 0.02, 0.05)
    assert floor.posterior_std(*args) == pytest.approx(reference_std(*args), rel=1e-8)


def test_the_floor_falls_with_the_sensor_rate_and_rises_to_one_measurement(floor):
    stds = [floor.posterior_std(t, 0.17, 10.0 / 3.0, 0.02, 0.05) for t in (0.25, 0.05, 0.01)]
    assert stds[0] > stds[1] > stds[2]
    # Gusts so strong that a period's forecast knows nothing: the position is the one
    # measurement's, 2 cm, less sigma_p^2 / (2 P_forecast) relative: 2.5e-5 here.
    assert floor.posterior_std(0.125, 1e4, 10.0 / 3.0, 0.02, 0.05) == pytest.approx(0.02,
                                                                                     rel=1e-4)


def test_the_script_prints_hover_winds_table(floor, capsys, monkeypatch):
    monkeypatch.setattr("sys.argv", ["position_floor.py", "--periods", "0.125"])
    floor.main()
    out = capsys.readouterr().out
    # The drag's slope k_i + 2 c_i |V_i| (0.5 0.5 0.2, 0.03 0.03 0.15; 3 m/s along x) x 0.5 m/s.
    assert "force std [0.34, 0.25, 0.1] N" in out
    assert "| 0.125 | 8 | 0.98 / 0.98 / 0.95 | 1.68 |" in out
