"""Nothing lost: termination signals, a hard kill, memory that cannot fit, the recording's cost,
and two runs started in the same second.

The signal tests fly a real ``empc-mj run`` in a subprocess and stop it once its first rows are
in the run folder; the others run in-process. All fly Experiment 1's E = 16 cycle, which the
other tests compile too (a subprocess loads it from the session's compilation cache).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from empc_mj import runio, stopping
from empc_mj.cli import main
from empc_mj.errors import UserError
from empc_mj.memory import out_of_memory_as_user_error
from empc_mj.rowstream import RowStream, load_run, read_parts

SHORT = ["--ensemble", "16", "-q"]


def start_run(out: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "empc_mj.cli", "run", "climb", *SHORT,
                             "--duration", "1000", "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_when_streaming(runs: dict, n: int = 3, timeout: float = 180.0) -> None:
    """Send each run {name: (folder, process, signal)} its signal once it has streamed ``n``
    parts of rows (it is flying), or fail."""
    deadline, waiting = time.monotonic() + timeout, dict(runs)
    while waiting:
        for name, (out, proc, signum) in list(waiting.items()):
            assert proc.poll() is None, proc.communicate()
            if (out / "rows" / f"part-{n:05d}.npz").is_file():
                proc.send_signal(signum)
                del waiting[name]
        assert time.monotonic() < deadline, f"no rows streamed from {sorted(waiting)}"
        time.sleep(0.05)


def rrd_verify(path: Path, *flags) -> subprocess.CompletedProcess:
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    return subprocess.run([rerun, "rrd", "verify", *flags, str(path)], capture_output=True,
                          text=True)


@pytest.fixture(scope="module")
def stopped_runs(tmp_path_factory):
    """Two runs flown side by side (their start-up and compile overlap): one sent SIGTERM, one
    SIGKILL, each once it has streamed a few parts of rows. {name: (folder, returncode, err)}."""
    base = tmp_path_factory.mktemp("stopped")
    runs = {"terminated": (signal.SIGTERM, ()), "killed": (signal.SIGKILL, ("--record-every", "4"))}
    procs = {name: (base / name, start_run(base / name, *extra), signum)
             for name, (signum, extra) in runs.items()}
    try:
        stop_when_streaming(procs)
        errs = {name: proc.communicate(timeout=120)[1] for name, (_, proc, _) in procs.items()}
        results = {name: (out, proc.returncode, errs[name])
                   for name, (out, proc, _) in procs.items()}
    finally:
        for _, proc, _ in procs.values():
            if proc.poll() is None:
                proc.kill()
    return results


# --- termination signals ------------------------------------------------------------------------

def test_sigterm_writes_every_output_and_exits_143(stopped_runs):
    out, code, err = stopped_runs["terminated"]
    assert code == 128 + signal.SIGTERM, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("empc-mj: interrupted by SIGTERM at t = ") and str(out) in last, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "interrupted" and "SIGTERM" in m["stopped"]
    with np.load(out / "trajectory.npz") as f:
        K = len(f["t"])
        assert 0 < K < 4000 and m["cycles"] == K     # stopped in flight: 1000 s are 4000 cycles
        np.testing.assert_allclose(f["t"], 0.25 * np.arange(K))
        assert all(len(f[k]) == K for k in f.files)
    assert len(list((out / "figures").glob("*.png"))) == 4
    assert not (out / "rows").exists()               # trajectory.npz took the parts' place
    assert rrd_verify(out / "recording.rrd").returncode == 0   # closed, footer included


def test_sighup_and_sigint_stop_an_in_process_run_and_handlers_come_back(tmp_path, capsys):
    """The CLI in this process: a signal sent once rows stream gives an interrupted run with
    all of its outputs and 128 + the signal's number; the previous handlers come back."""
    before = {s: signal.getsignal(s) for s in stopping.SIGNALS}
    for signum in (signal.SIGHUP, signal.SIGINT):
        out = tmp_path / signal.Signals(signum).name

        def send(out=out, signum=signum):
            deadline = time.monotonic() + 60
            while not (out / "rows" / "part-00001.npz").is_file() \
                    and time.monotonic() < deadline:
                time.sleep(0.01)
            os.kill(os.getpid(), signum)
        sender = threading.Thread(target=send)
        sender.start()
        code = main(["run", "climb", *SHORT, "--duration", "1000", "--no-record",
                     "--no-figures", "--out", str(out)])
        sender.join()
        assert code == 128 + signum
        err = capsys.readouterr().err
        assert f"interrupted by {signal.Signals(signum).name} at t = " in err
        assert json.loads((out / "metrics.json").read_text())["status"] == "interrupted"
        assert (out / "trajectory.npz").is_file()
        assert {s: signal.getsignal(s) for s in stopping.SIGNALS} == before


