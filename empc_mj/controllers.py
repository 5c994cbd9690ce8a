"""Registry of controllers: name -> controller class.

Every controller has the interface of ``controller_base.SamplingController``: ``init() ->
state`` and ``step(state, qpos, qvel, goal, key, index) -> (ctrl, state, CycleInfo)``; the
sampling ones are one jit-compiled cycle over the same MJX forecast, ensemble size and horizon,
NMPC (``nmpc.py``) a CasADi solve of the same objective over the same horizon. Its options
come from ``RunConfig.controller_options``, checked by its own params class (``params_type``);
EMPC's also default to the config's top-level keys of the same names. The registry feeds the
CLI and the tests.
"""

from __future__ import annotations

from .baselines import CEM, MPPI, PredictiveSampling
from .controller import EMPC
from .controller_base import SamplingController
from .cycle_call import MAX_CYCLE_INDEX
from .errors import UserError
from .estimation_settings import EstimationSettings
from .forecast import ForecastSpec
from .nmpc import NMPC
from .runtime import DEFAULT_OPTIONS, RuntimeOptions

CONTROLLERS = {
    "empc": EMPC,
    "mppi": MPPI,                 # baselines/mppi.py: exponentially weighted mean
    "ps": PredictiveSampling,     # baselines/ps.py: predictive sampling, the best member
    "cem": CEM,                   # baselines/cem.py: cross-entropy method, E split over iterations
    "nmpc": NMPC,                 # nmpc.py: multiple-shooting NMPC with CasADi (the peers extra)
}


def forecast_spec(config) -> ForecastSpec:
    return ForecastSpec(control_period=config.control_period, periods=config.horizon_steps,
                        max_dt=config.forecast_max_dt, integrator=config.forecast_integrator,
                        impl=config.forecast_impl)


def controller_params(config):
    """The params of ``config``'s controller (built and checked without compiling anything);
    a bad controller name or option is one ``UserError`` line."""
    if config.controller not in CONTROLLERS:
        raise UserError(f"invalid configuration: controller must be one of "
                        f"{', '.join(CONTROLLERS)}, got {config.controller!r}")
    if config.cycles > MAX_CYCLE_INDEX:
        raise UserError(f"invalid configuration: duration {config.duration} s is "
                        f"{config.cycles} control cycles; at most {MAX_CYCLE_INDEX} (the cycle "
                        "index travels exactly in float32)")
    cls = CONTROLLERS[config.controller]
    if not issubclass(cls, SamplingController) and config.control_knots not in (
            1, config.horizon_steps):
        raise UserError(f"invalid configuration: controller {config.controller} plans one "
                        f"command per period; control_knots must be 1 or horizon_steps "
                        f"({config.horizon_steps}), got {config.control_knots}")
    return cls.params_type.from_config(config)


def check_options(config) -> None:
    """Raise ``UserError`` now if ``config``'s controller or its options are bad."""
    controller_params(config)


def compute_budget(config) -> tuple[int, int]:
    """(forecast rollouts per control cycle, control periods per rollout): the same for every
    sampling controller at the same E and horizon (CEM splits E over its iterations); NMPC
    integrates one shooting trajectory (and its derivatives) per solver iteration."""
    if CONTROLLERS.get(config.controller) is NMPC:
        return 1, config.horizon_steps
    return config.ensemble, config.horizon_steps


def build_controller(config, vehicle, options: RuntimeOptions = DEFAULT_OPTIONS):
    """``config``'s controller, with its estimator (``estimator="enkf"``) in the same cycle."""
    params, cls = controller_params(config), CONTROLLERS[config.controller]
    return cls(vehicle, forecast_spec(config), params, options,
               EstimationSettings.from_config(config))
