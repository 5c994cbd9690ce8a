"""The run configuration: every number that determines a run, resolved, validated, JSON-able."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from .errors import UserError
from .model import DEFAULT_MODEL
from .sampling import SPREAD_RULES
from .state import NSTATE

ZERO_STATE = (0.0,) * NSTATE
OBJECTIVES = ("terminal", "trajectory")


@dataclass(frozen=True)
class RunConfig:
    """A closed-loop run. Control and simulation time steps are first-class settings."""

    scenario: str
    model: str = str(DEFAULT_MODEL)
    controller: str = "empc"              # a name in controllers.CONTROLLERS
    controller_options: dict = field(default_factory=dict)   # the controller's options (its
                                          # params class; EMPC's default to the keys below)
    seed: int = 0
    duration: float = 100.0               # s of simulated flight
    control_period: float = 0.25          # s, delta T: one cycle, the plant's zero-order hold
    horizon_steps: int = 4                # N control periods in the forecast horizon
    forecast_max_dt: float = 0.125        # s, the forecast's largest integrator step (longer
                                          # than a period: one step spans whole periods)
    forecast_integrator: str = "rk4"      # "rk4", "rk6" (4th / 6th order, integrate.py) or
                                          # "mjx" (mjx.step, the model's integrator)
    forecast_impl: str = "jax"            # MJX implementation: "jax", or "warp" (MuJoCo Warp,
                                          # the optional extra; integrator "mjx" only)
    ensemble: int = 100                   # E members
    rho: tuple[float, ...] = (1e-3,) * NSTATE     # tolerance per performance variable
    sigma0: float = 0.01                  # prior spread per rotor (on a 0..12 command range)
    spread: str = "constant"              # spread rule, see sampling.py
    spread_floor: float = 0.5             # 'posterior' rule: floor as a fraction of sigma0
    # EMPC's options (also settable as controller_options, which take precedence):
    selection: str = "median"             # how the plant's command is picked from U+
    perturb_goals: bool = False           # perturbed goals z_e ~ N(z, C_zz)
    svd_rtol: float = 0.0                 # truncate singular values below rtol * max
    update_method: str = "svd"            # "svd" (paper) or "gram" (same result, see update.py)
    perturbation_basis: str = "wrench"    # the first guess's directions: "wrench" (the paper's
                                          # four) or "actuators" (every rotor)
    posterior_bounds: str = "clip"        # "clip" each member (paper) or "project" the mean
                                          # into the actuators' range first (bounds.py)
    initial_state: tuple[float, ...] = ZERO_STATE
    waypoints: tuple[tuple[float, ...], ...] = ()   # goals in the paper's 12 variables
    switch_mae: float | None = None       # next waypoint when the 12-variable MAE drops below
    # Trajectory tracking (references.py, docs/tracking.md): a moving reference instead of the
    # waypoints (which then stay empty; the run starts at rest on the reference's start).
    trajectory: dict | None = None        # {"shape", "size", "period", "center", "yaw", ...}
    objective: str = "terminal"           # "terminal": the horizon's end (the paper's M^term);
                                          # "trajectory": every period (M^traj, stacked)
    objective_indicators: tuple[int, ...] = ()   # o_n per period (1: in the objective); ()
                                          # all ones
    control_knots: int = 1                # piecewise-constant commands over the horizon (1:
                                          # the paper's held command)
    # The world (world.py, world_settings.py): how the flown vehicle and what the controller
    # receives differ from the controller's model. The defaults are the identical twin.
    plant_model: str | None = None        # MJCF of the plant (None: ``model``), same actuators
    plant_scale: dict = field(default_factory=dict)   # {"mass", "inertia", "thrust", ...}
    actuator_tau: float = 0.0             # s, first-order motor lag on the plant (0: none)
    wind: dict | None = None              # {"mean": [m/s]*3, "turbulence": m/s, "length_scale": m}
    sensor_noise: dict | str | None = None   # sigma per group {"position", ...} or "px4"
    latency: float = 0.0                  # s, the age of the measurement the controller sees
    rotor_failure: dict | None = None     # {"rotor": i, "time": s, "efficiency": 0..1}
    # The estimator (estimation_settings.py): what the controller plans from.
    estimator: str = "none"               # "none": the measurement; "enkf": the ensemble filter
    estimate: tuple[str, ...] = ("wrench",)   # parameters augmented to the state (enkf)
    observe: str = "state"                # "state" or "pose": what the filter is given
    obs_noise: dict | float | None = None  # the filter's R per group where the sensor has none
    estimator_options: dict = field(default_factory=dict)   # spreads, rates, ensemble, ...
    record: bool = True                   # write recording.rrd
    record_every: int = 1                 # log the ensemble forecast every k-th cycle
    figures: bool = True                  # write figures/ (matplotlib, headless)

    @property
    def cycles(self) -> int:
        return int(round(self.duration / self.control_period))

    @property
    def horizon(self) -> float:
        return self.horizon_steps * self.control_period

    def replace(self, **changes) -> "RunConfig":
        return dataclasses.replace(self, **changes).validated()

    def validated(self) -> "RunConfig":
        """Check the plain data; the controller's name and options are checked by the
        controller's own params class when it is built (``controllers.controller_params``)."""
        def bad(msg):
            raise UserError(f"invalid configuration: {msg}")

        def positive(name):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                bad(f"{name} must be a positive number, got {v!r}")

        for name in ("duration", "control_period", "forecast_max_dt", "sigma0"):
            positive(name)
        if not isinstance(self.ensemble, int) or self.ensemble < 2:
            bad(f"ensemble must be an integer >= 2, got {self.ensemble!r}")
        if not isinstance(self.horizon_steps, int) or self.horizon_steps < 1:
            bad(f"horizon_steps must be an integer >= 1, got {self.horizon_steps!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            bad(f"seed must be a non-negative integer, got {self.seed!r}")
        if len(self.rho) != NSTATE or not all(math.isfinite(r) and r > 0 for r in self.rho):
            bad(f"rho must be {NSTATE} positive tolerances, got {list(self.rho)}")
        if self.cycles < 1:
            bad(f"duration {self.duration} s is shorter than one control period")
        if len(self.initial_state) != NSTATE:
            bad(f"initial_state must have {NSTATE} entries")
        if self.trajectory is None and (not self.waypoints
                                        or any(len(w) != NSTATE for w in self.waypoints)):
            bad(f"waypoints must be a non-empty list of {NSTATE}-vectors")
        self._validate_tracking(bad)
        if self.switch_mae is not None and not self.switch_mae > 0:
            bad(f"switch_mae must be positive or null, got {self.switch_mae!r}")
        if not isinstance(self.controller_options, dict):
            bad("controller_options must be a JSON object")
        from .forecast_spec import IMPLS, INTEGRATORS
        if self.forecast_integrator not in INTEGRATORS:
            bad(f"forecast_integrator must be one of {', '.join(INTEGRATORS)}, "
                f"got {self.forecast_integrator!r}")
        if self.forecast_impl not in IMPLS:
            bad(f"forecast_impl must be {' or '.join(IMPLS)}, got {self.forecast_impl!r}")
        if self.forecast_impl == "warp" and self.forecast_integrator != "mjx":
            bad("forecast_impl warp runs mjx.step: it needs forecast_integrator mjx")
        if self.spread not in SPREAD_RULES:
            bad(f"spread must be one of {', '.join(SPREAD_RULES)}, got {self.spread!r}")
        if not 0 < self.spread_floor <= 1:
            bad(f"spread_floor must be in (0, 1], got {self.spread_floor!r}")
        if not isinstance(self.record_every, int) or self.record_every < 1:
            bad(f"record_every must be an integer >= 1, got {self.record_every!r}")
        from .world_settings import WorldSettings
        WorldSettings.from_config(self)            # one line on a bad world setting
        from .estimation_settings import EstimationSettings
        EstimationSettings.from_config(self)       # ... and on a bad estimator setting
        return self

    def _validate_tracking(self, bad) -> None:
        from .forecast_spec import ForecastSpec
        from .references import Reference
        if self.trajectory is not None:
            if self.waypoints or self.switch_mae is not None:
                bad("a trajectory replaces the goal: it cannot be set on a scenario with a fixed "
                    "goal or waypoints (use figure8, circle or helix)")
            if any(self.initial_state):
                bad("with a trajectory the run starts at rest on the reference's start: "
                    "leave initial_state at zeros")
            Reference.from_dict(self.trajectory)           # one line on a bad shape
        if self.objective not in OBJECTIVES:
            bad(f"objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}")
        o = self.objective_indicators
        if o and (self.objective != "trajectory" or len(o) != self.horizon_steps
                  or any(v not in (0, 1) for v in o) or not any(o)):
            bad(f"objective_indicators must be {self.horizon_steps} entries of 0 or 1, not all 0, "
                f"with objective trajectory; got {list(o)}")
        spec = ForecastSpec(self.control_period, self.horizon_steps, self.forecast_max_dt)
        if self.objective == "trajectory" and spec.periods_per_step != 1:
            bad("objective trajectory needs a state every period: forecast_max_dt must be below "
                f"two control periods ({2 * self.control_period:g} s)")
        K = self.control_knots
        if isinstance(K, bool) or not isinstance(K, int) or K < 1 \
                or self.horizon_steps % K or (self.horizon_steps // K) % spec.periods_per_step:
            bad(f"control_knots must be an integer >= 1 that divides horizon_steps "
                f"({self.horizon_steps}) into segments of whole forecast steps, got {K!r}")

    # --- JSON ----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise UserError(f"invalid configuration: unknown keys {unknown}")
        if "scenario" not in d:
            raise UserError("invalid configuration: missing 'scenario'")
        values = {}
        for k, v in d.items():
            try:
                values[k] = _coerce(k, v)
            except (TypeError, ValueError):
                raise UserError(f"invalid configuration: {k} has the wrong type: {v!r}") from None
        return cls(**values).validated()

    @classmethod
    def load(cls, path: str | Path) -> "RunConfig":
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"{path}: cannot read configuration: {exc}") from None
        if not isinstance(d, dict):
            raise UserError(f"{path}: configuration must be a JSON object")
        d.pop("_provenance", None)
        return cls.from_dict(d)




_OPTIONAL_OBJECTS = {"plant_model": str, "plant_scale": dict, "wind": dict, "trajectory": dict,
                     "sensor_noise": (dict, str), "rotor_failure": dict}


def _coerce(key: str, value):
    """JSON value -> the field's Python type (lists become tuples, ints stay ints)."""
    if key in ("rho", "initial_state"):
        return tuple(float(x) for x in value)
    if key == "waypoints":
        return tuple(tuple(float(x) for x in w) for w in value)
    if key == "objective_indicators":
        if not isinstance(value, (list, tuple)) or not all(
                isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise TypeError(key)
        return tuple(value)
    if key == "estimate":
        if isinstance(value, str):
            return (value,)
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise TypeError(key)
        return tuple(value)
    if key == "obs_noise":
        if value is None or (isinstance(value, (dict, int, float))
                             and not isinstance(value, bool)):
            return value
        raise TypeError(key)
    if key in ("controller_options", "estimator_options"):
        if not isinstance(value, dict):
            raise TypeError(key)
        return dict(value)
    if key == "switch_mae":
        return None if value is None else float(value)
    if key in _OPTIONAL_OBJECTS:        # the world's JSON objects, checked in validated()
        if value is None or isinstance(value, _OPTIONAL_OBJECTS[key]):
            return value
        raise TypeError(key)
    default = getattr(RunConfig, key, None)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise TypeError(key)
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not float(value).is_integer():
            raise TypeError(key)
        return int(value)
    if isinstance(default, float):
        if isinstance(value, bool):
            raise TypeError(key)
        return float(value)
    if not isinstance(value, str):
        raise TypeError(key)
    return value
