"""What the controller receives: the true state plus white noise and a random-walking bias.

    y_k = x(t_k - latency) + b_k + v_k,   v_k ~ N(0, diag(sigma^2)),
    b_{k+1} = b_k + sqrt(dT) diag(walk) e_k,   b_0 = 0,  e_k ~ N(0, I)

with sigma and walk per variable group (``world_settings.SensorNoise``). The delay is the
world's (``World.delayed_state``), since only the plant knows its past between cycles. With no
noise and no bias the measurement is the true state itself, the same array.
"""

from __future__ import annotations

import numpy as np

from .state import EULER, wrap_angle
from .world_settings import SensorNoise


class Sensor:
    def __init__(self, noise: SensorNoise, control_period: float, rng: np.random.Generator):
        self.sigma = np.asarray(noise.sigma)                  # (12,)
        self.walk = np.asarray(noise.walk) * np.sqrt(control_period)   # (12,) per cycle
        self.bias = np.zeros(12)
        self.rng = rng
        self.exact = noise.is_zero

    def measure(self, state: np.ndarray) -> np.ndarray:
        """The measurement of ``state`` (12,), and the bias advanced one cycle."""
        if self.exact:
            return state
        y = state + self.bias + self.sigma * self.rng.standard_normal(12)
        y[EULER] = wrap_angle(y[EULER])
        self.bias = self.bias + self.walk * self.rng.standard_normal(12)
        return y
