"""Will the run fit in memory? An estimate before the compile, and XLA's out-of-memory error
caught: either way one line that names E and the memory, instead of minutes of compiling and a
traceback.

The estimate is calibrated on the CPU backend: the peak resident memory of a two-cycle
Experiment 1 (quadrotor, rk4, 4 kept states) was 1.17, 1.19 and 1.81 GB at E = 2e4, 8e4 and 1e6,
i.e. ~0.8 GB of compiler and runtime plus ~650 bytes a member (the members' MJX data lives in
batches of ``forecast.CPU_BATCH``, so per member only the prior, the kept states and the
update's work arrays remain). The model, a fixed part plus per member a constant and copies of
the kept states (outputs x 12 float32), gives 976 bytes there: ~1.5 x, so that what it refuses
would not have fitted; what it lets through and still does not fit is caught by
``out_of_memory_as_user_error``.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

from .errors import UserError

FIXED_BYTES = 1.0e9           # compiler and runtime beyond the process at the check (~0.8 GB)
MEMBER_BYTES = 400.0          # per member: the prior, keys and the update's vectors, bytes
STATE_COPIES = 3.0            # per member: copies of the kept states (outputs x 12 float32)
GIB = 2.0 ** 30


def ensemble_bytes(config) -> float:
    """The part of a run's peak memory that grows with its ensemble, bytes (an over-estimate)."""
    from .forecast import ForecastSpec
    spec = ForecastSpec(config.control_period, config.horizon_steps, config.forecast_max_dt,
                        integrator=config.forecast_integrator)
    return config.ensemble * (MEMBER_BYTES + STATE_COPIES * spec.outputs * 12 * 4)


def available_bytes() -> tuple[float, str]:
    """Memory a run may use now and where that figure comes from: the device's limit on an
    accelerator; on the CPU the host's available memory (or a cgroup's limit, if lower)."""
    import jax
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if stats.get("bytes_limit"):
            return float(stats["bytes_limit"]), f"{device.device_kind} memory"
    candidates = [(_meminfo_available(), "available memory")]
    if hasattr(os, "sysconf") and "SC_PHYS_PAGES" in os.sysconf_names:
        candidates.append((os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"),
                           "physical memory"))
    candidates.append((_cgroup_free(), "memory left under the cgroup's limit"))
    known = [(b, what) for b, what in candidates if b is not None]
    return min(known) if known else (float("inf"), "unknown memory")


def check_memory(config) -> None:
    """UserError (one line) if ``config``'s ensemble and horizon cannot fit. Only an ensemble
    whose own part outweighs the fixed one is refused: a small run is never turned away on a
    machine short of memory for other reasons (the error catch is there for it)."""
    grows = ensemble_bytes(config)
    if grows <= FIXED_BYTES:
        return
    need = FIXED_BYTES + grows
    have, what = available_bytes()
    if need > have:
        raise UserError(f"ensemble E = {config.ensemble} with a horizon of "
                        f"{config.horizon_steps} periods needs about {need / GIB:.1f} GiB, more "
                        f"than the {have / GIB:.1f} GiB of {what}; lower --ensemble")


@contextmanager
def out_of_memory_as_user_error(config):
    """XLA's RESOURCE_EXHAUSTED (or a host MemoryError) inside the block -> one-line UserError."""
    try:
        yield
    except MemoryError:
        raise UserError(f"ensemble E = {config.ensemble}: out of host memory; lower "
                        f"--ensemble") from None
    except RuntimeError as exc:     # jax.errors.JaxRuntimeError is one
        text = str(exc)
        if "RESOURCE_EXHAUSTED" not in text:
            raise
        detail = text.split("\n", 1)[0].strip()
        have, what = available_bytes()
        raise UserError(f"ensemble E = {config.ensemble} does not fit in memory ({detail}; "
                        f"{have / GIB:.1f} GiB of {what}); lower --ensemble") from None


def _meminfo_available() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _cgroup_free() -> float | None:
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current") as f:
            return float(limit) - float(f.read().strip())
    except (OSError, ValueError):
        return None
