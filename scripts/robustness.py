"""Long-run robustness of the closed loop: several seeds, long waypoint runs, no divergence.

    python scripts/robustness.py --scenario waypoints --seeds 0 1 2 3 --duration 300 [--set KEY=JSON]

Prints one row per seed (status, waypoints reached, laps, cross-track RMS / max, max tilt,
smallest prior spread and weakest whitened singular value) and exits 1 if any run diverged or
tilted past 0.2 rad. Its results for the waypoint square are in docs/spread.md.
"""

from __future__ import annotations

import argparse
import json
import sys

from empc_mj import runtime
from empc_mj.metrics import compute_metrics
from empc_mj.scenarios import default_config
from empc_mj.simulate import simulate

MAX_TILT = 0.2


def run_seeds(scenario: str, seeds, duration: float, **changes) -> list[dict]:
    rows = []
    for seed in seeds:
        cfg = default_config(scenario).replace(seed=seed, duration=duration, record=False,
                                               figures=False, **changes)
        r = simulate(cfg)
        m = compute_metrics(r.trajectory, cfg, wall_time_s=r.wall_time_s,
                            waypoints_reached=r.waypoints_reached)
        m.update(seed=seed, status=r.status, duration_s=duration)
        rows.append(m)
    return rows


def healthy(m: dict) -> bool:
    return m["status"] == "ok" and m["max_tilt_rad"] < MAX_TILT


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="waypoints")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--duration", type=float, default=200.0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    runtime.use_cpu_cores()   # as the command line: the cores as CPU devices
    changes = {k: json.loads(v) for k, _, v in (s.partition("=") for s in a.set)}
    rows = run_seeds(a.scenario, a.seeds, a.duration, **changes)
    cols = ("seed", "status", "waypoints_reached", "laps_completed", "cross_track_rms_m",
            "cross_track_max_m", "max_tilt_rad", "min_prior_sigma", "min_weakest_singular")
    for m in rows:
        if a.json:
            print(json.dumps(m))
        else:
            print("  ".join(f"{c}={m.get(c):.4g}" if isinstance(m.get(c), float)
                            else f"{c}={m.get(c)}" for c in cols))
    return 0 if all(healthy(m) for m in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
