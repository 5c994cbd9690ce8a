"""Plots of a comparison: tracks overlaid per scenario, and error against time (log y)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLORS = {"empc": "tab:blue", "mppi": "tab:orange", "ps": "tab:green", "cem": "tab:red"}
DPI = 100


def _figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _load(root: Path, run: dict) -> dict:
    with np.load(root / run["dir"] / "trajectory.npz") as f:
        return {k: f[k] for k in f.files}


def plot_scenario(root: Path, scen: str, runs: list, controllers: list) -> list[Path]:
    """tracks-<scen>.png (XY and XZ projections, every run) and error-<scen>.png (position
    error and 12-variable MAE vs time, log y: every seed thin, the median over seeds thick)."""
    from .config import RunConfig
    trajs = [(r, _load(root, r)) for r in runs]
    trajs = [(r, tr) for r, tr in trajs if len(tr["t"])]
    if not trajs:
        return []
    cfg = RunConfig.load(root / trajs[0][0]["dir"] / "config.json")
    W = np.asarray(cfg.waypoints, float).reshape(-1, 12)[:, :3]   # none with a trajectory
    start = np.asarray(cfg.initial_state, float)[:3]
    pts = np.vstack([W, start[None]])
    lo, hi = pts.min(axis=0) - 0.5, pts.max(axis=0) + 0.5

    fig = _figure((11, 5))
    axes = fig.subplots(1, 2)
    for ax, (a, b) in zip(axes, ((0, 1), (0, 2))):
        legs = np.vstack([W, W[:1]]) if len(W) >= 3 else np.vstack([start, W])
        ax.plot(legs[:, a], legs[:, b], color="gray", ls="--", lw=1.0, label="planned")
        ax.plot(W[:, a], W[:, b], ls="none", marker="o", color="black", markersize=6,
                label="goal" if len(W) == 1 else "waypoints")
        ax.plot(start[a], start[b], ls="none", marker="o", color="tab:green", markersize=7,
                label="start")
        seen = set()
        for r, tr in trajs:
            c = r["controller"]
            p = tr["state"][:, :3]
            ax.plot(p[:, a], p[:, b], color=COLORS.get(c, None), lw=0.9, alpha=0.75,
                    label=c if c not in seen else None)
            seen.add(c)
        ax.set_xlim(lo[a], hi[a])
        ax.set_ylim(lo[b], hi[b])
        ax.set_aspect("equal", adjustable="box")
        names = "xyz"
        ax.set_xlabel(f"{names[a]} [m]")
        ax.set_ylabel(f"{names[b]} [m]")
        ax.set_title(f"{names[a]}{names[b]}".upper() + " projection", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(f"{scen}: flown tracks, every seed (runs leaving the frame are clipped)")
    paths = [root / f"tracks-{scen}.png"]
    fig.savefig(paths[0], dpi=DPI)

    from .state import wrap_error
    fig = _figure((11, 8))
    axes = fig.subplots(2, 1, sharex=True)
    series = (("|position - goal| [m]", lambda tr: np.linalg.norm(
                   tr["state"][:, :3] - tr["goal"][:, :3], axis=1)),
              ("12-variable MAE (angles wrapped)", lambda tr: np.mean(
                   np.abs(wrap_error(tr["state"] - tr["goal"])), axis=1)))
    for ax, (label, fn) in zip(axes, series):
        for c in controllers:
            cell = [tr for r, tr in trajs if r["controller"] == c]
            errs = [fn(tr) for tr in cell]
            for tr, e in zip(cell, errs):
                ax.plot(tr["t"], np.maximum(e, 1e-6), color=COLORS.get(c), lw=0.6, alpha=0.35)
            if errs:
                K = min(len(e) for e in errs)
                med = np.median(np.stack([e[:K] for e in errs]), axis=0)
                ax.plot(cell[0]["t"][:K], np.maximum(med, 1e-6), color=COLORS.get(c), lw=2.0,
                        label=f"{c} (median of {len(errs)})")
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.grid(which="minor", axis="y", alpha=0.08)
    axes[0].axhline(0.05, color="gray", ls=":", lw=1.0, label="settle radius 0.05 m")
    if cfg.switch_mae is not None and len(W) > 1:
        axes[1].axhline(cfg.switch_mae, color="gray", ls=":", lw=1.0,
                        label=f"waypoint switch, MAE < {cfg.switch_mae:g}")
        axes[1].legend(fontsize=8, loc="best")
    axes[1].set_xlabel("time [s]")
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(f"{scen}: error to the goal in force (thin: seeds; below 1e-6 drawn at 1e-6)")
    paths.append(root / f"error-{scen}.png")
    fig.savefig(paths[1], dpi=DPI)
    return paths


# --- command line ----------------------------------------------------------------------------
