"""A sweep's summaries: ``table.md`` (one line per controller and grid point, over seeds) and a
plot per grid axis (success rate, settle time and final error against the axis, a line per
controller).

A run succeeds when it ends "ok" within ``compare.NEAR_M`` of its goal (compare's "held"): a
vehicle standing off its goal by metres, or lost, has not. A failed task counts as a run that did
not succeed and has no numbers. On a plot, an axis of numbers is the x axis (a list of numbers,
such as ``wind.mean``, by its length); axes of words (``estimator``) split the lines instead, and
the other numeric axes are averaged over.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from .compare import NEAR_M, format_cell, summarise

QUANTITIES = (("settle_time_s", "settle time [s]", "{:.2f}"),
              ("final_pos_err_m", "final error [m]", "{:.3g}"),
              ("max_overshoot_m", "max overshoot [m]", "{:.3g}"))


def succeeded(row: dict) -> bool:
    m = row.get("metrics") or {}
    err = m.get("final_pos_err_m")
    return (row["status"] == "ok" and isinstance(err, (int, float)) and math.isfinite(err)
            and err < NEAR_M)


def _value_text(v) -> str:
    return json.dumps(v, separators=(",", ":"))


def cells(document: dict) -> dict:
    """{(scenario, model, controller, grid values as text...): [rows]}, in the rows' order."""
    axes = list(document["spec"]["grid"])
    out: dict = {}
    for row in document["rows"]:
        key = (row["scenario"], row["model"], row["controller"],
               *(_value_text(row[a]) for a in axes))
        out.setdefault(key, []).append(row)
    return out


def table_markdown(document: dict) -> str:
    spec, engine = document["spec"], document["engine"]
    axes = list(spec["grid"])
    lines = ["# Sweep", "",
             f"{len(document['rows'])} runs on Ray {engine['version']} ({engine['address']}, "
             f"{engine['workers']} workers); seeds 0..{spec['seeds'] - 1} per line. Success: "
             f"status ok and a final position error below {NEAR_M:g} m. Each number is mean ± "
             "std (ddof 1) over the runs with a value; (n/N) where only n of N have one "
             "(settle time: the runs that settle within 0.05 m; 'never' if none did).", ""]
    header = (["scenario", "model", "controller", *axes, "runs", "failed", "success"]
              + [q[1] for q in QUANTITIES])
    lines += ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for key, group in cells(document).items():
        scen, model, ctrl, *values = key
        n_ok = sum(succeeded(r) for r in group)
        stats = [format_cell(summarise([(r["metrics"] or {}).get(q) for r in group]), fmt, q)
                 for q, _, fmt in QUANTITIES]
        lines.append("| " + " | ".join(
            [scen, Path(model).stem, ctrl, *(f"`{v}`" for v in values), str(len(group)),
             str(sum(r["status"] == "failed" for r in group)),
             f"{n_ok}/{len(group)} ({n_ok / len(group):.0%})", *stats]) + " |")
    failed = [r for r in document["rows"] if r["status"] == "failed"]
    if failed:
        lines += ["", "## Failed runs", ""]
        lines += [f"- `{r['run_dir']}`: {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


def axis_number(value):
    """A grid value as a number on an x axis: itself, a list's length; None for words."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, list) and value and all(isinstance(x, (int, float)) for x in value):
        return float(np.linalg.norm(value))
    return None


def plot_axis(root: Path, document: dict, axis: str) -> Path | None:
    """``<axis>.png``: success rate, settle time and final error against ``axis``."""
    from .compare_plots import COLORS, _figure
    rows, axes = document["rows"], list(document["spec"]["grid"])
    if any(axis_number(r[axis]) is None for r in rows):
        return None
    words = [a for a in axes if a != axis and any(axis_number(r[a]) is None for r in rows)]
    scenarios = sorted({r["scenario"] for r in rows})
    lines: dict = {}
    for r in rows:        # a line per scenario (if several), controller and word-valued axis
        label = " ".join(([r["scenario"]] if len(scenarios) > 1 else []) + [r["controller"]]
                         + [f"{a}={r[a]}" for a in words])
        lines.setdefault((label, r["controller"]), {}).setdefault(
            axis_number(r[axis]), []).append(r)
    fig = _figure((13, 4))
    panels = fig.subplots(1, 3)
    styles = ("-", "--", ":", "-.")
    for n, ((label, ctrl), points) in enumerate(lines.items()):
        xs = sorted(points)
        success = [np.mean([succeeded(r) for r in points[x]]) for x in xs]
        settle = [_mean(points[x], "settle_time_s") for x in xs]
        error = [_mean(points[x], "final_pos_err_m") for x in xs]
        style = dict(color=COLORS.get(ctrl), ls=styles[n % len(styles)], marker="o", label=label)
        for panel, ys in zip(panels, (success, settle, error)):
            panel.plot(xs, ys, **style)
    name = axis if not isinstance(rows[0][axis], list) else f"|{axis}|"
    for panel, title in zip(panels, ("success rate", "settle time [s], mean of runs that settle",
                                     "final position error [m], mean")):
        panel.set_xlabel(name)
        panel.set_title(title)
        panel.grid(alpha=0.3)
    panels[0].set_ylim(-0.05, 1.05)
    if any(_mean(rs, "final_pos_err_m") for pts in lines.values() for rs in pts.values()):
        panels[2].set_yscale("log")
    panels[0].legend(fontsize="small")
    path = root / (re.sub(r"[^A-Za-z0-9._=-]", "_", axis) + ".png")
    fig.savefig(path)
    return path


def _mean(rows: list, key: str):
    v = [(r["metrics"] or {}).get(key) for r in rows]
    v = [x for x in v if isinstance(x, (int, float)) and math.isfinite(x)]
    return float(np.mean(v)) if v else np.nan


def write_summaries(root: Path, document: dict) -> list[Path]:
    (root / "table.md").write_text(table_markdown(document))
    paths = [root / "table.md"]
    for axis in document["spec"]["grid"]:
        path = plot_axis(root, document, axis)
        if path is not None:
            paths.append(path)
    return paths
