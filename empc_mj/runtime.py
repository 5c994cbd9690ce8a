"""How the package's compiled code runs: XLA options for everything that runs the forecast
(``jit``), where the members run (``member_mesh``) and the process-wide settings the command
line applies at its edge (the host's cores as CPU devices, the persistent compilation cache,
single-threaded BLAS)."""

from __future__ import annotations

import ctypes
import os
from pathlib import Path
from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from threadpoolctl import threadpool_limits

from .errors import UserError

XLA_CPU_TUNING = True   # False: XLA's default CPU options (``empc-mj bench --xla-defaults``)
TRANSFER_KINDS = ("auto", "pageable", "pinned")
HOST_TRANSFERS = "auto"   # the cycle's input and result: one of TRANSFER_KINDS (``pinned_host``)
PINNED_READS = ("asarray", "buffer")
PINNED_READ = "buffer"    # how a result in pinned host memory comes to NumPy (``read_host``)
RESULT_WAITS = ("block", "poll")
RESULT_WAIT = "poll"      # how the host waits for a result off the CPU backend (``read_host``)


# Fewer members a device and the split costs more than it saves: on 2 cores the forecast took
# 3.4 ms split against 3.1 ms on one device at E = 64, and 2.7 against 5.0 ms at E = 96.
MIN_MEMBERS_PER_DEVICE = 48


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:        # macOS, Windows
        return os.cpu_count() or 1


def use_cpu_cores(count: int | None = None) -> int:
    """Expose the host's cores as ``count`` JAX CPU devices (default: $EMPC_MJ_CPU_DEVICES, else
    the cores this process may use), over which the CPU forecast splits its members
    (``member_mesh``). XLA runs one compiled program on one core; with the members split over
    two devices the 2-core forecast at E = 1024 ran about twice as fast. It must run before JAX's
    first computation (the command line and the test suite call it first); later it changes
    nothing. Returns the number of CPU devices in effect."""
    if count is None:
        text = os.environ.get("EMPC_MJ_CPU_DEVICES", "").strip()
        if text and not (text.isdigit() and int(text) >= 1):
            raise UserError(f"EMPC_MJ_CPU_DEVICES must be a whole number >= 1, got {text!r}")
        count = int(text) if text else usable_cores()
    if count < 1:
        raise ValueError(f"CPU device count must be >= 1, got {count}")
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:   # the backends are up already: keep the devices they have
        pass
    return len(jax.devices("cpu"))


def member_mesh(ensemble: int):
    """The mesh the forecast splits its E members over (padded to a multiple of its size), or
    None for one device: all of the CPU backend's devices when there are several and E gives
    each at least MIN_MEMBERS_PER_DEVICE. Always all of them, so that every part of a compiled
    cycle (and the pinned result, ``pinned_host``) has one device set. Accelerators keep one
    device: a GPU runs all members in each kernel."""
    n = len(jax.devices())
    if jax.default_backend() != "cpu" or n == 1 or ensemble < n * MIN_MEMBERS_PER_DEVICE:
        return None
    return _all_devices()


def _all_devices() -> Mesh:
    """One mesh axis, "members", over every device of the default backend."""
    return Mesh(np.array(jax.devices()), ("members",))


def enable_compilation_cache() -> None:
    """Persist compiled XLA programs so a second run with the same configuration skips the
    compile. Location: $EMPC_MJ_CACHE_DIR, default ~/.cache/empc-mj/jax; set it to "" to disable."""
    path = os.environ.get("EMPC_MJ_CACHE_DIR", str(Path.home() / ".cache" / "empc-mj" / "jax"))
    if not path:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def single_threaded_blas():
    """Context manager: BLAS/LAPACK (OpenBLAS under NumPy, SciPy and JAX's CPU linear algebra)
    on one thread. The update's (E, 12) SVD is far too small to gain from threads, and OpenBLAS's
    idle threads busy-wait after each call: on two cores they took a third of the CPU from the
    next forecast or from native MuJoCo (a 1024-member rollout went from 29 to 41 ms)."""
    return threadpool_limits(limits=1, user_api="blas")


