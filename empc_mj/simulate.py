"""The closed loop: world -> measurement -> controller cycle -> command held for one period.

    true state --(sensor: noise, bias, latency)--> measured --> controller --> command --> world

The controller and the flight plan see only the measurement; the metrics are computed on the true
state. Side effects stay at the edges: ``simulate`` returns arrays; a per-cycle ``on_cycle``
callback (the recorder, a progress bar) sees each cycle's results after they leave jit.
"""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import jax
import numpy as np

from .config import RunConfig
from .controllers import build_controller
from .goals import Goals
from .model import Vehicle, analyse
from .references import reference_of
from .state import state_to_free_joint
from .stopping import interruptible
from .update import weakest_singular
from .world import World, build_world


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
    measured: np.ndarray   # (K, 12) the state the controller received at t
    wind: np.ndarray       # (K, 3) m/s, the air velocity at the vehicle at t (world frame)
    dropped_members: np.ndarray   # (K,) forecasts not finite at t, left out of the update
    # With an estimator (``estimator="enkf"``), else None and not saved:
    estimate: np.ndarray | None = None     # (K, 12) the posterior mean state at t
    params: np.ndarray | None = None       # (K, P) the parameters' posterior mean
    params_std: np.ndarray | None = None   # (K, P) their posterior spread
    nis: np.ndarray | None = None          # (K,) normalised innovation squared of y at t

    def arrays(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}

    def save(self, path) -> None:
        """Write ``path`` whole or not at all (a temporary file beside it, then a rename)."""
        from .runio import replace_atomically
        replace_atomically(path, lambda f: np.savez(f, **self.arrays()))


# A cycle's row as ``simulate`` keeps it (``cycle_row``): these columns, then the spread_gram.
ROW_NAMES = ("t", "state", "ctrl", "ctrl_std", "goal", "prior_sigma", "waypoint_index",
             "measured", "wind", "dropped_members", "estimate", "params", "params_std", "nis")
ESTIMATE_NAMES = ROW_NAMES[-4:]     # None in every row of a controller with no estimator
INTEGER_COLUMNS = ("waypoint_index", "dropped_members")


def cycle_row(t, state, ctrl, goal, info, schedule, sensed) -> tuple:
    """One cycle's row (``ROW_NAMES``, then the spread_gram), copied off the live arrays."""
    est = getattr(info, "estimate", None)   # a custom controller's info may lack it
    estimate = (None,) * 4 if est is None else (
        np.array(est.state, float), np.array(est.params, float),
        np.array(est.params_std, float), float(est.nis))
    return (t, np.array(state, float), np.array(ctrl, float),
            np.array(info.posterior_std, float), np.array(goal, float),
            float(info.prior_sigma), schedule.index, np.array(sensed.measured, float),
            np.array(sensed.air_velocity, float), int(getattr(info, "dropped_members", 0)),
            *estimate, info.spread_gram)


@dataclass
class RunResult:
    config: RunConfig
    vehicle: Vehicle
    trajectory: Trajectory
    wall_time_s: float                       # the closed loop, compilation excluded
    compile_time_s: float = 0.0              # first call of the cycle (compile or cache load)
    status: str = "ok"                       # "ok", "diverged" or "interrupted"
    message: str = ""
    stop_signal: int | None = None           # the signal an interrupted run stopped on
    waypoints_reached: int = 0
    events: list = field(default_factory=list)   # (t, text): what happened to the world


class Sensed(NamedTuple):
    """What the world adds to a cycle, for ``on_cycle``."""

    measured: np.ndarray        # (12,) the state the controller received
    air_velocity: np.ndarray    # (3,) m/s
    events: list                # (t, text) since the last cycle


def controller_coordinates(vehicle: Vehicle, measured: np.ndarray):
    """(qpos, qvel) of the controller's model with its free joint at the ``measured`` state."""
    qpos, qvel = vehicle.model.qpos0.copy(), np.zeros(vehicle.model.nv)
    free_qpos, free_qvel = state_to_free_joint(np.asarray(measured, dtype=float))
    qpos[vehicle.qpos_adr:vehicle.qpos_adr + 7] = free_qpos
    qvel[vehicle.qvel_adr:vehicle.qvel_adr + 6] = free_qvel
    return qpos, qvel


