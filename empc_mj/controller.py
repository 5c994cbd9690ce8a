"""The receding-horizon EMPC controller: sample -> forecast -> update -> select, one jit call.

evosax-style: hyper-parameters (``EMPCParams``) are static and separate from the evolving
``EMPCState`` pytree; PRNG keys come in explicitly each cycle and are never stored.
"""

from __future__ import annotations

import itertools
import math
import threading
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .forecast import ForecastSpec, make_forecast
from .model import Vehicle
from .runtime import PinnedSlot, jit, jit_key, pinned_host, read_host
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
    # (NumPy between cycles: jit_cycle carries the state through the host with the command)


class CycleInfo(NamedTuple):
    posterior_std: object        # (nu,) spread of the posterior ensemble (NumPy, from jit_cycle)
    prior_sigma: object          # () the spread the prior was drawn with (NumPy, from jit_cycle)
    forecast_pos: jax.Array      # (E, 3) members' positions at the horizon (left on the device)
    forecast_mean: object        # (12,) ensemble-mean terminal state (NumPy, from jit_cycle)
    spread_gram: object = None   # (12, 12) S^T S of the whitened forecast spread (NumPy)
    directions: int | None = None  # k, the perturbed directions (jit_cycle sets it)

    @property
    def weakest_singular(self) -> float | None:
        """The k-th whitened singular value: the weakest perturbed direction's spread in units
        of rho (>> 1 healthy). Solved from ``spread_gram`` on the host when read, so that the
        command does not wait for it (``update.weakest_singular``)."""
        if self.spread_gram is None or self.directions is None:
            return None
        return weakest_singular(self.spread_gram, self.directions)


MAX_CYCLE_INDEX = 2 ** 24   # the index travels in the float32 input vector: exact below this


def jit_cycle(cycle, vehicle: Vehicle):
    """Compile ``cycle(state, qpos, qvel, goal, key) -> (ctrl, state, info)``, where the cycle
    fills ``info.spread_gram`` and leaves ``directions`` unset. Returns
    ``call(state, qpos, qvel, goal, key, index=0) -> (ctrl (nu,), state, info)``: the cycle runs
    with ``jax.random.fold_in(key, index)`` (folded on the device); ``ctrl``, the new state and
    what the closed loop reads of ``info`` every cycle come back as NumPy values, and only
    ``info.forecast_pos`` stays on the device until a recorder asks for it.

    Each array a jit call takes or returns costs the host a fixed price on a GPU (~0.1 ms a
    transfer, tens of microseconds a buffer: BENCHMARKS.md, "the floor"), as much as a step of
    the forecast, and an eager ``fold_in`` ~0.2 ms on the CPU. So the call takes one host
    vector, of uint32 words: qpos, qvel, the goal, the cycle index and the state's leaves as
    floats bit-cast into it, then the key's data (on an accelerator written into one reused
    array in pinned host memory that the program copies in itself, ``runtime.PinnedSlot``);
    and returns one vector (there written by the program straight to pinned host memory,
    ``runtime.pinned_host``) with the command, the spreads, the Gram matrix, the forecast mean
    and the new state, beside the forecast's positions. The state round-trips through the host
    bit for bit; the diagnostic's small eigensolver runs on the host, and only when
    ``info.weakest_singular`` is read, after the command is out (``CycleInfo``). The Python
    around the call only copies numbers into and out of vectors laid out once per layout
    (``_Packing``).

    ``call.prepare`` (same arguments) returns the compiled function (through the slot where
    there is one), that input vector (reused: valid until the next ``prepare``) and
    ``finish``, which turns the function's result into ``call``'s: ``call`` is
    ``finish(fn(u))``, split for benchmarks. Calls run one at a time: ``call`` holds a lock
    from ``prepare`` until the result is read.
    """
    nq, nv = vehicle.model.nq, vehicle.model.nv
    k = vehicle.perturbation.shape[1]
    dtype = np.dtype(jnp.result_type(float))
    pinned = pinned_host()           # None: NumPy in, a plain device result out (HOST_TRANSFERS)
    packings: dict = {}              # per layout of the input vector (state, goal, key)
    lock = threading.Lock()          # one call at a time (``call``)
    last_key: list = [None, None]    # (key, its data): the closed loop passes one key throughout

    def prepare(state, qpos, qvel, goal, key, index: int = 0):
        """(the compiled cycle, its one input vector, ``finish``): ``call`` without the call,
        so that benchmarks can time the host's work around it (``scripts/cycle_split.py``)."""
        if not 0 <= index < MAX_CYCLE_INDEX:
            raise ValueError(f"cycle index must be in [0, {MAX_CYCLE_INDEX}), got {index}")
        leaves, treedef = jax.tree_util.tree_flatten(state)
        if last_key[0] is not key:                   # key_data is an eager device call
            typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
            data = jax.random.key_data(key) if typed else key
            impl = jax.random.key_impl(key) if typed else None
            last_key[:] = key, (np.asarray(data, np.uint32).ravel(), impl)
        key_words, impl = last_key[1]
        goal = np.ravel(goal)
        layout = (treedef, tuple(np.shape(leaf) for leaf in leaves), goal.size, impl)
        packing = packings.get(layout)
        if packing is None:
            packing = packings[layout] = _Packing(cycle, layout, nq, nv, dtype, key_words.size,
                                                  pinned, k)
        packing.fill(qpos, qvel, goal, index, leaves, key_words)
        return packing.fn, packing.u, packing.finish

    def call(state, qpos, qvel, goal, key, index: int = 0):
        # one call at a time from the writes into the reused vectors to the read of the result
        # (the program has read its input by then); prepare's caches are shared too
        with lock:
            fn, u, finish = prepare(state, qpos, qvel, goal, key, index)
            return finish(fn(u))
    call.prepare = prepare
    return call


