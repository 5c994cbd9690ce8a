"""How long a controller takes to produce each command, and how often its solver converged: the
``solve_time_ms_*`` and ``solver_*`` entries of a run's metrics (the runner and ``compare``).

``Timed`` wraps any registered controller and times its ``step`` (the command path: for NMPC the
NLP solve, for EMPC and the sampling baselines their compiled cycle), keyed by the cycle index,
so that ``simulate``'s untimed first call (the compile, or NMPC's first solve, at index 0) is
replaced by the loop's own call at index 0. A controller with a solver of its own (NMPC) keeps a
``solve_log`` the same way, {index: {"success", "iterations", ...}}, whose convergence is
counted here. Nothing in the closed loop or the controllers' interface changes.
"""

from __future__ import annotations

import time

import numpy as np


class Timed:
    """``controller`` with its ``step`` timed (wall clock, ms); every other attribute is the
    controller's own."""

    def __init__(self, controller):
        self.controller = controller
        self.step_ms: dict[int, float] = {}

    def __getattr__(self, name):
        return getattr(self.controller, name)

    def init(self):
        self.step_ms = {}               # one run's cycles
        return self.controller.init()

    def step(self, state, qpos, qvel, goal, key, index: int = 0):
        start = time.perf_counter()
        out = self.controller.step(state, qpos, qvel, goal, key, index)
        self.step_ms[int(index)] = (time.perf_counter() - start) * 1e3
        return out

    def stats(self, cycles: int | None = None) -> dict:
        """The run's entries for metrics.json over its first ``cycles`` cycles (all by default:
        a run that stopped early has timed the cycles it flew)."""
        return solve_stats(self.step_ms, getattr(self.controller, "solve_log", None), cycles)


def solve_stats(step_ms: dict, solve_log: dict | None, cycles: int | None = None) -> dict:
    """``solve_time_ms_median`` and ``solve_time_ms_p99`` of the timed steps; with a
    ``solve_log``, ``solver_failures`` (solves that did not converge), ``solver_success_rate``
    and ``solver_iterations_median``. None where nothing was timed."""
    keep = (lambda k: True) if cycles is None else (lambda k: k < cycles)
    ms = np.asarray([t for k, t in step_ms.items() if keep(k)], float)
    out = {"solve_time_ms_median": float(np.median(ms)) if ms.size else None,
           "solve_time_ms_p99": float(np.percentile(ms, 99)) if ms.size else None}
    if solve_log is not None:
        log = [entry for k, entry in solve_log.items() if keep(k)]
        failures = sum(not entry["success"] for entry in log)
        out.update({"solver_failures": int(failures),
                    "solver_success_rate": 1.0 - failures / len(log) if log else None,
                    "solver_iterations_median": (float(np.median([e["iterations"] for e in log]))
                                                 if log else None)})
    return out