def test_a_signal_while_outputs_are_written_is_held_not_raised():
    with stopping.stop_on_signals():
        os.kill(os.getpid(), signal.SIGTERM)           # not interruptible here: held
        assert stopping.held_signal() == signal.SIGTERM
        os.kill(os.getpid(), signal.SIGTERM)
        with pytest.raises(stopping.Stopped):          # held, then raised where a stop may land
            with stopping.interruptible():
                pass
        with pytest.raises(stopping.Stopped) as stopped:
            with stopping.interruptible():
                os.kill(os.getpid(), signal.SIGHUP)
                time.sleep(1.0)
        assert stopped.value.signum == signal.SIGHUP
        assert stopping.held_signal() is None


# --- a hard kill ------------------------------------------------------------------------------

@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_sigkill_leaves_rows_the_figures_and_a_readable_recording(stopped_runs, monkeypatch):
    out, code, _ = stopped_runs["killed"]
    assert code == -signal.SIGKILL
    assert not (out / "trajectory.npz").exists() and not (out / "metrics.json").exists()
    json.loads((out / "config.json").read_text())      # whole: written atomically
    rows = read_parts(out)
    K = len(rows.t)
    assert K > 0 and rows.state.shape == (K, 12) and rows.ctrl.shape == (K, 4)
    np.testing.assert_allclose(rows.t, 0.25 * np.arange(K))    # no cycle lost between parts
    assert np.all(np.isfinite(rows.weakest_singular))
    traj, note = load_run(out)
    assert note.startswith("unfinished") and len(traj.t) == K

    from matplotlib.figure import Figure
    titles, suptitle = [], Figure.suptitle

    def recorded_suptitle(self, text, **kw):
        titles.append(text)
        return suptitle(self, text, **kw)
    monkeypatch.setattr(Figure, "suptitle", recorded_suptitle)
    assert main(["figures", str(out)]) == 0
    assert len(titles) == 4 and all("[unfinished" in t for t in titles), titles
    # The file has no footer (the process never closed it) but every chunk in it is whole.
    assert rrd_verify(out / "recording.rrd", "--check-footers", "false").returncode == 0
    from rerun.chunk import RrdReader
    quad = [c for c in RrdReader(out / "recording.rrd").stream().to_chunks()
            if c.entity_path == "/world/quad" and not c.is_static]
    assert quad, "no flown cycle reached the recording"