def cpu_compiler_options() -> dict:
    """XLA options for the forecast's compiled functions on the CPU backend, {} elsewhere.

    MJX's batched kernels are thousands of tiny (6 x 6) products and reductions. On XLA's CPU
    backend two defaults hurt them: the YNNPACK fusions (a reduction over 6 numbers per member
    took 0.8 ms at E = 1024) and multi-threaded Eigen for small batched matrix products (0.5 ms
    for one 6 x 6 product per member, 20 us single-threaded). Turning both off changes results
    only at round-off (the same operations in other kernels) and halves ``mjx.forward`` there
    (BENCHMARKS.md).
    """
    if jax.default_backend() != "cpu" or not XLA_CPU_TUNING:
        return {}
    return {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_multi_thread_eigen": False}


def host_transfers() -> str:
    """``HOST_TRANSFERS`` resolved: "auto" is "pinned" on an accelerator, "pageable" on the CPU
    and under XLA's VMM allocator (``vmm_allocator``)."""
    if HOST_TRANSFERS not in TRANSFER_KINDS:
        raise ValueError(f"HOST_TRANSFERS must be one of {TRANSFER_KINDS}, got {HOST_TRANSFERS!r}")
    if HOST_TRANSFERS == "auto":
        return "pageable" if jax.default_backend() == "cpu" or vmm_allocator() else "pinned"
    return HOST_TRANSFERS


def vmm_allocator(environ=os.environ) -> bool:
    """Whether XLA's GPU client runs on its VMM allocator: asked for directly, or forced by a
    command-buffer update mode (``--xla_gpu_command_buffer_update_mode=SKIP_TEMP`` and kin). On an
    H200 with jax 0.11.2 the cycle with its result in pinned host memory died there (SIGSEGV)
    while the plain transfer ran, so "auto" transfers do not pin under it (BENCHMARKS.md)."""
    return (environ.get("XLA_PYTHON_CLIENT_ALLOCATOR", "").strip().lower() == "vmm"
            or "xla_gpu_command_buffer_update_mode" in environ.get("XLA_FLAGS", ""))


def pinned_host():
    """Where the control cycle's result goes: the default device's pinned (page-locked) host
    memory when ``host_transfers()`` is "pinned", else None (a device array that NumPy copies
    back through the runtime's staging buffers).

    On an H100 host a small result written to pinned memory by the program itself came back
    ~0.12 ms sooner than through the staging copy, and the whole cycle at E = 16384 0.4 ms
    sooner (BENCHMARKS.md); on the CPU it costs a few microseconds more. The input comes in
    through pinned memory as well, in one reused array (``PinnedSlot``, 0.08 ms off the compiled
    call on an H100): a fresh pinned array a call took longer than the transfer saved.
    """
    if host_transfers() == "pageable":
        return None
    if jax.default_backend() == "cpu" and len(jax.devices()) > 1:   # the cycle spans them all
        return NamedSharding(_all_devices(), PartitionSpec(), memory_kind="pinned_host")
    return jax.sharding.SingleDeviceSharding(jax.devices()[0], memory_kind="pinned_host")


class PinnedSlot:
    """A reusable input vector in pinned host memory (``pinned_host()``), rewritten in place.

    On a GPU a NumPy argument costs each call a staging copy, a host-to-device transfer of its
    own and an event the program waits on before its first kernel; a program that takes its
    input in pinned memory copies it in itself, as its first operation. Allocating a pinned
    array each call costs more than it saves (``pinned_host``), so one array is made once and
    its bytes are overwritten before each call. That is safe only while no call that reads
    it is still running: the caller writes the next input after the last call's result has
    been read (``controller.jit_cycle`` holds a lock from the write to that read). JAX never
    reads the array itself, so it does not notice the change.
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


def result_reading() -> tuple[str, str]:
    """(how the host waits, how it reads) for the cycle's result as ``read_host`` applies them
    here: the CPU backend always "block"s, and only a pinned result is read from its buffer
    (for benchmark rows: the settings alone would claim a poll the CPU never runs)."""
    wait = "block" if jax.default_backend() == "cpu" else RESULT_WAIT
    return wait, PINNED_READ if host_transfers() == "pinned" else "asarray"


def read_host(array) -> np.ndarray:
    """A compiled call's result as NumPy.

    ``RESULT_WAIT = "poll"`` (default): off the CPU backend the host polls until the result is
    ready rather than sleeping in the runtime's wait (a woken thread on a virtual machine may
    take long to run again, and runs on cold caches); on the CPU backend, which computes in the
    caller's threads, it waits as "block". ``PINNED_READ = "buffer"`` (default): a result in
    pinned host memory is copied straight from its buffer once ready, where ``np.asarray``
    takes the runtime's device-to-host path although the bytes are in host memory already.

    H100, E = 1024 (16384), the closed loop's call, interleaved in one process: 790 (1644) us
    with "block" and "asarray", 820 (1396) with "poll" and "asarray", **700 (1329)** with both
    defaults; "block" with "buffer" took 1501 (2846) us, ``block_until_ready`` on a pinned
    result being far slower than the wait inside ``np.asarray`` (BENCHMARKS.md)."""
    if PINNED_READ not in PINNED_READS or RESULT_WAIT not in RESULT_WAITS:
        raise ValueError(f"PINNED_READ must be one of {PINNED_READS} and RESULT_WAIT one of "
                         f"{RESULT_WAITS}, got {PINNED_READ!r} and {RESULT_WAIT!r}")
    if RESULT_WAIT == "poll" and jax.default_backend() != "cpu":   # the CPU computes in it
        while not array.is_ready():
            pass
    if PINNED_READ == "asarray" or array.sharding.memory_kind != "pinned_host":
        return np.asarray(array)
    array.block_until_ready()
    data = array.addressable_shards[0].data if len(array.sharding.device_set) > 1 else array
    raw = (ctypes.c_char * data.nbytes).from_address(data.unsafe_buffer_pointer())
    return np.frombuffer(raw, data.dtype).reshape(data.shape).copy()


def jit_key() -> tuple:
    """What ``jit`` adds to a compiled function's identity (for caches of compiled cycles)."""
    return tuple(sorted(cpu_compiler_options().items())) + (host_transfers(), len(jax.devices()))


def jit(fn: Callable, **kwargs) -> Callable:
    """``jax.jit`` with ``cpu_compiler_options``: for everything that runs the forecast."""
    return jax.jit(fn, compiler_options=cpu_compiler_options() or None, **kwargs)