class _Packing:
    """One layout of ``jit_cycle``'s call (the state's tree and leaf shapes, the goal's size,
    the key's kind): the compiled cycle, one reused input vector with a NumPy view for each
    argument, and where each part of the result lies, so that the Python around a call copies
    numbers and slices (it took ~0.25 ms a cycle on a GPU host building fresh arrays)."""

    def __init__(self, cycle, layout, nq: int, nv: int, dtype, n_key: int, pinned, k: int):
        treedef, shapes, n_goal, key_impl = layout
        self.treedef, self.shapes, self.k = treedef, shapes, k
        words = dtype.itemsize // 4                 # uint32 words per float (1, or 2 under x64)
        sizes = [int(np.prod(sh, dtype=int)) for sh in shapes]
        n_float = nq + nv + n_goal + 1 + sum(sizes)
        self.u = np.zeros(n_float * words + n_key, np.uint32)      # the call's one input
        f = self.u[:n_float * words].view(dtype)
        self.qpos, self.qvel = f[:nq], f[nq:nq + nv]
        self.goal, self.index = f[nq + nv:nq + nv + n_goal], f[nq + nv + n_goal:][:1]
        at = list(itertools.accumulate([nq + nv + n_goal + 1, *sizes]))   # each leaf's start
        self.leaves = [f[a:a + n].reshape(sh) for a, n, sh in zip(at, sizes, shapes)]
        self.key, self.key_words = self.u[n_float * words:], None
        self.parts: list = []                      # the result's part sizes, known once traced
        self.slices = self.gram_shape = None       # from ``parts``, at the first ``finish``

        def packed(u):                                       # (n_float * words + n_key,)
            f = u[:n_float * words]
            f = jax.lax.bitcast_convert_type(f.reshape(-1, words) if words > 1 else f, dtype)
            qpos, qvel, goal = f[:nq], f[nq:nq + nv], f[nq + nv:nq + nv + n_goal]
            index = f[nq + nv + n_goal].astype(jnp.uint32)
            state = treedef.unflatten([f[a:a + n].reshape(sh)
                                       for a, n, sh in zip(at, sizes, shapes)])
            key = u[n_float * words:]
            key = key if key_impl is None else jax.random.wrap_key_data(key, impl=key_impl)
            ctrl, new_state, info = cycle(state, qpos, qvel, goal, jax.random.fold_in(key, index))
            new_leaves, new_def = jax.tree_util.tree_flatten(new_state)
            if new_def != treedef or [leaf.shape for leaf in new_leaves] != list(shapes):
                raise ValueError(f"the cycle's new state {new_def} differs from its state "
                                 f"{treedef}")
            back = [jnp.ravel(a).astype(dtype) for a in (ctrl, info.posterior_std,
                                                         info.prior_sigma, info.forecast_mean,
                                                         info.spread_gram, *new_leaves)]
            self.parts[:] = [a.size for a in back]
            return jnp.concatenate(back), info.forecast_pos

        if pinned is None:
            self.fn = jit(packed)
        else:   # the program copies its input in from pinned host memory and writes its result
            # there; the positions stay on the device
            device = pinned.with_memory_kind("device")
            program = jit(lambda u: packed(jax.device_put(u, device)), in_shardings=pinned,
                          out_shardings=(pinned, device))
            self.fn = _through_slot(program, PinnedSlot(self.u.size, np.uint32, pinned))

    def fill(self, qpos, qvel, goal, index: int, leaves, key_words) -> None:
        """Write one call's arguments into the input vector (the key's only when it changed)."""
        self.qpos[:], self.qvel[:], self.goal[:], self.index[0] = qpos, qvel, goal, index
        for view, leaf in zip(self.leaves, leaves):
            view[...] = leaf
        if self.key_words is not key_words:
            self.key[:], self.key_words = key_words, key_words

    def finish(self, result):
        """(ctrl (nu,), new state, info) from the compiled cycle's result."""
        to_host, forecast_pos = result
        to_host = read_host(to_host)                                   # the one transfer back
        if self.slices is None:               # Python ints: NumPy's cost microseconds here
            at = [0, *itertools.accumulate(self.parts)]
            self.slices = [slice(a, b) for a, b in zip(at[:-1], at[1:])]
            self.gram_shape = (round(math.sqrt(self.parts[4])),) * 2
        ctrl, post_std, prior, mean, gram, *state = self.slices
        floats = to_host[:gram.stop].astype(float)
        new_state = self.treedef.unflatten([to_host[s].reshape(sh)
                                            for s, sh in zip(state, self.shapes)])
        info = CycleInfo(posterior_std=floats[post_std], prior_sigma=float(floats[prior.start]),
                         forecast_pos=forecast_pos, forecast_mean=floats[mean],
                         spread_gram=floats[gram].reshape(self.gram_shape), directions=self.k)
        return floats[ctrl], new_state, info


def _through_slot(program, slot: PinnedSlot):
    """``program`` fed through ``slot``: its input vector (a JAX array comes to the host first)
    is written into it (``run.program`` and ``run.slot`` for benchmarks)."""
    def run(u):
        return program(slot.write(np.asarray(u)))
    run.program, run.slot = program, slot
    return run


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
        dtype = jnp.result_type(float)     # host arrays: the state travels in the call's vector
        return EMPCState(center=np.asarray(self.vehicle.trim, dtype),
                         sigma=np.asarray(self.params.spread.sigma0, dtype))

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
            states = forecast(qpos, qvel, U)                   # (E, spec.outputs, 12)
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
