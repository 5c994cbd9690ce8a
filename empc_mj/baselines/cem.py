"""The cross-entropy method (de Boer, Kroese, Mannor & Rubinstein 2005, "A tutorial on the
cross-entropy method", Ann. Oper. Res. 134), on EMPC's forecast, prior and objective.

The search runs in the prior's own coordinates eps (u = centre + sigma P eps, clipped): the
first iteration draws eps ~ N(0, I), EMPC's first-guess distribution; each iteration scores its
members with EMPC's performance index J (``common.objective``), keeps the ``elite_fraction``
lowest, and refits a diagonal Gaussian N(m, diag(s^2)) to the elites' eps (sample mean and
ddof = 1 std, floored at ``std_min``); the next iteration samples from it. The applied command is
the last refit's mean, centre + sigma P m, and the next cycle is centred on it.

The compute budget equals EMPC's: the E rollouts of a cycle are split across the iterations
(E = 100 and 2 iterations -> 50 + 50; when E is not divisible the first iteration takes the
remainder, e.g. 34 + 33 + 33), so every controller forecasts E members x N periods per cycle.
Equal shares run as one ``lax.scan`` over the iterations (one compiled forecast); unequal ones
compile a second forecast for the first iteration.

Options (``controller_options``), with their sources:

* ``iterations`` (default 2): refits per cycle. MuJoCo MPC's and hydrax's CEM refit once per
  planning step and warm-start across steps; de Boer et al. iterate to convergence. With one
  held command per cycle and the prior redrawn around the applied command every cycle, the
  refits must happen within the cycle; two keep 50 members and 5 elites per refit at E = 100
  (a 4-D diagonal Gaussian from fewer elites is mostly noise). Measured on the climb (E = 100,
  noise_scale 20): 2, 3 and 4 iterations settle at 15.0, 14.25 and 13.25 s, final errors
  0.018, 0.013, 0.024 m; 3 (34 + 33 + 33) costs a second compile.
* ``elite_fraction`` (default 0.1): elites per iteration max(2, floor(0.1 n)), MuJoCo MPC's
  default ``n_elite = max(num_trajectories / 10, 2)`` (mjpc/planners/cross_entropy/planner.cc).
* ``std_min`` (default 0.1): floor on the refit std, in units of the prior sigma; MuJoCo MPC's
  and hydrax's CEM floor the std likewise (``std_min`` / ``sigma_min``) so that it cannot
  collapse on a handful of elites.
* ``noise_scale`` (default [1, 3, 10, 30]): the first iteration's std, in units of the prior
  sigma (1 is EMPC's own first guess), or a list: the first iteration's members in equal
  groups, one per scale (``common.member_scales``). The groups give both reach (30 sigma, 0.3 N
  per rotor on the paper's vehicle, for the climb's first seconds) and precision (1 sigma, for
  the waypoints' 1e-3 criterion); the refit then averages the elites. A single scale of 20
  settles the climb but reaches no waypoint; [1, 3, 10] (no 30) loses the climb. The
  objective's C_uu keeps the prior sigma whatever the scale.
* ``knots`` (default 2 from a run's config, where two segments of whole forecast steps fit its
  horizon; else 1, and the config's ``control_knots`` where set): the plan's two commands,
  warm started by the last plan shifted a period. With the held command (1) the grouped
  scales lost two climbs of five (seeds 3 and 4); with 2 knots every seed settles and every
  waypoint square is completed (docs/compare.md, "Tuning").

``CycleInfo.posterior_std`` is the std (ddof = 1) of the last iteration's elite commands;
``weakest_singular`` comes from the first iteration, the one drawn from EMPC's prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..controller_base import (SamplingController, cycle_info, fraction, option, positive_int,
                               positive_number)
from .common import (SamplerParams, check_shares, member_scales, member_shares,
                     next_plan_state, noise_scale_option, objective, scored_forecast)


@dataclass(frozen=True)
class CEMParams(SamplerParams):
    noise_scale: float | tuple[float, ...] = noise_scale_option((1.0, 3.0, 10.0, 30.0))
    default_knots = 2       # two knots, warm started, where they fit the run's horizon
    iterations: int = option(2, positive_int, "refits per cycle; the E rollouts are split across")
    elite_fraction: float = option(0.1, fraction, "elites per iteration, at least 2")
    std_min: float = option(0.1, positive_number,
                            "floor of the refit std, units of the prior sigma")

    @property
    def sizes(self) -> tuple[int, ...]:
        """Members per iteration, summing to E; the first takes the remainder."""
        return member_shares(self.ensemble, self.iterations)

    def elites(self, n: int) -> int:
        return min(n, max(2, int(self.elite_fraction * n + 1e-9)))

    def checked(self, name: str) -> "CEMParams":
        check_shares(name, self.ensemble, self.iterations, "iteration")
        return self


def refit(eps, J, n_elite: int, std_min: float):
    """Mean and std (ddof = 1, floored) of the ``n_elite`` lowest-cost rows of eps (n, k)."""
    _, idx = jax.lax.top_k(-J, n_elite)
    elite = eps[idx]
    return elite.mean(axis=0), jnp.maximum(elite.std(axis=0, ddof=1), std_min), idx


class CEM(SamplingController):
    name = "cem"
    params_type = CEMParams

    def build_cycle(self, sh):
        p = self.params
        sizes = p.sizes
        k = sh.P.shape[1]

        def to_ctrl(center, sigma, eps):          # (..., [K,] k) -> (..., [K,] nu)
            return jnp.clip(center + sigma * eps @ sh.P.T, sh.lo, sh.hi)

        def cycle(state, qpos, qvel, goal, key, phys=None):
            c, s = state.center, state.sigma            # c (nu,), or (K, nu) with knots
            shape = (*c.shape[:-1], k)                  # each member's eps: ([K,] k)

            def iteration(m, sd, kk, n, scale=None):
                z = jax.random.normal(kk, (n, *shape), c.dtype)
                if scale is not None:                   # a list of scales: one per group
                    z = z * jnp.asarray(scale, c.dtype).reshape((n,) + (1,) * len(shape))
                eps = m + sd * z
                U = to_ctrl(c, s, eps)
                Z_all = sh.forecast(qpos, qvel, U, phys)                   # (n, N, 12)
                Z = Z_all[:, -1, :]                                        # (n, 12)
                J = objective(U, *scored_forecast(p, Z_all, goal), sh.rho, c, s, sh.P_pinv)
                m, sd, idx = refit(eps, J, p.elites(n), p.std_min)
                return (m, sd), (U[idx], Z)

            def body(carry, kk):
                return iteration(*carry, kk, sizes[-1])

            keys = jax.random.split(key, p.iterations)
            grouped = np.ndim(p.noise_scale) > 0
            first_sd = 1.0 if grouped else p.noise_scale
            carry = (jnp.zeros(shape, c.dtype), jnp.full(shape, first_sd, c.dtype))
            if sizes[0] == sizes[-1] and not grouped:   # equal shares: one scan, one forecast
                carry, (U_elites, Zs) = jax.lax.scan(body, carry, keys)
                Z_prior, U_elite = Zs[0], U_elites[-1]
                Z_all = Zs.reshape(-1, Zs.shape[-1])
            else:               # iteration 0 alone: the remainder of E, or grouped scales
                scale = member_scales(p.noise_scale, sizes[0]) if grouped else None
                carry, (U_elite, Z_prior) = iteration(*carry, keys[0], sizes[0], scale)
                Z_all = Z_prior
                if p.iterations > 1:
                    carry, (U_elites, Zs) = jax.lax.scan(body, carry, keys[1:])
                    U_elite = U_elites[-1]
                    Z_all = jnp.concatenate([Z_prior, Zs.reshape(-1, Zs.shape[-1])], axis=0)
            plan = to_ctrl(c, s, carry[0])                                   # ([K,] nu)
            ctrl, post_std, new_state = next_plan_state(p, state, plan,
                                                        jnp.std(U_elite, axis=0, ddof=1), sh.P,
                                                        self.spec.periods)
            info = cycle_info(post_std, s, Z_all, Z_prior, sh.rho,
                              count_dropped=p.drop_non_finite)
            return ctrl, new_state, info

        return cycle
