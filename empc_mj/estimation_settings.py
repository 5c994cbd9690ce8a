"""The estimator's settings as plain data: what is estimated, what is observed, how noisy.

Checked when a ``RunConfig`` is validated, without importing JAX or MJX (as
``world_settings`` is for the world). The config keys:

* ``estimator``: ``"none"`` (the controller sees the measurement, with the model's nominal
  parameters) or ``"enkf"`` (``estimator.analyse`` on the forecast's engine, every period);
* ``estimate``: names of ``PARAMETERS`` augmented to the state, in the order of theta
  (``rotors``, one efficiency per actuator, reads the actuator count from the model);
* ``observe``: ``"state"`` (all 12 variables) or ``"pose"`` (position and attitude);
* ``obs_noise``: the filter's observation-noise std where the sensor has none, per group
  (``SENSOR_GROUPS``) or one number for all; elsewhere R is the sensor's white-noise sigma;
* ``estimator_options``: the prior spreads and random-walk rates of ``EstimatorParams``, and
  ``ensemble`` (the filter's members; default the controller's), ``inflation``, ``plan_with``,
  ``analysis`` (``"svd"`` or ``"gram"``, ``estimator.analyse``'s method).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from .errors import UserError
from .world_settings import SENSOR_GROUPS, SensorNoise

ESTIMATORS = ("none", "enkf")
OBSERVE = {"state": 12, "pose": 6}   # observed variables: the first 12 or 6 (position, attitude)

# The canonical physical parameters, (E, 11): what the MJX step reads, whatever is estimated.
PHYSICAL = ("force_x", "force_y", "force_z",      # N, world frame, at the vehicle's COM
            "torque_x", "torque_y", "torque_z",   # N m, body frame
            "mass_scale",                         # x body_mass and body_inertia
            "thrust_scale",                       # x actuator_gear (force and reaction torque)
            "com_x", "com_y", "com_z")            # m, body_ipos offset in the body frame
NOMINAL = np.array([0.0] * 6 + [1.0, 1.0] + [0.0] * 3)   # (11,) the model as loaded
# With ``rotors`` estimated, nu columns follow: actuator i's efficiency, x its gear (force and
# yaw reaction), 1 as loaded, 0 for a dead rotor; the canonical vector is then (11 + nu,).
EFFICIENCY = "efficiency_{}"


class Block(NamedTuple):
    """One name of ``estimate``: its columns of ``PHYSICAL`` and the settings of its spread."""
    columns: tuple[int, ...]      # indices into PHYSICAL (per_actuator: none, see below)
    std: tuple[str, ...]          # EstimatorParams field giving each column's prior std
    rate: tuple[str, ...]         # ... and its random-walk rate (per sqrt(s))
    per_actuator: bool = False    # one column per actuator, after PHYSICAL's, std/rate shared


PARAMETERS = {
    "wrench": Block((0, 1, 2, 3, 4, 5), ("force_std",) * 3 + ("torque_std",) * 3,
                    ("force_rate",) * 3 + ("torque_rate",) * 3),
    "mass": Block((6,), ("mass_std",), ("mass_rate",)),
    "thrust": Block((7,), ("thrust_std",), ("thrust_rate",)),
    "com": Block((8, 9, 10), ("com_std",) * 3, ("com_rate",) * 3),
    "rotors": Block((), ("rotor_std",), ("rotor_rate",), per_actuator=True),
}


def groups(four) -> np.ndarray:
    """Per-group values (position, attitude, velocity, rate) -> (12,)."""
    return np.repeat(np.asarray(four, dtype=float), 3)


@dataclass(frozen=True)
class EstimatorParams:
    """Prior spreads (std of the initial ensemble) and random-walk rates (std per sqrt(s)).

    Defaults for the paper's 2 kg quadrotor (weight 19.6 N): a force prior of 1 N is a 5 % mass
    error's weight; a torque of 0.1 N m is a 2 cm COM offset's; the rates let a parameter drift
    by ~one prior std in a minute or more, slow against the 0.25 s period, so that the filter
    averages many measurements yet follows a change (a payload, wind).
    """

    estimate: tuple[str, ...] = ("wrench",)   # names of PARAMETERS, in the order of theta
    force_std: float = 1.0         # N
    torque_std: float = 0.1        # N m
    mass_std: float = 0.1          # scale
    thrust_std: float = 0.05       # scale
    com_std: float = 0.02          # m
    force_rate: float = 0.1        # N / sqrt(s)
    torque_rate: float = 0.01      # N m / sqrt(s)
    mass_rate: float = 0.005       # 1 / sqrt(s)
    thrust_rate: float = 0.005     # 1 / sqrt(s)
    com_rate: float = 0.001        # m / sqrt(s)
    # A rotor's efficiency: a prior of 10 % (a worn or mismatched propeller), walking by its
    # prior std in ~100 s. Faster walks drift where the filter cannot see: a hexarotor's six
    # efficiencies meet four wrench components, and at 0.05 / sqrt(s) its hover wandered 11 cm.
    rotor_std: float = 0.1         # scale
    rotor_rate: float = 0.01       # 1 / sqrt(s)
    # The 12-state: prior std and additive process noise, per group (position m, attitude rad,
    # velocity m/s, Euler-angle rate rad/s). The process noise stands for the forecast's own
    # error (integration, unmodelled dynamics); zero position/attitude noise: those are
    # integrals of the velocities, which carry it.
    state_std: tuple[float, float, float, float] = (0.01, 0.01, 0.01, 0.01)
    state_rate: tuple[float, float, float, float] = (0.0, 0.0, 0.01, 0.01)
    # The vehicle's actuator count, for ``rotors`` (``EstimationSettings.from_config`` reads it
    # from the model); not an option.
    actuators: int = 0

    def __post_init__(self):
        estimate = (self.estimate,) if isinstance(self.estimate, str) else tuple(self.estimate)
        object.__setattr__(self, "estimate", estimate)
        known = ", ".join(PARAMETERS)
        for name in estimate:
            if name not in PARAMETERS:
                raise UserError(f"estimate: unknown parameter {name!r} (known: {known})")
        if len(set(estimate)) != len(estimate):
            raise UserError(f"estimate: a parameter is named twice in {list(estimate)}")
        if isinstance(self.actuators, bool) or not isinstance(self.actuators, int) or (
                self.actuators < ("rotors" in estimate)):
            raise UserError(f"estimate rotors needs the vehicle's actuator count, got "
                            f"{self.actuators!r}")
        for f in fields(self):
            if f.name in ("estimate", "actuators"):
                continue
            value = getattr(self, f.name)
            values = tuple(value) if isinstance(value, (tuple, list)) else (value,)
            if f.name.startswith("state_"):
                if len(values) != 4:
                    raise UserError(f"{f.name}: 4 values (position, attitude, velocity, "
                                    f"rate), got {len(values)}")
                object.__setattr__(self, f.name, tuple(float(v) for v in values))
            positive = f.name.endswith("_std")
            for v in values:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                        math.isfinite(v) and (v > 0 if positive else v >= 0)):
                    need = "> 0" if positive else ">= 0"
                    raise UserError(f"{f.name} must be finite and {need}, got {v!r}")

    @property
    def efficiencies(self) -> int:
        """The per-actuator efficiency columns of the canonical vector: nu with ``rotors``."""
        return self.actuators if "rotors" in self.estimate else 0

    @property
    def width(self) -> int:
        """The canonical physical vector's length: ``PHYSICAL``, then the efficiencies."""
        return len(PHYSICAL) + self.efficiencies

    @property
    def nominal(self) -> np.ndarray:
        """(width,) the model as loaded: ``NOMINAL``, every rotor at efficiency 1."""
        return np.concatenate([NOMINAL, np.ones(self.efficiencies)])

    def _block_columns(self, name: str) -> tuple[int, ...]:
        block = PARAMETERS[name]
        if block.per_actuator:
            return tuple(range(len(PHYSICAL), len(PHYSICAL) + self.actuators))
        return block.columns

    @property
    def columns(self) -> tuple[int, ...]:
        """theta's columns in the canonical vector, (P,)."""
        return tuple(c for name in self.estimate for c in self._block_columns(name))

    @property
    def names(self) -> tuple[str, ...]:
        """theta's column names (the ``params`` of a trajectory), (P,)."""
        return tuple(PHYSICAL[c] if c < len(PHYSICAL) else EFFICIENCY.format(c - len(PHYSICAL))
                     for c in self.columns)

    def _per_column(self, which: str) -> np.ndarray:
        values = []
        for name in self.estimate:
            block = PARAMETERS[name]
            settings = getattr(block, which)          # field names, one per column
            if block.per_actuator:                    # ... or one for every actuator's
                settings = settings * self.actuators
            values += [getattr(self, f) for f in settings]
        return np.array(values, dtype=float)

    @property
    def theta_std(self) -> np.ndarray:
        return self._per_column("std")           # (P,)

    @property
    def theta_rate(self) -> np.ndarray:
        return self._per_column("rate")          # (P,)


