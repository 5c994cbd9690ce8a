"""The CLI: outputs of a run, reproducibility from seed and from config.json, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from empc_mj.cli import main

SHORT = ["--duration", "3", "--ensemble", "16", "-q"]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "climb-short"
    assert main(["run", "climb", *SHORT, "--out", str(out)]) == 0
    return out


def test_run_folder_contents(short_run):
    for name in ("config.json", "trajectory.npz", "metrics.json", "recording.rrd"):
        assert (short_run / name).is_file(), name
    assert list((short_run / "figures").glob("*.png"))
    with np.load(short_run / "trajectory.npz") as f:
        K = 12                                           # 3 s / 0.25 s
        assert f["t"].shape == (K,) and f["state"].shape == (K, 12)
        assert f["ctrl"].shape == (K, 4) and f["ctrl_std"].shape == (K, 4)
        assert f["goal"].shape == (K, 12)
        assert np.all(np.isfinite(f["state"])) and np.all(np.isfinite(f["ctrl"]))
        np.testing.assert_allclose(f["t"], 0.25 * np.arange(K))
    m = json.loads((short_run / "metrics.json").read_text())
    for key in ("settle_time_s", "final_pos_err_m", "final_yaw_err_rad", "final_mae",
                "max_overshoot_m", "max_tilt_rad", "cycles", "wall_time_s", "real_time_factor",
                "ensemble", "horizon_s", "control_period_s"):
        assert key in m, key
    assert m["cycles"] == 12 and m["ensemble"] == 16 and m["horizon_s"] == 1.0
    assert m["mujoco_warnings"] == 0 and not (short_run / "mujoco_warnings.txt").exists()
    cfg = json.loads((short_run / "config.json").read_text())
    assert cfg["scenario"] == "climb" and cfg["ensemble"] == 16 and cfg["seed"] == 0


def test_same_seed_same_trajectory(short_run, tmp_path):
    """The same command again, and config.json re-run in a fresh process (the installed entry
    point, nothing shared with this one but the persistent compilation cache), fly the same
    trajectory bit for bit; another seed does not."""
    again = tmp_path / "again"
    assert main(["run", "climb", *SHORT, "--out", str(again), "--no-record", "--no-figures"]) == 0
    from_config = tmp_path / "from-config"
    proc = subprocess.run([sys.executable, "-m", "empc_mj.cli", "run", "--config",
                           str(short_run / "config.json"), "--out", str(from_config), "-q",
                           "--no-record", "--no-figures"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    other_seed = tmp_path / "other-seed"
    assert main(["run", "climb", *SHORT, "--seed", "1", "--out", str(other_seed),
                 "--no-record", "--no-figures"]) == 0
    with np.load(short_run / "trajectory.npz") as a:
        for folder in (again, from_config):
            with np.load(folder / "trajectory.npz") as b:
                assert a.files == b.files
                for k in a.files:
                    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        with np.load(other_seed / "trajectory.npz") as c:
            assert not np.array_equal(a["ctrl"], c["ctrl"])


def test_mujoco_warnings_go_into_the_run_folder(short_run, tmp_path, monkeypatch):
    """A plant MuJoCo warns about (a position past its limit of 1e10 m: it resets the data)
    leaves its warning in the run folder and counts it in metrics.json; nothing is written to
    MUJOCO_LOG.TXT in the working directory. (E = 16 as ``short_run``: no new compile.)"""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "warned"
    assert main(["run", "climb", "--duration", "0.5", "--ensemble", "16", "-q", "--no-record",
                 "--no-figures", "--set", "initial_state=[0,0,1e11,0,0,0,0,0,0,0,0,0]",
                 "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["mujoco_warnings"] == 1
    assert "Nan, Inf or huge value in QPOS" in (out / "mujoco_warnings.txt").read_text()
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_empc_options_have_one_route():
    """EMPC's options are ``controller_options`` as every controller's; the config's top-level
    keys of the same names stay their defaults (existing configs run as before): the same
    params either way, hence the same compiled cycle (params are its cache key). A bad value
    is one line naming where it was set."""
    from empc_mj.controller import EMPCParams
    from empc_mj.controllers import controller_params
    from empc_mj.errors import UserError
    from empc_mj.scenarios import default_config
    cfg = default_config("climb")
    assert controller_params(cfg) == EMPCParams(ensemble=cfg.ensemble, rho=cfg.rho)
    top = controller_params(cfg.replace(selection="mean", update_method="gram"))
    opts = controller_params(cfg.replace(controller_options={"selection": "mean",
                                                             "update_method": "gram"}))
    assert top == opts and (opts.selection, opts.update_method) == ("mean", "gram")
    both = cfg.replace(selection="mean", controller_options={"selection": "median"})
    assert controller_params(both).selection == "median"           # the option wins
    with pytest.raises(UserError, match=r"configuration: selection must be one of median, mean"):
        controller_params(cfg.replace(selection="mode"))
    with pytest.raises(UserError, match=r"controller_options empc.update_method must be one of"):
        controller_params(cfg.replace(controller_options={"update_method": "qr"}))
    with pytest.raises(UserError, match="controller must be one of empc, mppi, ps, cem"):
        controller_params(cfg.replace(controller="lqr"))


def test_config_validation_imports_no_controller():
    """``RunConfig`` is plain data: loading and validating one (in a fresh process) imports no
    controller module, and not MJX (so that the command line can choose how MJX is imported,
    ``runtime.load_mjx``); the controller checks its own options when it is built."""
    code = ("import sys; from empc_mj.config import RunConfig; from empc_mj.scenarios import "
            "default_config; [RunConfig.from_dict(default_config(s).to_dict()) for s in "
            "('climb', 'figure8', 'hover-wind')]; "
            "print(' '.join(sorted(m for m in sys.modules "
            "if m.startswith(('empc_mj', 'mujoco')))))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    loaded = set(proc.stdout.split())
    assert "empc_mj.config" in loaded
    assert not loaded & {"empc_mj.controller", "empc_mj.controllers", "empc_mj.controller_base",
                         "empc_mj.cycle_call", "empc_mj.baselines", "empc_mj.forecast",
                         "mujoco.mjx"}, loaded


def test_mjx_without_warp_where_no_run_needs_it():
    """``load_mjx(with_warp=False)``, as ``run`` calls it for a forecast on MJX's JAX
    implementation, imports MJX without MuJoCo Warp (fresh process); a forecast on Warp is then
    one line saying why, and ``import warp`` itself still works. With the warp extra, a plain
    ``load_mjx(True)`` has Warp."""
    code = ("import sys; from empc_mj.runtime import load_mjx; print(load_mjx(with_warp=False), "
            "'warp' in sys.modules); from empc_mj.forecast import ForecastSpec, make_forecast; "
            "from empc_mj.model import DEFAULT_MODEL, analyse; from empc_mj.errors import "
            "UserError\ntry:\n make_forecast(analyse(DEFAULT_MODEL), ForecastSpec(0.25, 4, "
            "0.05, integrator='mjx', impl='warp'))\nexcept UserError as e: print(e)\n"
            "import importlib.util\nif importlib.util.find_spec('warp'): import warp")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    first, *rest = proc.stdout.splitlines()
    assert first == "False False"
    import importlib.util
    if importlib.util.find_spec("warp") is None:
        assert rest == ["forecast impl 'warp' needs warp-lang: pip install 'empc-mj[warp]'"]
        return
    assert len(rest) == 1 and "MJX was imported without MuJoCo Warp" in rest[0], rest
    with_warp = subprocess.run([sys.executable, "-c", "from empc_mj.runtime import load_mjx; "
                                "print(load_mjx(with_warp=True))"],
                               capture_output=True, text=True)
    assert with_warp.stdout.split() == ["True"], with_warp.stderr


def test_figures_command_redraws_a_run(short_run, tmp_path, capsys):
    for png in (short_run / "figures").glob("*.png"):
        png.unlink()
    assert main(["figures", str(short_run)]) == 0
    assert len(list((short_run / "figures").glob("*.png"))) == 4
    assert main(["figures", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_never_overwrites(short_run, capsys):
    assert main(["run", "climb", *SHORT, "--out", str(short_run)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert (short_run / "trajectory.npz").is_file()


@pytest.fixture(scope="module")
def bad_models(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "malformed.xml").write_text("<mujoco><worldbody><body></mujoco>")
    return d


def test_bench_prints_rows_beside_native_mujoco(capsys):
    """``empc-mj bench forecast --json`` on a one-step horizon, one E (each E is two more
    compiles): a row with positive times, ratios taken against native MuJoCo in the same run, and the forecast's horizon error
    against the plant (a 0.25 s RK4 step: well below 1e-4). ``--xla-defaults`` applies to the
    run only; the result transfer ("auto") is the plain one on the CPU; each row names how the
    result was waited for and read there (the CPU blocks; a pageable result is not pinned)."""
    from empc_mj import runtime
    assert main(["bench", "forecast", "-E", "4", "--horizon", "0.25", "--forecast-dt", "0.25",
                 "--repeats", "1", "--xla-defaults", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["ensemble"] for r in rows] == [4]
    for r in rows:
        assert r["steps"] == 1 and r["xla_defaults"] and r["dynamics"] == "lean"
        assert r["transfers"] == "pageable"
        assert (r["result_wait"], r["result_read"]) == ("block", "asarray")   # as on the CPU
        assert min(r["project_s"], r["forecast_s"], r["native_s"]) > 0
        assert r["ratio"] == pytest.approx(r["project_s"] / r["native_s"])
        assert r["forecast_ratio"] == pytest.approx(r["forecast_s"] / r["native_s"])
        assert 0 < r["horizon_pos_err_m"] <= r["horizon_state_err"] < 1e-4
    assert runtime.cpu_compiler_options()        # the tuned options stay the default
    import jax
    assert all(r["devices"] == len(jax.devices()) >= 2 for r in rows)   # the cores (conftest)


def test_bench_on_mujoco_warp_prints_json_only(capsys):
    """``--impl warp`` (the warp extra): stdout holds only the JSON rows; Warp's own start-up
    and per-module lines are silenced. In a fresh process, where Warp starts and loads its
    modules."""
    pytest.importorskip("warp", reason="the warp extra is not installed")
    proc = subprocess.run([sys.executable, "-m", "empc_mj.cli", "bench", "forecast", "-E", "2",
                           "--horizon", "0.25", "--forecast-dt", "0.25", "--integrator", "mjx",
                           "--impl", "warp", "--repeats", "1", "--json"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [(r["ensemble"], r["impl"], r["integrator"]) for r in rows] == [(2, "warp", "mjx")]
    assert rows[0]["horizon_pos_err_m"] < 1e-4
    from empc_mj.bench import print_table
    print_table(rows)                   # the table names the implementation; rk4's dynamics only
    header = capsys.readouterr().out.splitlines()[1]
    assert "mjx on MJX warp" in header and "dynamics" not in header, header


def test_single_threaded_blas_limits_and_restores():
    """Inside ``single_threaded_blas`` every BLAS library threadpoolctl sees runs on one thread;
    on leaving, the previous thread counts return."""
    from threadpoolctl import threadpool_info

    from empc_mj.runtime import single_threaded_blas
    blas = lambda: [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]  # noqa: E731
    before = blas()
    assert before, "no BLAS library found"
    with single_threaded_blas():
        assert set(blas()) == {1}
    assert blas() == before


@pytest.mark.parametrize("args, needle", [
    (["run", "hover-upside-down"], "unknown scenario"),
    (["run", "climb", "--ensemble", "1"], "ensemble must be an integer >= 2"),
    (["run", "climb", "--duration", "0"], "duration must be a positive number"),
    (["run", "climb", "--duration", "-5"], "duration must be a positive number"),
    (["run", "climb", "--duration", "1e7"], "at most 16777216"),
    (["run", "climb", "--set", "rho=[0.001,0.001,0,0.001,0.001,0.001,0.001,0.001,0.001,0.001,0.001,0.001]"],
     "rho must be 12 positive tolerances"),
    (["run", "climb", "--set", "rho=-1"], "rho has the wrong type"),
    (["run", "climb", "--set", "ensemble=2.5"], "ensemble has the wrong type"),
    (["run", "climb", "--model", "no/such/model.xml"], "model file not found"),
    (["run", "climb", "--model", "{bad}/malformed.xml"], "cannot load model"),
    (["run", "climb", "--ensemble", "ten"], "invalid int value"),
    (["run", "climb", "--set", "horizon=3"], "unknown keys"),
    (["run", "climb", "--set", 'forecast_impl="gpu"'], "forecast_impl must be jax or warp"),
    (["run", "climb", "--set", 'forecast_impl="warp"'], "needs forecast_integrator mjx"),
    (["run"], "give a scenario"),
    (["run", "--config", "no/such/config.json"], "cannot read configuration"),
    (["bench", "forecast", "--ensemble", "1"], "ensemble sizes must be >= 2"),
    (["bench", "forecast", "--forecast-dt", "0"], "forecast dt must be > 0"),
    (["bench", "forecast", "--unroll", "0", "--repeats", "0"], "repeats must be >= 1, got 0; unroll"),
    (["bench", "forecast", "--threads", "0"], "threads must be >= 1, got 0"),
    (["bench", "forecast", "--impl", "warp", "-E", "2"], "use integrator 'mjx'"),
    (["bench", "forecast", "--transfers", "zero-copy"], "invalid choice: 'zero-copy'"),
])
def test_bad_input_one_line_exit_2(args, needle, bad_models, capsys, tmp_path):
    args = [a.replace("{bad}", str(bad_models)) for a in args]
    assert main([*args, "--out", str(tmp_path / "out")] if args[0] == "run" and len(args) > 1
                else args) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err


@pytest.mark.parametrize("value", ["two", "0", "-1"])
def test_bad_cpu_device_count_is_one_line(value, monkeypatch, capsys):
    """$EMPC_MJ_CPU_DEVICES (how many CPU devices the cores become) must be a whole number."""
    monkeypatch.setenv("EMPC_MJ_CPU_DEVICES", value)
    assert main(["list"]) == 2
    err = capsys.readouterr().err
    assert "EMPC_MJ_CPU_DEVICES must be a whole number >= 1" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_cpu_devices_are_fixed_once_jax_runs():
    """After JAX's first computation the device count cannot change: ``use_cpu_cores`` keeps
    what the backend has (the suite's, set in conftest) and says so in its return value."""
    import jax

    from empc_mj import runtime
    have = len(jax.devices("cpu"))
    assert runtime.use_cpu_cores(have + 3) == have >= 2
    with pytest.raises(ValueError, match=">= 1"):
        runtime.use_cpu_cores(0)


def test_bad_input_from_the_shell(bad_models):
    """The installed entry point: exit status 2, one line on stderr, no traceback, nothing run."""
    proc = subprocess.run([sys.executable, "-m", "empc_mj.cli", "run", "climb", "--model",
                           str(bad_models / "malformed.xml")], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "malformed.xml" in lines[0] and "Traceback" not in proc.stderr
