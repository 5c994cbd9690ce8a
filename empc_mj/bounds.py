"""The posterior mean kept inside the actuator range (``empc_update``'s ``bounds="project"``).

The update's posterior is Gaussian in the commands: mean u_bar + Delta* and covariance M. With
A = U~ / sqrt(E-1) (E, n) the prior's control anomalies and S (E, O) the whitened forecast
anomalies,

    Delta* = A^T (I + S S^T)^{-1} S d_bar,     M = A^T (I + S S^T)^{-1} A,

the Kalman step and the posterior covariance of the ensemble's linear model (M = C_uu - K C_zu).
Clipping Delta* to the box [lo, hi] - u_bar keeps each component in range but ignores how the
components trade: a rotor that wants to go below zero is cut off and nothing makes up for it.
The most probable command in the box, the mode of that Gaussian restricted to it, is instead

    Delta = argmin_{l <= Delta <= h} 1/2 (Delta - Delta*)^T M^{-1} (Delta - Delta*),

a projection in the posterior's own metric: a clipped rotor's share moves to the commands the
posterior couples it with. With the commands of a working set W held at their bounds b_W, the
rest follow as the Gaussian's conditional mean, which needs no inverse of M (M is singular
where the prior perturbs fewer directions than there are commands):

    lambda_W = M_WW^{-1} (Delta*_W - b_W),   Delta = Delta* - M_{:W} lambda_W,

lambda the multipliers (M^{-1}(Delta* - Delta), zero off W). The primal active-set method
(Nocedal and Wright, Numerical Optimization, 16.5) finds W from the prior mean Delta = 0,
inside the box: it steps toward the conditional mean until a free command meets its bound,
which joins W, and where the step is whole it frees the member of W whose multiplier has the
wrong sign (pushing a command into its bound). Where Delta* is inside the box the first step is
whole with W empty, and Delta is Delta* bit for bit. Every iterate lies on Delta* + range(M),
the directions the ensemble can move (Delta = 0 does), so the problem is always feasible; more
bounds than the ensemble can hold at once (M_WW singular) are met in least squares by a ridge.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def posterior_covariance(A, S):
    """M = A^T (I + S S^T)^{-1} A (n, n), the posterior covariance of the mean's step, from the
    thin SVD S = V diag(sig) W^T: (I + S S^T)^{-1} = I - V diag(sig^2 / (1 + sig^2)) V^T, so

        M = G^T diag(1 / (1 + sig^2)) G + R^T R,   G = V^T A,  R = A - V G,

    a sum of two positive semidefinite terms. Neither a Cholesky factor of the (E, E) matrix
    I + S S^T nor the difference C_uu - K C_zu is formed: with tolerances of 1e-3 the whitened
    spread reaches sig ~ 1e4, and both would lose M to float32 round-off (the factor fails at a
    condition number of sig^2)."""
    V, sig, _ = jnp.linalg.svd(S, full_matrices=False)                     # (E, k), (k,)
    G = V.T @ A                                                             # (k, n)
    R = A - V @ G                                                           # (E, n)
    return (G.T * (1.0 / (1.0 + sig ** 2))) @ G + R.T @ R


def box_projection(step, M, lower, upper, iterations: int | None = None):
    """Delta (n,): the point of the box [lower, upper] (lower <= 0 <= upper) nearest ``step``
    in the metric M^{-1} (``M`` (n, n) symmetric positive semidefinite), by the primal
    active-set method; each iteration one (n, n) solve, 3 n + 2 of them unless ``iterations``
    (once optimal, an iteration changes nothing)."""
    n = step.shape[0]
    iterations = 3 * n + 2 if iterations is None else iterations
    eye = jnp.eye(n, dtype=M.dtype)
    ridge = 1e3 * jnp.finfo(M.dtype).eps * jnp.trace(M) / n + jnp.finfo(M.dtype).tiny

    def conditional_mean(at_upper, at_lower):
        held = (at_upper | at_lower).astype(M.dtype)                          # (n,) W
        bound = jnp.where(at_upper, upper, lower)
        system = held[:, None] * M * held[None, :] + jnp.diag(1.0 - held) + ridge * eye
        lam = jnp.linalg.solve(system, held * (step - bound))               # 0 off W
        return lam, step - M @ lam

    def iteration(_, carry):
        x, at_upper, at_lower = carry
        held = at_upper | at_lower
        lam, target = conditional_mean(at_upper, at_lower)
        move = target - x
        # The largest fraction of the move that keeps the free commands in the box.
        room = jnp.where(move > 0, (upper - x) / jnp.where(move > 0, move, 1.0),
                         jnp.where(move < 0, (lower - x) / jnp.where(move < 0, move, 1.0),
                                   jnp.inf))
        room = jnp.where(held, jnp.inf, jnp.maximum(room, 0.0))
        blocking = jnp.argmin(room)
        whole = room[blocking] >= 1.0
        # Whole: at the conditional mean; free the held command pushing hardest into its bound.
        wrong = jnp.where(at_upper, -lam, jnp.where(at_lower, lam, 0.0))   # > 0: wrong sign
        worst = jnp.argmax(wrong)
        release = whole & (wrong[worst] > 0)
        freed = (jnp.arange(n) == worst) & release
        # Partial: stop at the first bound met, and hold that command there.
        alpha = jnp.minimum(room[blocking], 1.0)
        hit = (jnp.arange(n) == blocking) & ~whole
        x = jnp.where(whole, target, x + alpha * move)
        x = jnp.where(hit, jnp.where(move > 0, upper, lower), x)
        at_upper = (at_upper & ~freed) | (hit & (move > 0))
        at_lower = (at_lower & ~freed) | (hit & (move < 0))
        return x, at_upper, at_lower

    none = jnp.zeros(n, bool)
    x, _, _ = jax.lax.fori_loop(0, iterations, iteration, (jnp.zeros_like(step), none, none))
    return jnp.clip(x, lower, upper)      # a held command is its bound to the ridge's round-off
