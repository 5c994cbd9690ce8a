"""Where one forecast's time goes: a JAX profiler trace of the compiled forecast, summarised.

    python scripts/profile_forecast.py [--ensemble 1024] [--dynamics lean|forward]
        [--forecast-dt 0.125] [--cycle [--update-method gram] [--estimate NAME ...
        [--analysis svd|gram|cholesky] [--filter-members N]]] [--top 25] [--out PREFIX]

With --cycle the whole EMPC cycle is traced (sampling, forecast, update, median, the host
round trip) instead of the forecast alone; with --estimate, the cycle with the ensemble filter
in it (``estimator="enkf"``, obs_noise 1e-3, estimating those parameters).
Prints the median wall time of the forecast, the number of device operations per call (XLA
thunks on the CPU, kernels and library calls on a GPU) and the most expensive ones with the
stage of MJX's pipeline they come from. With --out, writes PREFIX.txt (the summary) and
PREFIX.hlo (the optimised HLO the names refer to).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import statistics
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from empc_mj.controller import EMPC, EMPCParams
from empc_mj.estimation_settings import EstimationSettings, EstimatorParams
from empc_mj.forecast import ForecastSpec, make_forecast
from empc_mj.integrate import TABLEAUS
from empc_mj import runtime
from empc_mj.model import DEFAULT_MODEL, analyse
from empc_mj.runtime import jit, single_threaded_blas
from empc_mj.state import state_to_free_joint

CALL = "empc_mj_traced_call"   # the host span of one traced call, dispatch to result ready
HOST = ("Thunk", "$", "Pjit", "Common", "Slinky", "DevicePut", "Execute", "PjRt", "cu", "Stream",
        "Buffer", "Transfer", "Tpu", "Host", "Memcpy", "Py", CALL)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ensemble", "-E", type=int, default=1024)
    p.add_argument("--dynamics", choices=["lean", "forward"], default="lean")
    p.add_argument("--forecast-dt", type=float, default=0.125)
    p.add_argument("--integrator", choices=list(TABLEAUS), default="rk4")
    p.add_argument("--cycle", action="store_true", help="trace the whole EMPC cycle")
    p.add_argument("--update-method", choices=["svd", "gram"], default="svd")
    p.add_argument("--estimate", nargs="*", metavar="NAME",
                   help="with --cycle: the filter in the cycle, estimating these parameters")
    p.add_argument("--analysis", choices=["svd", "gram", "cholesky"], default=None,
                   help="the filter's analysis (default: --update-method's)")
    p.add_argument("--filter-members", type=int, default=None,
                   help="the filter's ensemble with --estimate (default: E)")
    p.add_argument("--transfers", choices=runtime.TRANSFER_KINDS, default="auto",
                   help="the cycle's result transfer (RuntimeOptions.host_transfers)")
    p.add_argument("--calls", type=int, default=5, help="calls traced")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--out", help="prefix for PREFIX.txt and PREFIX.hlo")
    a = p.parse_args(argv)
    runtime.use_cpu_cores()   # as the command line: the cores as CPU devices
    vehicle = analyse(DEFAULT_MODEL)
    spec = ForecastSpec(0.25, 4, a.forecast_dt, integrator=a.integrator, dynamics=a.dynamics)
    stages = TABLEAUS[a.integrator].stages
    fc = jit(make_forecast(vehicle, spec))
    qpos, qvel = state_to_free_joint(np.r_[0, 0, 1, 0.1, -0.1, 0.3, np.zeros(6)])
    U = jax.numpy.asarray(vehicle.trim + 0.01 * np.random.default_rng(1).standard_normal(
        (a.ensemble, vehicle.nu)), jax.numpy.result_type(float))
    run = lambda: fc(qpos, qvel, U).block_until_ready()   # noqa: E731
    if a.cycle:
        estimation = None if a.estimate is None else EstimationSettings(
            kind="enkf", obs_noise=(1e-3,) * 12,
            params=EstimatorParams(estimate=tuple(a.estimate)),
            analysis=a.analysis or a.update_method, ensemble=a.filter_members)
        ctl = EMPC(vehicle, spec, EMPCParams(ensemble=a.ensemble, update_method=a.update_method),
                   runtime.RuntimeOptions(host_transfers=a.transfers), estimation)
        key, goal = jax.random.key(0), np.r_[1.0, 1.0, 1.0, np.zeros(9)]
        state = ctl.step(ctl.init(), qpos, qvel, goal, key)[1]     # a later cycle's state
        run = lambda: jax.block_until_ready(ctl.step(state, qpos, qvel, goal, key))  # noqa: E731
    with single_threaded_blas():
        for _ in range(3):
            run()
        times = []
        for _ in range(20):
            t0 = time.perf_counter()
            run()
            times.append(time.perf_counter() - t0)
        trace_dir = tempfile.mkdtemp(prefix="empc-mj-trace-")
        jax.profiler.start_trace(trace_dir)
        for _ in range(a.calls):
            with jax.profiler.TraceAnnotation(CALL):
                run()
        jax.profiler.stop_trace()
    if a.cycle:
        fn, u, _ = ctl._cycle.prepare(state, qpos, qvel, goal, key)
        hlo = getattr(fn, "program", fn).lower(u).compile().as_text()
    else:
        hlo = fc.lower(qpos, qvel, U).compile().as_text()
    stage = {}
    for line in hlo.splitlines():
        m = re.match(r"\s*%?(\S+) = \S+ .*?op_name=\"([^\"]+)\"", line)
        if m:
            stage[m.group(1)] = m.group(2).split("closed_call/")[-1].split("/")[0]
    events = json.load(gzip.open(sorted(glob.glob(f"{trace_dir}/**/*.trace.json.gz",
                                                  recursive=True))[-1]))["traceEvents"]
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(HOST):
            total[e["name"]] += e["dur"] / a.calls
            count[e["name"]] += 1 / a.calls
    by_stage = collections.Counter()
    for name, us in total.items():
        by_stage[stage.get(name.split(":")[0], "other")] += us
    what = f"EMPC cycle (update {a.update_method})" if a.cycle else "forecast"
    if a.cycle and a.estimate is not None:
        what += (f" with the filter ({ctl.filter_members} members, {estimation.analysis} "
                 f"analysis, estimating {', '.join(a.estimate) or 'nothing'})")
    lines = [f"device: {jax.devices()[0].device_kind}; {what}; E = {a.ensemble}, "
             f"dynamics {a.dynamics}, "
             f"dt {spec.dt} s ({spec.steps} {spec.integrator} steps)",
             f"median wall time per call: {1e3 * statistics.median(times):.3f} ms",
             f"device operations per call: {sum(count.values()):.0f} "
             f"({sum(count.values()) / (stages * spec.steps):.0f} per evaluation "
             f"of the dynamics), busy {sum(total.values()) / 1e3:.3f} ms",
             "", "by stage [us per call]:"]
    lines += [f"  {us:10.0f}  {name}" for name, us in by_stage.most_common(10)]
    lines += ["", f"top {a.top} operations [us per call, calls per call]:"]
    lines += [f"  {us:10.0f}  x{count[name]:<5.0f} {name[:60]:60s} {stage.get(name, '')}"
              for name, us in total.most_common(a.top)]
    lines += ["", *timeline(events)]
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out + ".txt").write_text(text + "\n")
        if hlo:
            Path(a.out + ".hlo").write_text(hlo)
    return 0


def timeline(events) -> list[str]:
    """Who waits for whom in one call: the host's span against the device's kernels.

    Per traced call (medians): the call's wall span on the host; when the device's first
    operation starts after the call began; the device's span (first start to last end), its
    busy time (union of operation intervals) and so its idle time inside the span; and how long
    the host still takes after the last device operation ends. A device idle for much of its
    span is waiting for the host to launch work; a busy one is the chain of kernels itself.
    """
    names = {(e["pid"], e.get("tid")): e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") in ("process_name", "thread_name")}
    device = {e["pid"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"
              and e["args"]["name"].startswith("/device:")}
    ops = sorted((e["ts"], e["ts"] + e["dur"]) for e in events if e.get("ph") == "X"
                 and e["pid"] in device and "stream" in names.get((e["pid"], e.get("tid")),
                                                                  "").lower())
    calls = sorted((e["ts"], e["ts"] + e["dur"]) for e in events
                   if e.get("ph") == "X" and e["name"] == CALL)
    if not ops or not calls:
        return ["timeline: no device streams in the trace (CPU)"]
    rows = collections.defaultdict(list)
    for t0, t1 in calls:
        mine = [(s, e) for s, e in ops if t0 <= s < t1]
        if not mine:
            continue
        busy, end = 0.0, mine[0][0]
        for s, e in mine:                        # union of intervals, sorted by start
            busy += max(0.0, e - max(s, end))
            end = max(end, e)
        span = end - mine[0][0]
        for k, v in (("host span", t1 - t0), ("first device op after", mine[0][0] - t0),
                     ("device span", span), ("device busy", busy), ("device idle", span - busy),
                     ("host after last device op", t1 - end), ("device operations", len(mine))):
            rows[k].append(v)
    threads = sorted({names.get((e["pid"], e.get("tid")), "?") for e in events
                      if e.get("ph") == "X" and e["pid"] in device})
    out = [f"timeline, medians over {len(rows['host span'])} traced calls [us]"
           f" (device threads: {', '.join(threads)[:200]}):"]
    out += [f"  {statistics.median(v):10.1f}  {k}" for k, v in rows.items()]
    return out


if __name__ == "__main__":
    raise SystemExit(main())
