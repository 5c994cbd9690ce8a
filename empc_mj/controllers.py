"""Registry of controllers on the shared forecast engine: name -> builder(config, vehicle).

Every controller has the same interface as ``controller.EMPC``: ``init() -> state`` and
``step(state, qpos, qvel, goal, key) -> (ctrl, state, CycleInfo)``, one jit-compiled cycle over
the same MJX forecast, ensemble size and horizon. The registry feeds the CLI and the tests.
"""

from __future__ import annotations

from .controller import EMPC, EMPCParams
from .forecast import ForecastSpec
from .sampling import SpreadRule


def forecast_spec(config) -> ForecastSpec:
    return ForecastSpec(control_period=config.control_period, periods=config.horizon_steps,
                        max_dt=config.forecast_max_dt)


def build_empc(config, vehicle) -> EMPC:
    params = EMPCParams(ensemble=config.ensemble, rho=tuple(config.rho),
                        spread=SpreadRule(config.spread, config.sigma0, config.spread_floor),
                        selection=config.selection, perturb_goals=config.perturb_goals,
                        svd_rtol=config.svd_rtol)
    return EMPC(vehicle, forecast_spec(config), params)


CONTROLLERS = {
    "empc": build_empc,
}


def build_controller(config, vehicle):
    return CONTROLLERS[config.controller](config, vehicle)
