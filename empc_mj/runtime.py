"""How the package's compiled code runs: XLA options for everything that runs the forecast
(``jit``), and the process-wide settings the command line applies at its edge (the persistent
compilation cache, single-threaded BLAS)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import jax
from threadpoolctl import threadpool_limits

XLA_CPU_TUNING = True   # False: XLA's default CPU options (``empc-mj bench --xla-defaults``)
TRANSFER_KINDS = ("auto", "pageable", "pinned")
HOST_TRANSFERS = "auto"   # how the cycle's result comes back: one of TRANSFER_KINDS (``pinned_host``)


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
    """``HOST_TRANSFERS`` resolved: "auto" is "pinned" on an accelerator, "pageable" on the CPU."""
    if HOST_TRANSFERS not in TRANSFER_KINDS:
        raise ValueError(f"HOST_TRANSFERS must be one of {TRANSFER_KINDS}, got {HOST_TRANSFERS!r}")
    if HOST_TRANSFERS == "auto":
        return "pageable" if jax.default_backend() == "cpu" else "pinned"
    return HOST_TRANSFERS


def pinned_host():
    """Where the control cycle's result goes: the default device's pinned (page-locked) host
    memory when ``host_transfers()`` is "pinned", else None (a device array that NumPy copies
    back through the runtime's staging buffers).

    On an H100 host a small result written to pinned memory by the program itself came back
    ~0.12 ms sooner than through the staging copy, and the whole cycle at E = 16384 0.4 ms
    sooner (BENCHMARKS.md); on the CPU it costs a few microseconds more. The input stays a
    plain NumPy array: putting it in pinned memory first took longer than the transfer saved.
    """
    if host_transfers() == "pageable":
        return None
    return jax.sharding.SingleDeviceSharding(jax.devices()[0], memory_kind="pinned_host")


def jit_key() -> tuple:
    """What ``jit`` adds to a compiled function's identity (for caches of compiled cycles)."""
    return tuple(sorted(cpu_compiler_options().items())) + (host_transfers(),)


def jit(fn: Callable, **kwargs) -> Callable:
    """``jax.jit`` with ``cpu_compiler_options``: for everything that runs the forecast."""
    return jax.jit(fn, compiler_options=cpu_compiler_options() or None, **kwargs)
