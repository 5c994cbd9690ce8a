"""A run's rows streamed to its folder while it flies, and read back from a run that never ended.

``RowStream`` writes ``rows/part-00001.npz``, ``part-00002.npz``, ... (the keys of
``trajectory.npz``, each part the cycles since the last) at most about ``FLUSH_EVERY_S`` of wall
time apart, each part whole or not at all: a SIGKILL or a power loss loses at most the rows of
that last second. At a run's end ``trajectory.npz`` holds them all and the parts are removed.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .errors import UserError
from .runio import replace_atomically
from .simulate import cycle_row, rows_to_trajectory

ROWS_DIR = "rows"
FLUSH_EVERY_S = 1.0


class RowStream:
    """Pass ``add`` the arguments of ``simulate``'s ``on_cycle``; ``close`` writes what is left,
    ``remove`` deletes the parts once ``trajectory.npz`` is safely written."""

    def __init__(self, run_dir, vehicle, every_s: float = FLUSH_EVERY_S, clock=time.monotonic):
        self.dir = Path(run_dir) / ROWS_DIR
        self.dir.mkdir(exist_ok=True)
        self.vehicle, self.every_s, self.clock = vehicle, every_s, clock
        self.parts = 0
        self._pending: list[tuple] = []
        self._last = clock()

    def add(self, k, t, state, ctrl, goal, info, schedule, sensed) -> None:
        self._pending.append(cycle_row(t, state, ctrl, goal, info, schedule, sensed))
        if self.clock() - self._last >= self.every_s:
            self.flush()

    def flush(self) -> None:
        self._last = self.clock()
        if not self._pending:
            return
        traj = rows_to_trajectory(self._pending, self.vehicle.nu, self.vehicle)
        name = self.dir / f"part-{self.parts + 1:05d}.npz"
        replace_atomically(name, lambda f: np.savez(f, **traj.arrays()))
        self.parts += 1
        self._pending = []

    close = flush

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def read_parts(run_dir) -> SimpleNamespace | None:
    """The rows of ``run_dir/rows/part-*.npz`` in order, or None if there are none. Parts are
    read up to the first unreadable one (a disk that failed mid-write): the rows before it
    are still the run's."""
    arrays: dict[str, list] = {}
    for path in sorted((Path(run_dir) / ROWS_DIR).glob("part-*.npz")):
        try:
            with np.load(path, allow_pickle=False) as part:
                chunk = {k: np.asarray(part[k]) for k in part.files}
        except (OSError, ValueError, EOFError):
            break
        for key, value in chunk.items():
            arrays.setdefault(key, []).append(value)
    if not arrays:
        return None
    return SimpleNamespace(**{k: np.concatenate(v) for k, v in arrays.items()})


def load_run(run_dir) -> tuple[SimpleNamespace, str]:
    """A run folder's rows and a note for its figures' titles ("" for a run that ended well):
    ``trajectory.npz`` if it was written, else the streamed parts of a run that never ended."""
    from .figures import load_trajectory
    run_dir = Path(run_dir)
    if (run_dir / "trajectory.npz").is_file():
        traj = load_trajectory(run_dir / "trajectory.npz")
        try:
            status = json.loads((run_dir / "metrics.json").read_text()).get("status", "ok")
        except (OSError, ValueError):
            status = "unfinished (no metrics)"
        return traj, status_note(status, traj)
    traj = read_parts(run_dir)
    if traj is None:
        raise UserError(f"{run_dir}: not a run folder (needs config.json and trajectory.npz "
                        f"or {ROWS_DIR}/part-*.npz)")
    return traj, status_note("unfinished: the rows streamed", traj)


def status_note(status: str, traj) -> str:
    """"" for a run that ended well, else e.g. "interrupted up to t = 3.00 s" (for titles)."""
    if status == "ok":
        return ""
    t = np.asarray(traj.t, float)
    return status + (f" up to t = {t[-1]:.2f} s" if t.size else " (no rows)")
