"""What the sampling baselines share with EMPC, so that only the update rule differs.

* The forecast, the state and the interface: the controllers' scaffold
  (``controller_base.SamplingController``), with the run's ``ForecastSpec`` (same MJX model,
  grid and horizon).
* The plan: ``knots`` piecewise-constant commands over the horizon (``sampling.sample_knots``),
  the plant getting the chosen plan's first and the next cycle's first guess centred on that plan
  shifted by one period (``sampling.shifted_plan``), as MuJoCo MPC's and hydrax's samplers warm
  start their splines; ``knots = 1`` holds one command over the horizon, as the paper's EMPC.
* The first guess: ``sampling.sample_prior`` (or ``sample_knots``) with the vehicle's
  perturbation basis P and the spread rule's sigma, centred on the last plan (the trim on the
  first cycle).
* The passes (MPPI and predictive sampling, ``RefiningParams``): ``iterations`` draws within
  the cycle, each centred on the last one's plan at ``anneal`` times its spread, the E
  rollouts split across them (``sampling_cycle``); CEM refits its own way.
* The objective: EMPC's own performance index (``update.empc_update``'s docstring),

      J(u) = 1/2 ||z - z_hat_N(u)||^2_{C_zz^-1} + 1/2 ||u - u_bar||^2_{C_uu^-1},

  or, with ``cost = "running"`` (and always with ``objective: trajectory``, whose goal is one
  reference state per period), the first term summed over every period's forecast state,
  1/2 sum_n ||z_n - z_hat_n(u)||^2_{C_zz^-1}: the running cost of MuJoCo MPC's and hydrax's
  samplers, which knots need (a terminal cost alone lets the later knots undo any first one).

  Here C_zz = diag(rho^2) (angle errors wrapped to (-pi, pi]), u_bar the prior mean (the centre)
  and C_uu = sigma^2 P P^T the prior covariance. P is (nu, 4): for more than four actuators
  C_uu is rank-deficient and its pseudo-inverse is used,
  (u - u_bar)^T C_uu^+ (u - u_bar) = ||P^+ (u - u_bar)||^2 / sigma^2, which for an unclipped
  sample u = u_bar + sigma P eps is exactly ||eps||^2 (``objective``); with knots the prior
  term sums over them (each knot is an independent draw).

A baseline's hyper-parameters are the ``option`` fields of its params class, set from
``RunConfig.controller_options`` (``ControllerParams.from_config``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..controller_base import (ControllerParams, ControllerState, cycle_info, one_of, option,
                               positive_int, positive_number, positive_numbers)
from ..errors import UserError
from ..sampling import sample_knots, sample_prior, shifted_plan
from ..state import ANGLE_MASK, wrap_error


def noise_scale_option(default=20.0):
    """The sampling spread's option; its default is each algorithm's, from the tuning sweep
    (docs/compare.md, "Tuning"): 1 is EMPC's own first guess, which no baseline flies."""
    return option(default, positive_numbers, "sampling spread as a multiple of the prior sigma "
                  "(1: EMPC's first guess), or a list: the members split into equal groups, "
                  "one per scale; the objective's C_uu keeps the prior sigma")


