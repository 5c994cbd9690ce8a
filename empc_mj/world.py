"""The world the controller flies in: the plant grown up.

The plant is C MuJoCo stepping its own ``MjModel``, built from ``plant_model`` (default: the
controller's model) and edited by ``plant_scale``; the controller's model is never touched. Around
it, the world adds what the controller does not know about: wind and its drag (``wind.py``), a
first-order motor lag, a rotor that fails mid-flight, and a sensor that is noisy, biased and late
(``sensor.py``). Everything random is drawn from the run's seed.

With the default settings (``WorldSettings.is_identical_twin``) this is the paper's identical twin,
bit for bit: the plant is stepped exactly as before and the controller reads the true state.
"""

from __future__ import annotations

import math
import mujoco
import numpy as np

from .errors import UserError
from .model import Vehicle, analyse, load_model
from .plant import Plant
from .sensor import Sensor
from .wind import Turbulence, body_drag_coefficients, body_drag_force, has_fluid
from .world_settings import PlantScale, WorldSettings

WIND_STREAM, SENSOR_STREAM = 1, 2     # independent random streams spawned from the run's seed


def vehicle_bodies(model: mujoco.MjModel, root: int) -> list[int]:
    """The free body ``root`` and every body welded below it."""
    bodies = []
    for b in range(1, model.nbody):
        a = b
        while a > 0 and a != root:
            a = model.body_parentid[a]
        if a == root:
            bodies.append(b)
    return bodies


def plant_model(vehicle: Vehicle, scale: PlantScale) -> mujoco.MjModel:
    """The plant's own ``MjModel``: ``vehicle``'s file with ``scale`` applied (body mass,
    inertia and COM; actuator gain and gear)."""
    model = load_model(vehicle.path)
    bodies = vehicle_bodies(model, vehicle.body_id)
    if any(scale.com_offset):
        model = _shift_com(model, vehicle, bodies, np.asarray(scale.com_offset))
    if scale.is_identity:
        return model
    model.body_mass[bodies] *= scale.mass
    model.body_inertia[bodies] *= np.asarray(scale.inertia)
    gain = scale.thrust * np.asarray(scale.rotor_efficiency or (1.0,) * model.nu)
    model.actuator_gainprm[:, 0] *= gain
    model.actuator_biasprm[:, 0] *= gain
    model.actuator_gear[:, 5] *= scale.yaw_moment
    mujoco.mj_setConst(model, mujoco.MjData(model))      # subtree masses and the like
    return model


