"""The sampling baselines' tuning sweep: every combination of a grid of options, flown as
``empc-mj run`` (one process each, pinned to one core), on the scenarios whose success defines
a default that flies (``climb`` settles, ``waypoints`` reaches all five).

    python scripts/tune_baselines.py [--controllers mppi,ps,cem] [--scenarios climb,waypoints]
        [--seeds 1] [--first-seed 0] [--jobs N] [--climb-duration 40] [--out rows.jsonl] [--grid small|full]
        [--options JSON|NAME:JSON ...]

Each row: the scenario, controller, options, seed, exit status and the run's headline metrics
(settle time, final error, waypoints reached, largest tilt, wall time). Rows are appended to
``--out`` as each run ends, so an interrupted sweep keeps what it flew. The table at the end
sorts each scenario's rows by success, then by settle time or waypoints reached.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
METRICS = ("settle_time_s", "final_pos_err_m", "rms_pos_err_m", "waypoints_reached",
           "cross_track_rms_m", "max_tilt_rad", "wall_time_s")

GRIDS = {
    # knots x cost x noise for every sampler; MPPI's temperature beside
    "full": {"knots": [1, 4], "cost": ["terminal", "running"],
             "noise_scale": [3, 10, 30, [1, 3, 10, 30]]},
    "small": {"knots": [1, 4], "noise_scale": [10, [1, 3, 10, 30]]},
}
EXTRA = {"mppi": {"relative_temperature": [0.01, 0.001]}}


def grid_options(controller: str, grid: dict) -> list[dict]:
    axes = dict(grid, **EXTRA.get(controller, {}))
    keys = list(axes)
    return [dict(zip(keys, values)) for values in itertools.product(*axes.values())]


def fly(job, core: int, workdir: Path) -> dict:
    scenario, controller, options, seed, duration = job
    out = Path(tempfile.mkdtemp(dir=workdir))
    argv = [sys.executable, "-c", "import sys; from empc_mj.cli import main; "
            "sys.exit(main(sys.argv[1:]))", "run", scenario, "--controller", controller,
            "--seed", str(seed), "--no-record", "--no-figures", "--quiet", "--out", str(out),
            "--set", "controller_options=" + json.dumps(options)]
    if duration:
        argv += ["--duration", str(duration)]
    env = dict(os.environ, EMPC_MJ_CPU_DEVICES="1", EMPC_MJ_CACHE_DIR="")
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True,
                          preexec_fn=lambda: os.sched_setaffinity(0, {core}))
    row = {"scenario": scenario, "controller": controller, "options": options, "seed": seed,
           "status": proc.returncode, "process_s": round(time.perf_counter() - t0, 1)}
    metrics = out / "metrics.json"
    if metrics.exists():
        m = json.loads(metrics.read_text())
        row.update({k: m.get(k) for k in METRICS})
    else:
        row["error"] = proc.stderr.strip().splitlines()[-1:] if proc.stderr else []
    return row


def success(row) -> bool:
    if row["scenario"] == "waypoints":
        return (row.get("waypoints_reached") or 0) >= 5
    return row.get("settle_time_s") is not None


def table(rows):
    for scenario in sorted({r["scenario"] for r in rows}):
        sub = [r for r in rows if r["scenario"] == scenario]
        sub.sort(key=lambda r: (not success(r), -(r.get("waypoints_reached") or 0),
                                r.get("settle_time_s") or 1e9, r.get("final_pos_err_m") or 1e9))
        print(f"\n{scenario}\n| controller | options | seed | ok | settle [s] | waypoints | "
              "final error [m] | max tilt [rad] |\n|---|---|---|---|---|---|---|---|")
        for r in sub:
            f = r.get("final_pos_err_m")
            t = r.get("max_tilt_rad")
            print(f"| {r['controller']} | `{json.dumps(r['options'])}` | {r['seed']} | "
                  f"{'yes' if success(r) else 'no'} | {r.get('settle_time_s')} | "
                  f"{r.get('waypoints_reached')} | {f if f is None else f'{f:.3g}'} | "
                  f"{t if t is None else f'{t:.2f}'} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--controllers", default="mppi,ps,cem")
    p.add_argument("--scenarios", default="climb,waypoints")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. + seeds - 1")
    p.add_argument("--jobs", type=int, default=len(os.sched_getaffinity(0)))
    p.add_argument("--climb-duration", type=float, default=40.0)
    p.add_argument("--grid", choices=list(GRIDS), default="full")
    p.add_argument("--options", nargs="*", default=None,
                   help="JSON option sets to fly instead of the grid: every controller's, or "
                        "one controller's as NAME:JSON")
    p.add_argument("--out", default="tune-baselines.jsonl")
    args = p.parse_args(argv)

    jobs = []
    for controller in args.controllers.split(","):
        sets = ([json.loads(o.partition(":")[2] if o.startswith(f"{controller}:") else o)
                 for o in args.options
                 if o.startswith(f"{controller}:") or o.startswith("{")]
                if args.options is not None else grid_options(controller, GRIDS[args.grid]))
        for scenario in args.scenarios.split(","):
            duration = args.climb_duration if scenario == "climb" else None
            seeds = range(args.first_seed, args.first_seed + args.seeds)
            for options, seed in itertools.product(sets, seeds):
                jobs.append((scenario, controller, options, seed, duration))
    # the longest first (waypoints, knots), so that the pool ends together
    jobs.sort(key=lambda j: (j[0] != "waypoints", -j[2].get("knots", 1)))
    cores = sorted(os.sched_getaffinity(0))[:args.jobs]
    free = list(cores)
    rows = []
    workdir = Path(tempfile.mkdtemp(prefix="tune-"))
    print(f"{len(jobs)} runs on {len(cores)} cores", flush=True)

    def task(job):
        core = free.pop()
        try:
            return fly(job, core, workdir)
        finally:
            free.append(core)

    with open(args.out, "a") as sink, ThreadPoolExecutor(len(cores)) as pool:
        for row in pool.map(task, jobs):
            rows.append(row)
            sink.write(json.dumps(row) + "\n")
            sink.flush()
            print(f"[{len(rows)}/{len(jobs)}] {row['scenario']} {row['controller']} "
                  f"{json.dumps(row['options'])}: settle {row.get('settle_time_s')}, "
                  f"waypoints {row.get('waypoints_reached')}, final "
                  f"{row.get('final_pos_err_m')}, {row['process_s']} s", flush=True)
    table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
