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
from .runtime import jit, jit_key, pinned_host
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
    posterior_std: object        # (nu,) spread of the posterior ensemble (NumPy, from jit_cycle)
    prior_sigma: object          # () the spread the prior was drawn with (NumPy, from jit_cycle)
    forecast_pos: jax.Array      # (E, 3) members' positions at the horizon (left on the device)
    forecast_mean: jax.Array     # (12,) ensemble-mean terminal state (left on the device)
    spread_gram: object = None   # (12, 12) S^T S of the whitened forecast spread (NumPy)
    weakest_singular: object = None  # float, k-th whitened singular value (k = perturbed
                                 # directions, 4): the weakest one's spread in units of rho
                                 # (>> 1 healthy); from spread_gram on the host (jit_cycle)


MAX_CYCLE_INDEX = 2 ** 24   # the index travels in the float32 input vector: exact below this


def jit_cycle(cycle, vehicle: Vehicle):
    """Compile ``cycle(state, qpos, qvel, goal, key) -> (ctrl, state, info)``, where the cycle
    fills ``info.spread_gram`` and leaves ``weakest_singular`` unset. Returns
    ``call(state, qpos, qvel, goal, key, index=0) -> (ctrl (nu,), state, info)``: the cycle runs
    with ``jax.random.fold_in(key, index)`` (folded on the device), and ``ctrl`` and what the
    closed loop reads of ``info`` every cycle (posterior_std, prior_sigma, spread_gram,
    weakest_singular) come back as NumPy values.

    Each host-device transfer costs ~0.1 ms on a GPU, as much as a step of the forecast, and an
    eager ``fold_in`` ~0.2 ms on the CPU, so the three host vectors and the cycle index go in as
    one array, and the command, the posterior spread, the prior spread and the Gram matrix come
    back as one array (on an accelerator written by the program straight to pinned host memory,
    ``runtime.pinned_host``); the diagnostic's small eigensolver then runs on the host
    (``update.weakest_singular``). The forecast's positions stay on the device until a recorder
    asks for them.
    """
    nq, nv, nu = vehicle.model.nq, vehicle.model.nv, vehicle.nu
    k = vehicle.perturbation.shape[1]
    pinned = pinned_host()           # None: a plain device result (runtime.HOST_TRANSFERS)

    def packed(state, x, key):
        key = jax.random.fold_in(key, x[-1].astype(jnp.uint32))
        ctrl, new_state, info = cycle(state, x[:nq], x[nq:nq + nv], x[nq + nv:-1], key)
        to_host = jnp.concatenate([ctrl, info.posterior_std, jnp.ravel(info.prior_sigma),
                                   jnp.ravel(info.spread_gram)])   # (nu + nu + 1 + O*O,)
        return to_host, new_state, info._replace(posterior_std=None, prior_sigma=None,
                                                 spread_gram=None)

    dtype = np.dtype(jnp.result_type(float))
    if pinned is None:
        compiled = jit(packed)
    else:   # the program writes the result to pinned host memory; the rest stays on the device
        on_device = pinned.with_memory_kind("device")
        compiled = jit(packed, out_shardings=(pinned, on_device, on_device))

    def call(state, qpos, qvel, goal, key, index: int = 0):
        if not 0 <= index < MAX_CYCLE_INDEX:
            raise ValueError(f"cycle index must be in [0, {MAX_CYCLE_INDEX}), got {index}")
        x = np.concatenate([np.ravel(qpos), np.ravel(qvel), np.ravel(goal), [index]]).astype(dtype)
        to_host, new_state, info = compiled(state, x, key)
        to_host = np.asarray(to_host, dtype=float)                      # the one transfer back
        ctrl, post_std, prior_sigma = to_host[:nu], to_host[nu:2 * nu], to_host[2 * nu]
        O = int(round(np.sqrt(to_host.size - 2 * nu - 1)))
        gram = to_host[2 * nu + 1:].reshape(O, O)
        info = info._replace(posterior_std=post_std, prior_sigma=prior_sigma, spread_gram=gram,
                             weakest_singular=weakest_singular(gram, k))
        return ctrl, new_state, info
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

    def step(self, state: EMPCState, qpos, qvel, goal, key, index: int = 0):
        """One control cycle from the plant's qpos/qvel with ``fold_in(key, index)``; returns
        (ctrl (nu,) NumPy, state, info) (``jit_cycle``)."""
        return self._cycle(state, qpos, qvel, goal, key, index)
