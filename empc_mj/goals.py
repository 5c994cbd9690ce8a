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
