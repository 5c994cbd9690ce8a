"""``empc-mj compare`` on a tiny grid: climb, EMPC vs predictive sampling, 2 seeds, 15 s, E = 64.
Predictive sampling flies at its default noise scale (20), given explicitly: the same compiled
cycle as test_baselines.py's closed-loop climb, which a worker that ran it loads, not compiles.

The outputs exist, and every number of the table equals the one recomputed here from the
per-run trajectory.npz (settle time, overshoot, final error via empc_mj.metrics on the run's
config.json; control effort sum_k ||u_k - trim||^2 dT with plain NumPy), summarised as mean and
std (ddof 1) over the seeds. The cycle and solve times are wall-clock measurements, taken from
metrics.json (the solvers' convergence: n/a for these samplers; nmpc's in test_nmpc.py).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from empc_mj.cli import main
from empc_mj.compare import QUANTITIES, format_cell, summarise
from empc_mj.config import RunConfig
from empc_mj.metrics import compute_metrics, settle_time
from empc_mj.model import analyse

ARGS = ["--scenarios", "climb", "--controllers", "empc,ps", "--seeds", "2", "--duration", "15",
        "--ensemble", "64", "--option", "ps.noise_scale=20", "-q"]


@pytest.fixture(scope="module")
def compare_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp") / "grid"
    assert main(["compare", *ARGS, "--out", str(out)]) == 0
    return out


def test_outputs_exist(compare_dir):
    for name in ("results.json", "table.md", "tracks-climb.png", "error-climb.png"):
        assert (compare_dir / name).is_file(), name
    for ctrl in ("empc", "ps"):
        for seed in (0, 1):
            run = compare_dir / "runs" / f"climb-{ctrl}-seed{seed}"
            for name in ("config.json", "trajectory.npz", "metrics.json"):
                assert (run / name).is_file(), run / name
            cfg = json.loads((run / "config.json").read_text())
            assert cfg["controller"] == ctrl and cfg["seed"] == seed and cfg["ensemble"] == 64
            assert cfg["record"] is False and cfg["figures"] is False
    res = json.loads((compare_dir / "results.json").read_text())
    assert len(res["runs"]) == 4 and set(res["summary"]["climb"]) == {"empc", "ps"}
    assert res["summary"]["climb"]["ps"]["options"] == {"noise_scale": 20}


def _recompute(run_dir):
    cfg = RunConfig.load(run_dir / "config.json")
    with np.load(run_dir / "trajectory.npz") as f:
        tr = {k: f[k] for k in f.files}
    trim = analyse(cfg.model).trim
    err = np.linalg.norm(tr["state"][:, :3] - tr["goal"][:, :3], axis=1)
    m = compute_metrics(type("T", (), tr), cfg, wall_time_s=1.0, waypoints_reached=0)
    du = tr["ctrl"] - trim
    return {"settle_time_s": settle_time(tr["t"], err),
            "max_overshoot_m": m["max_overshoot_m"],
            "final_pos_err_m": float(err[-1]),
            # RMS over the last 20 s of flight (all of a shorter run), by hand
            "rms_pos_err_m": float(np.sqrt(np.mean(
                err[tr["t"] >= tr["t"][-1] + cfg.control_period - 20.0 - 1e-9] ** 2))),
            "control_effort": float(np.sum(du * du) * cfg.control_period),
            # wall-clock measurements (none of the solver's for these samplers), as recorded
            **{key: json.loads((run_dir / "metrics.json").read_text()).get(key)
               for key in ("cycle_time_ms", "solve_time_ms_median", "solve_time_ms_p99",
                           "solver_success_rate")}}


def test_table_matches_trajectories(compare_dir):
    table = (compare_dir / "table.md").read_text().split("## Ranks")[0]   # the scenario's
    assert "64 × 4" in table and "budget" in table
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[1:-1]]
            for line in table.splitlines() if line.startswith(("| empc ", "| ps "))}
    header = next(line for line in table.splitlines() if line.startswith("| controller"))
    columns = [c.strip() for c in header.split("|")[1:-1]]
    for ctrl in ("empc", "ps"):
        runs = [_recompute(compare_dir / "runs" / f"climb-{ctrl}-seed{s}") for s in (0, 1)]
        row = dict(zip(columns, rows[ctrl]))
        assert row["runs ok"] == "2/2" and row["budget"] == "64 × 4"
        held = sum(r["final_pos_err_m"] < 1.0 for r in runs)
        assert row["held (< 1 m at end)"] == f"{held}/2" and row["success"] == f"{held}/2"
        for key, title, fmt, where in QUANTITIES:
            if where not in ("single", "all"):          # the waypoints' and references'
                assert title not in columns
                continue
            values = [r[key] for r in runs]
            assert row[title] == format_cell(summarise(values), fmt, key), (ctrl, key, values)
            finite = [v for v in values if v is not None]
            if finite:                                    # the printed mean, to its precision
                printed = float(row[title].split(" ")[0])
                assert printed == pytest.approx(np.mean(finite), rel=5e-3, abs=5e-3)
    res = json.loads((compare_dir / "results.json").read_text())
    for r in res["runs"]:
        again = _recompute(compare_dir / r["dir"])
        for key in ("max_overshoot_m", "final_pos_err_m", "rms_pos_err_m", "control_effort"):
            assert r["metrics"][key] == pytest.approx(again[key], rel=1e-12), key
        assert r["metrics"]["settle_time_s"] == again["settle_time_s"]


def test_never_overwrites(compare_dir, capsys):
    assert main(["compare", *ARGS, "--out", str(compare_dir)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err


@pytest.mark.parametrize("args, needle", [
    (["--controllers", "empc,lqr"], "unknown controller 'lqr'"),
    (["--scenarios", "moon"], "unknown scenario 'moon'"),
    (["--seeds", "0"], "--seeds must be an integer >= 1"),
    (["--option", "ps.bogus=1"], "unknown controller_options for ps: bogus"),
    (["--option", "cem.iterations=2"], "options given for cem"),
    (["--option", "noise_scale=2"], "expects CONTROLLER.KEY=VALUE"),
    (["--controllers", ","], "needs a comma-separated list"),
    (["--ensemble", "1"], "ensemble must be an integer >= 2"),
])
def test_bad_input_one_line_exit_2(args, needle, capsys, tmp_path):
    out = tmp_path / "never"
    assert main(["compare", "--controllers", "empc,ps", *args, "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_tracking_scenarios_get_the_tracking_columns():
    """A scenario with a reference is tabled by its tracking error, not a settle time or
    waypoints; climb and waypoints keep theirs."""
    from empc_mj.compare import quantity_keys, scenario_kind
    from empc_mj.scenarios import default_config
    kinds = {name: scenario_kind(default_config(name))
             for name in ("climb", "waypoints", "figure8")}
    assert kinds == {"climb": "single", "waypoints": "multi", "figure8": "track"}
    track = [q[0] for q in quantity_keys("track")]
    assert "tracking_rms_m" in track and "tracking_max_m" in track
    assert "settle_time_s" not in track and "waypoints_reached" not in track
    assert "tracking_rms_m" not in [q[0] for q in quantity_keys("single")]


def _cell(runs, ok, held, success, **means):
    row = {"runs": runs, "ok": ok, "held": held, "success": success}
    for key, *_ in QUANTITIES:
        m = means.get(key)
        row[key] = {"mean": m, "std": 0.0, "n": runs if m is not None else 0, "of": runs}
    return row


def test_ranks_by_success_then_the_scenarios_measure():
    """Hand-made cells: success first; then the settle time (a controller that never settles
    behind every one that does), the RMS error breaking a tie; waypoints reached, more first;
    equal keys share the better rank; cells without a success share theirs, however far they
    flew; the mean rank over the scenarios ranked, and first places only where successful."""
    from empc_mj.compare_rank import ranks, ranks_markdown
    results = {
        "scenarios": {"climb": {"kind": "single"}, "square": {"kind": "multi"}},
        "summary": {
            "climb": {
                "a": _cell(5, 5, 5, 5, settle_time_s=14.0, rms_pos_err_m=1e-4),
                "b": _cell(5, 5, 5, 5, settle_time_s=14.0, rms_pos_err_m=1e-5),
                "c": _cell(5, 5, 4, 4, settle_time_s=9.0, rms_pos_err_m=1e-6),
                "d": _cell(5, 5, 5, 5, settle_time_s=None, rms_pos_err_m=1e-7),
            },
            "square": {
                "a": _cell(5, 5, 5, 5, waypoints_reached=5.0, cross_track_rms_m=3e-3),
                "b": _cell(5, 5, 5, 5, waypoints_reached=10.0, cross_track_rms_m=9e-3),
                "c": _cell(5, 5, 5, 5, waypoints_reached=5.0, cross_track_rms_m=3e-3),
                "d": _cell(5, 0, 5, 0, waypoints_reached=10.0, cross_track_rms_m=1e-3),
            },
            "lost": {
                "a": _cell(5, 5, 0, 0, settle_time_s=None, rms_pos_err_m=650.0),
                "b": _cell(5, 5, 0, 0, settle_time_s=None, rms_pos_err_m=860.0),
            }}}
    results["scenarios"]["lost"] = {"kind": "single"}
    r = ranks(results)
    assert r["per_scenario"]["climb"] == {"b": 1, "a": 2, "d": 3, "c": 4}
    assert r["per_scenario"]["square"] == {"b": 1, "a": 2, "c": 2, "d": 4}
    assert r["per_scenario"]["lost"] == {"a": 1, "b": 1}
    assert r["mean"] == pytest.approx({"a": 5 / 3, "b": 1.0, "c": 3.0, "d": 3.5})
    assert r["firsts"] == {"a": 0, "b": 2, "c": 0, "d": 0}
    assert r["scenarios"] == {"a": 3, "b": 3, "c": 2, "d": 2}
    table = "\n".join(ranks_markdown(results))
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    assert [row.split("|")[1].strip() for row in rows[1:]] == ["b", "a", "c", "d"]
    assert "| b | 1.00 | 2/3 | 1 | 1 | 1 |" in table
    assert "| c | 3.00 | 0/2 | 4 | 2 | — |" in table


def test_compare_table_ranks_its_controllers(compare_dir):
    res = json.loads((compare_dir / "results.json").read_text())
    assert set(res["ranks"]["per_scenario"]["climb"]) == {"empc", "ps"}
    assert "## Ranks" in (compare_dir / "table.md").read_text()
    for row in res["summary"]["climb"].values():
        assert row["success"] <= min(row["ok"], row["held"])


def test_all_scenarios_is_every_registered_one_but_the_slow():
    from empc_mj.cli import scenario_list
    from empc_mj.scenarios import NOT_IN_ALL, SCENARIOS
    assert NOT_IN_ALL == ("hover-wind-80hz", "hexa-rotor-out-80hz")
    assert set(NOT_IN_ALL) <= set(SCENARIOS)
    assert scenario_list("all", "compare") == [n for n in SCENARIOS if n not in NOT_IN_ALL]
    assert scenario_list("hover-wind-80hz", "compare") == ["hover-wind-80hz"]
    assert scenario_list("climb, waypoints", "compare") == ["climb", "waypoints"]
