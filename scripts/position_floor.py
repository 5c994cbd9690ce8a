"""How well any filter can know the vehicle's position in a scenario's gusts, per sensor rate.

    python scripts/position_floor.py [--scenario hover-wind] [--sensor px4]
        [--periods 0.25 0.125 0.05 0.025]

Per world axis, the steady-state Kalman filter of a point mass in the scenario's turbulence: the
state is position, velocity and the gusts' acceleration a, a first-order Gauss-Markov process
(the world's Ornstein-Uhlenbeck gust, ``wind.py``) with the std of the drag it changes,

    p' = v,   v' = a,   a' = -a / tau + sqrt(2 / tau) sigma_a w,
    sigma_a = (dF/dw) sigma_w / m,   tau = L / |V|,

dF/dw the slope of the model's ``empc_mj_drag`` at the mean wind (k_i + 2 c_i |V_i| per axis,
its quadratic term being element-wise), measured every control period with the sensor's position
and velocity noise. Everything else is assumed known: the commands, the vehicle, the mean drag.
It is a floor: a controller cannot hold the vehicle closer to its goal, RMS, than this filter
knows where the vehicle is. Prints the posterior std per axis and in 3-D (the root sum of
squares).
"""

from __future__ import annotations

import argparse

import numpy as np
import scipy.linalg

from empc_mj.model import analyse, load_model
from empc_mj.scenarios import default_config
from empc_mj.wind import MIN_ADVECTION_SPEED, body_drag_coefficients
from empc_mj.world_settings import SensorNoise


def discretise(a: np.ndarray, qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of x' = A x + w, E[w w^T] = Qc delta, over dt (Van Loan's matrix exponential)."""
    n = len(a)
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n], m[:n, n:], m[n:, n:] = -a, qc, a.T
    e = scipy.linalg.expm(m * dt)
    f = e[n:, n:].T
    return f, f @ e[:n, n:]


def posterior_std(period: float, sigma_a: float, tau: float, sigma_p: float,
                  sigma_v: float) -> float:
    """The steady-state posterior std of position (m) after each period's measurement."""
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
    f, q = discretise(a, np.diag([0.0, 0.0, 2.0 * sigma_a ** 2 / tau]), period)
    h = np.eye(3)[:2]
    r = np.diag([sigma_p ** 2, sigma_v ** 2])
    prior = scipy.linalg.solve_discrete_are(f.T, h.T, q, r)
    gain = prior @ h.T @ np.linalg.inv(h @ prior @ h.T + r)
    return float(np.sqrt(((np.eye(3) - gain @ h) @ prior)[0, 0]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="hover-wind")
    p.add_argument("--sensor", default="px4", help="a sensor_noise preset")
    p.add_argument("--periods", type=float, nargs="+", default=[0.25, 0.125, 0.05, 0.025])
    args = p.parse_args()
    config = default_config(args.scenario)
    mass = analyse(config.model).mass
    coefficients = body_drag_coefficients(load_model(config.model))
    if coefficients is None or config.wind is None:
        raise SystemExit(f"{args.scenario}: needs wind and a model with a body drag")
    k, c = coefficients
    mean = np.asarray(config.wind["mean"], dtype=float)
    speed = float(np.linalg.norm(mean))
    sigma_w = float(config.wind["turbulence"])
    tau = config.wind["length_scale"] / max(speed, MIN_ADVECTION_SPEED)
    # The drag's slope per axis at a level hover, yaw zero (body axes = world axes): the
    # quadratic term is element-wise, c_i |v_i| v_i, so its derivative is 2 c_i |V_i|.
    slope = k + 2.0 * c * np.abs(mean)
    sigma_a = slope * sigma_w / mass
    noise = SensorNoise.parse(args.sensor)
    sigma_p, sigma_v = noise.sigma[0], noise.sigma[6]
    print(f"{args.scenario}: mass {mass:g} kg, gusts {sigma_w:g} m/s, tau {tau:.2f} s, drag "
          f"slope {np.round(slope, 3).tolist()} N/(m/s) -> force std "
          f"{np.round(slope * sigma_w, 3).tolist()} N; {args.sensor}: position {sigma_p:g} m, "
          f"velocity {sigma_v:g} m/s")
    print("| period [s] | rate [Hz] | std x / y / z [cm] | 3-D [cm] |")
    print("|---|---|---|---|")
    for period in args.periods:
        std = np.array([posterior_std(period, s, tau, sigma_p, sigma_v) for s in sigma_a])
        print(f"| {period:g} | {1 / period:g} | {' / '.join(f'{100 * s:.2f}' for s in std)} | "
              f"{100 * np.sqrt(np.sum(std ** 2)):.2f} |")


if __name__ == "__main__":
    main()
