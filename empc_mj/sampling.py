"""First-guess control ensembles and the rule that sets their spread.

The spread is part of the feedback law: the update's gain along each direction is
sigma^2 / (sigma^2 + 1) in units of the tolerance rho (see ``update.whitened_anomalies``), so the
prior spread must be a controlled quantity. A spread carried over by a sample estimate random-walks
toward collapse over hundreds of cycles, after which the weakest direction (yaw, for the paper's
vehicle) loses its correction and the loop oscillates. Two rules, both bounded below:

* ``constant`` (default): sigma_k = sigma0 every cycle. This is the paper's first-cycle spread,
  kept; it flies the paper's experiments at the authors' accuracy.
* ``posterior``: sigma_{k+1} = clip(s_k, floor * sigma0, sigma0), where s_k is the posterior
  ensemble's spread in the same units (total posterior variance over trace(P P^T), i.e. the RMS
  per-rotor spread on the paper's vehicle; paper: "the sampling distribution from the posterior
  control ensemble variances generates the first-guess control input perturbations for the next
  control cycle"). The floor makes collapse impossible.

Perturbations are drawn in wrench space: u = center + sigma * P eps, eps ~ N(0, I_4), with the
vehicle's perturbation basis P = B_c^+ diag(M_c a_ref) (``model.analyse``): each of the four
controllable directions (collective thrust, roll, pitch and yaw torque) gets the body acceleration
that sigma excites on the paper's vehicle (a_ref per unit sigma), whatever the vehicle's mass,
inertia, rotor count or actuator set. On the paper's quadrotor P P^T = I, so this is exactly the
authors' sampling: sigma per rotor, equal spread in the four orthogonal rotor modes
(collective, two tilts, yaw).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

SPREAD_RULES = ("constant", "posterior")


@dataclass(frozen=True)
class SpreadRule:
    kind: str = "constant"
    sigma0: float = 0.01     # spread in units of the paper's per-rotor spread (the paper's 0.01)
    floor: float = 0.5       # ``posterior`` only: lower bound as a fraction of sigma0

    def next_sigma(self, sigma, post_std, P):
        """The prior spread of the next cycle (a scalar, in units of the basis ``P`` (nu, k))."""
        if self.kind == "constant":
            return jnp.full_like(sigma, self.sigma0)
        s = jnp.sqrt(jnp.sum(post_std ** 2) / jnp.sum(P ** 2))
        return jnp.clip(s, self.floor * self.sigma0, self.sigma0)


def sample_prior(key, center, sigma, P, E, ctrl_lo, ctrl_hi):
    """U_0 = center + sigma * eps P^T, eps ~ N(0, I_k), clipped to the actuator range: (E, nu).

    P (nu, k) is the perturbation basis (``Vehicle.perturbation``); the identity gives
    i.i.d. N(0, sigma^2) per actuator.
    """
    eps = jax.random.normal(key, (E, P.shape[1]), center.dtype)          # (E, k)
    return jnp.clip(center + sigma * eps @ P.T, ctrl_lo, ctrl_hi)


def sample_knots(key, center, sigma, P, E, ctrl_lo, ctrl_hi):
    """``sample_prior`` for K piecewise-constant commands: center (K, nu), each member perturbing
    every knot independently, U_0 = center + sigma * eps P^T, eps ~ N(0, I) (E, K, k): (E, K, nu).
    """
    eps = jax.random.normal(key, (E, *center.shape[:-1], P.shape[1]), center.dtype)  # (E, K, k)
    return jnp.clip(center + sigma * eps @ P.T, ctrl_lo, ctrl_hi)


def shifted_plan(plan, segment: int):
    """The warm start of the next cycle's knots (K, nu): the plan one control period later,
    averaged over each new knot's segment of ``segment`` periods (its piecewise-constant L2
    projection), the last knot held: knot j becomes ((segment - 1) plan_j + plan_{j+1}) /
    segment, i.e. plan_{j+1} when every knot is one period long."""
    later = jnp.concatenate([plan[1:], plan[-1:]])                  # (K, nu)
    return ((segment - 1) * plan + later) / segment


def select(U_post, how: str):
    """The command the plant gets from the posterior ensemble (E, nu) -> (nu,)."""
    if how == "median":
        return jnp.median(U_post, axis=0)
    if how == "mean":
        return jnp.mean(U_post, axis=0)
    raise ValueError(f"unknown selection {how!r}")


SELECTIONS = ("median", "mean")
