"""How close any controller can hold a hovering vehicle in a scenario's gusts: an LQG frontier.

    python scripts/lqg_bound.py [--scenario hover-wind] [--sensor px4] [--period 0.025]
        [--rotor-std 1 2 3] [--error 0.02] [--runs RUN_DIR ...] [--window 20]

``position_floor.py`` bounds what a filter can know; this bounds what a controller can do with
it. Linearised at a level hover (yaw zero, so body and world axes agree), each horizontal axis
is the chain from a rotor-torque command to position, and the vertical axis a point mass under
the collective thrust, both pushed by the gusts' drag (a first-order Gauss-Markov acceleration,
as in ``position_floor.py``) and damped by the drag's slope s = dF/dv at the mean wind:

    x-axis (pitch):  p' = v,  v' = g th - (s/m) v + a,  th' = om,  om' = tau / I,
                     a' = -a / tau_c + sqrt(2 / tau_c) sigma_a w
    z-axis:          p' = v,  v' = f / m - (s/m) v + a,  a' as above

The command (torque tau or thrust change f) is held over each control period, and each period's
measurement (position, velocity, attitude and rate; height and its rate; the sensor's white
noise, its bias walk left out) is analysed by the steady-state Kalman filter before the command
is chosen. For a linear system with Gaussian noise the filter and the discrete LQR on position
alone, with an effort weight r, are the best of all controllers (the separation principle), and

    E[p p] = X_pp + P_pp,   X = A_cl X A_cl^T + L S L^T,   A_cl = F - G K,

X the covariance of the filtered estimate in the closed loop (L the Kalman gain, S the
innovation covariance) and P the filter's posterior. Sweeping r trades the commands' chatter
against the error, the frontier: per r, the 3-D RMS position error and the std of the busier
rotor's command (one horizontal axis's torque split over its two rotors, tau = arm (f_+ - f_-),
and a quarter of the thrust's). ``--rotor-std`` gives the frontier's error at each std and
``--error`` the std each error needs (interpolated between its points); ``--runs`` places flown
runs (their ``trajectory.npz``) at their own chatter. Nothing here is nonlinear, saturated,
biased or delayed beyond the held command: a floor, not a forecast.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.linalg

from empc_mj.model import analyse, load_model
from empc_mj.scenarios import default_config
from empc_mj.wind import MIN_ADVECTION_SPEED, body_drag_coefficients
from empc_mj.world_settings import SensorNoise


def discretise(a, b, qc, dt):
    """(F, G, Q) of x' = A x + B u + w, u held over dt and E[w w^T] = Qc delta (matrix
    exponentials: the input's block, and Van Loan's for the noise)."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    e = scipy.linalg.expm(block * dt)
    van_loan = np.zeros((2 * n, 2 * n))
    van_loan[:n, :n], van_loan[:n, n:], van_loan[n:, n:] = -a, qc, a.T
    v = scipy.linalg.expm(van_loan * dt)
    f = v[n:, n:].T
    return e[:n, :n], e[:n, n:], f @ v[:n, n:]


def closed_loop(f, g, q, h, r_meas, effort):
    """(position variance, command variance) of the LQG loop with effort weight ``effort``."""
    n = len(f)
    prior = scipy.linalg.solve_discrete_are(f.T, h.T, q, r_meas)
    s = h @ prior @ h.T + r_meas
    gain = prior @ h.T @ np.linalg.inv(s)
    posterior = (np.eye(n) - gain @ h) @ prior
    weight = np.zeros((n, n))
    weight[0, 0] = 1.0
    cost = scipy.linalg.solve_discrete_are(f, g, weight, np.atleast_2d(effort))
    k = np.linalg.solve(g.T @ cost @ g + effort, g.T @ cost @ f)
    # The filtered estimate's step: predict under the closed loop, then correct by L times the
    # innovation, whose covariance is S.
    a_cl = f - g @ k
    x = scipy.linalg.solve_discrete_lyapunov(a_cl, gain @ s @ gain.T)
    return float(x[0, 0] + posterior[0, 0]), float((k @ x @ k.T)[0, 0])


