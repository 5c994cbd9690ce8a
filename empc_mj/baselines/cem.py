"""The cross-entropy method (de Boer, Kroese, Mannor & Rubinstein 2005, "A tutorial on the
cross-entropy method", Ann. Oper. Res. 134), on EMPC's forecast, prior and objective.

The search runs in the prior's own coordinates eps (u = centre + sigma P eps, clipped): the
first iteration draws eps ~ N(0, I), exactly EMPC's first guess; each iteration scores its
members with EMPC's performance index J (``common.objective``), keeps the ``elite_fraction``
lowest, and refits a diagonal Gaussian N(m, diag(s^2)) to the elites' eps (sample mean and
ddof = 1 std, floored at ``std_min``); the next iteration samples from it. The applied command is
the last refit's mean, centre + sigma P m, and the next cycle is centred on it.

The compute budget equals EMPC's: the E rollouts of a cycle are split across the iterations
(as evenly as possible, the first iteration taking the remainder: E = 100 and 3 iterations ->
34 + 33 + 33), so every controller forecasts E members x N periods per cycle.

Options (``controller_options``), with their sources:

* ``iterations`` (default 3): refinements per cycle. MuJoCo MPC's and hydrax's CEM run one
  refit per planning step and warm-start across steps; with one held command per cycle and a
  prior redrawn around the applied command each cycle, a few refits within the cycle are what
  make it CEM rather than elite-averaged sampling. de Boer et al. iterate to convergence; three
  keeps >= 33 members per iteration at E = 100.
* ``elite_fraction`` (default 0.1): elites per iteration max(2, round(0.1 n)), MuJoCo MPC's
  default ``n_elite = max(num_trajectories / 10, 2)`` (planners/cross_entropy/planner.cc).
* ``std_min`` (default 0.1): floor on the refit std, in units of the prior sigma; MuJoCo MPC's
  and hydrax's CEM floor the std likewise (``std_min`` / ``sigma_min``) so that it cannot
  collapse on a handful of elites.

``CycleInfo.posterior_std`` is the std (ddof = 1) of the last iteration's elite commands;
``weakest_singular`` comes from the first iteration, the one drawn from EMPC's prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ..errors import UserError
from ..sampling import SpreadRule
from .common import (Option, SamplingController, cycle_info, fraction, next_state, objective,
                     parse_options, positive_int, positive_number, spread_from_config)

OPTIONS = {
    "iterations": Option(3, positive_int, "refits per cycle; the E rollouts are split across"),
    "elite_fraction": Option(0.1, fraction, "elites per iteration, at least 2"),
    "std_min": Option(0.1, positive_number, "floor of the refit std, units of the prior sigma"),
}


@dataclass(frozen=True)
class CEMParams:
    ensemble: int = 100
    rho: tuple[float, ...] = (1e-3,) * 12
    spread: SpreadRule = SpreadRule()
    iterations: int = 3
    elite_fraction: float = 0.1
    std_min: float = 0.1

    @property
    def sizes(self) -> tuple[int, ...]:
        """Members per iteration, summing to E; the first takes the remainder."""
        q, r = divmod(self.ensemble, self.iterations)
        return (q + r,) + (q,) * (self.iterations - 1)

    def elites(self, n: int) -> int:
        return min(n, max(2, int(round(self.elite_fraction * n))))


def params_from_config(config) -> CEMParams:
    o = parse_options("cem", config.controller_options, OPTIONS)
    p = CEMParams(ensemble=config.ensemble, rho=tuple(config.rho),
                  spread=spread_from_config(config), **o)
    if min(p.sizes) < 2:
        raise UserError(f"invalid configuration: controller_options cem.iterations = "
                        f"{p.iterations} leaves fewer than 2 of the {p.ensemble} members per "
                        "iteration")
    return p


def refit(eps, J, n_elite: int, std_min: float):
    """Mean and std (ddof = 1, floored) of the ``n_elite`` lowest-cost rows of eps (n, k)."""
    _, idx = jax.lax.top_k(-J, n_elite)
    elite = eps[idx]
    return elite.mean(axis=0), jnp.maximum(elite.std(axis=0, ddof=1), std_min), idx


class CEM(SamplingController):
    name = "cem"

    def build_cycle(self, sh):
        p = self.params
        sizes = p.sizes
        k = sh.P.shape[1]

        def to_ctrl(center, sigma, eps):
            return jnp.clip(center + sigma * eps @ sh.P.T, sh.lo, sh.hi)

        def cycle(state, qpos, qvel, goal, key):
            c, s = state.center, state.sigma
            goal = jnp.asarray(goal, c.dtype)

            def evaluate(eps):
                U = to_ctrl(c, s, eps)
                Z = sh.forecast(qpos, qvel, U)[:, -1, :]
                return U, Z, objective(U, Z, goal, sh.rho, c, s, sh.P_pinv)

            keys = jax.random.split(key, p.iterations)
            # Iteration 0: EMPC's first guess (sample_prior's draw, unclipped coordinates kept).
            eps0 = jax.random.normal(keys[0], (sizes[0], k), c.dtype)
            U0, Z0, J0 = evaluate(eps0)
            m, sd, idx = refit(eps0, J0, p.elites(sizes[0]), p.std_min)
            U_elite = U0[idx]
            Z_all = Z0
            if p.iterations > 1:
                n = sizes[1]

                def one(carry, kk):
                    m, sd = carry
                    eps = m + sd * jax.random.normal(kk, (n, k), c.dtype)
                    U, Z, J = evaluate(eps)
                    m, sd, idx = refit(eps, J, p.elites(n), p.std_min)
                    return (m, sd), (U[idx], Z)

                (m, sd), (U_elites, Z_rest) = jax.lax.scan(one, (m, sd), keys[1:])
                U_elite = U_elites[-1]
                Z_all = jnp.concatenate([Z0, Z_rest.reshape(-1, Z0.shape[1])], axis=0)
            ctrl = to_ctrl(c, s, m)
            post_std = jnp.std(U_elite, axis=0, ddof=1)
            info = cycle_info(post_std, s, Z_all, Z0, sh.rho, sh.nu)
            return ctrl, next_state(p.spread, state, ctrl, post_std, sh.P), info

        return cycle