def _shift_com(model, vehicle: Vehicle, bodies: list[int], offset: np.ndarray):
    """Recompile with every vehicle body's inertial frame moved by ``offset`` (body frame of the
    vehicle): the same shift for each body moves their common COM by it. It goes through MjSpec
    because the compiler's frame shortcuts for a body at its own COM would not hold otherwise."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    root = data.xmat[vehicle.body_id].reshape(3, 3)
    spec = mujoco.MjSpec.from_file(vehicle.path)
    for b in bodies:
        body = spec.bodies[b]
        relative = root.T @ data.xmat[b].reshape(3, 3)
        body.explicitinertial = True
        body.fullinertia = [math.nan] + [0.0] * 5         # diagonal inertia in iquat's frame
        body.mass, body.inertia = model.body_mass[b], model.body_inertia[b]
        body.iquat = model.body_iquat[b]
        body.ipos = model.body_ipos[b] + relative.T @ offset
    return spec.compile()


def _plant_vehicle(settings: WorldSettings, vehicle: Vehicle) -> Vehicle:
    if settings.plant_model is None:
        return vehicle
    plant = analyse(settings.plant_model)
    if plant.actuator_names != vehicle.actuator_names:
        raise UserError(f"{settings.plant_model}: plant_model must have the model's actuators in "
                        f"the same order ({', '.join(vehicle.actuator_names)}), has "
                        f"{', '.join(plant.actuator_names)}")
    return plant


def build_world(config, vehicle: Vehicle) -> "World":
    """The world of ``config`` around the controller's ``vehicle``; bad settings raise one-line
    ``UserError``s before anything is flown."""
    settings = WorldSettings.from_config(config)
    plant_vehicle = _plant_vehicle(settings, vehicle)
    nu = plant_vehicle.nu
    eff = settings.plant_scale.rotor_efficiency
    if eff is not None and len(eff) != nu:
        raise UserError(f"invalid configuration: plant_scale.rotor_efficiency needs one factor "
                        f"per actuator ({nu}), got {len(eff)}")
    failure = settings.rotor_failure
    if failure is not None and failure.rotor >= nu:
        raise UserError(f"invalid configuration: rotor_failure.rotor {failure.rotor} is out of "
                        f"range: the model has actuators 0..{nu - 1}")
    model = plant_model(plant_vehicle, settings.plant_scale)
    if settings.wind is not None:
        coeffs = body_drag_coefficients(model)
        if coeffs is None and not has_fluid(model):
            raise UserError(f"{plant_vehicle.path}: a wind setting needs a model with drag: "
                            "MuJoCo's fluid model (density or viscosity) or an empc_mj_drag "
                            "numeric (see models/README.md)")
        if coeffs is not None and not np.all(np.isfinite(coeffs)):
            raise UserError(f"{plant_vehicle.path}: the empc_mj_drag numeric needs six "
                            "non-negative numbers (linear kx ky kz, quadratic cx cy cz)")
    return World(settings, plant_vehicle, model, config.control_period, config.seed)


class World:
    """The true vehicle and its air, stepped one control period at a time."""

    def __init__(self, settings: WorldSettings, vehicle: Vehicle, model: mujoco.MjModel,
                 control_period: float, seed: int):
        self.settings, self.vehicle = settings, vehicle
        self.plant = Plant(vehicle, control_period, model=model)
        self.model, self.data = self.plant.model, self.plant.data
        self.substeps, self.dt = self.plant.substeps, self.plant.timestep
        streams = [np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(s,)))
                   for s in (WIND_STREAM, SENSOR_STREAM)]
        self.sensor = Sensor(settings.sensor_noise, control_period, streams[1])
        wind = settings.wind
        self.air_mean = np.zeros(3) if wind is None else np.asarray(wind.mean, dtype=float)
        self.turbulence = (Turbulence(wind.turbulence, wind.length_scale,
                                      float(np.linalg.norm(self.air_mean)), self.dt, streams[0])
                           if wind is not None and wind.turbulence > 0 else None)
        self.drag = None if wind is None else body_drag_coefficients(model)
        self.fluid = wind is not None and has_fluid(model)
        self.air_velocity = self.air_mean + (0 if self.turbulence is None
                                             else self.turbulence.value)
        self.lag = (math.exp(-self.dt / settings.actuator_tau)
                    if settings.actuator_tau > 0 else None)
        self.actuation = None                                # (nu,) the lagged command
        self.failure = settings.rotor_failure
        self.failed_at: float | None = None                   # the plant time it took effect
        self.events: list[tuple[float, str]] = []
        self.delay_steps = int(round(settings.latency / self.dt))
        self.delay_phase = (-self.delay_steps) % self.substeps   # substep of the delayed sample
        self._past: dict[int, np.ndarray] = {}                 # plant step index -> true state
        self._steps = 0
        self._initial = None
        self.per_step = (wind is not None or self.lag is not None or self.failure is not None
                         or self.delay_phase != 0)

    # --- the plant's state ----------------------------------------------------------------------
    def reset(self, state12: np.ndarray) -> None:
        """Start a flight at ``state12``: rotors intact and at hover, no past to delay."""
        if self.failed_at is not None:
            self.model.actuator_gainprm[self.failure.rotor, 0] = self._intact[0]
            self.model.actuator_biasprm[self.failure.rotor, 0] = self._intact[1]
        self.failed_at, self.events = None, []
        self.plant.reset(state12)
        self._initial = self.plant.state()
        self.actuation = self.vehicle.trim.copy()
        self._past.clear()
        self._steps = 0

    def state(self) -> np.ndarray:
        """The true state, the paper's 12 variables."""
        return self.plant.state()

    def delayed_state(self, k: int) -> np.ndarray:
        """The true state ``latency`` (rounded to plant steps) before cycle ``k``; before the run
        started, the initial state (the vehicle is taken to have rested there)."""
        if self.delay_steps == 0:
            return self.state()
        n = k * self.substeps - self.delay_steps
        if n <= 0:
            return self._initial.copy()
        for old in [i for i in self._past if i < n]:
            del self._past[old]
        return self._past[n]

    def measure(self, k: int) -> np.ndarray:
        """What the controller receives at cycle ``k``."""
        return self.sensor.measure(self.delayed_state(k))

    # --- one control period ---------------------------------------------------------------------
    def step(self, ctrl: np.ndarray) -> None:
        """Hold ``ctrl`` for one control period."""
        if not self.per_step:
            if self.delay_steps:
                self._past[self._steps] = self.state()
            self.plant.step(ctrl)
            self._steps += self.substeps
            return
        ctrl = self.plant.check(ctrl)
        if self.lag is None:
            self.data.ctrl[:] = ctrl
        for i in range(self.substeps):
            if self.delay_steps and i == self.delay_phase:
                self._past[self._steps] = self.state()
            self._apply_failure()
            self._apply_air()
            if self.lag is not None:
                self.data.ctrl[:] = self.actuation
            mujoco.mj_step(self.model, self.data)
            if self.lag is not None:        # exact first-order response over the step
                self.actuation = ctrl + (self.actuation - ctrl) * self.lag
            self._steps += 1

    def _apply_failure(self) -> None:
        f = self.failure
        if f is None or self.failed_at is not None or self.data.time < f.time - 1e-9:
            return
        self._intact = (self.model.actuator_gainprm[f.rotor, 0],
                        self.model.actuator_biasprm[f.rotor, 0])
        self.model.actuator_gainprm[f.rotor, 0] *= f.efficiency
        self.model.actuator_biasprm[f.rotor, 0] *= f.efficiency
        self.failed_at = float(self.data.time)
        name = self.vehicle.actuator_names[f.rotor]
        self.events.append((self.failed_at, f"rotor {f.rotor} ({name}) fails: "
                                            f"{f.efficiency:.0%} of its force from now on"))

    def _apply_air(self) -> None:
        if self.settings.wind is None:
            return
        gust = self.turbulence.step() if self.turbulence is not None else 0.0
        self.air_velocity = self.air_mean + gust
        if self.fluid:
            self.model.opt.wind[:] = self.air_velocity
        if self.drag is not None:
            v = self.vehicle
            qpos = self.data.qpos[v.qpos_adr:v.qpos_adr + 7]
            qvel = self.data.qvel[v.qvel_adr:v.qvel_adr + 6]
            rotation = np.empty(9)
            mujoco.mju_quat2Mat(rotation, qpos[3:7])
            rotation = rotation.reshape(3, 3)
            # The centre of mass moves with the origin plus the spin about it (w x r, by hand:
            # np.cross costs ten times the rest of this step).
            w, r = qvel[3:6], self.model.body_ipos[v.body_id]
            spin = np.array([w[1] * r[2] - w[2] * r[1], w[2] * r[0] - w[0] * r[2],
                             w[0] * r[1] - w[1] * r[0]])
            v_com = qvel[:3] + rotation @ spin
            self.data.xfrc_applied[v.body_id, :3] = body_drag_force(
                self.drag, rotation, v_com, self.air_velocity)