def member_scales(noise_scale, E: int) -> np.ndarray:
    """Each member's sampling scale (E,): ``noise_scale`` for all, or a list of L scales over L
    contiguous groups of members, group sizes differing by at most one (member e gets scale
    ``floor(e L / E)``): a draw that reaches far and one that refines near the goal in the
    same ensemble."""
    scales = np.atleast_1d(np.asarray(noise_scale, dtype=float))
    return scales[(np.arange(E) * len(scales)) // E]


@dataclass(frozen=True)
class SamplerParams(ControllerParams):
    """What every sampling baseline adds to the shared params; each algorithm's own options
    follow in its subclass."""

    noise_scale: float | tuple[float, ...] = noise_scale_option()   # units of the prior sigma
    knots: int = option(1, positive_int, "piecewise-constant commands over the horizon, warm "
                        "started by the last plan shifted a period (1: one held command); "
                        "must divide horizon_steps; from a config, the config's "
                        "control_knots, else the algorithm's default_knots where they fit")
    cost: str = option("terminal", one_of("terminal", "running"),
                       "the goal's error at the horizon's end, or summed over every period")
    per_period_goal: bool = False               # objective trajectory: a goal per period

    default_knots = 1       # where the config sets no control_knots and this K fits the horizon

    @classmethod
    def config_defaults(cls, config) -> dict:
        if config.control_knots > 1:
            return {"knots": config.control_knots}
        return {"knots": cls.default_knots} if fits_horizon(config, cls.default_knots) else {}

    @classmethod
    def from_config(cls, config) -> "SamplerParams":
        params = super().from_config(config)
        K, N = params.knots, config.horizon_steps
        if not fits_horizon(config, K):
            raise UserError(f"invalid configuration: controller_options {config.controller}."
                            f"knots must divide horizon_steps ({N}) into segments of whole "
                            f"forecast steps, got {K}")
        return dataclasses.replace(params, per_period_goal=config.objective == "trajectory")


def fits_horizon(config, knots: int) -> bool:
    """Whether ``knots`` split the config's horizon into equal segments of whole forecast
    steps (a knot may not end inside a step)."""
    from ..forecast import ForecastSpec
    N = config.horizon_steps
    step = ForecastSpec(config.control_period, N, config.forecast_max_dt).periods_per_step
    return N % knots == 0 and (N // knots) % step == 0


def objective(U, Z_hat, goal, rho, center, sigma, P_pinv, angle_mask=ANGLE_MASK):
    """EMPC's performance index per member, J (E,) (see the module docstring).

    U (E, nu) commands, or (E, K, nu) knots; Z_hat (E, 12) terminal forecasts, or (E, N, 12)
    every period's (a running cost); goal (12,), or (N, 12) one per period; rho (12,), center
    (nu,) or (K, nu) the prior mean, sigma () the prior spread, P_pinv (k, nu) the
    pseudo-inverse of the basis. A member whose forecast or cost is not finite gets J = +inf
    (never selected, zero weight).
    """
    D = wrap_error(Z_hat - goal, jnp.asarray(angle_mask)) / rho          # (E, [N,] 12) whitened
    D = D.reshape(U.shape[0], -1)
    eps = ((U - center) @ P_pinv.T / sigma).reshape(U.shape[0], -1)       # (E, K k)
    J = 0.5 * jnp.sum(D * D, axis=1) + 0.5 * jnp.sum(eps * eps, axis=1)
    return jnp.where(jnp.isfinite(J), J, jnp.inf)


def sample_ensemble(key, center, sigma, P, E, lo, hi, nominal: bool, noise_scale=1.0):
    """The first guess (``sampling.sample_prior``, or ``sample_knots`` for a centre (K, nu), at
    ``noise_scale`` times the prior sigma, or one scale per group of members
    (``member_scales``), or each member's own as a JAX array (E,) (an annealed pass's); 1 is
    EMPC's own draw): (E, nu) or (E, K, nu); with ``nominal`` member 0 is the centre itself
    (predictive sampling's unperturbed candidate)."""
    sample = sample_knots if center.ndim == 2 else sample_prior
    if np.ndim(noise_scale) == 0:
        scale = float(noise_scale)
    else:                                        # (E, 1[, 1]): broadcast over [knots,] nu
        if not isinstance(noise_scale, jax.Array):      # a list of groups' scales
            noise_scale = member_scales(noise_scale, E)
        scale = jnp.asarray(noise_scale, center.dtype).reshape((E,) + (1,) * center.ndim)
    U = sample(key, center, scale * sigma, P, E, lo, hi)
    if nominal:
        U = U.at[0].set(jnp.clip(center, lo, hi))
    return U


def scored_forecast(params, Z_all, goal):
    """(the forecast states the cost reads, their goal): the horizon's end (E, 12) against the
    goal (12,), or every period (E, N, 12) against the goal held or one per period (N, 12)."""
    goal = jnp.asarray(goal, Z_all.dtype)
    if params.per_period_goal:
        return Z_all, goal.reshape(Z_all.shape[1:])
    return (Z_all, goal) if params.cost == "running" else (Z_all[:, -1, :], goal)


def next_plan_state(params, state, plan, plan_std, P, periods: int):
    """(the plant's command (nu,), its spread (nu,), the next state) from the chosen plan,
    (nu,) or (K, nu) over a horizon of ``periods``: the first knot, and the plan shifted by a
    period as the next centre."""
    if plan.ndim == 1:
        ctrl, post_std, center = plan, plan_std, plan
    else:
        segment = periods // plan.shape[0]                # control periods per knot
        ctrl, post_std, center = plan[0], plan_std[0], shifted_plan(plan, segment)
    sigma = params.spread.next_sigma(state.sigma, post_std, P)
    return ctrl, post_std, ControllerState(center=center, sigma=sigma)


@dataclass(frozen=True)
class RefiningParams(SamplerParams):
    """The options of a sampler that may search again within the cycle (MPPI, predictive
    sampling): ``iterations`` passes, each drawn around the last pass's plan at ``anneal``
    times the last pass's spread, the E rollouts split across them."""

    iterations: int = option(5, positive_int, "sampling passes per cycle, each centred on the "
                             "last pass's plan; the E rollouts are split across them (1: one "
                             "pass, the algorithm as published)")
    anneal: float = option(0.4, positive_number, "each pass's spread as a multiple of the "
                           "last pass's")

    @property
    def sizes(self) -> tuple[int, ...]:
        """Members per pass (``member_shares``)."""
        return member_shares(self.ensemble, self.iterations)

    def checked(self, name: str) -> "RefiningParams":
        check_shares(name, self.ensemble, self.iterations, "pass")
        return self


def member_shares(ensemble: int, parts: int) -> tuple[int, ...]:
    """E members split over ``parts`` passes or iterations, summing to E, the first taking the
    remainder: 100 over 3 -> (34, 33, 33)."""
    q, r = divmod(ensemble, parts)
    return (q + r,) + (q,) * (parts - 1)


def check_shares(name: str, ensemble: int, parts: int, per: str) -> None:
    """One ``UserError`` line where ``iterations`` leaves a share of fewer than 2 members."""
    if min(member_shares(ensemble, parts)) < 2:
        raise UserError(f"invalid configuration: controller_options {name}.iterations = "
                        f"{parts} leaves fewer than 2 of the {ensemble} members per {per}")


def sampling_cycle(params, sh, choose, nominal: bool, periods: int):
    """The cycle of a sampler that draws, forecasts, scores and chooses (MPPI, predictive
    sampling): ``choose(U, J) -> (plan, plan_std)`` picks the plan from the members' flattened
    plans U (n, K nu) and their costs J (n,); only ``choose`` differs between the algorithms.

    With ``iterations`` > 1 (``RefiningParams``) the search is annealed within the cycle, as
    DIAL-MPC anneals MPPI (Xue et al. 2024, arXiv:2409.15610) and as hydrax's samplers iterate:
    pass i draws its share of the E members around pass i - 1's plan (the first around the
    prior's centre) at ``noise_scale`` x ``anneal``^i times the prior sigma, and the last pass's
    plan is applied. Every pass scores with the same J, whose prior term stays the cycle's
    first guess (centre and sigma), so the passes' costs compare; with ``nominal`` each pass's
    member 0 is the last plan, and predictive sampling's J never rises from pass to pass.
    """
    passes, sizes = params.iterations, params.sizes

    def cycle(state, qpos, qvel, goal, key, phys=None):
        shape = state.center.shape                                         # ([K,] nu)

        def search(center, key, n, scale):
            U = sample_ensemble(key, center, state.sigma, sh.P, n, sh.lo, sh.hi, nominal,
                                scale)                                     # (n, [K,] nu)
            Z_all = sh.forecast(qpos, qvel, U, phys)                       # (n, N, 12)
            Z_cost, scored_goal = scored_forecast(params, Z_all, goal)
            J = objective(U, Z_cost, scored_goal, sh.rho, state.center, state.sigma, sh.P_pinv)
            plan, plan_std = choose(U.reshape(n, -1), J)                   # (K nu,), (K nu,)
            return plan.reshape(shape), plan_std.reshape(shape), Z_all[:, -1, :]

        if passes == 1:
            plan, plan_std, Z_hat = search(state.center, key, sizes[0], params.noise_scale)
            Z_prior = Z_hat
        else:
            keys = jax.random.split(key, passes)
            scales = jnp.asarray(np.stack([member_scales(params.noise_scale, sizes[-1])
                                           * params.anneal ** i for i in range(passes)]),
                                 state.center.dtype)                       # (passes, n)

            def body(center, xs):
                plan, plan_std, Z_hat = search(center, xs[0], sizes[-1], xs[1])
                return plan, (plan_std, Z_hat)

            first = 0 if sizes[0] == sizes[-1] else 1   # equal shares: one scan, one forecast
            plan, Z_prior = state.center, None
            if first:                  # the remainder of E: the first pass compiled on its own
                plan, _, Z_prior = search(plan, keys[0], sizes[0],
                                          member_scales(params.noise_scale, sizes[0]))
            plan, (stds, Zs) = jax.lax.scan(body, plan, (keys[first:], scales[first:]))
            plan_std = stds[-1]
            Z_hat = Zs.reshape(-1, Zs.shape[-1])                           # (E [- n_0], 12)
            if first:
                Z_hat = jnp.concatenate([Z_prior, Z_hat], axis=0)          # (E, 12)
            else:
                Z_prior = Zs[0]                                            # (n_0, 12)
        ctrl, post_std, new_state = next_plan_state(params, state, plan, plan_std, sh.P,
                                                    periods)
        info = cycle_info(post_std, state.sigma, Z_hat, Z_prior, sh.rho,
                          count_dropped=params.drop_non_finite)
        return ctrl, new_state, info

    return cycle
