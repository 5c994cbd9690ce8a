"""Sampling-based baselines on EMPC's engine: the same MJX forecast, first guess, ensemble size,
horizon and performance index; only the update rule differs.

| module | algorithm | command from the scored ensemble |
|---|---|---|
| ``mppi`` | MPPI (Williams et al. 2017) | weighted mean, over annealed passes |
| ``ps`` | predictive sampling (Howell et al. 2022) | the best member, over annealed passes |
| ``cem`` | cross-entropy method (de Boer et al. 2005) | mean of refit elites, E split over iterations |

``common`` holds what they share with EMPC and with each other.
"""

from .cem import CEM
from .mppi import MPPI
from .ps import PredictiveSampling

__all__ = ["CEM", "MPPI", "PredictiveSampling"]
