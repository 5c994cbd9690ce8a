"""The closed loop: plant state -> EMPC cycle -> command held for one period, repeated.

Side effects stay at the edges: ``simulate`` returns arrays; a per-cycle ``on_cycle`` callback
(the recorder, a progress bar) sees each cycle's results after they leave jit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import jax
import numpy as np

from .config import RunConfig
from .controllers import build_controller
from .goals import GoalSchedule
from .model import Vehicle, analyse
from .plant import Plant
from .update import weakest_singular


@dataclass
class Trajectory:
    """One row per control cycle (the contents of ``trajectory.npz``)."""

    t: np.ndarray          # (K,) s, start of the cycle
    state: np.ndarray      # (K, 12) plant state at t, the paper's order
    ctrl: np.ndarray       # (K, nu) command applied over [t, t + dT)
    ctrl_std: np.ndarray   # (K, nu) posterior ensemble spread per actuator
    goal: np.ndarray       # (K, 12) goal in force at t
    prior_sigma: np.ndarray        # (K,) spread the prior ensemble was drawn with
    weakest_singular: np.ndarray   # (K,) weakest whitened forecast singular value
    waypoint_index: np.ndarray     # (K,) index of the goal in force

    def save(self, path) -> None:
        np.savez(path, **self.__dict__)


@dataclass
class RunResult:
    config: RunConfig
    vehicle: Vehicle
    trajectory: Trajectory
    wall_time_s: float                       # the closed loop, compilation excluded
    compile_time_s: float = 0.0              # first call of the cycle (compile or cache load)
    status: str = "ok"                       # "ok", "diverged" or "interrupted"
    message: str = ""
    waypoints_reached: int = 0


def simulate(config: RunConfig, on_cycle: Callable | None = None,
             vehicle: Vehicle | None = None, controller=None) -> RunResult:
    """Fly ``config``; a run is fully determined by the config (seed included).

    ``on_cycle(k, t, state, ctrl, goal, info: CycleInfo, schedule)`` is called after each cycle.
    A non-finite state or command stops the run; the rows so far are returned with
    status "diverged".
    """
    vehicle = vehicle or analyse(config.model)
    plant = Plant(vehicle, config.control_period)
    plant.reset(np.asarray(config.initial_state))
    controller = controller or build_controller(config, vehicle)
    schedule = GoalSchedule(config.waypoints, config.switch_mae)
    cstate = controller.init()
    base_key = jax.random.key(config.seed)
    K, nu = config.cycles, vehicle.nu
    rows = {name: [] for name in Trajectory.__dataclass_fields__}
    grams = []   # each cycle's spread_gram: weakest_singular is solved from them after the loop
    status, message, t = "ok", "", 0.0
    # Compile (or load from the persistent cache) outside the timed loop: the cycle is pure, so
    # a call on the initial state changes nothing.
    start = time.perf_counter()
    controller.step(cstate, plant.qpos, plant.qvel, np.asarray(config.waypoints[0]), base_key)
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    try:
        for k in range(K):
            t = k * config.control_period
            x = plant.state()
            if not np.all(np.isfinite(x)):
                status, message = "diverged", f"plant state became non-finite at t = {t:.3f} s"
                break
            schedule.update(x)
            goal = schedule.goal.copy()
            ctrl, cstate, info = controller.step(cstate, plant.qpos, plant.qvel, goal,
                                                 base_key, k)     # fold_in(base_key, k) inside
            if not np.all(np.isfinite(ctrl)):
                status, message = "diverged", f"non-finite command at t = {t:.3f} s"
                break
            for name, value in (("t", t), ("state", x), ("ctrl", ctrl),
                                ("ctrl_std", info.posterior_std),
                                ("goal", goal), ("prior_sigma", float(info.prior_sigma)),
                                ("waypoint_index", schedule.index)):
                rows[name].append(value)
            grams.append(info.spread_gram)
            if on_cycle is not None:
                on_cycle(k, t, x, ctrl, goal, info, schedule)
            plant.step(ctrl)
    except KeyboardInterrupt:
        status, message = "interrupted", f"interrupted at t = {t:.3f} s"
    # The diagnostic off the command path: one batched solve. A controller that gives no Gram
    # matrix (a custom one passed in) gets NaN, not an error that would lose the run's rows.
    if grams and all(g is not None for g in grams):
        k = vehicle.perturbation.shape[1]
        rows["weakest_singular"] = list(weakest_singular(np.stack(grams), k))
    else:
        rows["weakest_singular"] = [np.nan] * len(grams)
    wall = time.perf_counter() - start
    empty = {"state": (0, 12), "ctrl": (0, nu), "ctrl_std": (0, nu), "goal": (0, 12)}
    traj = Trajectory(**{n: np.asarray(v, dtype=int if n == "waypoint_index" else float)
                         if v else np.zeros(empty.get(n, (0,)))
                         for n, v in rows.items()})
    return RunResult(config=config, vehicle=vehicle, trajectory=traj, wall_time_s=wall,
                     compile_time_s=compile_s, status=status, message=message,
                     waypoints_reached=schedule.reached)