def simulate(config: RunConfig, on_cycle: Callable | None = None,
             vehicle: Vehicle | None = None, controller=None,
             world: World | None = None) -> RunResult:
    """Fly ``config``; a run is fully determined by the config (seed included).

    ``on_cycle(k, t, state, ctrl, goal, info: CycleInfo, schedule, sensed: Sensed)`` is called
    after each cycle. A non-finite state or command, or a cycle with more than half its
    forecasts not finite (``CycleInfo.dropped_members``), stops the run; the rows so far are
    returned with status "diverged".
    """
    vehicle = vehicle or analyse(config.model)
    world = world or build_world(config, vehicle)
    reference = reference_of(config, gravity=-float(vehicle.model.opt.gravity[2]))
    x0 = np.asarray(config.initial_state) if reference is None else reference.start_state()
    world.reset(x0)
    plant = world.plant
    # The plant's own coordinates go to the controller while they are what it would be sent
    # anyway (same model, exact measurement): the identical twin stays bit for bit.
    exact_view = world.settings.plant_model is None and world.sensor.exact \
        and world.delay_steps == 0
    controller = controller or build_controller(config, vehicle)
    goals = Goals(config, reference)
    schedule = goals.schedule
    cstate = controller.init()
    base_key = jax.random.key(config.seed)
    K, nu = config.cycles, vehicle.nu
    # One tuple per cycle (ROW_NAMES, then the spread_gram), appended in one step: a stop (a
    # signal) never leaves columns of different lengths. weakest_singular is solved at the end.
    cycle_rows = []
    status, message, t, seen, stop_signal = "ok", "", 0.0, 0, None
    compile_s, start, flying = 0.0, time.perf_counter(), False
    try:
        with interruptible():
            # Compile (or load from the persistent cache) outside the timed loop: the cycle is
            # pure, so a call on the initial state changes nothing.
            qpos0, qvel0 = ((plant.qpos, plant.qvel) if exact_view
                            else controller_coordinates(vehicle, x0))
            controller.step(cstate, qpos0, qvel0, goals.at(0.0)[1], base_key)
            compile_s = time.perf_counter() - start
            start, flying = time.perf_counter(), True
            for k in range(K):
                t = k * config.control_period
                x = plant.state()
                if not np.all(np.isfinite(x)):
                    status, message = "diverged", f"plant state became non-finite at t = {t:.3f} s"
                    break
                y = x if exact_view else world.measure(k)
                # the flight plan runs on what the vehicle knows
                goal, controller_goal = goals.at(t, y)
                qpos, qvel = ((plant.qpos, plant.qvel) if exact_view
                              else controller_coordinates(vehicle, y))
                ctrl, cstate, info = controller.step(cstate, qpos, qvel, controller_goal,
                                                     base_key, k)  # fold_in(base_key, k) inside
                dropped = int(getattr(info, "dropped_members", 0))
                if dropped and 2 * dropped > controller.rollouts_per_cycle:
                    status = "diverged"
                    message = (f"{dropped} of {controller.rollouts_per_cycle} forecasts were not "
                               f"finite at t = {t:.3f} s (more than half)")
                    break
                estimate = getattr(info, "estimate", None)
                if estimate is not None and not (np.all(np.isfinite(estimate.state))
                                                 and np.all(np.isfinite(estimate.params))):
                    status = "diverged"
                    message = f"the estimator's posterior became non-finite at t = {t:.3f} s"
                    break
                if not np.all(np.isfinite(ctrl)):
                    status, message = "diverged", f"non-finite command at t = {t:.3f} s"
                    break
                sensed = Sensed(y, world.air_velocity, world.events[seen:])
                cycle_rows.append(cycle_row(t, x, ctrl, goal, info, schedule, sensed))
                if on_cycle is not None:
                    on_cycle(k, t, x, ctrl, goal, info, schedule, sensed)
                seen = len(world.events)
                world.step(ctrl)
    except KeyboardInterrupt as exc:
        stop_signal = getattr(exc, "signum", signal.SIGINT)
        status = "interrupted"
        message = f"interrupted by {signal.Signals(stop_signal).name} at t = {t:.3f} s"
    traj = rows_to_trajectory(cycle_rows, nu, vehicle)
    wall = time.perf_counter() - start if flying else 0.0
    return RunResult(config=config, vehicle=vehicle, trajectory=traj, wall_time_s=wall,
                     compile_time_s=compile_s, status=status, message=message,
                     stop_signal=stop_signal, waypoints_reached=schedule.reached,
                     events=list(world.events))


def rows_to_trajectory(cycle_rows, nu: int, vehicle: Vehicle) -> Trajectory:
    """The per-cycle tuples (``ROW_NAMES``, then the spread_gram) as a ``Trajectory``."""
    columns = {n: [row[i] for row in cycle_rows] for i, n in enumerate(ROW_NAMES)}
    grams = [row[len(ROW_NAMES)] for row in cycle_rows]
    # The diagnostic off the command path: one batched solve. A controller that gives no Gram
    # matrix (a custom one passed in) gets NaN, not an error that would lose the run's rows.
    if grams and all(g is not None for g in grams):
        columns["weakest_singular"] = list(weakest_singular(np.stack(grams),
                                                            vehicle.perturbation.shape[1]))
    else:
        columns["weakest_singular"] = [np.nan] * len(grams)
    empty = {"state": (0, 12), "ctrl": (0, nu), "ctrl_std": (0, nu), "goal": (0, 12),
             "measured": (0, 12), "wind": (0, 3), "estimate": (0, 12)}
    values = {}
    for n in Trajectory.__dataclass_fields__:
        if n in ESTIMATE_NAMES and (not columns[n] or columns[n][0] is None):
            values[n] = None       # no estimator (an empty run of one gets no columns either)
        elif columns[n]:
            values[n] = np.asarray(columns[n], dtype=int if n in INTEGER_COLUMNS else float)
        else:
            values[n] = np.zeros(empty.get(n, (0,)))
    return Trajectory(**values)
