"""MuJoCo's warnings kept with the run that raised them.

By default C MuJoCo prints each warning and appends it to ``MUJOCO_LOG.TXT`` in the working
directory, far from the run (a diverging plant warns of non-finite accelerations). While
``captured`` is active they are collected instead; the runner counts them in ``metrics.json``
(``mujoco_warnings``) and writes them to the run folder (``WARNINGS_FILE``). MuJoCo issues the
first warning of each kind per ``MjData`` reset (its ``data.warning`` counters hold the rest),
so the count is of distinct warnings, not of steps that warned.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import mujoco

WARNINGS_FILE = "mujoco_warnings.txt"


@contextlib.contextmanager
def captured():
    """Collect MuJoCo's warnings into the yielded list (one message each) until the block
    ends; MuJoCo's own handler (print and ``MUJOCO_LOG.TXT``) is back afterwards."""
    messages: list[str] = []
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield messages
    finally:
        mujoco.set_mju_user_warning(None)


def keep(messages: list[str], run_dir: Path, metrics: dict) -> None:
    """Count ``messages`` in ``metrics`` and write them to the run folder when there are any."""
    metrics["mujoco_warnings"] = len(messages)
    if messages:
        (Path(run_dir) / WARNINGS_FILE).write_text("".join(m.rstrip() + "\n" for m in messages))
