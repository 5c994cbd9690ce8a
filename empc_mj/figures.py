"""Headless figures of one closed-loop run, after the paper's Figs. 1-5, written as PNGs.

``make_figures`` draws from a ``Trajectory`` (or anything with the same array attributes, such
as ``load_trajectory("trajectory.npz")``). It uses ``matplotlib.figure.Figure`` with the Agg
canvas directly, never pyplot: no display, no global figure state, safe off the main thread.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .errors import UserError
from .state import NSTATE, STATE_NAMES, STATE_UNITS

FIGURE_FILES = ("states.png", "controls.png", "spread.png", "track.png")
ESTIMATION_FIGURE = "estimation.png"     # runs with an estimator
REQUIRED_KEYS = ("t", "state", "ctrl", "ctrl_std", "goal", "prior_sigma")
DPI = 100
CTRL_LABEL = "command (thrust, N)"
GROUPS = (("position", (0, 1, 2)), ("attitude", (3, 4, 5)),
          ("linear rate", (6, 7, 8)), ("angular rate", (9, 10, 11)))


def load_trajectory(npz_path) -> SimpleNamespace:
    """Arrays of a saved ``trajectory.npz`` as attributes (every key the file holds)."""
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError) as exc:
        raise UserError(f"{npz_path}: cannot read trajectory: {exc}") from None
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise UserError(f"{npz_path}: trajectory lacks {', '.join(missing)}")
    return SimpleNamespace(**arrays)


def _arrays(traj, nu_hint: int):
    t = np.asarray(traj.t, float).reshape(-1)
    K = t.size

    def rows(a, n):
        return np.asarray(a, float).reshape(K, n)

    ctrl = np.asarray(traj.ctrl, float)
    nu = ctrl.shape[-1] if ctrl.ndim == 2 and ctrl.shape[-1] else nu_hint
    return (t, rows(traj.state, NSTATE), rows(ctrl, nu), rows(traj.ctrl_std, nu),
            rows(traj.goal, NSTATE), np.asarray(traj.prior_sigma, float).reshape(K))


def _floor(a) -> float:
    """A positive floor for a log axis: a decade below the smallest positive finite value."""
    a = np.asarray(a, float)
    pos = a[np.isfinite(a) & (a > 0)]
    return float(pos.min()) * 0.1 if pos.size else 1e-12


def _positive(a, floor):
    """Values for a log axis: entries below ``floor`` raised to it, non-finite ones left out."""
    a = np.asarray(a, float)
    return np.where(np.isfinite(a), np.maximum(a, floor), np.nan)


def _new(figsize):
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


def _style(K):
    """Lines alone vanish when a run has one or two rows; add markers for short runs."""
    return dict(marker="o", markersize=3) if K <= 20 else {}


def _edges(t):
    """Cycle boundaries: the goal at row k holds over [t_k, t_k+1); the last row for one period."""
    dt = float(np.median(np.diff(t))) if t.size >= 2 else 1.0
    return np.append(t, t[-1] + (dt if dt > 0 else 1.0)) if t.size else t


def _floor_note(ax, a, floor):
    if np.any(np.isfinite(a) & (np.asarray(a) < floor)):
        ax.text(0.99, 0.01, f"values below {floor:.1g} drawn at {floor:.1g}", fontsize=7,
                color="gray", ha="right", va="bottom", transform=ax.transAxes)


def _log_grid(ax):
    ax.grid(alpha=0.3)
    ax.grid(which="minor", axis="y", alpha=0.08)


def measured_rows(traj, state) -> np.ndarray | None:
    """The trajectory's ``measured`` (K, 12) where it differs from the true state, else None
    (the identical twin, or a file written before the world existed)."""
    y = getattr(traj, "measured", None)
    if y is None:
        return None
    y = np.asarray(y, float).reshape(state.shape)
    return None if np.array_equal(y, state) else y


def _states(fig, t, x, g, title, y=None):
    axes = fig.subplots(4, 3, sharex=True, squeeze=False)
    mk = _style(t.size)
    edges = _edges(t)
    for r, (group, idx) in enumerate(GROUPS):
        for c, i in enumerate(idx):
            ax = axes[r, c]
            if y is not None:
                ax.plot(t, y[:, i], ls="none", marker=".", markersize=2, color="tab:purple",
                        alpha=0.6, label="measured")
            ax.plot(t, x[:, i], color="tab:blue", lw=1.4, label="state", **mk)
            if t.size:
                ax.stairs(g[:, i], edges, color="red", ls="--", lw=1.2, baseline=None,
                          label="goal")
            ax.set_ylabel(f"{STATE_NAMES[i]} [{STATE_UNITS[i]}]")
            ax.set_title(f"{group}: {STATE_NAMES[i]}", fontsize=9)
            ax.grid(alpha=0.3)
            ax.ticklabel_format(axis="y", useOffset=False)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8, loc="best")
    seen = "; measured (purple dots)" if y is not None else ""
    fig.suptitle(f"{title}: true state (blue) and goal (red dashed){seen}")


def _controls(fig, t, u, trim, names, title):
    nu = u.shape[1]
    ncols = 1 if nu == 1 else 2 if nu <= 4 else 3
    nrows = -(-nu // ncols)
    axes = fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False).ravel()
    mk = _style(t.size)
    for j in range(nu):
        ax = axes[j]
        ax.plot(t, u[:, j], color="tab:blue", lw=1.2, label="command", **mk)
        ax.axhline(trim[j], color="red", ls="--", lw=1.2, label="hover trim")
        ax.set_title(f"{names[j]} (trim {trim[j]:.3g})", fontsize=10)
        if j % ncols == 0:
            ax.set_ylabel(CTRL_LABEL)
        if j + ncols >= nu:                  # lowest panel of its column
            ax.set_xlabel("time [s]")
            ax.tick_params(labelbottom=True)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    for ax in axes[nu:]:
        ax.set_visible(False)
    fig.suptitle(f"{title}: control inputs vs hover trim")


def _spread(fig, t, std, prior, names, title):
    ax = fig.subplots()
    mk = _style(t.size)
    total = np.sqrt(np.sum(np.square(std), axis=1))
    everything = np.concatenate([std.ravel(), total, prior])
    floor = _floor(everything)
    for j in range(std.shape[1]):
        ax.plot(t, _positive(std[:, j], floor), lw=0.9, alpha=0.8, label=f"{names[j]} std", **mk)
    ax.plot(t, _positive(total, floor), color="black", lw=2.0,
            label=r"total: $\sqrt{\sum_j \sigma_j^2}$", **mk)
    ax.plot(t, _positive(prior, floor), color="gray", ls="--", lw=1.4, label="prior sigma")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("ensemble std (thrust, N)")
    _log_grid(ax)
    _floor_note(ax, everything, floor)
    ax.legend(fontsize=8, loc="best", ncols=2 if std.shape[1] > 4 else 1)
    fig.suptitle(f"{title}: control ensemble spread")


def _track(fig, t, x, g, waypoints, title, reference=None):
    p = x[:, :3]
    start = p[:1]                                   # empty for a run with no rows
    if reference is not None:                       # a moving reference: its path, no goals
        wp, legs = np.zeros((0, 3)), np.asarray(reference, float).reshape(-1, 3)
    elif waypoints is not None:
        wp = np.asarray(waypoints, float).reshape(-1, NSTATE)[:, :3]
        legs = np.vstack([wp, wp[:1]]) if len(wp) >= 3 else wp
    else:
        # without a flight plan, mark the goals the run actually flew to
        _, first = np.unique(g[:, :3], axis=0, return_index=True)
        wp, legs = g[np.sort(first), :3], np.zeros((0, 3))
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    planes = [fig.add_subplot(2, 2, 2), fig.add_subplot(2, 2, 3)]
    err_ax = fig.add_subplot(2, 2, 4)
    views = [(ax3, (0, 1, 2)), (planes[0], (0, 1)), (planes[1], (0, 2))]
    for ax, dims in views:
        cols = lambda a: [a[..., d] for d in dims]  # noqa: E731
        if len(legs) >= 2:
            ax.plot(*cols(legs), color="red", lw=1.2,
                    label="reference" if reference is not None else "planned track")
        if len(wp) and len(start):
            ax.plot(*cols(np.vstack([start, wp[:1]])), color="red", ls=":", lw=1.0)
        if len(wp):
            ax.plot(*cols(wp), ls="none", marker="o", color="tab:blue", markersize=7,
                    label="waypoints" if waypoints is not None else "goals")
        ax.plot(*cols(p), color="black", lw=0.6, marker=".", markersize=4, label="flown")
        if waypoints is not None and len(wp) <= 20 and dims != (0, 2):
            for w, pos in enumerate(wp):
                ax.text(*cols(pos), f" {w + 1}", color="tab:blue", fontsize=9,
                        ha="left", va="bottom")
        ax.plot(*cols(start), ls="none", marker="o", color="tab:green", markersize=8,
                label="start")
        ax.set_xlabel(f"{STATE_NAMES[dims[0]]} [m]")
        ax.set_ylabel(f"{STATE_NAMES[dims[1]]} [m]")
        if len(dims) == 3:
            ax.set_zlabel("z [m]")
            ax.set_title("3-D track", fontsize=10)
        else:
            ax.set_title(f"{STATE_NAMES[dims[0]]}{STATE_NAMES[dims[1]]}".upper() + " projection",
                         fontsize=10)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
    planes[0].legend(fontsize=8, loc="best")
    err = np.linalg.norm(p - g[:, :3], axis=1)
    floor = _floor(err)
    err_ax.plot(t, _positive(err, floor), color="tab:blue", lw=1.2, **_style(t.size))
    _floor_note(err_ax, err, floor)
    err_ax.set_yscale("log")
    err_ax.set_xlabel("time [s]")
    err_ax.set_ylabel("|position - reference| [m]" if reference is not None
                      else "|position - goal| [m]")
    err_ax.set_title("tracking error" if reference is not None else "position error",
                     fontsize=10)
    _log_grid(err_ax)
    fig.suptitle(f"{title}: flight track")


def _estimation(fig, t, x, traj, names, dof, title):
    """The filter's error per group, its parameters with +-2 sigma bands, and its NIS."""
    xe = np.asarray(traj.estimate, float).reshape(len(t), NSTATE)
    th, sd = (np.asarray(a, float).reshape(len(t), -1) for a in (traj.params, traj.params_std))
    err_ax, par_ax, nis_ax = fig.subplots(3, 1, sharex=True)
    d = xe - x
    d[:, 3:6] = (d[:, 3:6] + np.pi) % (2 * np.pi) - np.pi
    for label, idx in GROUPS:
        err_ax.plot(t, _positive(np.linalg.norm(d[:, list(idx)], axis=1), 1e-9), label=label)
    err_ax.set_yscale("log")
    err_ax.set_ylabel("|estimate - true|")
    err_ax.set_title("estimation error (m, rad, m/s, rad/s)", fontsize=10)
    err_ax.legend(fontsize=8, ncol=4)
    _log_grid(err_ax)
    for i, name in enumerate(names):
        line, = par_ax.plot(t, th[:, i], label=name)
        par_ax.fill_between(t, th[:, i] - 2 * sd[:, i], th[:, i] + 2 * sd[:, i],
                            color=line.get_color(), alpha=0.2)
    par_ax.set_ylabel("parameter")
    par_ax.set_title("parameters, posterior mean +- 2 sigma (N, N m, scale, m)", fontsize=10)
    if names:
        par_ax.legend(fontsize=8, ncol=4)
    par_ax.grid(alpha=0.3)
    nis = np.asarray(traj.nis, float).reshape(len(t))
    nis_ax.plot(t, _positive(nis, 1e-9), lw=0.8, label="NIS")
    nis_ax.plot(t, np.cumsum(nis) / np.arange(1, len(t) + 1), label="running mean")
    nis_ax.axhline(dof, color="k", lw=0.8, ls="--", label=f"expected ({dof})")
    nis_ax.set_yscale("log")
    nis_ax.set_xlabel("t [s]")
    nis_ax.legend(fontsize=8, ncol=3)
    _log_grid(nis_ax)
    fig.suptitle(f"{title}: estimation")