# estimator_options beside EstimatorParams' own fields
FILTER_OPTIONS = ("ensemble", "inflation", "plan_with", "analysis")
PLAN_WITH = ("mean", "members")   # the parameters the controller's forecast members carry
ANALYSES = ("svd", "gram", "cholesky")   # ``estimator.analyse``'s method: the same posterior
                                         # mean and covariance


@dataclass(frozen=True)
class EstimationSettings:
    """The estimator of a run, checked; ``kind == "none"`` is the identity estimator."""

    kind: str = "none"
    params: EstimatorParams = EstimatorParams()
    observe: str = "state"
    obs_noise: tuple[float, ...] = ()   # (m,) std of the observed variables: R = diag(r^2)
    ensemble: int | None = None         # the filter's members (None: the controller's E)
    inflation: float = 1.0              # multiplies the prior anomalies before each analysis
    plan_with: str = "mean"             # the controller's members all carry the posterior mean
                                        # parameters, or "members": member e the filter's e
    analysis: str = "svd"               # the square-root filter's algebra: the thin SVD of
                                        # the (E, m) anomalies, the (m, m) Gram eigensolve, or
                                        # an unrolled Cholesky factor (no solver call: on a GPU
                                        # the one that stays in the cycle's graph)

    @property
    def on(self) -> bool:
        return self.kind != "none"

    @property
    def observed(self) -> int:
        return OBSERVE[self.observe]

    def members(self, controller_ensemble: int) -> int:
        return self.ensemble or controller_ensemble

    @classmethod
    def from_config(cls, config) -> "EstimationSettings":
        """The settings of ``config``'s estimator keys; a bad one is one ``UserError`` line."""
        def bad(msg):
            raise UserError(f"invalid configuration: {msg}")

        if config.estimator not in ESTIMATORS:
            bad(f"estimator must be one of {', '.join(ESTIMATORS)}, got {config.estimator!r}")
        if config.observe not in OBSERVE:
            bad(f"observe must be one of {', '.join(OBSERVE)}, got {config.observe!r}")
        options = dict(config.estimator_options or {})
        own = {f.name for f in fields(EstimatorParams)} - {"estimate", "actuators"}
        unknown = sorted(set(options) - own - set(FILTER_OPTIONS))
        if unknown:
            bad(f"unknown estimator_options: {', '.join(unknown)} "
                f"(known: {', '.join(sorted(own | set(FILTER_OPTIONS)))})")
        estimate = (config.estimate,) if isinstance(config.estimate, str) else config.estimate
        try:
            actuators = model_actuators(config.model) if "rotors" in estimate else 0
            params = EstimatorParams(estimate=tuple(estimate), actuators=actuators,
                                     **{k: v for k, v in options.items() if k in own})
        except UserError as exc:
            bad(str(exc))
        ensemble = options.get("ensemble")
        if ensemble is not None and (isinstance(ensemble, bool) or not isinstance(ensemble, int)
                                     or ensemble < 2):
            bad(f"estimator_options ensemble must be an integer >= 2, got {ensemble!r}")
        inflation = options.get("inflation", 1.0)
        if isinstance(inflation, bool) or not isinstance(inflation, (int, float)) or not (
                math.isfinite(inflation) and inflation >= 1):
            bad(f"estimator_options inflation must be a number >= 1, got {inflation!r}")
        plan_with = options.get("plan_with", "mean")
        if plan_with not in PLAN_WITH:
            bad(f"estimator_options plan_with must be one of {', '.join(PLAN_WITH)}, "
                f"got {plan_with!r}")
        analysis = options.get("analysis", "svd")
        if analysis not in ANALYSES:
            bad(f"estimator_options analysis must be one of {', '.join(ANALYSES)}, "
                f"got {analysis!r}")
        m = OBSERVE[config.observe]
        r = observation_noise(config)[:m]
        if config.estimator != "none" and not np.all(r > 0):
            missing = [g for g, v in zip(SENSOR_GROUPS, r[::3]) if not v > 0]
            bad(f"estimator {config.estimator} needs an observation noise for "
                f"{', '.join(missing)}: set sensor_noise, or obs_noise for a noise-free "
                "measurement (the filter's tolerance)")
        return cls(kind=config.estimator, params=params, observe=config.observe,
                   obs_noise=tuple(float(v) for v in r), ensemble=ensemble,
                   inflation=float(inflation), plan_with=plan_with, analysis=analysis)


