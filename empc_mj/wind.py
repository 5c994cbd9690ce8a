"""Air at the vehicle: a turbulence process and the drag it exerts on the plant.

**Turbulence.** Each world axis carries an independent Ornstein-Uhlenbeck process, the
first-order (Dryden-like) model of gusts,

    dw = -w / tau dt + sigma sqrt(2 / tau) dW,      tau = L / V,

stationary with std ``sigma`` and autocorrelation exp(-|lag| / tau). The correlation time is the
time the mean wind takes to carry an eddy of the correlation length L past the vehicle (Taylor's
frozen turbulence), V = |mean wind|, floored at 1 m/s so that still air keeps a finite time.
It is sampled exactly on the plant's grid: w_{n+1} = a w_n + sigma sqrt(1 - a^2) e_n with
a = exp(-dt / tau), e_n ~ N(0, I), starting from the stationary law w_0 ~ N(0, sigma^2 I).

**Drag.** The plant feels the air through one of two laws, both relative to the air velocity w:
- a model with MuJoCo's fluid model (``density`` or ``viscosity`` > 0) gets ``opt.wind = w``, and
  MuJoCo's own fluid forces act (the forecast's model keeps still air);
- a model that declares a body drag, ``<custom><numeric name="empc_mj_drag" data="kx ky kz
  cx cy cz"/></custom>``, gets the force, in the body axes b and applied at the centre of mass,

      F_b = -(k * v_b + c * |v_b| * v_b),      v_b = R^T (v_com - w)      (element-wise),

  a linear rotor-drag term k (N per m/s) and a quadratic body-drag term c (N per (m/s)^2).
  The forecast knows neither: drag is part of the world, not of the controller's model.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

DRAG_NUMERIC = "empc_mj_drag"
MIN_ADVECTION_SPEED = 1.0      # m/s, the floor of V in tau = L / V


class Turbulence:
    """Three independent Ornstein-Uhlenbeck processes (m/s), one step of ``dt`` per ``step()``."""

    def __init__(self, sigma: float, length_scale: float, mean_speed: float, dt: float,
                 rng: np.random.Generator):
        self.sigma = float(sigma)
        self.tau = length_scale / max(float(mean_speed), MIN_ADVECTION_SPEED)
        self.decay = math.exp(-dt / self.tau)
        self.kick = self.sigma * math.sqrt(1.0 - self.decay ** 2)
        self.rng = rng
        self.value = self.sigma * rng.standard_normal(3)           # (3,) stationary start

    def step(self) -> np.ndarray:
        """Advance one plant step; the new gust (3,)."""
        self.value = self.decay * self.value + self.kick * self.rng.standard_normal(3)
        return self.value


def body_drag_coefficients(model: mujoco.MjModel) -> np.ndarray | None:
    """(2, 3) [linear k; quadratic c] from the model's ``empc_mj_drag`` numeric, or None."""
    for i in range(model.nnumeric):
        if model.numeric(i).name == DRAG_NUMERIC:
            data = np.asarray(model.numeric(i).data, dtype=float)
            if data.shape != (6,) or np.any(data < 0) or not np.all(np.isfinite(data)):
                return np.full((2, 3), np.nan)        # world.build_world reports it
            return data.reshape(2, 3)
    return None


def has_fluid(model: mujoco.MjModel) -> bool:
    return model.opt.density > 0 or model.opt.viscosity > 0


def body_drag_force(coeffs: np.ndarray, rotation: np.ndarray, v_com: np.ndarray,
                    air: np.ndarray) -> np.ndarray:
    """World-frame drag force (3,) on a body with rotation ``rotation`` (3, 3, body -> world)
    moving at ``v_com`` (3,) through air moving at ``air`` (3,): the module's F_b, rotated."""
    v_b = rotation.T @ (v_com - air)
    f_b = -(coeffs[0] * v_b + coeffs[1] * np.abs(v_b) * v_b)
    return rotation @ f_b
