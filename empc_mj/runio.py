"""A run's folder under runs/: config first, then trajectory, metrics, recording, figures."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path


from . import __version__
from .config import RunConfig
from .errors import UserError

RUNS_DIR = Path("runs")


def new_run_dir(config: RunConfig, out: str | None) -> Path:
    """``out`` if given (must be new or empty), else runs/<scenario>-<timestamp>[-n]/; never
    an existing run."""
    if out is not None:
        path = Path(out)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise UserError(f"{out}: output folder exists and is not empty; refusing to overwrite")
    else:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = RUNS_DIR / f"{config.scenario}-{stamp}"
        n = 2
        while path.exists():
            path = RUNS_DIR / f"{config.scenario}-{stamp}-{n}"
            n += 1
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{path}: cannot create output folder: {exc.strerror}") from None
    return path


def provenance(vehicle) -> dict:
    import jax
    import mujoco
    return {"empc_mj": __version__, "mujoco": mujoco.__version__, "jax": jax.__version__,
            "jax_backend": jax.default_backend(), "jax_devices": len(jax.devices()),
            "python": platform.python_version(),
            "machine": platform.machine(), "model_sha256": vehicle.sha256,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def write_config(path: Path, config: RunConfig, vehicle) -> None:
    d = config.to_dict()
    d["_provenance"] = provenance(vehicle)   # informational; ignored when the config is loaded
    (path / "config.json").write_text(json.dumps(d, indent=2) + "\n")


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")

