"""How the package's compiled code runs: the run settings a controller is built with
(``RuntimeOptions``: XLA's CPU options, how the cycle's input and result travel), XLA options
for everything that runs the forecast (``jit``), where the members run (``member_mesh``) and the
process-wide settings the command line applies at its edge (the host's cores as CPU devices, the
persistent compilation cache, single-threaded BLAS). The cycle's call itself is
``cycle_call``."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh
from threadpoolctl import threadpool_limits

from .errors import UserError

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


def load_mjx(with_warp: bool) -> bool:
    """Import MuJoCo's MJX in this process, with MuJoCo Warp only ``with_warp``; returns
    whether MJX has Warp.

    MJX imports MuJoCo Warp whenever it is installed (the ``warp`` extra), ~5 s of a process's
    start that a forecast on MJX's JAX implementation never uses. The command line knows its
    runs' ``forecast_impl`` before anything imports MJX and calls this first. The first import
    decides: once MJX is in, this changes nothing (a library user's plain import takes Warp,
    as MJX does)."""
    import contextlib
    import io
    import sys
    if "mujoco.mjx" not in sys.modules:
        hide = not with_warp and "warp" not in sys.modules
        if hide:
            sys.modules["warp"] = None              # `import warp` fails inside MJX alone
        try:
            with contextlib.redirect_stdout(io.StringIO()):   # MJX's notice that warp is absent
                from mujoco import mjx  # noqa: F401
        finally:
            if hide:
                del sys.modules["warp"]
    from mujoco.mjx import warp as mjx_warp
    return bool(mjx_warp.WARP_INSTALLED)


def member_mesh(ensemble: int):
    """The mesh the forecast splits its E members over (padded to a multiple of its size), or
    None for one device: all of the CPU backend's devices when there are several and E gives
    each at least MIN_MEMBERS_PER_DEVICE. Always all of them, so that every part of a compiled
    cycle (and the pinned result, ``pinned_host``) has one device set. Accelerators keep one
    device: a GPU runs all members in each kernel."""
    n = len(jax.devices())
    if jax.default_backend() != "cpu" or n == 1 or ensemble < n * MIN_MEMBERS_PER_DEVICE:
        return None
    return all_devices()


def all_devices() -> Mesh:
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


TRANSFER_KINDS = ("auto", "pageable", "pinned")
RESULT_WAITS = ("block", "poll")
PINNED_READS = ("asarray", "buffer")


@dataclass(frozen=True)
class RuntimeOptions:
    """How a controller's compiled cycle runs, as a value: part of its compile cache key, so
    that two settings never share a compiled cycle. The defaults are the fastest measured
    (BENCHMARKS.md); none changes a result beyond the CPU tuning's round-off.

    * ``host_transfers``: the cycle's input and result through pinned host memory or as a NumPy
      argument and a plain device array; "auto" is pinned on an accelerator (``transfers``).
    * ``result_wait``: off the CPU backend, "poll" for the result or "block" in the runtime's
      wait (``cycle_call.read_host``).
    * ``pinned_read``: a pinned result copied from its "buffer" or through ``np.asarray``.
    * ``xla_cpu_tuning``: the forecast's tuned XLA CPU options, or XLA's defaults (False:
      ``empc-mj bench --xla-defaults``; ``cpu_compiler_options``).
    """

    host_transfers: str = "auto"
    result_wait: str = "poll"
    pinned_read: str = "buffer"
    xla_cpu_tuning: bool = True

    def __post_init__(self):
        for name, allowed in (("host_transfers", TRANSFER_KINDS), ("result_wait", RESULT_WAITS),
                              ("pinned_read", PINNED_READS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"RuntimeOptions.{name} must be one of {allowed}, "
                                 f"got {getattr(self, name)!r}")

    def transfers(self) -> str:
        """``host_transfers`` resolved: "auto" is "pinned" on an accelerator, "pageable" on the
        CPU and under XLA's VMM allocator (``vmm_allocator``)."""
        if self.host_transfers == "auto":
            return "pageable" if jax.default_backend() == "cpu" or vmm_allocator() else "pinned"
        return self.host_transfers

    def cache_key(self) -> tuple:
        """What these options add to a compiled cycle's identity, resolved on this backend."""
        return (tuple(sorted(cpu_compiler_options(self).items())), self.transfers(),
                self.result_wait, self.pinned_read, len(jax.devices()))


DEFAULT_OPTIONS = RuntimeOptions()


def vmm_allocator(environ=os.environ) -> bool:
    """Whether XLA's GPU client runs on its VMM allocator: asked for directly, or forced by a
    command-buffer update mode (``--xla_gpu_command_buffer_update_mode=SKIP_TEMP`` and kin). On an
    H200 with jax 0.11.2 the cycle with its result in pinned host memory died there (SIGSEGV)
    while the plain transfer ran, so "auto" transfers do not pin under it (BENCHMARKS.md)."""
    return (environ.get("XLA_PYTHON_CLIENT_ALLOCATOR", "").strip().lower() == "vmm"
            or "xla_gpu_command_buffer_update_mode" in environ.get("XLA_FLAGS", ""))


def cpu_compiler_options(options: RuntimeOptions = DEFAULT_OPTIONS) -> dict:
    """XLA options for the forecast's compiled functions on the CPU backend, {} elsewhere or
    with ``options.xla_cpu_tuning`` off.

    MJX's batched kernels are thousands of tiny (6 x 6) products and reductions. On XLA's CPU
    backend two defaults hurt them: the YNNPACK fusions (a reduction over 6 numbers per member
    took 0.8 ms at E = 1024) and multi-threaded Eigen for small batched matrix products (0.5 ms
    for one 6 x 6 product per member, 20 us single-threaded). Turning both off changes results
    only at round-off (the same operations in other kernels) and halves ``mjx.forward`` there
    (BENCHMARKS.md).
    """
    if jax.default_backend() != "cpu" or not options.xla_cpu_tuning:
        return {}
    return {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_multi_thread_eigen": False}


def jit(fn: Callable, options: RuntimeOptions = DEFAULT_OPTIONS, **kwargs) -> Callable:
    """``jax.jit`` with ``cpu_compiler_options``: for everything that runs the forecast."""
    return jax.jit(fn, compiler_options=cpu_compiler_options(options) or None, **kwargs)