def model_actuators(path) -> int:
    """The actuator count of the MJCF at ``path`` (``rotors`` has a column per actuator)."""
    from .model import load_model      # MuJoCo only where a per-actuator parameter needs it
    return int(load_model(path).nu)


def observation_noise(config) -> np.ndarray:
    """(12,) the filter's observation-noise std: the sensor's white-noise sigma (its bias walk
    is not part of R), and ``obs_noise`` (per group, or one number) where the sensor has none:
    a finite tolerance for an exact measurement."""
    sensor = np.asarray(SensorNoise().sigma if config.sensor_noise is None
                        else SensorNoise.parse(config.sensor_noise).sigma, float)
    given = config.obs_noise
    if given is None:
        return sensor
    if isinstance(given, (int, float)) and not isinstance(given, bool):
        given = {g: given for g in SENSOR_GROUPS}
    if not isinstance(given, dict):
        raise UserError(f"invalid configuration: obs_noise must be a number or an object of "
                        f"{', '.join(SENSOR_GROUPS)}, got {given!r}")
    unknown = sorted(set(given) - set(SENSOR_GROUPS))
    if unknown:
        raise UserError(f"invalid configuration: unknown obs_noise keys {unknown} "
                        f"(known: {', '.join(SENSOR_GROUPS)})")
    r = sensor.copy()
    for i, g in enumerate(SENSOR_GROUPS):
        if g in given:                  # checked everywhere, used where the sensor is exact
            v = given[g]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise UserError(f"invalid configuration: obs_noise.{g} must be a positive "
                                f"number, got {v!r}")
            r[3 * i:3 * i + 3] = np.where(sensor[3 * i:3 * i + 3] > 0,
                                          sensor[3 * i:3 * i + 3], v)
    return r
