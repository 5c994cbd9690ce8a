"""The call of a compiled control cycle: one host vector in, one out, as few transfers as the
runtime allows.

Each array a jit call takes or returns costs the host a fixed price on a GPU (~0.1 ms a
transfer, tens of microseconds a buffer: BENCHMARKS.md, "the floor"), as much as a step of the
forecast, and an eager ``fold_in`` ~0.2 ms on the CPU. So ``jit_cycle`` makes the call take one
host vector of uint32 words (qpos, qvel, the goal, the cycle index and the state's leaves as
floats bit-cast into it, then the key's data; on an accelerator written into one reused array
in pinned host memory that the program copies in itself, ``PinnedSlot``) and return one vector
(there written by the program straight to pinned host memory, ``pinned_host``) with the command,
the spreads, the Gram matrix, the forecast mean and the new state, beside the forecast's
positions. How it runs is a value, ``runtime.RuntimeOptions``.
"""

from __future__ import annotations

import ctypes
import itertools
import math
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from .model import Vehicle
from .runtime import DEFAULT_OPTIONS, RuntimeOptions, all_devices, jit
from .update import weakest_singular

MAX_CYCLE_INDEX = 2 ** 24   # the index travels in the float32 input vector: exact below this


class CycleInfo(NamedTuple):
    posterior_std: object        # (nu,) spread of the posterior ensemble (NumPy, from jit_cycle)
    prior_sigma: object          # () the spread the prior was drawn with (NumPy, from jit_cycle)
    forecast_pos: jax.Array      # (E, 3) members' positions at the horizon (left on the device)
    forecast_mean: object        # (12,) ensemble-mean terminal state (NumPy, from jit_cycle)
    spread_gram: object = None   # (12, 12) S^T S of the whitened forecast spread (NumPy)
    directions: int | None = None  # k, the perturbed directions (jit_cycle sets it)
    estimate: object = None      # an estimating controller's ``estimating.Estimate`` (NumPy)
    dropped_members: int = 0     # forecasts not finite, left out of the update (``step``)

    @property
    def weakest_singular(self) -> float | None:
        """The k-th whitened singular value: the weakest perturbed direction's spread in units
        of rho (>> 1 healthy). Solved from ``spread_gram`` on the host when read, so that the
        command does not wait for it (``update.weakest_singular``)."""
        if self.spread_gram is None or self.directions is None:
            return None
        return weakest_singular(self.spread_gram, self.directions)


def pinned_host(options: RuntimeOptions = DEFAULT_OPTIONS):
    """Where the control cycle's result goes: the default device's pinned (page-locked) host
    memory when ``options.transfers()`` is "pinned", else None (a device array that NumPy
    copies back through the runtime's staging buffers).

    On an H100 host a small result written to pinned memory by the program itself came back
    ~0.12 ms sooner than through the staging copy, and the whole cycle at E = 16384 0.4 ms
    sooner (BENCHMARKS.md); on the CPU it costs a few microseconds more. The input comes in
    through pinned memory as well, in one reused array (``PinnedSlot``, 0.08 ms off the compiled
    call on an H100): a fresh pinned array a call took longer than the transfer saved.
    """
    if options.transfers() == "pageable":
        return None
    if jax.default_backend() == "cpu" and len(jax.devices()) > 1:   # the cycle spans them all
        return NamedSharding(all_devices(), PartitionSpec(), memory_kind="pinned_host")
    return jax.sharding.SingleDeviceSharding(jax.devices()[0], memory_kind="pinned_host")


class PinnedSlot:
    """A reusable input vector in pinned host memory (``pinned_host()``), rewritten in place.

    On a GPU a NumPy argument costs each call a staging copy, a host-to-device transfer of its
    own and an event the program waits on before its first kernel; a program that takes its
    input in pinned memory copies it in itself, as its first operation. Allocating a pinned
    array each call costs more than it saves (``pinned_host``), so one array is made once and
    its bytes are overwritten before each call. That is safe only while no call that reads
    it is still running: the caller writes the next input after the last call's result has
    been read (``jit_cycle`` holds a lock from the write to that read). JAX never reads the
    array itself, so it does not notice the change.
    """

    def __init__(self, size: int, dtype, sharding):
        # ready before the first write: the zeros' own copy must not land after it
        self.array = jax.device_put(np.zeros(size, dtype), sharding).block_until_ready()
        self.nbytes = size * np.dtype(dtype).itemsize
        # one buffer per device the sharding spans (replicated), each written alike
        self._pointers = [s.data.unsafe_buffer_pointer() for s in self.array.addressable_shards]

    def write(self, values: np.ndarray) -> jax.Array:
        """Overwrite the slot with ``values`` (same size and dtype); returns the slot's array."""
        values = np.ascontiguousarray(values, self.array.dtype)
        if values.nbytes != self.nbytes:
            raise ValueError(f"slot holds {self.nbytes} bytes, got {values.nbytes}")
        for pointer in self._pointers:
            ctypes.memmove(pointer, values.ctypes.data, self.nbytes)
        return self.array


