"""MPPI: model predictive path integral control (Williams et al. 2017, "Information theoretic
MPC for model-based reinforcement learning", ICRA), on EMPC's forecast, prior and objective.

Each pass: draw n members exactly as EMPC's first guess, forecast them, score every member with
EMPC's performance index J (``common.objective``), and take the exponentially weighted mean

    w_e = exp(-(J_e - min J) / lambda) / sum_f exp(-(J_f - min J) / lambda),   u = sum_e w_e u_e.

The first pass is centred on the last applied command (the trim on the first cycle), each
later one on the last pass's mean at ``anneal`` times its spread (``common.sampling_cycle``),
and the last mean is applied. With the held command (one knot, the default) the "shift" of the
nominal sequence is the identity: the next cycle is centred on the applied command, as in
EMPC; with ``knots`` it is the plan shifted a period. Rollouts per cycle: E, split over the
passes.

Options (``controller_options``):

* ``relative_temperature`` (default 0.001): lambda = 0.001 (max J - min J) over a pass's
  members, i.e. weights exp(-1000 (J - min J) / (max J - min J)). J here is in whitened units
  and spans O(1e2..1e6) over a manoeuvre, so no fixed lambda suits every phase; normalising by
  the cost range is the scale-free form of PI^2 (Theodorou, Buchli & Schaal 2010, JMLR 11,
  which uses h = 10, i.e. 0.1 here). MuJoCo MPC's MPPI planner uses a fixed lambda = 0.01
  (mjpc/planners/mppi/planner.cc) and hydrax's MPPI takes the temperature as a required
  hyper-parameter (its examples use 1e-3..0.1); both are for their own O(1) cost scales, so a
  fixed default is not carried over. Measured (E = 100, one pass): at 0.1 the weights spread
  over too many members (the range is set by the worst ones) and the climb diverged at every
  noise_scale tried (10-40). With the five passes, 0.01 reaches 4-5 waypoints of 5 where
  0.001 completes every square.
* ``temperature`` (default null): a fixed lambda in units of J instead; setting it overrides
  ``relative_temperature``. lambda -> 0 recovers predictive sampling's argmin.
* ``include_nominal`` (default true): member 0 of each pass is the pass's centre, unperturbed,
  as in predictive sampling and as many MPPI implementations keep a zero-noise sample.
  Williams et al. (and MuJoCo MPC's MPPI) perturb every member; with the passes and no
  nominal no waypoint is reached (seeds 0-2): the mean then keeps the last pass's noise.
* ``noise_scale`` (default 20): the first pass's spread as a multiple of the prior sigma, or
  a list (groups of members, ``common.member_scales``); 1 is EMPC's own first guess, at which
  MPPI loses the climb. The objective's C_uu keeps the prior sigma.
* ``iterations`` (default 5) and ``anneal`` (default 0.4): five passes of E / 5 members at
  20, 8, 3.2, 1.3 and 0.5 sigma (``common.RefiningParams``; DIAL-MPC's annealed MPPI).
  Measured (E = 100, seeds 0-4; docs/compare.md, "Tuning"): one pass (the published MPPI,
  ``iterations`` 1) at 20 settles the climb in four seeds of five and completes no waypoint
  square, and no single-pass setting tried does both; the defaults settle every climb
  (14.0-14.75 s) and complete every square; four passes at 0.3 lose one climb of five.
* ``knots`` (default 1, the held command; the tracking scenarios' ``control_knots`` where
  set): with two knots the passes settle the climb sooner but lose one climb of three
  (docs/compare.md, "Tuning").

``CycleInfo.posterior_std`` is the last pass's weighted spread sqrt(sum_e w_e (u_e - u)^2) per
actuator.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ..controller_base import (SamplingController, boolean, optional_positive_number, option,
                               positive_number)
from .common import RefiningParams, sampling_cycle


@dataclass(frozen=True)
class MPPIParams(RefiningParams):
    relative_temperature: float = option(0.001, positive_number,
                                         "lambda as a fraction of the members' cost range")
    temperature: float | None = option(None, optional_positive_number,
                                       "fixed lambda (units of J)")
    include_nominal: bool = option(True, boolean, "member 0 of each pass is the last plan")


def mppi_weights(J, temperature=None, relative_temperature=0.001):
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

        return sampling_cycle(p, sh, choose, nominal=p.include_nominal,
                                 periods=self.spec.periods)
