"""The world's settings: how the flown vehicle and its surroundings differ from the controller's
model. Each is plain JSON data in ``RunConfig`` (``plant_scale``, ``wind``, ``sensor_noise``,
``rotor_failure``, ...); this module turns them into checked, frozen values and says in one line
what is wrong with a bad one. Checks that need the model (a rotor index, one factor per actuator)
happen in ``world.build_world``, where the model is loaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import UserError

# A PX4 vehicle flying on an RTK GNSS receiver and its IMU (docs/world.md gives the sources):
# position and velocity from the receiver's stated accuracy, body rates from PX4's default gyro
# noise (EKF2_GYR_NOISE) and its gyro bias random walk (EKF2_GYR_B_NOISE), attitude at the
# accuracy a flight controller's attitude estimate is usually quoted with.
SENSOR_PRESETS = {
    "px4": {"position": 0.02, "attitude": 0.01, "velocity": 0.05, "rate": 0.015,
            "bias_walk": {"rate": 1e-3}},
}
SENSOR_GROUPS = ("position", "attitude", "velocity", "rate")   # state slices 0:3, 3:6, 6:9, 9:12
PLANT_SCALE_KEYS = ("mass", "inertia", "thrust", "yaw_moment", "com_offset", "rotor_efficiency")
WIND_KEYS = ("mean", "turbulence", "length_scale")
FAILURE_KEYS = ("rotor", "time", "efficiency")
DEFAULT_LENGTH_SCALE_M = 10.0


def _bad(msg):
    raise UserError(f"invalid configuration: {msg}")


def _keys(name: str, value, allowed) -> dict:
    if not isinstance(value, dict):
        _bad(f"{name} must be a JSON object with keys {', '.join(allowed)}, got {value!r}")
    unknown = sorted(set(value) - set(allowed))
    if unknown:
        _bad(f"{name} has unknown keys {unknown}; allowed: {', '.join(allowed)}")
    return value


def _number(name: str, v, *, lo=None, hi=None, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _bad(f"{name} must be a finite number, got {v!r}")
    if positive and v <= 0:
        _bad(f"{name} must be positive, got {v!r}")
    if lo is not None and v < lo:
        _bad(f"{name} must be >= {lo:g}, got {v!r}")
    if hi is not None and v > hi:
        _bad(f"{name} must be <= {hi:g}, got {v!r}")
    return float(v)


def _vector(name: str, v, n: int | None = 3, **limits) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
        _bad(f"{name} must be a list of {n if n is not None else 'one'} numbers"
             f"{'' if n is not None else ' per actuator'}, got {v!r}")
    return tuple(_number(f"{name}[{i}]", x, **limits) for i, x in enumerate(v))


@dataclass(frozen=True)
class PlantScale:
    """Factors applied to the plant's ``MjModel`` only (``world.scaled_plant_model``)."""

    mass: float = 1.0                       # body_mass of the vehicle's bodies
    inertia: tuple[float, float, float] = (1.0, 1.0, 1.0)   # body_inertia, per body axis
    thrust: float = 1.0                     # every actuator's gain (force and reaction torque)
    yaw_moment: float = 1.0                 # the torque about each actuator's own z axis (gear[5])
    com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)   # m, body frame
    rotor_efficiency: tuple[float, ...] | None = None      # one gain factor per actuator

    @classmethod
    def parse(cls, d) -> "PlantScale":
        d = _keys("plant_scale", d, PLANT_SCALE_KEYS)
        kw = {}
        for key in ("mass", "thrust", "yaw_moment"):
            if key in d:
                kw[key] = _number(f"plant_scale.{key}", d[key], positive=key == "mass", lo=0)
        if "inertia" in d:
            v = d["inertia"]
            kw["inertia"] = (_vector("plant_scale.inertia", v, positive=True)
                             if isinstance(v, (list, tuple))
                             else (_number("plant_scale.inertia", v, positive=True),) * 3)
        if "com_offset" in d:
            kw["com_offset"] = _vector("plant_scale.com_offset", d["com_offset"])
        if "rotor_efficiency" in d:
            kw["rotor_efficiency"] = _vector("plant_scale.rotor_efficiency",
                                             d["rotor_efficiency"], None, lo=0, hi=1)
        return cls(**kw)

    @property
    def is_identity(self) -> bool:
        return self == PlantScale()


