"""``empc-mj sweep`` (and ``compare --engine ray``) on a local Ray of 2 CPUs, started once here.

The grid: climb, EMPC, E = 16, 1.5 s flown (6 cycles), plant mass x1.0 and x1.2, and a rotor
failure that is either none or of rotor 9, which the quadrotor lacks. That value passes the
configuration's checks (it needs the model to be found wrong) and raises when the run builds its
world: a task made to fail, through the path any run takes. Its rows are reported failed while
the others finish.

Each row's metrics equal those of the same ``empc-mj run`` flown alone, in a process with a
task's CPU devices, bit for bit, except the wall-clock measurements (wall_time_s,
real_time_factor, compile_time_s, solve_time_ms_*), which no two runs share.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytest.importorskip("ray")

from empc_mj.cli import main  # noqa: E402
from empc_mj.ray_engine import RayEngine, devices_per_task  # noqa: E402

WALL_CLOCK = ("wall_time_s", "real_time_factor", "compile_time_s", "solve_time_ms_median",
              "solve_time_ms_p99")
BAD_ROTOR = '{"rotor":9,"time":1,"efficiency":0}'
SWEEP = ["sweep", "--scenarios", "climb", "--controllers", "empc", "--seeds", "1",
         "--duration", "1.5", "-E", "16", "--grid", "plant_scale.mass=1.0,1.2",
         "--grid", f"rotor_failure=null,{BAD_ROTOR}", "-q"]


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    """The grid's flown rows as ``empc-mj run`` alone, {mass: run folder}: each in a process of
    its own with the CPU devices a Ray task of this sweep gets (``devices_per_task``). Flown
    first, one after the other: the first compiles the cycle into the session's compilation
    cache, where the second and then the Ray workers find it (they trace it, and load rather
    than compile it; two workers compiling it side by side on two cores took ~45 s each)."""
    base, folders = tmp_path_factory.mktemp("alone"), {}
    env = {**os.environ, "EMPC_MJ_CPU_DEVICES": str(devices_per_task(2, None))}
    for mass in (1.0, 1.2):
        folders[mass] = base / f"alone-{mass}"
        proc = subprocess.run([sys.executable, "-m", "empc_mj.cli", "run", "climb", "--duration",
                               "1.5", "-E", "16", "--no-record", "--no-figures", "-q", "--set",
                               f"plant_scale={json.dumps({'mass': mass})}",
                               "--out", str(folders[mass])], env=env, capture_output=True,
                              text=True)
        assert proc.returncode == 0, proc.stderr
    return folders


@pytest.fixture(scope="module")
def engine(alone):
    """One local Ray for the module; the commands below find it started and leave it up."""
    with RayEngine(workers=2) as started:
        yield started


@pytest.fixture(scope="module")
def sweep_dir(engine, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "campaign"
    assert main([*SWEEP, "--out", str(out)]) == 0
    return out


def _rows(out):
    return json.loads((out / "results.json").read_text())["rows"]


def _deterministic(metrics):
    return {k: v for k, v in metrics.items() if k not in WALL_CLOCK}


def test_results_and_summaries(sweep_dir):
    doc = json.loads((sweep_dir / "results.json").read_text())
    assert doc["engine"]["name"] == "ray" and doc["engine"]["workers"] == 2
    assert doc["engine"]["address"] == "local" and doc["engine"]["version"]
    rows = doc["rows"]
    assert len(rows) == 4
    assert [(r["plant_scale.mass"], r["rotor_failure"] is None) for r in rows] == [
        (1.0, True), (1.0, False), (1.2, True), (1.2, False)]
    for r in rows:
        assert r["scenario"] == "climb" and r["controller"] == "empc" and r["seed"] == 0
        assert r["model"].endswith("quadrotor.xml")
    for name in ("table.md", "plant_scale.mass.png"):
        assert (sweep_dir / name).is_file(), name


def test_failed_task_is_reported_and_the_others_finish(sweep_dir):
    rows = _rows(sweep_dir)
    failed = [r for r in rows if r["rotor_failure"] is not None]
    assert all(r["status"] == "failed" and r["metrics"] is None for r in failed)
    assert all("rotor_failure.rotor 9 is out of range" in r["error"] for r in failed)
    assert all("\n" not in r["error"] for r in failed)
    flown = [r for r in rows if r["rotor_failure"] is None]
    assert all(r["status"] == "ok" and r["metrics"]["cycles"] == 6 for r in flown)
    table = (sweep_dir / "table.md").read_text()
    assert "## Failed runs" in table and table.count("rotor_failure.rotor 9") == 2


def test_rows_equal_the_same_run_alone(sweep_dir, alone):
    for row in _rows(sweep_dir):
        if row["status"] != "ok":
            continue
        folder = alone[row["plant_scale.mass"]]
        run_dir = sweep_dir / row["run_dir"]
        config = json.loads((run_dir / "config.json").read_text())
        expected = json.loads((folder / "config.json").read_text())
        config.pop("_provenance"), expected.pop("_provenance")
        assert config == expected
        metrics = json.loads((folder / "metrics.json").read_text())
        assert _deterministic(row["metrics"]) == _deterministic(metrics)


def test_resume_reruns_nothing_complete(sweep_dir, capsys):
    done = {r["run_dir"]: (sweep_dir / r["run_dir"] / "metrics.json").stat().st_mtime_ns
            for r in _rows(sweep_dir) if r["status"] == "ok"}
    assert main([*SWEEP, "--out", str(sweep_dir)]) == 2      # not without --resume
    assert "--resume" in capsys.readouterr().err
    assert main([*SWEEP, "--out", str(sweep_dir), "--resume"]) == 0
    rows = _rows(sweep_dir)
    for r in rows:
        if r["run_dir"] in done:
            assert r.get("resumed") is True
            assert (sweep_dir / r["run_dir"] / "metrics.json").stat().st_mtime_ns \
                == done[r["run_dir"]]
        else:                                   # the failed ones are tried again, and fail
            assert r["status"] == "failed"
    assert len(rows) == 4


def test_resume_refuses_runs_of_another_configuration(sweep_dir, capsys):
    longer = [("2" if a == "1.5" else a) for a in SWEEP]        # --duration 2: same row names
    assert main([*longer, "--out", str(sweep_dir), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "holds a run of another configuration" in err and err.count("\n") == 1


@pytest.mark.parametrize("grid, message", [
    ("nosuchkey=1,2", "unknown configuration key 'nosuchkey'"),
    ("plant_scale.nosuch=1.0", "plant_scale has unknown keys ['nosuch']"),
    ("plant_scale.mass=1.0,-1", "plant_scale.mass must be positive"),
    ("ensemble=16,1", "ensemble must be an integer >= 2"),
    ("wind.mean=[0,0,0],[1,2]", "wind.mean must be a list of 3 numbers"),
    ("duration=1,,2", "an empty value"),
    ("seed=1,2", "its own option"),
    ("plant_scale.mass", "expects KEY=V1,V2"),
])
def test_bad_grid_is_one_line_and_exit_2(grid, message, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["sweep", "--scenarios", "climb", "--grid", grid, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()                         # checked before any folder or Ray


def test_without_ray_one_line_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)       # `import ray` now fails
    assert main(["sweep", "--scenarios", "climb", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "pip install 'empc-mj[sweep]'" in err and err.count("\n") == 1


def test_compare_on_ray_equals_compare_serial(engine, tmp_path):
    args = ["compare", "--scenarios", "climb", "--controllers", "empc", "--seeds", "1",
            "--duration", "1.5", "-E", "16", "-q"]
    assert main([*args, "--out", str(tmp_path / "serial")]) == 0
    assert main([*args, "--engine", "ray", "--out", str(tmp_path / "ray")]) == 0
    serial, on_ray = (json.loads((tmp_path / name / "results.json").read_text())["runs"]
                      for name in ("serial", "ray"))
    wall = (*WALL_CLOCK, "cycle_time_ms")
    assert [{k: v for k, v in r["metrics"].items() if k not in wall} for r in serial] == \
        [{k: v for k, v in r["metrics"].items() if k not in wall} for r in on_ray]


def test_grid_values_split_outside_json_nesting():
    from empc_mj.grid import parse_grid_items, set_dotted, split_top_level
    assert split_top_level('[0,0,0],[3,0,0]') == ["[0,0,0]", "[3,0,0]"]
    assert split_top_level('"a,b",{"k":[1,2]},3') == ['"a,b"', '{"k":[1,2]}', "3"]
    assert parse_grid_items(["estimator=none,enkf", "plant_scale.mass=1,1.1"]) == {
        "estimator": ["none", "enkf"], "plant_scale.mass": [1, 1.1]}
    base = {"plant_scale": {"thrust": 0.9}}
    set_dotted(base_copy := dict(base), "plant_scale.mass", 1.2)
    assert base_copy["plant_scale"] == {"thrust": 0.9, "mass": 1.2}
    assert base["plant_scale"] == {"thrust": 0.9}               # the shared object untouched