def test_rows_stream_in_parts_a_clock_second_apart(tmp_path):
    """``RowStream`` on a fake clock: a part when a second has passed since the last, none
    before; the parts read back in order as one trajectory, and are removed at the end."""
    from types import SimpleNamespace as NS

    from empc_mj.model import analyse
    vehicle = analyse()
    now = [0.0]
    stream = RowStream(tmp_path, vehicle, clock=lambda: now[0])
    info = NS(posterior_std=np.full(4, 0.01), prior_sigma=0.01, spread_gram=4.0 * np.eye(12))
    parts = []
    for k in range(10):
        now[0] = 0.3 * k
        stream.add(k, 0.25 * k, np.full(12, k), np.full(4, 4.9), np.zeros(12), info,
                   NS(index=k // 5), NS(measured=np.full(12, k), air_velocity=np.zeros(3)))
        parts.append(stream.parts)
    assert parts == [0, 0, 0, 0, 1, 1, 1, 1, 2, 2]     # at 1.2 s and 2.4 s of the clock
    stream.close()                                    # the last row
    assert stream.parts == 3
    with np.load(tmp_path / "rows" / "part-00002.npz") as part:
        np.testing.assert_array_equal(part["t"], 0.25 * np.arange(5, 9))
    rows = read_parts(tmp_path)
    np.testing.assert_array_equal(rows.t, 0.25 * np.arange(10))
    np.testing.assert_array_equal(rows.state[:, 0], np.arange(10))
    np.testing.assert_array_equal(rows.waypoint_index, np.arange(10) // 5)
    np.testing.assert_allclose(rows.weakest_singular, 2.0)
    stream.remove()
    assert read_parts(tmp_path) is None


def test_config_and_metrics_are_replaced_whole_or_not_at_all(tmp_path, monkeypatch):
    path = tmp_path / "metrics.json"
    runio.write_json(path, {"status": "ok"})

    def disk_full(_fd):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError):
        runio.write_json(path, {"status": "interrupted", "rows": list(range(1000))})
    assert json.loads(path.read_text()) == {"status": "ok"}    # the old file, whole
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]   # no temporary left


def test_a_normal_end_writes_trajectory_and_removes_the_parts(tmp_path):
    out = tmp_path / "short"
    assert main(["run", "climb", *SHORT, "--duration", "2", "--no-record", "--no-figures",
                 "--out", str(out)]) == 0
    assert (out / "trajectory.npz").is_file() and not (out / "rows").exists()
    assert load_run(out)[1] == ""


# --- memory -------------------------------------------------------------------------------------

def test_an_ensemble_that_cannot_fit_gets_one_line_quickly(tmp_path, capsys):
    start = time.monotonic()
    assert main(["run", "climb", "--ensemble", "200000000", "--no-record", "--no-figures",
                 "-q", "--out", str(tmp_path / "huge")]) == 2
    assert time.monotonic() - start < 20
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "E = 200000000" in err[0] and "GiB" in err[0], err


def test_xla_out_of_memory_becomes_one_line():
    import jax.numpy as jnp
    from empc_mj.scenarios import default_config
    cfg = default_config("climb")
    with pytest.raises(UserError, match=r"E = 100 does not fit in memory .*RESOURCE_EXHAUSTED"):
        with out_of_memory_as_user_error(cfg):
            jnp.zeros(2 ** 42, jnp.float32).block_until_ready()    # 16 TiB
    with pytest.raises(RuntimeError, match="not about memory"):
        with out_of_memory_as_user_error(cfg):
            raise RuntimeError("not about memory")


# --- two runs in the same second ----------------------------------------------------------------

def test_runs_started_in_the_same_second_get_distinct_folders(tmp_path, monkeypatch):
    """The folder is claimed by mkdir itself: a check that saw no folder (another process
    creating it a moment later, here every check) never hands out the same one twice."""
    from empc_mj.scenarios import default_config
    monkeypatch.setattr(runio, "RUNS_DIR", tmp_path / "runs")
    monkeypatch.setattr(time, "strftime", lambda _fmt, *a: "20260101-120000")
    monkeypatch.setattr(Path, "exists", lambda self: False)
    cfg = default_config("climb")
    folders = [runio.new_run_dir(cfg, None) for _ in range(3)]
    assert [f.name for f in folders] == ["climb-20260101-120000", "climb-20260101-120000-2",
                                         "climb-20260101-120000-3"]
    assert all(f.is_dir() for f in folders)


# --- the recording's cost -----------------------------------------------------------------------

def test_the_recorder_sends_columns_a_second_apart_not_a_log_call_per_value(tmp_path):
    """Per-cycle values are buffered: no log call per value and cycle (what cost Experiment 1
    half its real-time factor), one ``send_columns`` per entity once a second has passed."""
    from empc_mj.controller import CycleInfo
    from empc_mj.goals import GoalSchedule
    from empc_mj.model import analyse
    from empc_mj.record import Recorder
    from empc_mj.scenarios import default_config
    cfg = default_config("climb").replace(record_every=2)
    vehicle = analyse(cfg.model)
    schedule = GoalSchedule(cfg.waypoints, cfg.switch_mae)
    now, calls = [0.0], {"log": 0, "send_columns": 0}
    rec = Recorder(tmp_path / "r.rrd", vehicle, cfg, clock=lambda: now[0])
    for name in calls:
        def counted(*a, _call=getattr(rec.stream, name), _name=name, **kw):
            calls[_name] += 1
            return _call(*a, **kw)
        setattr(rec.stream, name, counted)
    info = CycleInfo(posterior_std=np.full(4, 0.01), prior_sigma=np.array(0.01),
                     forecast_pos=np.zeros((5, 3)), forecast_mean=np.zeros(12),
                     spread_gram=9.0 * np.eye(12), directions=4)
    for k in range(6):
        now[0] = 0.15 * k
        rec.on_cycle(k, 0.25 * k, np.zeros(12), vehicle.trim.copy(), schedule.goal, info,
                     schedule)
    assert calls == {"log": 0, "send_columns": 0}
    now[0] = 1.0
    rec.on_cycle(6, 1.5, np.zeros(12), vehicle.trim.copy(), schedule.goal, info, schedule)
    # quad, track, goal, forecast; per actuator command, trim, spread; prior sigma,
    # weakest singular value, dropped members; per state variable value and goal; the error
    entities = 4 + 3 * vehicle.nu + 3 + 2 * 12 + 1
    assert calls == {"log": 0, "send_columns": entities}
    rec.close()
