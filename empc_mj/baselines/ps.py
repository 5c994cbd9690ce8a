"""Predictive sampling (Howell et al. 2022, "Predictive Sampling: Real-time Behaviour Synthesis
with MuJoCo", arXiv:2212.00541; MuJoCo MPC's default ``sampling`` planner), on EMPC's forecast,
prior and objective.

Each cycle: the nominal (the previously applied command; the trim on the first cycle) plus E - 1
Gaussian perturbations of it drawn exactly as EMPC's first guess (``sampling.sample_prior``:
sigma times the vehicle's perturbation basis), all forecast; the member with the lowest EMPC
performance index J (``common.objective``) is applied and becomes the next nominal. With the
nominal among the candidates, the applied command is never worse, by J, than keeping the
previous one. Rollouts per cycle: E (nominal included).

Options (``controller_options``):

* ``noise_scale`` (default 20): the perturbations' spread as a multiple of the prior sigma
  (``sigma0`` and the ``spread`` rule), or a list (groups of members, ``common.member_scales``);
  1 is EMPC's own first guess, at which predictive sampling loses the climb. MuJoCo MPC's
  planner has a single noise scale too ("sampling_exploration", default 0.1 in its own units).
  Measured (E = 100; docs/compare.md, "Tuning"): at 20 the climb holds in four seeds of five
  but settles within 5 cm only after 90 s, and no waypoint is reached; grouped scales
  ([1, 3, 10] or [1, 3, 10, 30]) complete the waypoint square in two seeds of three and lose
  the climb in two or three. No setting tried does both. The objective's C_uu keeps the
  prior sigma whatever the scale.

``CycleInfo.posterior_std`` is the spread of the ensemble the winner was selected from (the
selected "distribution" is a single point).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ..controller_base import SamplingController
from .common import SamplerParams, single_pass_cycle


@dataclass(frozen=True)
class PSParams(SamplerParams):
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

        return single_pass_cycle(self.params, sh, choose, nominal=True, periods=self.spec.periods)
