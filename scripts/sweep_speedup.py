"""Sixteen runs flown serially against the same sixteen on Ray: the sweep's speed-up.

    python scripts/sweep_speedup.py [--runs 16] [--duration 30] [--workers 2] [--out FILE.json]

Each way is one fresh command in its own process, with its own empty compilation cache (a
campaign's first start, compiles included), timed from start to exit:

* serial: ``empc-mj compare`` of the runs (climb, EMPC, seeds 0..N-1), one after another in one
  process, its compiled cycle shared by all, its forecast split over every core as ``run``
  splits it;
* ray: ``empc-mj sweep`` of the same runs on a local Ray of ``--workers`` CPUs, each task on its
  share of the cores (Ray's start included);
* compare on ray: ``empc-mj compare --engine ray`` of the same runs.

Prints a row per way (wall time, the runs' own flight and compile times summed, the speed-up
over serial) and the load average before and after: on a machine busy with other work the
numbers say nothing. Beside the wall time, the steady rate: runs ended per second after each
process's first run (which carries its compile), from the times the runs' metrics.json were
written: (N - k) / (t_N - t_k) for k processes flying (1 serially, W on Ray).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def ways(runs: int, duration: float, workers: int) -> dict[str, list[str]]:
    common = ["--scenarios", "climb", "--controllers", "empc", "--seeds", str(runs),
              "--duration", str(duration), "-q"]
    return {"serial": ["compare", *common],
            "ray": ["sweep", *common, "--workers", str(workers)],
            "compare on ray": ["compare", *common, "--engine", "ray", "--workers", str(workers)]}


def flown(out: Path) -> tuple[float, float]:
    """(sum of the runs' flight wall times, sum of their compile times), from metrics.json."""
    flight = compile_ = 0.0
    for path in (out / "runs").glob("*/metrics.json"):
        m = json.loads(path.read_text())
        flight += m.get("wall_time_s") or 0.0
        compile_ += m.get("compile_time_s") or 0.0
    return flight, compile_


def steady_rate(out: Path, processes: int) -> float | None:
    """Runs per second after the first ``processes`` runs ended (their compiles)."""
    ends = sorted(p.stat().st_mtime for p in (out / "runs").glob("*/metrics.json"))
    if len(ends) <= processes or ends[-1] <= ends[processes - 1]:
        return None
    return (len(ends) - processes) / (ends[-1] - ends[processes - 1])


def time_way(args: list[str], scratch: Path, processes: int) -> dict:
    out = scratch / "out"
    env = {**os.environ, "EMPC_MJ_CACHE_DIR": str(scratch / "cache")}
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "empc_mj.cli", *args, "--out", str(out)],
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({done.returncode}): "
                         f"{done.stderr.strip().splitlines()[-1:]}")
    flight, compile_ = flown(out)
    return {"wall_s": wall, "flight_s_sum": flight, "compile_s_sum": compile_,
            "steady_runs_per_s": steady_rate(out, processes)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=16)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--ways", default="serial,ray,compare on ray",
                   help="comma-separated, of: serial, ray, compare on ray")
    p.add_argument("--out", help="write the rows and load averages as JSON here")
    args = p.parse_args()
    chosen = [w.strip() for w in args.ways.split(",")]
    load_before = os.getloadavg()
    rows = []
    for name in chosen:
        with tempfile.TemporaryDirectory(prefix="sweep-speedup-") as scratch:
            processes = 1 if name == "serial" else args.workers
            row = {"way": name, **time_way(ways(args.runs, args.duration, args.workers)[name],
                                           Path(scratch), processes)}
        rows.append(row)
        print(f"{name:15s} {row['wall_s']:7.1f} s wall  (flight {row['flight_s_sum']:.1f} s, "
              f"compile {row['compile_s_sum']:.1f} s, summed over the runs)", flush=True)
    load_after = os.getloadavg()
    serial = next((r for r in rows if r["way"] == "serial"), None)
    for row in rows:
        row["speedup"] = serial["wall_s"] / row["wall_s"] if serial else None
        row["steady_speedup"] = (row["steady_runs_per_s"] / serial["steady_runs_per_s"]
                                 if serial and serial["steady_runs_per_s"]
                                 and row["steady_runs_per_s"] else None)
    print(f"\n{args.runs} runs of climb ({args.duration:g} s), {os.cpu_count()} cores, "
          f"{args.workers} workers")
    for row in rows:
        if row["speedup"]:
            steady = (f"; steady {row['steady_runs_per_s']:.3f} runs/s, "
                      f"{row['steady_speedup']:.2f}x" if row["steady_speedup"] else "")
            print(f"  {row['way']:15s} {row['wall_s']:7.1f} s  speed-up {row['speedup']:.2f}x"
                  + steady)
    print("load average (1, 5, 15 min): before " + ", ".join(f"{x:.2f}" for x in load_before)
          + "; after " + ", ".join(f"{x:.2f}" for x in load_after))
    if args.out:
        Path(args.out).write_text(json.dumps(
            {"runs": args.runs, "duration": args.duration, "workers": args.workers,
             "cores": os.cpu_count(), "load_before": load_before, "load_after": load_after,
             "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