def make_figures(traj, out_dir, *, title: str, trim, actuator_names,
                 waypoints=None, param_names=(), observed: int = 12,
                 reference=None) -> list[Path]:
    """Write states.png, controls.png, spread.png and track.png into ``out_dir`` (and
    estimation.png for a run with an estimator); their paths.

    ``traj``: t (K,), state (K,12), ctrl (K,nu), ctrl_std (K,nu), goal (K,12), prior_sigma (K,);
    with an estimator also estimate (K,12), params and params_std (K,P), nis (K,).
    ``trim``: (nu,) hover command. ``waypoints``: optional (W,12) flight plan for the track;
    ``reference``: optional (T, 3) positions of a moving reference, drawn as its path (the
    rows' ``goal`` is then the reference at each cycle, drawn in states.png).
    ``param_names`` (P,) and ``observed`` (the NIS' degrees of freedom) label estimation.png.
    """
    trim = np.atleast_1d(np.asarray(trim, float))
    t, x, u, std, g, prior = _arrays(traj, trim.size)
    nu = u.shape[1]
    if trim.size != nu:
        raise ValueError(f"trim has {trim.size} entries for {nu} actuators")
    names = list(actuator_names or ())
    names = names if len(names) == nu else [f"actuator {j}" for j in range(nu)]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = -(-nu // (1 if nu == 1 else 2 if nu <= 4 else 3))
    y = measured_rows(traj, x)
    jobs = [(FIGURE_FILES[0], (11, 10), lambda f: _states(f, t, x, g, title, y)),
            (FIGURE_FILES[1], (10, 1.0 + 2.6 * rows),
             lambda f: _controls(f, t, u, trim, names, title)),
            (FIGURE_FILES[2], (8, 4.5), lambda f: _spread(f, t, std, prior, names, title)),
            (FIGURE_FILES[3], (11, 9), lambda f: _track(f, t, x, g, waypoints, title, reference))]
    if getattr(traj, "estimate", None) is not None:
        jobs.append((ESTIMATION_FIGURE, (10, 10), lambda f: _estimation(
            f, t, x, traj, list(param_names), observed, title)))
    paths = []
    for name, size, draw in jobs:
        fig = _new(size)
        draw(fig)
        paths.append(_save(fig, out / name))
    return paths
