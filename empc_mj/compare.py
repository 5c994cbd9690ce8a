"""``empc-mj compare``: EMPC against the sampling baselines on the same engine, over seeds.

The grid scenario x controller x seed is flown in-process with ``simulate.simulate`` (no recording,
no figures). Every controller gets the same forecast, ensemble size E, horizon N, first-guess
sampling and objective (``baselines/common.py``), so its compute budget per cycle is the same:
E rollouts of N control periods (``controllers.compute_budget``). Outputs, in a new folder
(default ``runs/compare-<timestamp>/``):

| file | contents |
|---|---|
| ``runs/<scenario>-<controller>-seed<k>/`` | ``config.json``, ``trajectory.npz``, ``metrics.json`` of each run |
| ``results.json`` | the grid, each run's metrics, per scenario x controller mean / std / n and success, and the ranks (``compare_rank.ranks``) |
| ``table.md`` | one table per scenario: mean ± std over seeds, success, the compute budget; then the ranks |
| ``tracks-<scenario>.png``, ``error-<scenario>.png`` | tracks overlaid; position error and MAE vs time (log) |

Quantities per run (``run_quantities``, all recomputable from ``trajectory.npz``):
settle time (``metrics.settle_time``, < 0.05 m for good), max overshoot and final position error
(``metrics.compute_metrics``), control effort sum_k ||u_k - trim||^2 dT (``metrics.control_effort``), and
for waypoint scenarios waypoints reached and cross-track RMS. The cycle time is the median wall
time between successive cycles after the first (which carries the compile), plant step included;
the solve time, the median and 99th percentile of the controller's own step (the command path:
NMPC's NLP solve, the others' compiled cycle; ``solve_stats.Timed``); and for NMPC the fraction
of cycles whose solve converged (n/a for the sampling controllers, which have no solver).
NMPC (``nmpc.py``) shares the objective and horizon, not the forecast: its budget is one
shooting trajectory (with its derivatives) per solver iteration.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .compare_plots import plot_scenario
from .compare_rank import ranks, ranks_markdown
from .errors import UserError

# Quantities in the tables: key, column header, format, scenarios it applies to ("single":
# one goal, "multi": a waypoint list, "track": a moving reference, "all").
QUANTITIES = (
    ("settle_time_s", "settle time [s]", "{:.2f}", "single"),
    ("waypoints_reached", "waypoints reached", "{:.1f}", "multi"),
    ("cross_track_rms_m", "cross-track RMS [m]", "{:.3g}", "multi"),
    ("tracking_rms_m", "tracking RMS [m]", "{:.3g}", "track"),
    ("tracking_max_m", "tracking max [m]", "{:.3g}", "track"),
    ("max_overshoot_m", "max overshoot [m]", "{:.3g}", "all"),
    ("final_pos_err_m", "final error [m]", "{:.3g}", "all"),
    ("rms_pos_err_m", "RMS error, last 20 s [m]", "{:.3g}", "single"),
    ("control_effort", "effort Σ‖u−trim‖²δT [N²s]", "{:.3g}", "all"),
    ("cycle_time_ms", "cycle time [ms]", "{:.3g}", "all"),
    ("solve_time_ms_median", "solve time median [ms]", "{:.3g}", "all"),
    ("solve_time_ms_p99", "solve time p99 [ms]", "{:.3g}", "all"),
    ("solver_success_rate", "solves converged", "{:.4g}", "all"),
)
NEAR_M = 1.0     # a run "held" if it ends within this distance of the goal in force


@dataclass
class CompareSpec:
    scenarios: list[str]
    controllers: list[str]
    seeds: int = 5
    model: str | None = None
    duration: float | None = None
    ensemble: int | None = None
    options: dict[str, dict] = field(default_factory=dict)   # controller -> controller_options
    settings: dict = field(default_factory=dict)   # config keys for every run (--set KEY=VALUE)

    def to_dict(self) -> dict:
        return {"scenarios": self.scenarios, "controllers": self.controllers,
                "seeds": self.seeds, "model": self.model, "duration": self.duration,
                "ensemble": self.ensemble, "options": self.options,
                "settings": self.settings}


# --- the numbers ---------------------------------------------------------------------------

def run_quantities(traj, config, trim, *, wall_time_s: float = 0.0,
                   waypoints_reached: int = 0) -> dict:
    """The table's per-run numbers from a trajectory (a ``Trajectory`` or ``trajectory.npz``):
    ``metrics.compute_metrics`` plus the control effort."""
    from .metrics import compute_metrics
    if isinstance(traj, dict):
        traj = SimpleNamespace(**traj)
    return compute_metrics(traj, config, wall_time_s=wall_time_s,
                           waypoints_reached=waypoints_reached, trim=trim)


def waypoints_reached_from(traj) -> int:
    """Waypoints reached, recomputed from the rows: the final waypoint index (it only grows)."""
    wp = np.asarray(traj.waypoint_index)
    return int(wp[-1]) if wp.size else 0


def _finite(x):
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def summarise(values: list) -> dict:
    """mean, std (ddof = 1; 0 for one value) and n over the finite values; None-s counted."""
    v = np.asarray([x for x in values if _finite(x)], float)
    return {"mean": float(v.mean()) if v.size else None,
            "std": float(v.std(ddof=1)) if v.size > 1 else (0.0 if v.size else None),
            "n": int(v.size), "of": len(values)}


def quantity_keys(kind: str) -> list[tuple]:
    """The table's quantities for a scenario of ``kind`` ("single", "multi" or "track")."""
    return [q for q in QUANTITIES if q[3] in ("all", kind)]