def result_reading(options: RuntimeOptions = DEFAULT_OPTIONS) -> tuple[str, str]:
    """(how the host waits, how it reads) for the cycle's result as ``read_host`` applies
    ``options`` here: the CPU backend always "block"s, and only a pinned result is read from its
    buffer (for benchmark rows: the options alone would claim a poll the CPU never runs)."""
    wait = "block" if jax.default_backend() == "cpu" else options.result_wait
    return wait, options.pinned_read if options.transfers() == "pinned" else "asarray"


def read_host(array, options: RuntimeOptions = DEFAULT_OPTIONS) -> np.ndarray:
    """A compiled call's result as NumPy.

    ``result_wait = "poll"`` (default): off the CPU backend the host polls until the result is
    ready rather than sleeping in the runtime's wait (a woken thread on a virtual machine may
    take long to run again, and runs on cold caches); on the CPU backend, which computes in the
    caller's threads, it waits as "block". ``pinned_read = "buffer"`` (default): a result in
    pinned host memory is copied straight from its buffer once ready, where ``np.asarray``
    takes the runtime's device-to-host path although the bytes are in host memory already.

    H100, E = 1024 (16384), the closed loop's call, interleaved in one process: 790 (1644) us
    with "block" and "asarray", 820 (1396) with "poll" and "asarray", **700 (1329)** with both
    defaults; "block" with "buffer" took 1501 (2846) us, ``block_until_ready`` on a pinned
    result being far slower than the wait inside ``np.asarray`` (BENCHMARKS.md)."""
    if options.result_wait == "poll" and jax.default_backend() != "cpu":   # the CPU computes in it
        while not array.is_ready():
            pass
    if options.pinned_read == "asarray" or array.sharding.memory_kind != "pinned_host":
        return np.asarray(array)
    array.block_until_ready()
    data = array.addressable_shards[0].data if len(array.sharding.device_set) > 1 else array
    raw = (ctypes.c_char * data.nbytes).from_address(data.unsafe_buffer_pointer())
    return np.frombuffer(raw, data.dtype).reshape(data.shape).copy()


def jit_cycle(cycle, vehicle: Vehicle, options: RuntimeOptions = DEFAULT_OPTIONS):
    """Compile ``cycle(state, qpos, qvel, goal, key) -> (ctrl, state, info)``, where the cycle
    fills ``info.spread_gram`` and leaves ``directions`` unset. Returns
    ``call(state, qpos, qvel, goal, key, index=0) -> (ctrl (nu,), state, info)``: the cycle runs
    with ``jax.random.fold_in(key, index)`` (folded on the device); ``ctrl``, the new state and
    what the closed loop reads of ``info`` every cycle come back as NumPy values, and only
    ``info.forecast_pos`` stays on the device until a recorder asks for it. The state
    round-trips through the host bit for bit; the diagnostic's small eigensolver runs on the
    host, and only when ``info.weakest_singular`` is read, after the command is out. The Python
    around the call only copies numbers into and out of vectors laid out once per layout
    (``_Packing``).

    ``call.prepare`` (same arguments) returns the compiled function (through the slot where
    there is one), that input vector (reused: valid until the next ``prepare``) and
    ``finish``, which turns the function's result into ``call``'s: ``call`` is
    ``finish(fn(u))``, split for benchmarks. Calls run one at a time: ``call`` holds a lock
    from ``prepare`` until the result is read. ``call.packings`` are the layouts made so far.
    """
    nq, nv = vehicle.model.nq, vehicle.model.nv
    k = vehicle.perturbation.shape[1]
    dtype = np.dtype(jnp.result_type(float))
    pinned = pinned_host(options)    # None: NumPy in, a plain device result out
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
            packing = packings[layout] = _Packing(cycle, layout, (nq, nv, dtype, key_words.size,
                                                                  k), pinned, options)
        packing.fill(qpos, qvel, goal, index, leaves, key_words)
        return packing.fn, packing.u, packing.finish

    def call(state, qpos, qvel, goal, key, index: int = 0):
        # one call at a time from the writes into the reused vectors to the read of the result
        # (the program has read its input by then); prepare's caches are shared too
        with lock:
            fn, u, finish = prepare(state, qpos, qvel, goal, key, index)
            return finish(fn(u))
    call.prepare, call.packings = prepare, packings
    return call


