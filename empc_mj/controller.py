"""The receding-horizon EMPC controller: sample -> forecast -> update -> select, one jit call.

evosax-style: hyper-parameters (``EMPCParams``) are static and separate from the evolving
``EMPCState`` pytree; PRNG keys come in explicitly each cycle and are never stored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .forecast import ForecastSpec, make_forecast
from .model import Vehicle
from .runtime import jit, jit_key
from .sampling import SpreadRule, sample_prior, select
from .state import ANGLE_MASK, POS
from .update import empc_update, weakest_singular, whitened_gram


@dataclass(frozen=True)
class EMPCParams:
    """Hyper-parameters of the controller (static under jit)."""

    ensemble: int = 100                      # E
    rho: tuple[float, ...] = (1e-3,) * 12    # per-variable tolerance, C_zz = diag(rho^2)
    spread: SpreadRule = SpreadRule()
    selection: str = "median"                # the paper's choice, robust to outliers
    perturb_goals: bool = False
    svd_rtol: float = 0.0
    update_method: str = "svd"               # "svd" (the paper's) or "gram" (same, faster on GPU)


class EMPCState(NamedTuple):
    center: jax.Array   # (nu,) mean of the next first-guess ensemble (the applied command)
    sigma: jax.Array    # () prior spread, in units of the vehicle's perturbation basis


class CycleInfo(NamedTuple):
    posterior_std: jax.Array     # (nu,) spread of the posterior ensemble
    prior_sigma: jax.Array       # () the spread the prior was drawn with
    forecast_pos: jax.Array      # (E, 3) members' positions at the horizon
    forecast_mean: jax.Array     # (12,) ensemble-mean terminal state
    spread_gram: object = None   # (12, 12) S^T S of the whitened forecast spread (NumPy)
    weakest_singular: object = None  # float, k-th whitened singular value (k = perturbed
                                 # directions, 4): the weakest one's spread in units of rho
                                 # (>> 1 healthy); from spread_gram on the host (jit_cycle)


def jit_cycle(cycle, vehicle: Vehicle):
    """Compile ``cycle(state, qpos, qvel, goal, key) -> (ctrl, state, info)``, where the cycle
    fills ``info.spread_gram`` and leaves ``weakest_singular`` unset. Returns a function of the
    same arguments giving (ctrl (nu,) NumPy, state, info with both as host values).

    Each host-device transfer costs ~0.1 ms on a GPU, as much as a step of the forecast, so the
    three host vectors go in as one array and the command comes back with the Gram matrix as one
    array; the diagnostic's small eigensolver then runs on the host (``update.weakest_singular``).
    """
    nq, nv, nu = vehicle.model.nq, vehicle.model.nv, vehicle.nu
    k = vehicle.perturbation.shape[1]

    def packed(state, x, key):
        ctrl, new_state, info = cycle(state, x[:nq], x[nq:nq + nv], x[nq + nv:], key)
        to_host = jnp.concatenate([ctrl, jnp.ravel(info.spread_gram)])   # (nu + O*O,)
        return to_host, new_state, info._replace(spread_gram=None)

    compiled, dtype = jit(packed), np.dtype(jnp.result_type(float))

    def call(state, qpos, qvel, goal, key):
        x = np.concatenate([np.ravel(qpos), np.ravel(qvel), np.ravel(goal)]).astype(dtype)
        to_host, new_state, info = compiled(state, x, key)
        to_host = np.asarray(to_host, dtype=float)                      # the one transfer back
        O = int(round(np.sqrt(to_host.size - nu)))
        gram = to_host[nu:].reshape(O, O)
        info = info._replace(spread_gram=gram, weakest_singular=weakest_singular(gram, k))
        return to_host[:nu], new_state, info
    return call


_CACHE: dict = {}
TRACE_COUNT = {"cycle": 0}   # incremented only while tracing: tests use it to prove no recompile


class EMPC:
    """EMPC for one vehicle, horizon and ensemble; the compiled cycle is shared per configuration."""

    def __init__(self, vehicle: Vehicle, spec: ForecastSpec, params: EMPCParams):
        self.vehicle, self.spec, self.params = vehicle, spec, params
        key = (vehicle.path, vehicle.sha256, spec, params, jit_key())
        if key not in _CACHE:
            _CACHE[key] = jit_cycle(self._build_cycle(), vehicle)
        self._cycle = _CACHE[key]

    def init(self) -> EMPCState:
        dtype = jnp.result_type(float)
        return EMPCState(center=jnp.asarray(self.vehicle.trim, dtype),
                         sigma=jnp.asarray(self.params.spread.sigma0, dtype))

    def _build_cycle(self):
        forecast = make_forecast(self.vehicle, self.spec)
        p, v = self.params, self.vehicle
        dtype = jnp.result_type(float)
        lo, hi = jnp.asarray(v.ctrl_lo, dtype), jnp.asarray(v.ctrl_hi, dtype)
        P = jnp.asarray(v.perturbation, dtype)                       # (nu, 4)
        rho = jnp.asarray(p.rho, dtype)
        mask = jnp.asarray(ANGLE_MASK)

        def cycle(state: EMPCState, qpos, qvel, goal, key):
            TRACE_COUNT["cycle"] += 1
            k_prior, k_goal = jax.random.split(key)
            U = sample_prior(k_prior, state.center, state.sigma, P, p.ensemble, lo, hi)
            states = forecast(qpos, qvel, U)                          # (E, N, 12)
            Z_hat = states[:, -1, :]                                  # (E, 12) terminal z
            goal = jnp.asarray(goal, dtype)
            U_post = empc_update(U, Z_hat, goal, rho, angle_mask=mask, key=k_goal,
                                 perturb_goals=p.perturb_goals, svd_rtol=p.svd_rtol,
                                 ctrl_lo=lo, ctrl_hi=hi, method=p.update_method)  # (E, nu)
            ctrl = select(U_post, p.selection)                        # (nu,)
            post_std = jnp.std(U_post, axis=0, ddof=1)                # (nu,)
            new_state = EMPCState(center=ctrl,
                                  sigma=p.spread.next_sigma(state.sigma, post_std, P))
            info = CycleInfo(posterior_std=post_std, prior_sigma=state.sigma,
                             forecast_pos=Z_hat[:, POS], forecast_mean=Z_hat.mean(axis=0),
                             spread_gram=whitened_gram(Z_hat, rho, mask))
            return ctrl, new_state, info

        return cycle

    def step(self, state: EMPCState, qpos, qvel, goal, key):
        """One control cycle from the plant's qpos/qvel; returns (ctrl (nu,) NumPy, state, info)."""
        return self._cycle(state, qpos, qvel, goal, key)
