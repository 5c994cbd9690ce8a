"""A sweep's results as markdown tables of one quantity over two grid axes, a table per line
(controller and the other axes' values), over the seeds.

    python scripts/sweep_pivot.py DIR/results.json --rows plant_scale.mass --columns wind.mean
        [--quantity success|final_pos_err_m|settle_time_s|...]

A cell is the success rate (``sweep_report.succeeded``) or the quantity's median over the runs
with a value, "n/a" where none has one. docs/sweep.md's campaign tables come from it.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from empc_mj.sweep_report import succeeded


def text(v) -> str:
    return json.dumps(v, separators=(",", ":"))


def cell(rows: list, quantity: str) -> str:
    if not rows:
        return ""
    if quantity == "success":
        return f"{sum(succeeded(r) for r in rows)}/{len(rows)}"
    v = [(r["metrics"] or {}).get(quantity) for r in rows]
    v = [x for x in v if isinstance(x, (int, float)) and math.isfinite(x)]
    return f"{np.median(v):.3g}" if v else "n/a"


def pivot(doc: dict, row_axis: str, column_axis: str, quantity: str) -> str:
    axes = [a for a in doc["spec"]["grid"] if a not in (row_axis, column_axis)]
    lines = {}
    for r in doc["rows"]:
        label = ", ".join([r["controller"]] + [f"{a} = {text(r[a])}" for a in axes])
        lines.setdefault(label, []).append(r)
    out = []
    for label, group in lines.items():
        columns = list(dict.fromkeys(text(r[column_axis]) for r in group))
        values = list(dict.fromkeys(text(r[row_axis]) for r in group))
        out += [f"**{label}** ({quantity})", "",
                f"| {row_axis} \\ {column_axis} | " + " | ".join(columns) + " |",
                "|---" * (len(columns) + 1) + "|"]
        for v in values:
            out.append(f"| {v} | " + " | ".join(
                cell([r for r in group if text(r[row_axis]) == v
                      and text(r[column_axis]) == c], quantity) for c in columns) + " |")
        out.append("")
    return "\n".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path)
    p.add_argument("--rows", required=True)
    p.add_argument("--columns", required=True)
    p.add_argument("--quantity", default="success")
    args = p.parse_args()
    print(pivot(json.loads(args.results.read_text()), args.rows, args.columns, args.quantity))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