@dataclass(frozen=True)
class Wind:
    """The air velocity at the vehicle: ``mean`` plus Ornstein-Uhlenbeck turbulence of std
    ``turbulence`` per axis, correlated over ``length_scale`` (see ``wind.Turbulence``)."""

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)    # m/s, world frame
    turbulence: float = 0.0                               # sigma, m/s per axis
    length_scale: float = DEFAULT_LENGTH_SCALE_M          # m

    @classmethod
    def parse(cls, d) -> "Wind":
        d = _keys("wind", d, WIND_KEYS)
        kw = {}
        if "mean" in d:
            kw["mean"] = _vector("wind.mean", d["mean"])
        if "turbulence" in d:
            kw["turbulence"] = _number("wind.turbulence", d["turbulence"], lo=0)
        if "length_scale" in d:
            kw["length_scale"] = _number("wind.length_scale", d["length_scale"], positive=True)
        return cls(**kw)


@dataclass(frozen=True)
class SensorNoise:
    """White Gaussian noise (sigma per variable group) on what the controller receives, plus an
    optional bias that random-walks with ``bias_walk`` sigma per square-root second."""

    position: float = 0.0      # m
    attitude: float = 0.0      # rad
    velocity: float = 0.0      # m/s
    rate: float = 0.0          # rad/s (Euler-angle rates)
    bias_walk: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)   # per sqrt(s), groups

    @classmethod
    def parse(cls, d) -> "SensorNoise":
        if isinstance(d, str):
            if d not in SENSOR_PRESETS:
                _bad(f"sensor_noise preset must be one of {', '.join(SENSOR_PRESETS)}, "
                     f"got {d!r}")
            d = SENSOR_PRESETS[d]
        d = _keys("sensor_noise", d, (*SENSOR_GROUPS, "bias_walk"))
        kw = {g: _number(f"sensor_noise.{g}", d[g], lo=0) for g in SENSOR_GROUPS if g in d}
        if "bias_walk" in d:
            walk = _keys("sensor_noise.bias_walk", d["bias_walk"], SENSOR_GROUPS)
            kw["bias_walk"] = tuple(_number(f"sensor_noise.bias_walk.{g}", walk.get(g, 0.0), lo=0)
                                    for g in SENSOR_GROUPS)
        return cls(**kw)

    @property
    def sigma(self) -> tuple[float, ...]:
        """(12,) white-noise sigma in the state's order."""
        return tuple(s for g in SENSOR_GROUPS for s in (getattr(self, g),) * 3)

    @property
    def walk(self) -> tuple[float, ...]:
        """(12,) bias random-walk sigma per sqrt(s), in the state's order."""
        return tuple(s for s in self.bias_walk for _ in range(3))

    @property
    def is_zero(self) -> bool:
        return not any(self.sigma) and not any(self.bias_walk)


@dataclass(frozen=True)
class RotorFailure:
    """From ``time`` on, actuator ``rotor`` (0-based) gives ``efficiency`` of its force."""

    rotor: int
    time: float
    efficiency: float = 0.0

    @classmethod
    def parse(cls, d) -> "RotorFailure":
        d = _keys("rotor_failure", d, FAILURE_KEYS)
        for key in ("rotor", "time"):
            if key not in d:
                _bad(f"rotor_failure needs '{key}'")
        rotor = d["rotor"]
        if isinstance(rotor, bool) or not isinstance(rotor, int) or rotor < 0:
            _bad(f"rotor_failure.rotor must be a 0-based actuator index, got {rotor!r}")
        return cls(rotor=rotor, time=_number("rotor_failure.time", d["time"], lo=0),
                   efficiency=_number("rotor_failure.efficiency", d.get("efficiency", 0.0),
                                      lo=0, hi=1))


@dataclass(frozen=True)
class WorldSettings:
    """Everything that makes the world differ from the controller's model, checked."""

    plant_model: str | None = None
    plant_scale: PlantScale = PlantScale()
    actuator_tau: float = 0.0
    wind: Wind | None = None
    sensor_noise: SensorNoise = SensorNoise()
    latency: float = 0.0
    rotor_failure: RotorFailure | None = None

    @classmethod
    def from_config(cls, config) -> "WorldSettings":
        return cls(plant_model=config.plant_model,
                   plant_scale=PlantScale.parse(config.plant_scale),
                   actuator_tau=_number("actuator_tau", config.actuator_tau, lo=0),
                   wind=None if config.wind is None else Wind.parse(config.wind),
                   sensor_noise=(SensorNoise() if config.sensor_noise is None
                                 else SensorNoise.parse(config.sensor_noise)),
                   latency=_number("latency", config.latency, lo=0),
                   rotor_failure=(None if config.rotor_failure is None
                                  else RotorFailure.parse(config.rotor_failure)))

    @property
    def is_identical_twin(self) -> bool:
        """The paper's setting: the plant is the model, and the controller reads the truth."""
        return self == WorldSettings()
