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
import numpy as np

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


def exact_moments(eps):
    """The draws (E, d) moved to second-order exact sampling: their sample mean exactly 0 and
    their sample covariance (ddof 1) exactly I. With the centred draws' thin QR factorisation
    Q R (R's diagonal made positive), eps' = sqrt(E - 1) Q = (eps - mean) L^{-T} for L L^T their
    sample covariance; the QR stays accurate in float32 where that covariance is ill-conditioned
    (E near d). The ensemble update's gain is a ratio of sample covariances; with C_uu exact,
    only the forecast's own curvature and noise remain in it, not the draw's chance imbalance
    between directions. Needs E > d (``EMPC``'s check)."""
    centred = eps - eps.mean(axis=0)                                     # (E, d)
    Q, R = jnp.linalg.qr(centred)                                        # (E, d), (d, d)
    sign = jnp.where(jnp.diagonal(R) < 0, -1.0, 1.0).astype(eps.dtype)   # (d,)
    return jnp.sqrt(jnp.asarray(eps.shape[0] - 1, eps.dtype)) * Q * sign


def _draws(key, shape, dtype, exact):
    """N(0, I) draws (E, ..., k), moment-exact over the flattened (..., k) when ``exact``."""
    eps = jax.random.normal(key, shape, dtype)
    if not exact:
        return eps
    return exact_moments(eps.reshape(shape[0], -1)).reshape(shape)


def sample_prior(key, center, sigma, P, E, ctrl_lo, ctrl_hi, exact=False):
    """U_0 = center + sigma * eps P^T, eps ~ N(0, I_k), clipped to the actuator range: (E, nu).

    P (nu, k) is the perturbation basis (``Vehicle.perturbation``); the identity gives
    i.i.d. N(0, sigma^2) per actuator. ``exact``: the draws' sample moments made exact
    (``exact_moments``).
    """
    eps = _draws(key, (E, P.shape[1]), center.dtype, exact)              # (E, k)
    return jnp.clip(center + sigma * eps @ P.T, ctrl_lo, ctrl_hi)


def sample_knots(key, center, sigma, P, E, ctrl_lo, ctrl_hi, exact=False):
    """``sample_prior`` for K piecewise-constant commands: center (K, nu), each member perturbing
    every knot independently, U_0 = center + sigma * eps P^T, eps ~ N(0, I) (E, K, k): (E, K, nu);
    ``exact`` makes the moments of all K k draws together exact.
    """
    eps = _draws(key, (E, *center.shape[:-1], P.shape[1]), center.dtype, exact)  # (E, K, k)
    return jnp.clip(center + sigma * eps @ P.T, ctrl_lo, ctrl_hi)


def actuator_basis(P, B_c):
    """The perturbation basis (nu, nu) over every actuator: the wrench basis P (nu, 4) and an
    orthonormal basis N of the allocation's null space (B_c N = 0, B_c (4, nu) the thrust and
    torque rows), scaled to the mean norm of P's columns, so that sigma means as much rotor
    spread in a direction that moves no wrench as in one that does. On a vehicle with four
    actuators, P itself (there is no null space). NumPy, at build time."""
    nu = P.shape[0]
    _, _, Vt = np.linalg.svd(B_c)                                   # (nu, nu)
    null = Vt[B_c.shape[0]:].T                                      # (nu, nu - 4)
    scale = np.linalg.norm(P, axis=0).mean()
    return np.concatenate([P, scale * null], axis=1) if nu > B_c.shape[0] else P


def shifted_plan(plan, segment: int):
    """The warm start of the next cycle's knots (K, nu): the plan one control period later,
    averaged over each new knot's segment of ``segment`` periods (its piecewise-constant L2
    projection), the last knot held: knot j becomes ((segment - 1) plan_j + plan_{j+1}) /
    segment, i.e. plan_{j+1} when every knot is one period long."""
    later = jnp.concatenate([plan[1:], plan[-1:]])                  # (K, nu)
    return ((segment - 1) * plan + later) / segment


def min_time_member(U, U_post, Z_all, goal, reach_mae, angle_mask):
    """The paper's minimum-time selection ("Control Selection": keep the whole forecast, pick
    the member whose state performs best earliest): the index of the posterior member whose
    forecast first comes within ``reach_mae`` of the goal (the 12-variable mean absolute error,
    angles wrapped), ties broken by the MAE at the horizon; -1 when none reaches it.

    The posterior members' forecasts are not run: they come from the prior's through the
    ensemble's own linear model, the paper's forward Gaussian process G = C_zu C_uu^{-1}:
    Z+_e = Z_e + G (u+_e - u_e).

    U, U_post: (E, m) prior and posterior controls; Z_all: (E, N, 12) the prior's forecast;
    goal: (12,); angle_mask: (12,) bool. Returns () int32.
    """
    E, N, O = Z_all.shape
    A = U - U.mean(axis=0)                                          # (E, m)
    Zf = Z_all.reshape(E, N * O)
    G_T = jnp.linalg.solve(A.T @ A, A.T @ (Zf - Zf.mean(axis=0)))  # (m, N O) = G^T
    Z_post = (Zf + (U_post - U) @ G_T).reshape(E, N, O)             # (E, N, 12)
    d = goal - Z_post
    d = jnp.where(angle_mask, jnp.pi - jnp.mod(jnp.pi - d, 2 * jnp.pi), d)
    mae = jnp.mean(jnp.abs(d), axis=-1)                             # (E, N)
    reached = mae < reach_mae
    first = jnp.where(reached.any(axis=1), jnp.argmax(reached, axis=1), N)   # (E,)
    score = first + mae[:, -1] / (1.0 + mae[:, -1])                 # earliest, then closest
    best = jnp.argmin(score)
    return jnp.where(first[best] < N, best, -1).astype(jnp.int32)


def select(U_post, how: str, keep=None):
    """The command the plant gets from the posterior ensemble (E, ...) -> (...); with ``keep``
    (E,) bool, from the kept members only (``update.finite_members``)."""
    if how not in ("median", "mean"):     # min_time is the controller's own
        raise ValueError(f"unknown selection {how!r}")
    if keep is None:
        return jnp.median(U_post, axis=0) if how == "median" else jnp.mean(U_post, axis=0)
    kept = jnp.where(keep.reshape(-1, *[1] * (U_post.ndim - 1)), U_post, jnp.nan)
    return jnp.nanmedian(kept, axis=0) if how == "median" else jnp.nanmean(kept, axis=0)


def kept_std(U_post, keep=None):
    """The posterior spread per actuator (nu,) over the kept members (all when ``keep`` is
    None)."""
    if keep is None:
        return jnp.std(U_post, axis=0, ddof=1)
    kept = jnp.where(keep.reshape(-1, *[1] * (U_post.ndim - 1)), U_post, jnp.nan)
    return jnp.nanstd(kept, axis=0, ddof=1)


SELECTIONS = ("median", "mean", "min_time")   # min_time: EMPC's, ``min_time_member``
