"""What fixes a compiled forecast: its integration grid and horizon (``ForecastSpec``).

Kept apart from ``forecast``, which imports MJX: the configuration's checks use the grid, and
checking a configuration imports neither MJX nor a controller.
"""

from __future__ import annotations

from dataclasses import dataclass

from .integrate import TABLEAUS
from .plant import steps_per_period

IMPLS = ("jax", "warp")   # MJX implementations the forecast runs on (ForecastSpec.impl)
INTEGRATORS = (*TABLEAUS, "mjx")   # ForecastSpec.integrator


@dataclass(frozen=True)
class ForecastSpec:
    """What fixes a compiled forecast: the integration grid and the horizon.

    The grid: steps of at most ``max_dt`` that end on period boundaries. With ``max_dt`` below
    two periods, ``substeps`` whole steps cover each period and a state is kept every period;
    a longer ``max_dt`` takes one step over ``periods_per_step`` whole periods (the largest
    number that fits in ``max_dt`` and divides the horizon), keeping the state at each step's
    end: (E, ``outputs``, 12) in all.
    """

    control_period: float   # s, one period of the zero-order hold
    periods: int            # N, horizon = N * control_period
    max_dt: float           # s, the forecast's largest integrator step
    integrator: str = "rk4"   # "rk4", "rk6": integrate.TABLEAUS; "mjx": mjx.step, the model's
    dynamics: str = "lean"    # rk4/rk6 only. "lean": dynamics.smooth_qacc; "forward": mjx.forward
    unroll: int = 1           # outputs per iteration of the compiled loop (lax.scan's unroll)
    impl: str = "jax"         # MJX implementation; "warp" (MuJoCo Warp) runs integrator "mjx" only

    @property
    def periods_per_step(self) -> int:
        fits = int(self.max_dt / self.control_period + 1e-9)
        return max([k for k in range(1, min(fits, self.periods) + 1) if self.periods % k == 0],
                   default=1)

    @property
    def outputs(self) -> int:
        """States kept per member: one at the end of every ``periods_per_step`` periods."""
        return self.periods // self.periods_per_step

    @property
    def _grid(self) -> tuple[int, float]:
        """(integrator steps per kept state, their length): whole steps within a period, or one
        step over ``periods_per_step`` periods."""
        k = self.periods_per_step
        if k == 1:
            return steps_per_period(self.max_dt, self.control_period)
        return 1, k * self.control_period

    @property
    def substeps(self) -> int:
        """Integrator steps per kept state (per period when ``periods_per_step`` is 1)."""
        return self._grid[0]

    @property
    def steps(self) -> int:
        return self.outputs * self.substeps

    @property
    def dt(self) -> float:
        return self._grid[1]

    @property
    def horizon(self) -> float:
        return self.periods * self.control_period
