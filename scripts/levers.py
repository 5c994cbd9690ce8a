"""The speed levers of the EMPC cycle, one at a time, each beside native ``mujoco.rollout``.

    python scripts/levers.py --out docs/bench/levers-cpu.jsonl [--levers base lean gram ...]
        [--ensembles 16 1024 16384]

Each lever is ``empc_mj.bench.bench_forecast`` with the settings below, cumulative in the order
given (each row names what differs from the row before). Rows are printed and written as JSON
lines; BENCHMARKS.md tabulates them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from empc_mj import runtime
from empc_mj.bench import bench_forecast, print_table

LEVERS = {
    # name: (what it changes, bench_forecast keywords)
    "base": ("mjx.forward as the RK4's dynamics, SVD update, XLA default CPU options",
             dict(dynamics_kind="forward", update_method="svd", xla_defaults=True)),
    "xla-cpu": ("+ tuned XLA CPU options (no YNNPACK fusions, single-threaded Eigen)",
                dict(dynamics_kind="forward", update_method="svd")),
    "lean": ("+ lean dynamics: MJX smooth pipeline, unrolled Cholesky, no applied forces",
             dict(dynamics_kind="lean", update_method="svd")),
    "gram": ("+ Gram form of the update", dict(dynamics_kind="lean", update_method="gram")),
    "dt250": ("+ RK4 step 0.25 s (4 steps over the 1 s horizon)",
              dict(dynamics_kind="lean", update_method="gram", forecast_dt=0.25)),
    "unroll": ("+ horizon loop fully unrolled",
               dict(dynamics_kind="lean", update_method="gram", forecast_dt=0.25, unroll=4)),
    "pinned": ("dt250 + the cycle's result written to pinned host memory",
               dict(dynamics_kind="lean", update_method="gram", forecast_dt=0.25,
                    transfers="pinned")),
    "pinned-unroll": ("pinned + horizon loop fully unrolled (one program, no device loop)",
                      dict(dynamics_kind="lean", update_method="gram", forecast_dt=0.25,
                           transfers="pinned", unroll=4)),
    # Not cumulative: the sixth-order RK6 on long steps in place of RK4 (transfers as now).
    "rk6": ("RK6 over one 1 s step (7 evaluations, RK4 at 0.25 s takes 16), Gram update",
            dict(dynamics_kind="lean", update_method="gram", forecast_dt=1.0, integrator="rk6",
                 transfers="auto")),
    "rk6-2": ("RK6 over two 0.5 s steps (14 evaluations; RK4 at 0.125 s takes 32), Gram update",
              dict(dynamics_kind="lean", update_method="gram", forecast_dt=0.5, integrator="rk6",
                   transfers="auto")),
    # Not cumulative: MuJoCo Warp runs mjx.step, the model's own RK4, in place of the lean RK4.
    "warp": ("MJX impl warp (MuJoCo Warp): mjx.step with the model's RK4 at 0.25 s, Gram update",
             dict(integrator="mjx", impl="warp", update_method="gram", forecast_dt=0.25)),
    "mjx-rk4": ("the same on MJX's JAX implementation (the warp lever's peer)",
                dict(integrator="mjx", update_method="gram", forecast_dt=0.25)),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="JSON-lines file to write")
    p.add_argument("--levers", nargs="+", default=list(LEVERS), choices=list(LEVERS))
    p.add_argument("--ensembles", type=int, nargs="+", default=[16, 1024, 16384])
    p.add_argument("--repeats", type=int, default=20)
    a = p.parse_args(argv)
    runtime.use_cpu_cores()   # as the command line: the cores as CPU devices
    runtime.enable_compilation_cache()   # a re-run (same flags) skips the compiles
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w") as f:
        for name in a.levers:
            what, kw = LEVERS[name]
            kw = {"transfers": "pageable", **kw}   # as they were measured, before 'pinned'
            print(f"\n== {name}: {what}", flush=True)
            for E in a.ensembles:    # a row written as soon as it is measured: a run cut
                rows = [dict(r, lever=name, lever_change=what)   # short keeps what it did
                        for r in bench_forecast(ensembles=[E], repeats=a.repeats, **kw)]
                print_table(rows)
                f.writelines(json.dumps(r) + "\n" for r in rows)
                f.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
