"""Command line: ``empc-mj run``, ``empc-mj bench``, ``empc-mj figures``, ``empc-mj list``,
``empc-mj compare``, ``empc-mj sweep``.

Bad input gets one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from .errors import RunDiverged, RunInterrupted, UserError
from .grid import json_value as _json_value
from .runtime import (TRANSFER_KINDS, enable_compilation_cache, load_mjx, single_threaded_blas,
                      use_cpu_cores)


class _Parser(argparse.ArgumentParser):
    def error(self, message):   # one line, exit 2 (argparse would print the usage first)
        raise UserError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    from .scenarios import SCENARIOS
    p = _Parser(prog="empc-mj", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="fly a scenario in closed loop and write runs/<id>/")
    r.add_argument("scenario", nargs="?", help=f"one of: {', '.join(SCENARIOS)}")
    r.add_argument("--config", help="a config.json to re-run (options below override it)")
    r.add_argument("--model", help="MJCF file of the multirotor (default: the paper's quadrotor)")
    r.add_argument("--controller", help="controller: empc (default), a sampling baseline "
                   "(mppi, ps, cem) or nmpc (CasADi, the peers extra)")
    r.add_argument("--ensemble", "-E", type=int, help="ensemble size E")
    r.add_argument("--seed", type=int, help="PRNG seed")
    r.add_argument("--duration", type=float, help="simulated seconds")
    r.add_argument("--out", help="output folder (default runs/<scenario>-<timestamp>/)")
    r.add_argument("--no-record", action="store_true", help="skip recording.rrd")
    r.add_argument("--no-figures", action="store_true", help="skip figures/")
    r.add_argument("--record-every", type=int, help="log the ensemble forecast every k-th cycle")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, VALUE in JSON (e.g. --set spread='\"posterior\"')")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar")

    b = sub.add_parser("bench", help="benchmarks (medians after warm-up, native MuJoCo alongside)")
    b.add_argument("what", choices=["forecast"])
    b.add_argument("--ensemble", "-E", type=int, nargs="+", default=[16, 100, 1024])
    b.add_argument("--horizon", type=float, default=1.0, help="forecast horizon, s")
    b.add_argument("--control-period", type=float, default=0.25)
    b.add_argument("--forecast-dt", type=float, default=0.125, help="forecast integrator step, s")
    b.add_argument("--integrator", choices=["rk4", "rk6", "mjx"], default="rk4",
                   help="forecast integrator (see docs/forecast-accuracy.md)")
    b.add_argument("--impl", choices=["jax", "warp"], default="jax",
                   help="MJX implementation of the forecast (warp: MuJoCo Warp, integrator mjx, "
                        "needs the warp extra)")
    b.add_argument("--update-method", choices=["svd", "gram"], default="svd")
    b.add_argument("--dynamics", choices=["lean", "forward"], default="lean",
                   help="rk4/rk6 forecast's dynamics: MJX's smooth pipeline with an unrolled solve "
                        "(lean) or mjx.forward")
    b.add_argument("--unroll", type=int, default=1,
                   help="kept states (periods, or the long steps spanning them) per "
                        "compiled loop step")
    b.add_argument("--xla-defaults", action="store_true",
                   help="XLA's default CPU options instead of the forecast's tuned ones")
    b.add_argument("--transfers", choices=TRANSFER_KINDS, default="auto",
                   help="the cycle's input and result: through pinned host memory (auto: on a "
                        "GPU) or a NumPy argument and a plain device array")
    b.add_argument("--repeats", type=int, default=20)
    b.add_argument("--threads", type=int, default=None, help="native rollout threads (default: all cores)")
    b.add_argument("--model", help="MJCF file (default: the paper's quadrotor)")
    b.add_argument("--json", action="store_true", help="print JSON rows instead of a table")

    f = sub.add_parser("figures", help="(re)draw the figures of a run folder")
    f.add_argument("run_dir")

    sub.add_parser("list", help="list scenarios and shipped models")

    c = sub.add_parser("compare", help="EMPC vs the sampling baselines and NMPC over seeds; "
                       "writes runs/compare-<timestamp>/ (table.md, results.json, plots)")
    c.add_argument("--scenarios", default="all",
                   help="comma-separated scenarios, or all (the default: every scenario "
                        "but the slow 80 Hz ones, hover-wind-80hz and hexa-rotor-out-80hz)")
    c.add_argument("--controllers", default="empc,mppi,ps,cem,nmpc",
                   help="comma-separated controllers")
    c.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per scenario x controller")
    c.add_argument("--model", help="MJCF file of the multirotor (default: the paper's quadrotor)")
    c.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    c.add_argument("--ensemble", "-E", type=int, help="ensemble size E (default: the scenario's)")
    c.add_argument("--out", help="output folder (default runs/compare-<timestamp>/)")
    c.add_argument("--option", action="append", default=[], metavar="CONTROLLER.KEY=VALUE",
                   help="a controller's controller_options entry, VALUE in JSON "
                        "(e.g. --option ps.noise_scale=30; '*.KEY=VALUE' for every sampling "
                        "baseline)")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a configuration key for every run, VALUE in JSON (e.g. "
                        "--set estimator='\"enkf\"' --set obs_noise=0.001)")
    c.add_argument("--engine", choices=["serial", "ray"], default="serial",
                   help="one run after another in this process (default), or a Ray task "
                        "each (the sweep extra)")
    c.add_argument("--workers", type=int, help="--engine ray: runs at once (default: the cores)")
    c.add_argument("--quiet", "-q", action="store_true", help="no progress bar")

    s = sub.add_parser("sweep", help="a campaign on Ray: scenarios x models x controllers x "
                       "grid x seeds, each run as `run` flies it; writes DIR/ (results.json, "
                       "table.md, plots)")
    s.add_argument("--scenarios", required=True,
                   help="comma-separated scenarios, or all (every scenario but the 80 Hz ones)")
    s.add_argument("--controllers", default="empc", help="comma-separated controllers")
    s.add_argument("--models", help="comma-separated MJCF files (default: each scenario's)")
    s.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 per grid point")
    s.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="an axis of the grid, values in JSON; dotted keys reach into objects "
                        "(e.g. --grid plant_scale.mass=1.0,1.1 --grid wind.mean=[0,0,0],[3,0,0])")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a configuration key for every run, VALUE in JSON (dotted keys too)")
    s.add_argument("--option", action="append", default=[], metavar="CONTROLLER.KEY=VALUE",
                   help="a controller's controller_options entry, as compare's --option")
    s.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    s.add_argument("--ensemble", "-E", type=int, help="ensemble size E (default: the scenario's)")
    s.add_argument("--workers", type=int, help="runs at once (default: the cores; with "
                   "--address, the cluster's CPUs)")
    s.add_argument("--address", help="an existing Ray cluster (e.g. 'auto' after `ray start "
                   "--head`); default: a local Ray of --workers CPUs")
    s.add_argument("--out", required=True, help="output folder DIR")
    s.add_argument("--resume", action="store_true",
                   help="go on in DIR: skip the runs whose folder holds complete outputs")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    return p


def _settings(items) -> dict:
    """``--set KEY=VALUE`` items as {key: the JSON value}."""
    settings = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise UserError(f"--set expects KEY=VALUE, got {item!r}")
        settings[key] = _json_value(value)
    return settings


def scenario_list(text: str, command: str) -> list[str]:
    """--scenarios: comma-separated names, or ``all`` for every registered scenario but the
    slow ones (``scenarios.NOT_IN_ALL``)."""
    from .compare import parse_list
    from .scenarios import NOT_IN_ALL, SCENARIOS
    names = parse_list(text, "scenarios", command)
    return [n for n in SCENARIOS if n not in NOT_IN_ALL] if names == ["all"] else names


def _resolve_config(args):
    from .config import RunConfig
    from .scenarios import default_config
    if args.config:
        cfg = RunConfig.load(args.config)
        if args.scenario and args.scenario != cfg.scenario:
            raise UserError(f"--config is for scenario {cfg.scenario!r}, not {args.scenario!r}")
    elif args.scenario:
        cfg = default_config(args.scenario)
    else:
        raise UserError("run: give a scenario or --config FILE")
    changes = {k: v for k, v in (("model", args.model), ("controller", args.controller),
                                 ("ensemble", args.ensemble),
                                 ("seed", args.seed), ("duration", args.duration),
                                 ("record_every", args.record_every)) if v is not None}
    if args.no_record:
        changes["record"] = False
    if args.no_figures:
        changes["figures"] = False
    if changes.get("model"):
        changes["model"] = str(Path(changes["model"]).resolve())
    merged = cfg.to_dict()
    merged.update(changes)
    merged.update(_settings(args.set))
    if isinstance(merged.get("plant_model"), str) and merged["plant_model"] != cfg.plant_model:
        merged["plant_model"] = str(Path(merged["plant_model"]).resolve())
    return RunConfig.from_dict(merged)


def cmd_run(args) -> int:
    config = _resolve_config(args)
    load_mjx(with_warp=config.forecast_impl == "warp")     # before anything imports MJX
    from .runner import execute
    from .stopping import held_signal, stop_on_signals
    with stop_on_signals():        # SIGTERM and SIGHUP stop a run as Ctrl-C does
        result, out = execute(config, out=args.out, progress=not args.quiet)
        late = held_signal()       # one that came while the outputs were written
    print(f"run folder: {out}")
    if result.status == "interrupted":
        raise RunInterrupted(result.stop_signal, f"{result.message}; the outputs so far are "
                                                 f"in {out}")
    if result.status != "ok":
        raise RunDiverged(result.message + f" (outputs so far are in {out})")
    if late is not None:
        raise RunInterrupted(late, f"interrupted by {signal.Signals(late).name} after the "
                                   f"run's end; its outputs are complete in {out}")
    return 0


def cmd_figures(args) -> int:
    from .runner import draw_figures
    run_dir = Path(args.run_dir)
    if not (run_dir / "config.json").is_file():
        raise UserError(f"{run_dir}: not a run folder (needs config.json and trajectory.npz)")
    from .config import RunConfig
    from .model import analyse
    from .rowstream import load_run
    config = RunConfig.load(run_dir / "config.json")
    traj, note = load_run(run_dir)       # a run that never ended: its streamed rows
    paths = draw_figures(traj, config, analyse(config.model), run_dir / "figures", note=note)
    print("\n".join(str(p) for p in paths))
    return 0


def cmd_list(_args) -> int:
    from .model import PACKAGE_MODELS
    from .scenarios import SCENARIOS
    print("scenarios:")
    for name, fn in SCENARIOS.items():
        print(f"  {name:20s} {(fn.__doc__ or '').split(chr(10))[0]}")
    print("models:")
    for p in sorted(PACKAGE_MODELS.glob("*.xml")):
        print(f"  {p}")
    return 0


def cmd_bench(args) -> int:
    load_mjx(with_warp=args.impl == "warp")
    from .bench import bench_forecast, print_table
    rows = bench_forecast(ensembles=args.ensemble, horizon=args.horizon,
                          control_period=args.control_period, forecast_dt=args.forecast_dt,
                          repeats=args.repeats, threads=args.threads, model=args.model,
                          integrator=args.integrator, update_method=args.update_method,
                          dynamics_kind=args.dynamics, unroll=args.unroll,
                          xla_defaults=args.xla_defaults, impl=args.impl,
                          transfers=args.transfers)
    if args.json:
        for row in rows:
            print(json.dumps(row))
    else:
        print_table(rows)
    return 0


def cmd_compare(args) -> int:
    load_mjx(with_warp=_settings(args.set).get("forecast_impl") == "warp")
    from .compare import CompareSpec, parse_list, parse_option_items, run_compare
    controllers = parse_list(args.controllers, "controllers")
    spec = CompareSpec(scenarios=scenario_list(args.scenarios, "compare"),
                       controllers=controllers, seeds=args.seeds, model=args.model,
                       duration=args.duration, ensemble=args.ensemble,
                       options=parse_option_items(args.option, controllers),
                       settings=_settings(args.set))
    if args.engine == "ray":
        from .compare import plan
        from .ray_engine import RayEngine
        plan(spec)                      # bad input: one line before Ray starts
        with RayEngine(args.workers) as engine:
            _, out = run_compare(spec, out=args.out, progress=not args.quiet, engine=engine)
    else:
        if args.workers is not None:
            raise UserError("compare: --workers needs --engine ray")
        _, out = run_compare(spec, out=args.out, progress=not args.quiet)
    print((out / "table.md").read_text())
    print(f"compare folder: {out}")
    return 0


def cmd_sweep(args) -> int:
    from .compare import parse_list, parse_option_items
    from .grid import SweepSpec, parse_grid_items
    from .ray_engine import import_ray
    from .sweep import run_sweep
    import_ray()                        # no Ray: how to install it, before anything else
    models = parse_list(args.models, "models", "sweep") if args.models else [None]
    controllers = parse_list(args.controllers, "controllers", "sweep")
    spec = SweepSpec(scenarios=scenario_list(args.scenarios, "sweep"),
                     controllers=controllers, options=parse_option_items(args.option, controllers),
                     seeds=args.seeds, models=models, grid=parse_grid_items(args.grid),
                     duration=args.duration, ensemble=args.ensemble,
                     settings=_settings(args.set))
    document, out = run_sweep(spec, args.out, workers=args.workers, address=args.address,
                              resume=args.resume, progress=not args.quiet)
    print((out / "table.md").read_text())
    failed = sum(r["status"] == "failed" for r in document["rows"])
    print(f"sweep folder: {out}" + (f" ({failed} runs failed: see table.md)" if failed else ""))
    return 0


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        use_cpu_cores()
        enable_compilation_cache()
        with single_threaded_blas():
            return {"run": cmd_run, "bench": cmd_bench, "figures": cmd_figures,
                    "list": cmd_list, "compare": cmd_compare,
                    "sweep": cmd_sweep}[args.command](args)
    except UserError as exc:
        print(f"empc-mj: error: {exc}", file=sys.stderr)
        return 2
    except RunDiverged as exc:
        print(f"empc-mj: run diverged: {exc}", file=sys.stderr)
        return 1
    except RunInterrupted as exc:
        print(f"empc-mj: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        print("empc-mj: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
