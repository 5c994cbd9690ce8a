"""What the sampling baselines share with EMPC, so that only the update rule differs.

* The forecast, the state and the interface: the controllers' scaffold
  (``controller_base.SamplingController``), with the run's ``ForecastSpec`` (same MJX model,
  grid and horizon); each member's command is held over the horizon, as in the paper.
* The first guess: ``sampling.sample_prior`` with the vehicle's perturbation basis P and the
  spread rule's sigma, centred on the previously applied command (the trim on the first cycle).
* The objective: EMPC's own performance index (``update.empc_update``'s docstring),

      J(u) = 1/2 ||z - z_hat_N(u)||^2_{C_zz^-1} + 1/2 ||u - u_bar||^2_{C_uu^-1},

  with C_zz = diag(rho^2) (angle errors wrapped to (-pi, pi]), u_bar the prior mean (the centre)
  and C_uu = sigma^2 P P^T the prior covariance. P is (nu, 4): for more than four actuators
  C_uu is rank-deficient and its pseudo-inverse is used,
  (u - u_bar)^T C_uu^+ (u - u_bar) = ||P^+ (u - u_bar)||^2 / sigma^2, which for an unclipped
  sample u = u_bar + sigma P eps is exactly ||eps||^2 (``objective``).

A baseline's hyper-parameters are the ``option`` fields of its params class, set from
``RunConfig.controller_options`` (``ControllerParams.from_config``).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ..controller_base import ControllerParams, cycle_info, next_state, option, positive_number
from ..sampling import sample_prior
from ..state import ANGLE_MASK, wrap_error


def noise_scale_option():
    return option(1.0, positive_number, "sampling spread as a multiple of the prior sigma "
                  "(1: EMPC's first guess); the objective's C_uu keeps the prior sigma")


@dataclass(frozen=True)
class SamplerParams(ControllerParams):
    """What every sampling baseline adds to the shared params; each algorithm's own options
    follow in its subclass."""

    noise_scale: float = noise_scale_option()   # sampling spread in units of the prior sigma


def objective(U, Z_hat, goal, rho, center, sigma, P_pinv, angle_mask=ANGLE_MASK):
    """EMPC's performance index per member, J (E,) (see the module docstring).

    U (E, nu) commands, Z_hat (E, 12) terminal forecasts, goal (12,), rho (12,), center (nu,)
    the prior mean, sigma () the prior spread, P_pinv (k, nu) the pseudo-inverse of the basis.
    A member whose forecast or cost is not finite gets J = +inf (never selected, zero weight).
    """
    D = wrap_error(Z_hat - goal, jnp.asarray(angle_mask)) / rho          # (E, 12) whitened
    eps = (U - center) @ P_pinv.T / sigma                                 # (E, k)
    J = 0.5 * jnp.sum(D * D, axis=1) + 0.5 * jnp.sum(eps * eps, axis=1)
    return jnp.where(jnp.isfinite(J), J, jnp.inf)


def sample_ensemble(key, center, sigma, P, E, lo, hi, nominal: bool, noise_scale: float = 1.0):
    """The first guess (``sampling.sample_prior`` at ``noise_scale`` times the prior sigma; 1 is
    EMPC's own draw); with ``nominal`` member 0 is the centre itself (predictive sampling's
    unperturbed candidate)."""
    U = sample_prior(key, center, noise_scale * sigma, P, E, lo, hi)
    if nominal:
        U = U.at[0].set(jnp.clip(center, lo, hi))
    return U


def single_pass_cycle(params, sh, choose, nominal: bool):
    """The cycle of a one-shot sampler (MPPI, predictive sampling): draw the first guess once,
    forecast it, score every member with J, and let ``choose(U, J) -> (ctrl, post_std)`` pick
    the command; only ``choose`` differs between the algorithms."""

    def cycle(state, qpos, qvel, goal, key, phys=None):
        U = sample_ensemble(key, state.center, state.sigma, sh.P, params.ensemble, sh.lo, sh.hi,
                            nominal, params.noise_scale)
        Z_hat = sh.forecast(qpos, qvel, U, phys)[:, -1, :]                 # (E, 12)
        goal = jnp.asarray(goal, U.dtype)
        J = objective(U, Z_hat, goal, sh.rho, state.center, state.sigma, sh.P_pinv)
        ctrl, post_std = choose(U, J)
        info = cycle_info(post_std, state.sigma, Z_hat, Z_hat, sh.rho,
                          count_dropped=params.drop_non_finite)
        return ctrl, next_state(params.spread, state, ctrl, post_std, sh.P), info

    return cycle
