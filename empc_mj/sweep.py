"""``empc-mj sweep``: a campaign of runs (scenario x model x controller x grid point x seed) on
Ray, each run one task through ``runner.execute``, the code path of ``empc-mj run``.

Outputs, in ``--out DIR``:

| file | contents |
|---|---|
| ``runs/<row>/`` | each run's folder, as ``empc-mj run --no-record --no-figures`` writes it |
| ``incomplete/<row>-<n>/`` | a run folder that never got its metrics (a killed worker, a retry), kept |
| ``results.json`` | the engine, the spec, and one row per run: labels, grid values, status, metrics |
| ``table.md``, ``<axis>.png`` | summaries per controller (``sweep_report``) |

``results.json`` is rewritten as each run ends, so a sweep stopped at any moment keeps what it
flew. ``--resume`` skips the rows whose folder holds a complete run of the same configuration.
A run that raises, or whose worker dies, is retried once by Ray and then reported in its row
(status "failed", the error in one line); the sweep goes on.
"""

from __future__ import annotations

import json
from pathlib import Path

from .errors import UserError
from .grid import Row, SweepSpec, plan_rows

COMPLETE = ("config.json", "trajectory.npz", "metrics.json")   # what a finished run leaves


# --- a task, in a Ray worker -------------------------------------------------------------

def fly_row(config_dict: dict, run_dir: str, mjx_warp: bool = True) -> dict:
    """One run as ``empc-mj run`` flies it (quietly), into ``run_dir``; returns its metrics.
    A folder a failed attempt left is moved aside first, never overwritten. ``mjx_warp``: the
    worker's MJX takes MuJoCo Warp (``runtime.load_mjx``; any row of the sweep that uses it)."""
    from .config import RunConfig
    from .runtime import enable_compilation_cache, load_mjx, single_threaded_blas, use_cpu_cores
    load_mjx(with_warp=mjx_warp)
    from .runner import execute
    use_cpu_cores()                 # $EMPC_MJ_CPU_DEVICES, this task's share (ray_engine)
    enable_compilation_cache()
    set_aside(Path(run_dir))
    config = RunConfig.from_dict(config_dict)
    with single_threaded_blas():
        _, out = execute(config, out=run_dir, progress=False, announce=lambda *_: None)
    return json.loads((out / "metrics.json").read_text())


def set_aside(run_dir: Path) -> None:
    """Move a non-empty ``run_dir`` to ``<root>/incomplete/<name>-<n>``: its rows are data."""
    if not run_dir.is_dir() or not any(run_dir.iterdir()):
        return
    shelf = run_dir.parent.parent / "incomplete"
    shelf.mkdir(exist_ok=True)
    for n in range(1, 10_000):
        try:
            run_dir.rename(shelf / f"{run_dir.name}-{n}")
            return
        except OSError:                     # taken: the next number
            continue
    raise UserError(f"{shelf}: no free name to set {run_dir.name} aside")


# --- the driver ----------------------------------------------------------------------------

def folder_state(run_dir: Path, config) -> str:
    """"new" (absent or empty), "complete" (a finished run of ``config``), "incomplete", or
    "other" (a finished run of another configuration)."""
    if not run_dir.is_dir() or not any(run_dir.iterdir()):
        return "new"
    if not all((run_dir / name).is_file() for name in COMPLETE):
        return "incomplete"
    from .config import RunConfig
    try:
        same = RunConfig.load(run_dir / "config.json").to_dict() == config.to_dict()
    except UserError:
        return "incomplete"
    return "complete" if same else "other"


def prepare_root(out: str, resume: bool) -> Path:
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if root.is_dir() and any(root.iterdir()) and not resume:
        raise UserError(f"{out}: folder exists and is not empty; --resume to go on with it, or "
                        "give a new --out")
    (root / "runs").mkdir(parents=True, exist_ok=True)
    return root


def result_row(row: Row, run_dir: Path, root: Path, metrics: dict | None,
               error: str | None = None, resumed: bool = False) -> dict:
    out = {"scenario": row.scenario, "controller": row.controller, "model": row.model,
           "seed": row.seed, **row.grid,
           "status": "failed" if error else metrics.get("status", "ok"),
           "metrics": metrics, "run_dir": str(run_dir.relative_to(root))}
    if error:
        out["error"] = error
    if resumed:
        out["resumed"] = True
    return out


def run_sweep(spec: SweepSpec, out: str, *, workers: int | None = None,
              address: str | None = None, resume: bool = False, progress: bool = True,
              announce=print, engine=None) -> tuple[dict, Path]:
    """Validate every row, then fly the ones left on Ray (``engine``, a started
    ``RayEngine``, or one started here); write the outputs. Returns (results, folder)."""
    from contextlib import nullcontext
    from .memory import check_memory
    from .model import analyse
    from .ray_engine import RayEngine, check_workers, import_ray
    from .runio import write_json
    from .sweep_report import write_summaries
    import_ray()                                   # no Ray: one line, before any work
    check_workers(workers)
    rows = plan_rows(spec)
    for model in {row.config.model for row in rows}:
        analyse(model)                             # a bad model file: one line, now
    for row in rows:
        check_memory(row.config)                   # ... and an ensemble that cannot fit
    root = prepare_root(out, resume)
    results: list = [None] * len(rows)
    todo = []
    for i, row in enumerate(rows):
        run_dir = root / "runs" / row.name
        state = folder_state(run_dir, row.config)
        if state == "other":
            raise UserError(f"{run_dir}: holds a run of another configuration; give a new --out")
        if state == "complete":
            metrics = json.loads((run_dir / "metrics.json").read_text())
            results[i] = result_row(row, run_dir, root, metrics, resumed=True)
        else:
            todo.append(i)
    announce(f"sweep: {len(rows)} runs ({len(rows) - len(todo)} already complete) into {root}")

    with nullcontext(engine) if engine is not None else RayEngine(workers, address) as engine:
        document = {"engine": engine.info(), "spec": spec.to_dict(), "rows": results}

        def save():
            write_json(root / "results.json",
                       {**document, "rows": [r for r in results if r is not None]})

        save()
        warp = any(row.config.forecast_impl == "warp" for row in rows)
        payloads = [(rows[i].config.to_dict(), str(root / "runs" / rows[i].name), warp)
                    for i in todo]
        for k, metrics, error in engine.run(fly_row, payloads, progress=progress, desc="sweep"):
            i = todo[k]
            results[i] = result_row(rows[i], root / "runs" / rows[i].name, root, metrics,
                                    error)
            save()                                 # as each run ends: a stopped sweep keeps it
    document["rows"] = results
    write_summaries(root, document)
    failed = [r for r in results if r["status"] == "failed"]
    for r in failed:
        announce(f"sweep: {r['run_dir']} failed: {r['error']}")
    return document, root
