"""A run's folder under runs/: config first, then trajectory, metrics, recording, figures.

Every file is written whole or not at all (a temporary file beside it, then ``os.replace``): a
run killed at any moment leaves no half-written config, metrics or trajectory.
"""

from __future__ import annotations

import json
import os
import platform
import threading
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
        _make_dir(path, exist_ok=True)
        return path
    stamp = time.strftime("%Y%m%d-%H%M%S")
    _make_dir(RUNS_DIR, exist_ok=True)
    # mkdir either creates the folder or fails: of two runs started in the same second (two
    # processes), exactly one gets each name, with no window between a check and the creation.
    for n in range(1, 10_000):
        path = RUNS_DIR / (f"{config.scenario}-{stamp}" + (f"-{n}" if n > 1 else ""))
        if _make_dir(path, exist_ok=False):
            return path
    raise UserError(f"{RUNS_DIR}: cannot find a free folder name for {config.scenario}-{stamp}")


def _make_dir(path: Path, *, exist_ok: bool) -> bool:
    """Create ``path`` (and its parents); False if it existed and ``exist_ok`` is False."""
    try:
        path.mkdir(parents=True, exist_ok=exist_ok)
    except FileExistsError:
        if exist_ok:        # a file, not a folder, is in the way
            raise UserError(f"{path}: cannot create output folder: a file has that name") from None
        return False
    except OSError as exc:
        raise UserError(f"{path}: cannot create output folder: {exc.strerror}") from None
    return True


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
    write_text_atomically(path / "config.json", json.dumps(d, indent=2) + "\n")


def write_json(path: Path, obj) -> None:
    write_text_atomically(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def write_text_atomically(path: Path, text: str) -> None:
    replace_atomically(path, lambda f: f.write(text.encode()))


def replace_atomically(path, write) -> None:
    """``write(binary file)`` into a temporary file in ``path``'s folder, then rename it to
    ``path``: readers (and a crash) see the old file or the new one, never a part of it."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{os.getpid()}-{threading.get_ident()}.tmp"
    try:   # os.open, not mkstemp: the file gets the umask's permissions, as a plain write would
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666), "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

