"""MPPI: model predictive path integral control (Williams et al. 2017, "Information theoretic
MPC for model-based reinforcement learning", ICRA), on EMPC's forecast, prior and objective.

Each cycle: draw the first guess U (E, nu) exactly as EMPC does, forecast it, score every member
with EMPC's performance index J (``common.objective``), and apply the exponentially weighted mean

    w_e = exp(-(J_e - min J) / lambda) / sum_f exp(-(J_f - min J) / lambda),   u = sum_e w_e u_e.

Commands are held over the horizon (one knot), so the "shift" of the nominal sequence is the
identity: the next cycle is centred on the applied command, as in EMPC. Rollouts per cycle: E.

Options (``controller_options``):

* ``relative_temperature`` (default 0.01): lambda = 0.01 (max J - min J) over the members, i.e.
  weights exp(-100 (J - min J) / (max J - min J)). J here is in whitened units and spans
  O(1e2..1e6) over a manoeuvre, so no fixed lambda suits every phase; normalising by the cost
  range is the scale-free form of PI^2 (Theodorou, Buchli & Schaal 2010, JMLR 11, which uses
  h = 10, i.e. 0.1 here). Measured on the climb (E = 100): at 0.1 the weights spread over too
  many members (the range is set by the worst ones) and the loop diverged at every noise_scale
  tried (10, 20, 30, 40); 0.01 flies it at noise_scale 20 and 30, 0.003 at 30. MuJoCo MPC's
  MPPI planner uses a fixed lambda = 0.01 (mjpc/planners/mppi/planner.cc) and hydrax's MPPI takes the temperature as a required hyper-parameter (its examples use
  1e-3..0.1); both are for their own O(1) cost scales, so a fixed default is not carried over.
* ``temperature`` (default null): a fixed lambda in units of J instead; setting it overrides
  ``relative_temperature``. lambda -> 0 recovers predictive sampling's argmin.
* ``include_nominal`` (default false): make member 0 the unperturbed centre (as predictive
  sampling does). Williams et al. (and MuJoCo MPC's MPPI) perturb every member.
* ``noise_scale`` (default 20): sample at noise_scale x the prior sigma, or a list (groups of
  members, ``common.member_scales``); 1 is EMPC's own first guess, at which MPPI loses the
  climb. Measured (E = 100; docs/compare.md, "Tuning"): at 20 the climb settles in four seeds of
  five (14.6 s) and the waypoint square is not completed in any; [1, 3, 10] at relative_temperature 1e-4 completes
  the waypoint square in three seeds of three and loses the climb in all three. No setting
  tried does both. The objective's C_uu keeps the prior sigma.

``CycleInfo.posterior_std`` is the weighted spread sqrt(sum_e w_e (u_e - u)^2) per actuator.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ..controller_base import (SamplingController, boolean, optional_positive_number, option,
                               positive_number)
from .common import SamplerParams, single_pass_cycle


@dataclass(frozen=True)
class MPPIParams(SamplerParams):
    relative_temperature: float = option(0.01, positive_number,
                                         "lambda as a fraction of the members' cost range")
    temperature: float | None = option(None, optional_positive_number,
                                       "fixed lambda (units of J)")
    include_nominal: bool = option(False, boolean, "member 0 is the unperturbed centre")


def mppi_weights(J, temperature=None, relative_temperature=0.01):
    """Normalised MPPI weights (E,) from costs J (E,); non-finite costs get weight 0.

    lambda = ``temperature`` if given, else ``relative_temperature`` * (max J - min J) over the
    finite costs. As lambda -> 0 the weights become one-hot on argmin J (ties share equally).
    """
    finite = jnp.isfinite(J)
    j_min = jnp.min(jnp.where(finite, J, jnp.inf))
    if temperature is None:
        spread = jnp.max(jnp.where(finite, J, -jnp.inf)) - j_min
        lam = relative_temperature * spread
    else:
        lam = jnp.asarray(temperature, J.dtype)
    lam = jnp.maximum(lam, jnp.finfo(J.dtype).tiny)
    w = jnp.where(finite, jnp.exp(-(J - j_min) / lam), 0.0)
    return w / jnp.sum(w)


def weighted_command(U, w):
    """u = sum_e w_e u_e and the weighted spread per actuator, (nu,), (nu,)."""
    u = w @ U
    std = jnp.sqrt(jnp.maximum(w @ (U - u) ** 2, 0.0))
    return u, std


class MPPI(SamplingController):
    name = "mppi"
    params_type = MPPIParams

    def build_cycle(self, sh):
        p = self.params

        def choose(U, J):
            return weighted_command(U, mppi_weights(J, p.temperature, p.relative_temperature))

        return single_pass_cycle(p, sh, choose, nominal=p.include_nominal,
                                 periods=self.spec.periods)
