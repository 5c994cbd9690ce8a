"""Where one EMPC cycle's call goes on this machine, untraced: the host's work around the compiled
cycle, the input's transfer, and the compiled cycle itself.

    python scripts/cycle_split.py [--ensemble 1024] [--integrator rk6] [--forecast-dt 1.0]
        [--update-method gram] [--repeats 400]

Times, in turn within each repeat (medians, microseconds):

* ``step``: the closed loop's call (``EMPC.step``), as ``bench``'s cycle column;
* ``compiled, host vector in``: the compiled cycle on the call's NumPy input vector, its result
  read on the host (``step`` without the packing and unpacking in Python);
* ``compiled, vector on device``: the same with the input already on the device (what a state
  source on the card, e.g. an estimator, would give: no host-to-device transfer of the input);
* ``prepare`` and ``finish``: the Python around the call (packing the input vector; unpacking
  the result and the diagnostic's 12 x 12 eigenvalue solve).

The compiled cycle's time minus the floor of a trivial call (``scripts/dispatch_floor.py``) is
its device work and its own dispatch.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

from empc_mj import runtime
from empc_mj.bench import machine
from empc_mj.controller import EMPC, EMPCParams
from empc_mj.forecast import ForecastSpec
from empc_mj.integrate import TABLEAUS
from empc_mj.model import DEFAULT_MODEL, analyse
from empc_mj.state import state_to_free_joint


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ensemble", "-E", type=int, default=1024)
    p.add_argument("--integrator", choices=list(TABLEAUS), default="rk6")
    p.add_argument("--forecast-dt", type=float, default=1.0)
    p.add_argument("--update-method", choices=["svd", "gram"], default="gram")
    p.add_argument("--repeats", type=int, default=400)
    a = p.parse_args(argv)
    runtime.use_cpu_cores()   # as the command line: the cores as CPU devices
    vehicle = analyse(DEFAULT_MODEL)
    spec = ForecastSpec(0.25, 4, a.forecast_dt, integrator=a.integrator)
    ctl = EMPC(vehicle, spec, EMPCParams(ensemble=a.ensemble, update_method=a.update_method))
    state, key = ctl.init(), jax.random.key(0)
    qpos, qvel = state_to_free_joint(np.r_[0, 0, 1, 0.1, -0.1, 0.3, np.zeros(6)])
    goal = np.r_[1.0, 1.0, 1.0, np.zeros(9)]
    fn, u, finish = ctl._cycle.prepare(state, qpos, qvel, goal, key)
    u_dev = jax.device_put(u)
    result = fn(u)
    jax.block_until_ready(result)

    def compiled(arg):                    # the result read on the host, every output ready
        to_host, forecast_pos = fn(arg)
        return np.asarray(to_host), forecast_pos.block_until_ready()
    rows = {
        "step (the closed loop's call)":
            lambda: jax.block_until_ready(ctl.step(state, qpos, qvel, goal, key)),
        "compiled, host vector in, result read": lambda: compiled(u),
        "compiled, vector on device, result read": lambda: compiled(u_dev),
        "prepare (Python: the input vector)":
            lambda: ctl._cycle.prepare(state, qpos, qvel, goal, key),
        "finish (Python: unpack, eigenvalues)": lambda: finish(result),
    }
    times = {name: [] for name in rows}
    with runtime.single_threaded_blas():
        for _ in range(20):
            for fn_ in rows.values():
                fn_()
        for _ in range(a.repeats):
            for name, fn_ in rows.items():
                t0 = time.perf_counter()
                fn_()
                times[name].append(time.perf_counter() - t0)
    print(f"machine: {machine()}")
    print(f"E = {a.ensemble}, {a.integrator} at {spec.dt:g} s ({spec.steps} steps), "
          f"{a.update_method} update, {runtime.host_transfers()} result transfer, "
          f"{a.repeats} repeats")
    for name, t in times.items():
        print(f"{1e6 * statistics.median(t):9.1f} us  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
