"""Predictive sampling (Howell et al. 2022, "Predictive Sampling: Real-time Behaviour Synthesis
with MuJoCo", arXiv:2212.00541; MuJoCo MPC's default ``sampling`` planner), on EMPC's forecast,
prior and objective.

Each pass: the nominal plus n - 1 Gaussian perturbations of it drawn exactly as EMPC's first
guess (``sampling.sample_prior``: sigma times the vehicle's perturbation basis), all forecast;
the member with the lowest EMPC performance index J (``common.objective``) wins. The first
pass's nominal is the previously applied command (the trim on the first cycle); each later
pass is centred on the last winner at ``anneal`` times the last pass's spread
(``common.sampling_cycle``), and the last winner is applied and becomes the next cycle's
nominal. With the nominal among every pass's candidates, the applied command is never worse,
by J, than keeping the previous one. Rollouts per cycle: E, split over the passes.

Options (``controller_options``):

* ``noise_scale`` (default 20): the first pass's spread as a multiple of the prior sigma
  (``sigma0`` and the ``spread`` rule), or a list (groups of members, ``common.member_scales``);
  1 is EMPC's own first guess, at which predictive sampling loses the climb. MuJoCo MPC's
  planner has a single noise scale too ("sampling_exploration", default 0.1 in its own units).
  The objective's C_uu keeps the prior sigma whatever the scale.
* ``iterations`` (default 5) and ``anneal`` (default 0.4): five passes of E / 5 members at 20,
  8, 3.2, 1.3 and 0.5 sigma, an annealed search within the cycle (``common.RefiningParams``).
  MuJoCo MPC's planner makes one pass (``iterations`` 1, still available). Measured (E = 100,
  seeds 0-4; docs/compare.md, "Tuning"): one pass at 20 holds the climb in four seeds of five
  but reaches no waypoint (the command keeps the draws' 0.2 N noise), and no single pass
  tried does both; five passes at 0.4 settle every climb (14.25-15.25 s) and complete every
  waypoint square; four at 0.3 lose one climb of five, four at 0.2 one of three, three at 0.1
  all three.
* ``knots`` (default 1, the held command; the tracking scenarios' ``control_knots`` where
  set): with two knots the passes settle the climb sooner but lose one climb of three
  (docs/compare.md, "Tuning").

``CycleInfo.posterior_std`` is the spread of the last pass's members (the selected
"distribution" is a single point).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ..controller_base import SamplingController
from .common import RefiningParams, sampling_cycle


@dataclass(frozen=True)
class PSParams(RefiningParams):
    """Predictive sampling has no options of its own beyond ``noise_scale``."""


def best_member(U, J):
    """The command with the lowest cost, (nu,) (the first one on ties)."""
    return U[jnp.argmin(J)]


class PredictiveSampling(SamplingController):
    name = "ps"
    params_type = PSParams

    def build_cycle(self, sh):
        def choose(U, J):
            return best_member(U, J), jnp.std(U, axis=0, ddof=1)

        return sampling_cycle(self.params, sh, choose, nominal=True, periods=self.spec.periods)
