"""Scaling curves of the EMPC cycle: time vs ensemble size and vs horizon, beside native
``mujoco.rollout`` on the same rollouts, written as JSON rows and a plot.

    python scripts/scaling.py --out docs/bench/scaling-cpu [--ensembles 16 64 ...]
        [--horizons 0.5 1 2 4] [--update-method svd|gram] [--integrator rk4|rk6|mjx]
        [--forecast-dt 0.125]

(``--integrator rk6 --forecast-dt 1.0``: one sixth-order step per second of horizon, the
fastest setting at the accuracy BENCHMARKS.md states for it.)

Each point is ``empc_mj.bench.bench_forecast`` (median over repeats after warm-up).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from matplotlib.figure import Figure
from matplotlib.ticker import LogLocator, NullFormatter, StrMethodFormatter

from empc_mj import runtime
from empc_mj.bench import bench_forecast


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output prefix: writes PREFIX.jsonl, PREFIX.png")
    p.add_argument("--ensembles", type=int, nargs="+", default=[16, 64, 256, 1024, 4096, 16384])
    p.add_argument("--horizons", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0])
    p.add_argument("--horizon-ensemble", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--update-method", default="svd", choices=["svd", "gram"])
    p.add_argument("--integrator", default="rk4", choices=["rk4", "rk6", "mjx"])
    p.add_argument("--forecast-dt", type=float, default=0.125,
                   help="the forecast's longest step, s (steps span whole control periods)")
    p.add_argument("--replot", action="store_true", help="plot PREFIX.jsonl without measuring")
    a = p.parse_args(argv)
    runtime.use_cpu_cores()   # as the command line: the cores as CPU devices
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if a.replot:
        if not out.with_suffix(".jsonl").is_file():
            p.error(f"--replot: no rows at {out.with_suffix('.jsonl')}")
        rows = [json.loads(line) for line in out.with_suffix(".jsonl").read_text().splitlines()]
    else:
        rows = measure(a, out.with_suffix(".jsonl"))
    plot(rows, out.with_suffix(".png"), a)
    print(out.with_suffix(".png"))
    return 0


def measure(a, path: Path) -> list[dict]:
    """Each point as it is measured, appended to ``path`` (a cut-short run keeps its rows)."""
    kw = dict(repeats=a.repeats, update_method=a.update_method, forecast_dt=a.forecast_dt,
              integrator=a.integrator)
    rows = []
    with path.open("w") as f:
        def add(row):
            rows.append(row)
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(json.dumps(row), flush=True)
        for E in a.ensembles:
            add(dict(bench_forecast(ensembles=[E], **kw)[0], sweep="ensemble"))
        for h in a.horizons:
            same = [r for r in rows if r["ensemble"] == a.horizon_ensemble and r["horizon_s"] == h]
            add(dict(same[0] if same else bench_forecast(
                ensembles=[a.horizon_ensemble], horizon=h, **kw)[0], sweep="horizon"))
    return rows


def plot(rows: list[dict], path: Path, a) -> None:
    fig = Figure(figsize=(10, 4), dpi=100, layout="constrained")
    for ax, sweep, key, label in ((fig.add_subplot(1, 2, 1), "ensemble", "ensemble", "ensemble size E"),
                                  (fig.add_subplot(1, 2, 2), "horizon", "horizon_s", "horizon [s]")):
        pts = sorted((r for r in rows if r["sweep"] == sweep), key=lambda r: r[key])
        if not pts:                                    # a run cut short before this sweep
            continue
        x = [r[key] for r in pts]
        ax.loglog(x, [1e3 * r["project_s"] for r in pts], "o-", label="EMPC cycle (MJX)")
        ax.loglog(x, [1e3 * r["forecast_s"] for r in pts], "^:", label="MJX forecast alone")
        same_grid = "" if pts[0]["integrator"] == "rk4" else ", its RK4 on the same grid"
        ax.loglog(x, [1e3 * r["native_s"] for r in pts], "s--",
                  label=f"native mujoco.rollout ({pts[0]['native_threads']} threads{same_grid})")
        ax.set_xticks(x)                                  # ticks at the measured points
        ax.yaxis.set_major_locator(LogLocator(subs=(1, 2, 5)))
        for axis in (ax.xaxis, ax.yaxis):                 # 0.5, 2, 1000 rather than 5x10^-1
            axis.set_major_formatter(StrMethodFormatter("{x:g}"))
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("time per cycle [ms]")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title("vs E (1 s horizon)" if sweep == "ensemble"
                     else f"vs horizon (E = {a.horizon_ensemble})")
        ax.legend(fontsize=8)
    r0 = rows[0]
    fig.suptitle(f"EMPC cycle scaling — {r0['machine']}; update {r0['update_method']}, "
                 f"{r0['integrator'].upper()} step {r0['forecast_dt_s']:g} s at the 1 s horizon",
                 fontsize=9)
    fig.savefig(path)


if __name__ == "__main__":
    raise SystemExit(main())
