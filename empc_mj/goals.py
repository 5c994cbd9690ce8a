"""The goal the controller regulates to: one fixed point, or a cyclic list of waypoints."""

from __future__ import annotations

import numpy as np

from .state import wrap_error


class GoalSchedule:
    """Waypoints (W, 12) visited in order, cyclically. With ``switch_mae`` None the first goal
    is held for good; otherwise the next becomes the goal once the mean absolute error over the
    12 variables (angles wrapped) drops below ``switch_mae`` (the paper's rule)."""

    def __init__(self, waypoints, switch_mae: float | None):
        self.waypoints = np.asarray(waypoints, dtype=float)    # (W, 12)
        self.switch_mae = switch_mae
        self.index = 0          # the current waypoint
        self.reached = 0        # waypoints reached so far (counting repeats on later laps)

    @property
    def goal(self) -> np.ndarray:
        return self.waypoints[self.index % len(self.waypoints)]

    def update(self, state: np.ndarray) -> bool:
        """Advance past the current waypoint if ``state`` satisfies it; True when it switched."""
        if self.switch_mae is None:
            return False
        if np.mean(np.abs(wrap_error(state - self.goal))) < self.switch_mae:
            self.index += 1
            self.reached += 1
            return True
        return False


class Goals:
    """The goal of each cycle, for the rows and for the controller: the waypoint in force, or
    the reference at t (``references.Reference``). The controller gets, with objective
    ``terminal``, the goal at the horizon's end (the reference at t + N dT; the waypoint as it
    is) and, with ``trajectory``, the goal at the end of every period, (N, 12) flattened (a
    waypoint repeated: regulation over the whole horizon)."""

    def __init__(self, config, reference=None):
        self.reference, self.config = reference, config
        self.periods, self.dT = config.horizon_steps, config.control_period
        self.schedule = GoalSchedule(config.waypoints if reference is None
                                     else [reference.start_state()], config.switch_mae)

    def at(self, t: float, measured=None) -> tuple[np.ndarray, np.ndarray]:
        """(the row's goal (12,), the controller's goal) at ``t``; ``measured`` advances the
        flight plan (waypoints only)."""
        if self.reference is None:
            if measured is not None:
                self.schedule.update(measured)
            goal = self.schedule.goal.copy()
            if self.config.objective == "trajectory":
                return goal, np.tile(goal, self.periods)
            return goal, goal
        times = t + self.dT * np.arange(0, self.periods + 1)           # now, then each period
        g = self.reference.goals(times)                                 # (N + 1, 12)
        if self.config.objective == "trajectory":
            return g[0], g[1:].ravel()
        return g[0], g[-1]
