"""The plant: C MuJoCo (``MjData`` + ``mj_step``) with a zero-order hold over the control period."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from .errors import RunDiverged
from .model import Vehicle
from .state import free_joint_to_state, state_to_free_joint


def steps_per_period(timestep: float, period: float) -> tuple[int, float]:
    """Whole integrator steps covering ``period``: (n, dt) with n * dt == period and dt <= timestep.

    The model's own timestep is kept when it divides the period; otherwise the largest dt below it
    that does is used, so the hold never ends mid-step.
    """
    n = max(1, math.ceil(period / timestep - 1e-9))
    return n, period / n


class Plant:
    """The "true" vehicle, stepped by C MuJoCo in float64."""

    def __init__(self, vehicle: Vehicle, control_period: float,
                 model: mujoco.MjModel | None = None):
        self.vehicle = vehicle
        # Its own copy: the timestep is set here, and the world may edit masses and gains.
        self.model = model if model is not None else mujoco.MjModel.from_xml_path(vehicle.path)
        self.substeps, dt = steps_per_period(self.model.opt.timestep, control_period)
        self.model.opt.timestep = dt
        self.data = mujoco.MjData(self.model)
        self.control_period = control_period

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def reset(self, state12: np.ndarray) -> None:
        v = self.vehicle
        mujoco.mj_resetData(self.model, self.data)
        qpos, qvel = state_to_free_joint(np.asarray(state12, dtype=float))
        self.data.qpos[v.qpos_adr:v.qpos_adr + 7] = qpos
        self.data.qvel[v.qvel_adr:v.qvel_adr + 6] = qvel
        mujoco.mj_forward(self.model, self.data)

    @property
    def qpos(self) -> np.ndarray:
        return self.data.qpos.copy()

    @property
    def qvel(self) -> np.ndarray:
        return self.data.qvel.copy()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def state(self) -> np.ndarray:
        """The paper's 12 variables (float64)."""
        v = self.vehicle
        return free_joint_to_state(self.data.qpos[v.qpos_adr:v.qpos_adr + 7],
                                   self.data.qvel[v.qvel_adr:v.qvel_adr + 6])

    def check(self, ctrl: np.ndarray) -> np.ndarray:
        """``ctrl`` as a float array, or ``RunDiverged`` if it is no command for this plant."""
        ctrl = np.asarray(ctrl, dtype=float)
        if ctrl.shape != (self.model.nu,) or not np.all(np.isfinite(ctrl)):
            raise RunDiverged(f"plant got an invalid command {ctrl.tolist()}")
        return ctrl

    def step(self, ctrl: np.ndarray) -> None:
        """Hold ``ctrl`` for one control period."""
        self.data.ctrl[:] = self.check(ctrl)
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