class _Packing:
    """One layout of ``jit_cycle``'s call (the state's tree and leaf shapes, the goal's size,
    the key's kind): the compiled cycle (``program``, the jitted function), one reused input
    vector with a NumPy view for each argument, and where each part of the result lies, so
    that the Python around a call copies numbers and slices (it took ~0.25 ms a cycle on a GPU
    host building fresh arrays)."""

    def __init__(self, cycle, layout, sizes_of, pinned, options: RuntimeOptions):
        treedef, shapes, n_goal, key_impl = layout
        nq, nv, dtype, n_key, self.k = sizes_of
        self.treedef, self.shapes, self.options = treedef, shapes, options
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

        def parts(u):                                        # (n_float * words + n_key,)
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
            extra = jax.tree_util.tree_leaves(info.estimate)
            back = [jnp.ravel(a).astype(dtype) for a in (ctrl, info.posterior_std,
                                                         info.prior_sigma, info.forecast_mean,
                                                         info.spread_gram, *new_leaves,
                                                         *extra)]
            # the count of left-out members, from a cycle that counts them (None otherwise)
            dropped = (None if isinstance(info.dropped_members, int)
                       else jnp.ravel(info.dropped_members).astype(dtype))
            return back, info.forecast_pos, info.estimate, dropped

        # The result's layout from the cycle's shapes alone: traced abstractly, not compiled.
        # ``parts`` is jitted so that the compiled program below reuses this one trace (tracing
        # the forecast takes seconds; its jaxpr is cached per argument shape).
        parts = jax.jit(parts)
        back, _, estimate, dropped = jax.eval_shape(parts, jax.ShapeDtypeStruct(self.u.shape,
                                                                                np.uint32))
        extra, extra_def = jax.tree_util.tree_flatten(estimate)
        self.estimate_layout = extra_def, [part.shape for part in extra]
        ends = list(itertools.accumulate(part.size for part in back))   # Python ints: fast
        self.slices = [slice(a, b) for a, b in zip([0, *ends[:-1]], ends)]
        self.gram_shape = (math.isqrt(back[4].size),) * 2
        self.dropped_at = None if dropped is None else ends[-1]    # after the rest, if counted

        def packed(u):
            back, forecast_pos, _, dropped = parts(u)   # the estimate's leaves are in back
            return jnp.concatenate(back if dropped is None else [*back, dropped]), forecast_pos

        if pinned is None:
            self.program = self.fn = jit(packed, options)
        else:   # the program copies its input in from pinned host memory and writes its result
            # there; the positions stay on the device
            device = pinned.with_memory_kind("device")
            self.program = jit(lambda u: packed(jax.device_put(u, device)), options,
                               in_shardings=pinned, out_shardings=(pinned, device))
            self.fn = _through_slot(self.program, PinnedSlot(self.u.size, np.uint32, pinned))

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
        to_host = read_host(to_host, self.options)                    # the one transfer back
        ctrl, post_std, prior, mean, gram, *rest = self.slices
        state, extra = rest[:len(self.shapes)], rest[len(self.shapes):]
        floats = to_host[:gram.stop].astype(float)
        new_state = self.treedef.unflatten([to_host[s].reshape(sh)
                                            for s, sh in zip(state, self.shapes)])
        extra_def, extra_shapes = self.estimate_layout
        estimate = extra_def.unflatten([to_host[s].astype(float).reshape(sh)
                                        for s, sh in zip(extra, extra_shapes)])
        info = CycleInfo(posterior_std=floats[post_std], prior_sigma=float(floats[prior.start]),
                         forecast_pos=forecast_pos, forecast_mean=floats[mean],
                         spread_gram=floats[gram].reshape(self.gram_shape), directions=self.k,
                         estimate=estimate,
                         dropped_members=(0 if self.dropped_at is None
                                          else int(to_host[self.dropped_at])))
        return floats[ctrl], new_state, info


def _through_slot(program, slot: PinnedSlot):
    """``program`` fed through ``slot``: its input vector (a JAX array comes to the host first)
    is written into it (``run.program`` and ``run.slot`` for benchmarks)."""
    def run(u):
        return program(slot.write(np.asarray(u)))
    run.program, run.slot = program, slot
    return run
