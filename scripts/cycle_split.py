"""Where one EMPC cycle's call goes on this machine, untraced: the host's work around the compiled
cycle, the input's transfer, the compiled cycle itself and the device's share of it.

    python scripts/cycle_split.py [--ensemble 1024] [--integrator rk6] [--forecast-dt 1.0]
        [--update-method gram] [--repeats 400] [--transfers auto] [--hlo FILE]
        [--estimate wrench ...] [--analysis svd|gram|cholesky] [--filter-members N]

Times, in turn within each repeat (medians, microseconds):

* ``step``: the closed loop's call (``EMPC.step``), as ``bench``'s cycle column;
* ``step, chained``: ``step`` as the closed loop calls it, each cycle's state fed to the next
  and its result held until the next (its buffers' addresses then differ from the last call's);
* ``compiled, host vector in``: the compiled cycle on the call's NumPy input vector, its result
  read on the host (``step`` without the packing and unpacking in Python), and again with the
  last result held until the next call;
* ``compiled, vector already in ... memory``: the same with the input already where the program
  reads it (on a GPU the pinned host memory it copies in from, ``cycle_call.PinnedSlot``; on the
  CPU the device): no writing or transfer of the input on the host;
* ``compiled, N calls in flight``: N calls on that input already in place issued before the last
  is waited for, per call: the device's time for one cycle where it exceeds the host's dispatch
  (on a GPU, what the kernels cost with the host out of the way). Not where the cycle spans
  several CPU devices: there tens of such calls in flight deadlock XLA's CPU runtime in the
  members' all-gather (seen with 50 at E = 100 on two cores; the closed loop has one in flight);
* ``floor``: a program with the cycle's signature (the same input; outputs of the same sizes
  and memory kinds) and no work: what the call costs the runtime whatever the cycle does;
* ``prepare`` and ``finish``: the Python around the call (packing the input vector; unpacking
  the result), alone, and ``finish`` timed right after a call (caches as the closed loop leaves
  them), beside the diagnostic's 12 x 12 eigenvalue solve, which is off the command path (solved
  when ``info.weakest_singular`` is read), right after a call.

Rows ``step, RESULT_WAIT ..., PINNED_READ ...`` time the closed loop's call under the other
settings of ``cycle_call.read_host`` (how the host waits for the result and reads it), each checked
to give the same command.

``--hlo FILE`` writes the compiled cycle's optimised HLO (its fusions are the device's kernels).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from empc_mj import runtime
from empc_mj.bench import machine
from empc_mj.controller import EMPC, EMPCParams
from empc_mj.estimation_settings import EstimationSettings, EstimatorParams
from empc_mj.forecast import ForecastSpec
from empc_mj.integrate import TABLEAUS
from empc_mj.model import DEFAULT_MODEL, analyse
from empc_mj.state import state_to_free_joint
from empc_mj.update import weakest_singular

IN_FLIGHT = 50


def floor_program(fn, compiled, u):
    """A program with ``fn``'s input and outputs (sizes, dtypes, memory kinds; ``compiled`` is
    ``fn`` compiled for ``u``) and no work."""
    outs = jax.eval_shape(fn, u)
    shardings = compiled.output_shardings

    def nothing(v):
        x = jax.device_put(v, device)[0].astype(jnp.float32)
        return tuple(jnp.zeros(o.shape, o.dtype) + x.astype(o.dtype) for o in outs)
    (into,), _ = compiled.input_shardings
    device = into.with_memory_kind("device")
    return jax.jit(nothing, in_shardings=into, out_shardings=tuple(shardings))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ensemble", "-E", type=int, default=1024)
    p.add_argument("--integrator", choices=list(TABLEAUS), default="rk6")
    p.add_argument("--forecast-dt", type=float, default=1.0)
    p.add_argument("--update-method", choices=["svd", "gram"], default="gram")
    p.add_argument("--repeats", type=int, default=400)
    p.add_argument("--transfers", choices=runtime.TRANSFER_KINDS, default="auto",
                   help="the call's input and result through pinned host memory (auto: on a GPU)")
    p.add_argument("--hlo", metavar="FILE", help="write the compiled cycle's optimised HLO here")
    p.add_argument("--analysis", choices=["svd", "gram", "cholesky"], default=None,
                   help="the filter's analysis (default: --update-method's)")
    p.add_argument("--estimate", nargs="*", metavar="NAME",
                   help="with the ensemble filter in the cycle (estimator enkf, E members, "
                        "obs_noise 1e-3, its analysis by --update-method), estimating these "
                        "parameters (e.g. wrench)")
    p.add_argument("--filter-members", type=int, default=None, metavar="N",
                   help="the filter's ensemble with --estimate (default: E)")
    a = p.parse_args(argv)
    runtime.use_cpu_cores()   # as the command line: the cores as CPU devices
    runtime.enable_compilation_cache()   # the other read settings' cycles load the same program
    options = runtime.RuntimeOptions(host_transfers=a.transfers)
    vehicle = analyse(DEFAULT_MODEL)
    spec = ForecastSpec(0.25, 4, a.forecast_dt, integrator=a.integrator)
    params = EMPCParams(ensemble=a.ensemble, update_method=a.update_method)
    estimation = None
    if a.estimate is not None:
        estimation = EstimationSettings(kind="enkf", obs_noise=(1e-3,) * 12,
                                        params=EstimatorParams(estimate=tuple(a.estimate)),
                                        analysis=a.analysis or a.update_method,
                                        ensemble=a.filter_members)
    ctl = EMPC(vehicle, spec, params, options, estimation)
    key = jax.random.key(0)
    qpos, qvel = state_to_free_joint(np.r_[0, 0, 1, 0.1, -0.1, 0.3, np.zeros(6)])
    goal = np.r_[1.0, 1.0, 1.0, np.zeros(9)]
    # the state after one cycle: every later cycle's (a filter's first prior is drawn before)
    state = ctl.step(ctl.init(), qpos, qvel, goal, key)[1]
    fn, u, finish = ctl._cycle.prepare(state, qpos, qvel, goal, key)
    result = fn(u)
    jax.block_until_ready(result)
    # On a GPU the call feeds the program through a reused pinned array (cycle_call.PinnedSlot)
    program, slot = getattr(fn, "program", fn), getattr(fn, "slot", None)
    feed = slot.write if slot is not None else (lambda v: v)    # noqa: E731
    compiled = program.lower(u).compile()
    (into,), _ = compiled.input_shardings
    u_in = jax.device_put(u, into)          # the input already where the program reads it
    if a.hlo:
        with open(a.hlo, "w") as f:
            f.write(compiled.as_text())
    floor = floor_program(program, compiled, u)
    gram = finish(result)[2].spread_gram
    k = vehicle.perturbation.shape[1]

    def read(out, copy=np.asarray):       # the result read on the host, the positions ready
        to_host, forecast_pos = out
        return copy(to_host), forecast_pos.block_until_ready()

    def in_flight():
        jax.block_until_ready([program(u_in) for _ in range(IN_FLIGHT)])

    def after_a_call(part):               # the call, then ``part`` alone timed
        def run():
            read(fn(u))
            t0 = time.perf_counter()
            part()
            return time.perf_counter() - t0
        return run
    held = {"compiled": None, "step": (state, None)}

    def compiled_held():                  # the call, its last result alive till the next call
        out = fn(u)
        read(out)
        held["compiled"] = out

    def step_held():                      # the closed loop: state chained, the last info alive
        _, new_state, info = ctl.step(held["step"][0], qpos, qvel, goal, key)
        held["step"] = (new_state, jax.block_until_ready(info))
    flight = f"compiled, {IN_FLIGHT} calls in flight (per call)"
    rows = {
        "step (the closed loop's call)":
            lambda: jax.block_until_ready(ctl.step(state, qpos, qvel, goal, key)),
        "step, chained, the last result alive (as in the closed loop)": step_held,
        "compiled, host vector in, result read": lambda: read(fn(u)),
        "compiled, host vector in, result read, the last result alive": compiled_held,
        f"compiled, vector already in {into.memory_kind} memory, result read":
            lambda: read(program(u_in)),
        **({flight: in_flight} if runtime.member_mesh(a.ensemble) is None else {}),
        "floor: the cycle's signature, no work, result read": lambda: read(floor(feed(u))),
        "prepare (Python: the input vector)":
            lambda: ctl._cycle.prepare(state, qpos, qvel, goal, key),
        "finish (Python: unpack)": lambda: finish(result),
    }

    def step_with(other):                  # the closed loop's call under other read settings
        return jax.block_until_ready(other.step(state, qpos, qvel, goal, key))

    for wait, reader in itertools.product(runtime.RESULT_WAITS, runtime.PINNED_READS):
        if (wait, reader) != (options.result_wait, options.pinned_read) and (
                reader == "asarray" or compiled.output_shardings[0].memory_kind == "pinned_host"):
            other = EMPC(vehicle, spec, params, dataclasses.replace(
                options, result_wait=wait, pinned_read=reader), estimation)
            ctrl = step_with(other)[0]
            print(f"step with RESULT_WAIT {wait}, PINNED_READ {reader} gives the same command: "
                  f"{np.array_equal(ctrl, ctl.step(state, qpos, qvel, goal, key)[0])}")
            rows[f"step, RESULT_WAIT {wait}, PINNED_READ {reader}"] = \
                functools.partial(step_with, other)

    tails = {"finish, right after a call": after_a_call(lambda: finish(result)),
             "eigenvalue solve alone, right after a call":
                 after_a_call(lambda: weakest_singular(gram, k))}
    per_call = {flight: IN_FLIGHT}
    times = {name: [] for name in [*rows, *tails]}
    with runtime.single_threaded_blas():
        for _ in range(10):
            for fn_ in [*rows.values(), *tails.values()]:
                fn_()
        for _ in range(a.repeats):
            for name, fn_ in rows.items():
                t0 = time.perf_counter()
                fn_()
                times[name].append((time.perf_counter() - t0) / per_call.get(name, 1))
            for name, fn_ in tails.items():
                times[name].append(fn_())
    print(f"machine: {machine()}")
    print(f"E = {a.ensemble}, {a.integrator} at {spec.dt:g} s ({spec.steps} steps), "
          f"{a.update_method} update, {options.transfers()} input and result transfer, "
          f"{a.repeats} repeats")
    if estimation is not None:
        print(f"filter: {estimation.members(a.ensemble)} members, {estimation.analysis} "
              f"analysis, estimating {', '.join(a.estimate) or 'nothing'}")
    for name, t in times.items():
        print(f"{1e6 * statistics.median(t):9.1f} us  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
