"""The estimator's goals, flown: each case without and with ``estimator="enkf"``, one row each.

    python scripts/estimation_goals.py [--cases climb-payload waypoints-mass ...] [--seeds 1]
        [--controllers empc] [--controller-options JSON] [--out FILE.jsonl]

Cases (the paper's quadrotor unless said; errors are of the true state):

* ``climb-payload``: Experiment 1, plant mass x1.2. Goal: settles <= 20 s, final error <= 5 mm.
* ``waypoints-mass``: Experiment 2, plant mass x1.1 and thrust x0.95. Goal: 5 waypoints.
* ``hover-wind``: hold in 3 m/s of wind, the ``px4`` sensor. Goal: RMS error, last 20 s <= 2 cm.
* ``hexa-rotor-out``: the hexarotor loses rotor 0 at 20 s. Goal: within 10 cm from 30 s on.
* ``twin-noise``: Experiment 1, the identical twin measured with the px4 preset's white noise
  (no bias walk), the filter's process noise a tenth of the defaults (``CONSISTENT``: the twin
  has none). Goal: the time-averaged NIS inside its 95 % chi-square band.
* ``twin-exact``: Experiment 1, the identical twin, exact measurements. Goal: the flown track
  within 1 mm of ``estimator="none"``'s.
* ``waypoints-noisy``: Experiment 2 on the ``px4`` sensor (no goal of the issue's: the world
  table's row). Shown: waypoints reached, cross-track RMS.
* ``hover-wind-fast``: ``hover-wind`` at 40 Hz, tuned (``HOVER_WIND_FAST``): the sensor measures
  every 0.025 s period, over a 1 s horizon of 10 knots, the goal every period from 0.1 s on,
  the tighter rho and a force walk of 0.5 N/sqrt(s) from a 0.5 N prior. The same goal.
* ``hover-wind-80hz``: the scenario of that name, ``hover-wind`` measured, filtered and
  controlled at 80 Hz (the goal every 0.025 s of a 1 s horizon, as at 40 Hz). The same goal.
* ``hexa-rotor-out-short``: the same failure at a 0.05 s period (a 0.5 s horizon), the yaw and
  its rate left free (rho 1e3), the filter estimating the rotors' efficiencies.
* ``hexa-rotor-out-iterated``: ``hexa-rotor-out-short`` with EMPC taking three Gauss-Newton
  steps a cycle (``iterations`` 3, ``EMPC_OPTIONS``).
* ``hexa-rotor-out-80hz``: the scenario of that name, ``hexa-rotor-out`` measured, filtered and
  controlled at 80 Hz, the yaw free, every rotor perturbed and the posterior mean kept in the
  rotors' range. The same goal.
* ``circle-weak-rotor``: the circle with rotor 0 at 85 % of its thrust, flown with the wrench
  estimated and with ``rotors`` (an efficiency per actuator). Shown: the tracking RMS against
  the intact vehicle's 3.4 mm (met: within 5 mm).

A noise-free measurement gets the filter's tolerance ``obs_noise`` = 1e-3 (m, rad, m/s, rad/s).
Prints a Markdown table; ``--out`` also writes one JSON row per run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from empc_mj import runtime
from empc_mj.metrics import compute_metrics
from empc_mj.scenarios import default_config
from empc_mj.simulate import simulate

ENKF = {"estimator": "enkf", "obs_noise": 1e-3}
# The twin has no process noise: the filter's own, a tenth of the defaults' (state) and of the
# random walks (wrench), is what a consistent filter of it assumes.
CONSISTENT = {"state_rate": [0.0, 0.0, 1e-3, 1e-3], "force_rate": 0.01, "torque_rate": 0.001}
WHITE_PX4 = {"position": 0.02, "attitude": 0.01, "velocity": 0.05, "rate": 0.015}
# hover-wind's best settings: a faster sensor lowers the filter's floor (position_floor.py).
# The goal from 0.1 s ahead on: the vehicle must tilt before it can move, so an estimate's jump
# cannot be corrected sooner, and goals it cannot reach only add noise to the update.
HOVER_WIND_FAST = {
    "sensor_noise": "px4", "control_period": 0.025, "forecast_max_dt": 0.025,
    "horizon_steps": 40, "control_knots": 10, "objective": "trajectory", "sigma0": 0.05,
    "objective_indicators": [0] * 4 + [1] * 36, "rho": [3e-4] * 3 + [3e-3] * 9,
    "estimator_options": {"force_rate": 0.5, "force_std": 0.5}}
CASES = {
    "climb-payload": ("climb-payload", {}),
    "waypoints-mass": ("waypoints", {"plant_scale": {"mass": 1.1, "thrust": 0.95}}),
    "hover-wind": ("hover-wind", {"sensor_noise": "px4"}),
    "hover-wind-fast": ("hover-wind", HOVER_WIND_FAST),
    "hover-wind-80hz": ("hover-wind-80hz", {}),
    "hexa-rotor-out": ("hexa-rotor-out", {}),
    "hexa-rotor-out-80hz": ("hexa-rotor-out-80hz", {}),
    "twin-noise": ("climb", {"sensor_noise": WHITE_PX4}),   # + CONSISTENT
    "twin-exact": ("climb", {}),
    "waypoints-noisy": ("waypoints-noisy", {}),
    "circle-weak-rotor": ("circle", {"plant_scale": {"rotor_efficiency": [0.85, 1, 1, 1]}}),
    "hexa-rotor-out-short": ("hexa-rotor-out", {
        "control_period": 0.05, "horizon_steps": 10,
        "rho": [1e-3] * 5 + [1e3] + [1e-3] * 5 + [1e3]}),
}
CASES["hexa-rotor-out-iterated"] = CASES["hexa-rotor-out-short"]
EMPC_OPTIONS = {"hexa-rotor-out-iterated": {"iterations": 3}}   # EMPC's controller_options
# The filters flown after "none": the default estimate (the wrench), and where a case says so
# other ``estimate`` lists too (the column "estimator" reads enkf:<names>).
FILTERS = {"circle-weak-rotor": [("wrench",), ("rotors",)], "hexa-rotor-out-short": [("rotors",)],
           "hexa-rotor-out-iterated": [("rotors",)], "hexa-rotor-out-80hz": [("rotors",)]}


def goal(case: str, m: dict, result, reference) -> tuple[str, bool]:
    """(the goal's number as text, whether it is met) for one run."""
    t, x = result.trajectory.t, result.trajectory.state
    if case == "climb-payload":
        s = m["settle_time_s"]
        return (f"settle {s if s is None else round(s, 2)} s, final {m['final_pos_err_m']:.2e} m",
                s is not None and s <= 20 and m["final_pos_err_m"] <= 5e-3)
    if case == "waypoints-mass":
        return f"{m['waypoints_reached']} waypoints", m["waypoints_reached"] >= 5
    if case.startswith("hover-wind"):
        return f"RMS {m['rms_pos_err_m']:.3g} m", m["rms_pos_err_m"] <= 0.02
    if case.startswith("hexa-rotor-out"):
        after = t >= 30.0
        worst = (float(np.linalg.norm(x[after, :3] - result.trajectory.goal[after, :3],
                                      axis=1).max()) if after.any() else float("inf"))
        return f"max {worst:.3g} m after 30 s", result.status == "ok" and worst <= 0.1
    if case == "twin-noise":
        if m.get("nis_mean") is None:
            return "no filter", False
        lo, hi = m["nis_band_95"]
        return (f"NIS {m['nis_mean']:.2f} in [{lo:.2f}, {hi:.2f}]", bool(m["nis_consistent"]))
    if case == "waypoints-noisy":
        ct = m.get("cross_track_rms_m")
        return (f"{m['waypoints_reached']} waypoints, cross-track RMS "
                f"{'n/a' if ct is None else f'{ct:.3g} m'}", m["waypoints_reached"] >= 5)
    if case == "circle-weak-rotor":
        return f"tracking RMS {m['tracking_rms_m']:.3g} m", m["tracking_rms_m"] <= 5e-3
    if case == "twin-exact":
        if reference is None or len(reference) != len(x):
            return "no reference", False
        d = float(np.abs(x[:, :3] - reference[:, :3]).max())
        return f"max {d:.2e} m from none", d <= 1e-3
    raise ValueError(case)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--controllers", nargs="+", default=["empc"])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--controller-options", type=json.loads, default={},
                   help="controller_options (JSON) for every controller but empc, e.g. "
                        "'{\"noise_scale\": 20}'")
    p.add_argument("--out", help="JSON rows to this file")
    args = p.parse_args()
    runtime.use_cpu_cores()
    runtime.enable_compilation_cache()
    rows = []
    print("| case | controller | estimator | seed | goal | met | real time |")
    print("|---|---|---|---|---|---|---|")
    for case in args.cases:
        scenario, changes = CASES[case]
        for controller in args.controllers:
            for seed in range(args.seeds):
                reference = None
                filters = [("enkf", names) for names in FILTERS.get(case, [("wrench",)])]
                for estimator, names in [("none", ()), *filters]:
                    extra = ({**ENKF, "estimate": names} if estimator == "enkf"
                             else {"estimator": "none"})   # even where the scenario filters
                    if estimator == "enkf" and case in FILTERS:
                        estimator = f"enkf:{','.join(names)}"
                    if case == "twin-noise" and estimator == "enkf":
                        extra = {**extra, "estimator_options": CONSISTENT}
                    options = (EMPC_OPTIONS.get(case, {}) if controller == "empc"
                               else args.controller_options)
                    config = dataclasses.replace(default_config(scenario), **changes, **extra,
                                                 controller=controller, seed=seed,
                                                 controller_options=options,
                                                 record=False, figures=False).validated()
                    result = simulate(config)
                    m = compute_metrics(result.trajectory, config,
                                        wall_time_s=result.wall_time_s,
                                        waypoints_reached=result.waypoints_reached)
                    text, met = goal(case, m, result, reference)
                    if estimator == "none":
                        reference = result.trajectory.state
                    rtf = m["real_time_factor"]
                    print(f"| {case} | {controller} | {estimator} | {seed} | {text} | "
                          f"{'yes' if met else 'no'} | {rtf:.1f}x |", flush=True)
                    rows.append({"case": case, "controller": controller, "seed": seed,
                                 "estimator": estimator, "status": result.status,
                                 "goal": text, "met": met, "metrics": m})
    if args.out:
        with open(args.out, "w") as f:
            for row in rows:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
