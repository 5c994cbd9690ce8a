"""Registry of controllers on the shared forecast engine: name -> builder(config, vehicle).

Every controller has the same interface as ``controller.EMPC``: ``init() -> state`` and
``step(state, qpos, qvel, goal, key) -> (ctrl, state, CycleInfo)``, one jit-compiled cycle over
the same MJX forecast, ensemble size and horizon. The registry feeds the CLI and the tests.
"""

from __future__ import annotations

from .baselines import CEM, MPPI, PredictiveSampling
from .baselines import cem as _cem, mppi as _mppi, ps as _ps
from .controller import EMPC, EMPCParams
from .errors import UserError
from .forecast import ForecastSpec
from .sampling import SpreadRule


def forecast_spec(config) -> ForecastSpec:
    return ForecastSpec(control_period=config.control_period, periods=config.horizon_steps,
                        max_dt=config.forecast_max_dt, integrator=config.forecast_integrator,
                        impl=config.forecast_impl)


def build_empc(config, vehicle) -> EMPC:
    check_options(config)
    params = EMPCParams(ensemble=config.ensemble, rho=tuple(config.rho),
                        spread=SpreadRule(config.spread, config.sigma0, config.spread_floor),
                        selection=config.selection, perturb_goals=config.perturb_goals,
                        svd_rtol=config.svd_rtol, update_method=config.update_method)
    return EMPC(vehicle, forecast_spec(config), params)


def build_mppi(config, vehicle) -> MPPI:
    return MPPI(vehicle, forecast_spec(config), _mppi.params_from_config(config))


def build_ps(config, vehicle) -> PredictiveSampling:
    return PredictiveSampling(vehicle, forecast_spec(config), _ps.params_from_config(config))


def build_cem(config, vehicle) -> CEM:
    return CEM(vehicle, forecast_spec(config), _cem.params_from_config(config))


CONTROLLERS = {
    "empc": build_empc,
    "mppi": build_mppi,      # baselines/mppi.py: exponentially weighted mean
    "ps": build_ps,          # baselines/ps.py: predictive sampling, the best member
    "cem": build_cem,        # baselines/cem.py: cross-entropy method, E split over iterations
}

_OPTION_PARSERS = {"mppi": _mppi.params_from_config, "ps": _ps.params_from_config,
                   "cem": _cem.params_from_config}


def check_options(config) -> None:
    """Raise ``UserError`` now if ``config.controller_options`` do not fit its controller
    (without building or compiling anything)."""
    if config.controller == "empc":
        if config.controller_options:
            raise UserError("invalid configuration: empc takes no controller_options (its "
                            "settings are config keys), got "
                            f"{', '.join(sorted(config.controller_options))}")
        return
    _OPTION_PARSERS[config.controller](config)


def compute_budget(config) -> tuple[int, int]:
    """(forecast rollouts per control cycle, control periods per rollout): the same for every
    registered controller at the same E and horizon (CEM splits E over its iterations)."""
    return config.ensemble, config.horizon_steps


def build_controller(config, vehicle):
    return CONTROLLERS[config.controller](config, vehicle)