def scenario_kind(cfg) -> str:
    if cfg.trajectory is not None:
        return "track"
    return "multi" if len(cfg.waypoints) > 1 else "single"


def format_cell(s: dict, fmt: str, key: str = "") -> str:
    """'mean ± std' (std only for n > 1), '(n/N)' when some runs have no value; with none:
    'never' for the settle time (no run settled), else 'n/a'."""
    if s["n"] == 0:
        return "never" if s["of"] and key == "settle_time_s" else "n/a"
    cell = fmt.format(s["mean"])
    if s["n"] > 1:
        cell += " ± " + fmt.format(s["std"])
    if s["n"] < s["of"]:
        cell += f" ({s['n']}/{s['of']})"
    return cell


def table_markdown(results: dict) -> str:
    """One markdown table per scenario: mean ± std over seeds (ddof 1), with the budget."""
    spec = results["spec"]
    lines = ["# EMPC vs sampling baselines", "",
             f"Seeds 0..{spec['seeds'] - 1} per cell; each cell is mean ± std (ddof 1) over the "
             "seeds with a value; (n/N) where only n of N runs have one (settle time: runs that "
             "settle; 'never' if none did). 'runs ok': no non-finite state or command; 'held': "
             f"runs ending within {NEAR_M:g} m of the goal in force (a run that tipped over and "
             "flew away is 'ok' but not 'held'). Every controller runs the same MJX forecast, "
             "first-guess sampling and objective; the budget column is forecast rollouts per "
             "control cycle × horizon steps (control periods per rollout). nmpc shares the "
             "objective and horizon but solves them with CasADi over its own model of the "
             "dynamics: one shooting trajectory per solver iteration. Cycle time: median "
             "wall time between cycles after the first (compile), plant step included. Solve "
             "time: the controller's step alone (median, 99th percentile over the cycles); "
             "solves converged: the fraction of nmpc's cycles whose solve converged. "
             "'success': runs both ok and held.", ""]
    for scen, block in results["summary"].items():
        info = results["scenarios"][scen]
        lines += [f"## {scen}", "",
                  f"E = {info['ensemble']}, horizon {info['horizon_steps']} × "
                  f"{info['control_period']} s, {info['duration']} s flown, forecast step "
                  f"≤ {info['forecast_max_dt']} s ({info['forecast_integrator'] or 'mjx'}); "
                  f"compute budget {info['budget']} (rollouts per cycle × horizon steps) for "
                  "every sampling controller.", ""]
        qs = quantity_keys(info["kind"])
        lines.append(f"| controller | options | runs ok | held (< {NEAR_M:g} m at end) | "
                     "success | budget | " + " | ".join(q[1] for q in qs) + " |")
        lines.append("|---" * (6 + len(qs)) + "|")
        for ctrl, row in block.items():
            opts = json.dumps(row["options"], sort_keys=True) if row["options"] else "defaults"
            cells = [format_cell(row[q[0]], q[2], q[0]) for q in qs]
            lines.append(f"| {ctrl} | `{opts}` | {row['ok']}/{row['runs']} | "
                         f"{row['held']}/{row['runs']} | {row['success']}/{row['runs']} | "
                         f"{row['budget']} | "
                         + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines + ranks_markdown(results))


