"""Process-wide settings the command line applies at its edge: the persistent compilation cache
and single-threaded BLAS."""

from __future__ import annotations

import os
from pathlib import Path

from threadpoolctl import threadpool_limits


def enable_compilation_cache() -> None:
    """Persist compiled XLA programs so a second run with the same configuration skips the
    compile. Location: $EMPC_MJ_CACHE_DIR, default ~/.cache/empc-mj/jax; set it to "" to disable."""
    path = os.environ.get("EMPC_MJ_CACHE_DIR", str(Path.home() / ".cache" / "empc-mj" / "jax"))
    if not path:
        return
    import jax
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def single_threaded_blas():
    """Context manager: BLAS/LAPACK (OpenBLAS under NumPy, SciPy and JAX's CPU linear algebra)
    on one thread. The update's (E, 12) SVD is far too small to gain from threads, and OpenBLAS's
    idle threads busy-wait after each call: on two cores they took a third of the CPU from the
    next forecast or from native MuJoCo (a 1024-member rollout went from 29 to 41 ms)."""
    return threadpool_limits(limits=1, user_api="blas")
