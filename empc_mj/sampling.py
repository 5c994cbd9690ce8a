"""First-guess control ensembles and the rule that sets their spread.

The spread is part of the feedback law: the update's gain along each direction is
sigma^2 / (sigma^2 + 1) in units of the tolerance rho (see ``update.whitened_anomalies``), so the
prior spread must be a controlled quantity. A spread carried over by a sample estimate random-walks
toward collapse over hundreds of cycles, after which the weakest direction (yaw, for the paper's
vehicle) loses its correction and the loop oscillates. Two rules, both bounded below:

* ``constant`` (default): sigma_k = sigma0 every cycle. This is the paper's first-cycle spread,
  kept; it flies the paper's experiments at the authors' accuracy.
* ``posterior``: sigma_{k+1} = clip(s_k, floor * sigma0, sigma0), where s_k is the RMS over
  actuators of the posterior ensemble's per-actuator spread (paper: "the sampling distribution
  from the posterior control ensemble variances generates the first-guess control input
  perturbations for the next control cycle"). The floor makes collapse impossible.

Perturbations are isotropic in actuator space (after per-actuator scaling). For the paper's
four rotors this is the same distribution as drawing in the four orthogonal rotor modes
(collective, two tilts, yaw) with equal spread per mode, as the authors' code does.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

SPREAD_RULES = ("constant", "posterior")


@dataclass(frozen=True)
class SpreadRule:
    kind: str = "constant"
    sigma0: float = 0.01     # per-actuator spread, in units of ``scale`` (the paper's 0.01)
    floor: float = 0.5       # ``posterior`` only: lower bound as a fraction of sigma0

    def next_sigma(self, sigma, post_std, scale):
        """The prior spread of the next cycle (a scalar, in units of ``scale``)."""
        if self.kind == "constant":
            return jnp.full_like(sigma, self.sigma0)
        s = jnp.sqrt(jnp.mean((post_std / scale) ** 2))
        return jnp.clip(s, self.floor * self.sigma0, self.sigma0)


def sample_prior(key, center, sigma, scale, E, ctrl_lo, ctrl_hi):
    """U_0 ~ N(center, (sigma * scale)^2 I), clipped to the actuator range, shape (E, nu)."""
    eps = jax.random.normal(key, (E, center.shape[0]), center.dtype)
    return jnp.clip(center + sigma * scale * eps, ctrl_lo, ctrl_hi)


def select(U_post, how: str):
    """The command the plant gets from the posterior ensemble (E, nu) -> (nu,)."""
    if how == "median":
        return jnp.median(U_post, axis=0)
    if how == "mean":
        return jnp.mean(U_post, axis=0)
    raise ValueError(f"unknown selection {how!r}")


SELECTIONS = ("median", "mean")
