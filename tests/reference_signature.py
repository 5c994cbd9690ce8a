"""What decides whether a float32 closed loop reproduces bit for bit: the processor's vector
instructions (XLA compiles for the host) and the versions that compile and integrate it."""

from __future__ import annotations

import platform
from importlib.metadata import version
from pathlib import Path

ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_bf16",
             "amx_tile", "asimd", "sve")


def machine_signature() -> str:
    flags = set()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags.update(line.split(":", 1)[1].split())
    isa = ",".join(f for f in ISA_FLAGS if f in flags)
    versions = ",".join(f"{p}={version(p)}" for p in ("jax", "jaxlib", "mujoco", "mujoco-mjx"))
    return f"{platform.machine()};{isa};{versions}"