# --- the grid ----------------------------------------------------------------------------------

def plan(spec: CompareSpec) -> list:
    """Validated ``RunConfig``s of the grid, in order scenario, controller, seed; bad input
    (unknown scenario or controller, bad options, seeds < 1) raises ``UserError`` before any run."""
    from .config import RunConfig
    from .controllers import CONTROLLERS, check_options
    from .scenarios import default_config
    if not spec.scenarios:
        raise UserError("compare: give at least one scenario")
    if not spec.controllers:
        raise UserError("compare: give at least one controller")
    bad = [c for c in spec.controllers if c not in CONTROLLERS]
    if bad:
        raise UserError(f"compare: unknown controller {bad[0]!r}; choose from: "
                        f"{', '.join(CONTROLLERS)}")
    extra = sorted(set(spec.options) - set(spec.controllers))
    if extra:
        raise UserError(f"compare: options given for {', '.join(extra)}, which is not in "
                        "--controllers")
    for name, seq in (("scenarios", spec.scenarios), ("controllers", spec.controllers)):
        if len(set(seq)) != len(seq):
            raise UserError(f"compare: --{name} lists a name twice")
    if isinstance(spec.seeds, bool) or not isinstance(spec.seeds, int) or spec.seeds < 1:
        raise UserError(f"compare: --seeds must be an integer >= 1, got {spec.seeds!r}")
    configs = []
    for scen in spec.scenarios:
        base = default_config(scen).to_dict()
        if spec.model:
            base["model"] = str(Path(spec.model).resolve())
        for key in ("duration", "ensemble"):
            if getattr(spec, key) is not None:
                base[key] = getattr(spec, key)
        base.update(spec.settings)
        base.update(record=False, figures=False)
        for ctrl in spec.controllers:
            for seed in range(spec.seeds):
                cfg = RunConfig.from_dict({**base, "controller": ctrl, "seed": seed,
                                           "controller_options": dict(spec.options.get(ctrl, {}))})
                check_options(cfg)
                configs.append(cfg)
    return configs


def new_compare_dir(out: str | None) -> Path:
    from .runio import new_run_dir
    return new_run_dir(SimpleNamespace(scenario="compare"), out)


def run_name(config) -> str:
    return f"{config.scenario}-{config.controller}-seed{config.seed}"


def run_compare(spec: CompareSpec, out: str | None = None, progress: bool = True,
                announce=print, engine=None) -> tuple[dict, Path]:
    """Fly the grid and write the outputs; returns (results, folder). ``engine``: None flies
    the runs one after another in this process; a started ``ray_engine.RayEngine``, one task
    each (``--engine ray``)."""
    from tqdm import tqdm

    from .compare_run import fly, fly_in_worker
    from .memory import check_memory
    from .model import analyse

    configs = plan(spec)
    vehicles = {}
    for cfg in configs:                 # load every model before the first run: errors early
        check_memory(cfg)               # ... and refuse an ensemble that cannot fit
        if cfg.model not in vehicles:
            vehicles[cfg.model] = analyse(cfg.model)
    root = new_compare_dir(out)
    (root / "runs").mkdir()
    announce(f"compare: {len(configs)} runs ({len(spec.scenarios)} scenarios × "
             f"{len(spec.controllers)} controllers × {spec.seeds} seeds) into {root}")
    runs, interrupted = [], False

    def entry(cfg, metrics):
        return {"scenario": cfg.scenario, "controller": cfg.controller, "seed": cfg.seed,
                "options": cfg.controller_options,
                "dir": str(Path("runs") / run_name(cfg)), "metrics": metrics}

    if engine is not None:
        done = {}
        warp = any(cfg.forecast_impl == "warp" for cfg in configs)
        payloads = [(cfg.to_dict(), str(root / "runs" / run_name(cfg)), warp) for cfg in configs]
        for i, metrics, error in engine.run(fly_in_worker, payloads, progress=progress,
                                            desc="compare"):
            if error:                   # the grid's other runs go on; this one is named
                announce(f"compare: {run_name(configs[i])} failed: {error}")
            else:
                done[i] = entry(configs[i], metrics)
        runs = [done[i] for i in sorted(done)]      # the serial order, whatever ended first
        results = assemble(spec, configs, runs)
        write_outputs(root, results, runs, vehicles)
        return results, root

    bar = tqdm(total=len(configs), unit="run", disable=not progress, desc="compare")
    try:
        for cfg in configs:
            bar.set_description(run_name(cfg))
            m = fly(cfg, vehicles[cfg.model], root / "runs" / run_name(cfg), bar)
            runs.append(entry(cfg, m))
            bar.update(1)
            if m["status"] == "interrupted":
                interrupted = True
                break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    results = assemble(spec, configs, runs)
    write_outputs(root, results, runs, vehicles)
    if interrupted:
        announce(f"compare: interrupted; {len(runs)} runs written to {root}")
        raise KeyboardInterrupt
    return results, root