def axes(config, sensor, period):
    """Per world axis: (F, G, Q, H, R, rotor std per unit command std)."""
    vehicle = analyse(config.model)
    mass = vehicle.mass
    model = load_model(config.model)
    gravity = float(-model.opt.gravity[2])
    k_lin, c_quad = body_drag_coefficients(model)
    mean = np.asarray(config.wind["mean"], dtype=float)
    sigma_w = float(config.wind["turbulence"])
    tau_c = config.wind["length_scale"] / max(float(np.linalg.norm(mean)), MIN_ADVECTION_SPEED)
    slope = k_lin + 2.0 * c_quad * np.abs(mean)            # dF/dv per axis, N/(m/s)
    sigma_a = slope * sigma_w / mass
    noise = SensorNoise.parse(sensor).sigma
    # Torque about an axis comes from one pair of rotors: the arm is the allocation's torque
    # per newton, and each rotor carries half the torque's thrust difference.
    arm = np.abs(vehicle.allocation[3:5]).max(axis=1)
    out = []
    for i in range(3):
        gust = 2.0 * sigma_a[i] ** 2 / tau_c
        if i < 2:
            inertia = vehicle.inertia[1 - i]
            a = np.zeros((5, 5))
            a[0, 1], a[1, 1], a[1, 2], a[1, 4] = 1.0, -slope[i] / mass, gravity, 1.0
            a[2, 3], a[4, 4] = 1.0, -1.0 / tau_c
            b = np.array([[0.0], [0.0], [0.0], [1.0 / inertia], [0.0]])
            qc = np.diag([0.0, 0.0, 0.0, 0.0, gust])
            h = np.eye(5)[:4]
            r_meas = np.diag([noise[i], noise[6 + i], noise[4 - i], noise[10 - i]]) ** 2
            per_rotor = 1.0 / (2.0 * arm[1 - i])
        else:
            a = np.array([[0.0, 1.0, 0.0], [0.0, -slope[i] / mass, 1.0], [0.0, 0.0, -1.0 / tau_c]])
            b = np.array([[0.0], [1.0 / mass], [0.0]])
            qc = np.diag([0.0, 0.0, gust])
            h = np.eye(3)[:2]
            r_meas = np.diag([noise[2], noise[8]]) ** 2
            per_rotor = 1.0 / vehicle.nu
        # A floor of process noise on every state (1e-12 per second) keeps the filter's Riccati
        # equation solvable where a state has none; it moves the results by ~1e-5 relative.
        f, g, q = discretise(a, b, qc + 1e-12 * np.eye(len(a)), period)
        out.append((f, g, q, h, r_meas, per_rotor))
    return out


def frontier(per_axis, efforts):
    """Per effort weight (rotor newtons): (weight, 3-D RMS position, the busier rotor's command
    std, per-axis RMS position); weights the Riccati solver cannot take are left out."""
    rows = []
    for effort in efforts:
        var_p, var_rotor = [], []
        for f, g, q, h, r_meas, per_rotor in per_axis:
            # The effort weight is on rotor newtons, whatever the axis's command.
            try:
                vp, vu = closed_loop(f, g, q, h, r_meas, effort / per_rotor ** 2)
            except np.linalg.LinAlgError:   # a weight too far out for the Riccati solver
                break
            var_p.append(vp)
            var_rotor.append(vu * per_rotor ** 2)
        else:
            # A rotor carries one horizontal axis's torque and a quarter of the thrust.
            rotor = np.sqrt(max(var_rotor[:2]) + var_rotor[2])
            rows.append((effort, np.sqrt(sum(var_p)), rotor, np.sqrt(var_p)))
    return rows


def at_rotor_std(rows, bound):
    """(error, rotor std) on the frontier where the rotor std reaches ``bound``, interpolated in
    log std between its points; its least error if every point is within ``bound``, None if
    none is."""
    rotor = np.array([row[2] for row in rows])
    error = np.array([row[1] for row in rows])
    if bound < rotor.min():
        return None
    if bound >= rotor.max():
        return float(error.min()), float(rotor[error.argmin()])
    order = np.argsort(rotor)
    return float(np.interp(np.log(bound), np.log(rotor[order]), error[order])), float(bound)


def rotor_std_for(rows, target):
    """The rotor std at which the frontier's error falls to ``target`` m (None if it never does)."""
    rotor = np.array([row[2] for row in rows])
    error = np.array([row[1] for row in rows])
    if target < error.min():
        return None
    if target >= error.max():
        return float(rotor.min())
    order = np.argsort(error)
    return float(np.exp(np.interp(target, error[order], np.log(rotor[order]))))


def flown(path, window):
    """(3-D RMS position error, per-axis RMS, the busiest rotor's command std) over a run's last
    ``window`` seconds, from its ``trajectory.npz``."""
    path = Path(path)
    data = np.load(path / "trajectory.npz" if path.is_dir() else path)
    last = data["t"] >= data["t"][-1] - window
    error = data["state"][last, :3] - data["goal"][last, :3]
    per_axis = np.sqrt(np.mean(error ** 2, axis=0))
    chatter = float(data["ctrl"][last].std(axis=0).max())
    return float(np.sqrt(np.sum(per_axis ** 2))), per_axis, chatter


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="hover-wind")
    p.add_argument("--sensor", default="px4", help="a sensor_noise preset")
    p.add_argument("--period", type=float, default=0.025)
    p.add_argument("--rotor-std", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    p.add_argument("--error", type=float, nargs="+", default=[0.02],
                   help="RMS errors (m): the rotor std the frontier needs for each")
    p.add_argument("--runs", nargs="*", default=[],
                   help="run folders (or trajectory.npz files) flown at --period: each against "
                        "the bound at its own rotor std, over the last --window seconds")
    p.add_argument("--window", type=float, default=20.0)
    p.add_argument("--per-decade", type=int, default=10, help="effort weights a decade, 1e-9..1e3")
    args = p.parse_args()
    config = default_config(args.scenario)
    efforts = np.logspace(-9, 3, 12 * args.per_decade + 1)
    rows = frontier(axes(config, args.sensor, args.period), efforts)
    if not rows:
        raise SystemExit("no effort weight gave a solvable Riccati equation")
    print(f"{args.scenario}, {args.sensor}, {1 / args.period:g} Hz: RMS position against the "
          "rotor commands' std (the busier rotor: one horizontal axis's torque and the thrust)")
    print("| effort weight [1/N^2] | RMS x / y / z [cm] | 3-D [cm] | rotor command std [N] |")
    print("|---|---|---|---|")
    for effort, pos, rotor, axis in rows[::args.per_decade]:
        print(f"| {effort:.0e} | {' / '.join(f'{100 * a:.2f}' for a in axis)} | {100 * pos:.2f} "
              f"| {rotor:.2f} |")
    best = min(rows, key=lambda row: row[1])
    print(f"least error: {100 * best[1]:.2f} cm at a rotor std of {best[2]:.2f} N")
    for bound in args.rotor_std:
        point = at_rotor_std(rows, bound)
        if point is not None:
            print(f"rotor std {bound:g} N: {100 * point[0]:.2f} cm")
    for target in args.error:
        need = rotor_std_for(rows, target)
        print(f"{100 * target:g} cm: " + ("below the least error" if need is None
                                           else f"a rotor std of {need:.2f} N"))
    for run in args.runs:
        pos, axis, rotor = flown(run, args.window)
        point = at_rotor_std(rows, rotor)
        bound = "none so quiet" if point is None else f"{100 * point[0]:.2f} cm"
        print(f"{run}: {100 * pos:.2f} cm ({' / '.join(f'{100 * a:.2f}' for a in axis)}) at a "
              f"rotor std of {rotor:.2f} N; the bound at that std: {bound}")


if __name__ == "__main__":
    main()