def assemble(spec: CompareSpec, configs: list, runs: list) -> dict:
    """results.json: the spec, per-scenario settings, every run, and the per-cell summary."""
    from .controllers import compute_budget
    scenarios, summary = {}, {}
    for cfg in configs:
        if cfg.scenario not in scenarios:
            rollouts, periods = compute_budget(cfg)
            scenarios[cfg.scenario] = {
                "ensemble": cfg.ensemble, "horizon_steps": cfg.horizon_steps,
                "control_period": cfg.control_period, "duration": cfg.duration,
                "multi": len(cfg.waypoints) > 1, "kind": scenario_kind(cfg),
                "rollouts_per_cycle": rollouts,
                "forecast_max_dt": cfg.forecast_max_dt,
                "forecast_integrator": getattr(cfg, "forecast_integrator", None),
                "budget": f"{rollouts} × {periods}"}
    for scen, info in scenarios.items():
        summary[scen] = {}
        for ctrl in spec.controllers:
            cell = [r for r in runs if r["scenario"] == scen and r["controller"] == ctrl]
            if not cell:
                continue
            row = {"runs": len(cell), "ok": sum(r["metrics"]["status"] == "ok" for r in cell),
                   "held": sum(map(held, cell)),
                   "success": sum(r["metrics"]["status"] == "ok" and held(r) for r in cell),
                   "options": cell[0]["options"],
                   "budget": "{} × {}".format(*compute_budget(
                       next(c for c in configs if (c.scenario, c.controller) == (scen, ctrl))))}
            for key, *_ in QUANTITIES:
                row[key] = summarise([r["metrics"].get(key) for r in cell])
            summary[scen][ctrl] = row
    results = {"spec": spec.to_dict(), "scenarios": scenarios, "runs": runs, "summary": summary}
    return {**results, "ranks": ranks(results)}


def held(run: dict) -> bool:
    """Whether a run ended within ``NEAR_M`` of the goal in force."""
    err = run["metrics"].get("final_pos_err_m")
    return _finite(err) and err < NEAR_M


def write_outputs(root: Path, results: dict, runs: list, vehicles: dict) -> list[Path]:
    from .runio import write_json
    write_json(root / "results.json", _jsonable(results))
    (root / "table.md").write_text(table_markdown(results))
    paths = [root / "results.json", root / "table.md"]
    for scen in results["scenarios"]:
        paths += plot_scenario(root, scen, [r for r in runs if r["scenario"] == scen],
                               results["spec"]["controllers"])
    return paths


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


# --- plots -----------------------------------------------------------------------------------

def parse_list(text: str, what: str, command: str = "compare") -> list[str]:
    items = [s.strip() for s in (text or "").split(",") if s.strip()]
    if not items:
        raise UserError(f"{command}: --{what} needs a comma-separated list")
    return items


def parse_option_items(items: list[str], controllers: list[str]) -> dict[str, dict]:
    """``CONTROLLER.KEY=VALUE`` (VALUE in JSON) -> {controller: {key: value}}; ``*.KEY=VALUE``
    applies to every listed sampling baseline (not empc, nor nmpc, which samples nothing)."""
    out: dict[str, dict] = {}
    for item in items:
        lhs, sep, value = item.partition("=")
        name, dot, key = lhs.partition(".")
        if not sep or not dot or not name or not key:
            raise UserError(f"compare: --option expects CONTROLLER.KEY=VALUE, got {item!r}")
        try:
            v = json.loads(value)
        except json.JSONDecodeError:
            v = value
        targets = ([c for c in controllers if c not in ("empc", "nmpc")] if name == "*"
                   else [name])
        for t in targets:
            out.setdefault(t, {})[key] = v
    return out
