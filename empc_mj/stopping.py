"""Termination signals (SIGINT, SIGTERM, SIGHUP) stop a run the way Ctrl-C does, and never
while its outputs are being written.

The CLI installs the handlers around a run (``stop_on_signals``, main thread only). The closed
loop marks where a stop may land (``interruptible``): there a signal raises ``Stopped`` (a
``KeyboardInterrupt``, which ``simulate`` already ends a run on); elsewhere it is held, and
raised when the loop next becomes interruptible or read by the caller once the outputs are safe.
Without the handlers (a library caller), SIGINT raises ``KeyboardInterrupt`` anywhere, as usual.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                if hasattr(signal, name))


class Stopped(KeyboardInterrupt):
    """A termination signal arrived while the closed loop was flying."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _State:
    installed = False     # our handlers are in place
    armed = False         # inside ``interruptible``: a signal raises at once
    pending: int | None = None   # a signal that arrived while not armed


def _handler(signum, _frame) -> None:
    if _State.armed:
        _State.armed = False            # one raise: the loop's own clean-up is not interrupted
        raise Stopped(signum)
    if _State.pending is None:
        _State.pending = signum


@contextmanager
def stop_on_signals():
    """Route SIGINT, SIGTERM and SIGHUP to ``_handler`` inside the block; the previous handlers
    come back on leaving. Outside the main thread (where Python cannot install handlers) it
    does nothing."""
    if threading.current_thread() is not threading.main_thread() or _State.installed:
        yield
        return
    previous = {s: signal.signal(s, _handler) for s in SIGNALS}
    _State.installed, _State.armed, _State.pending = True, False, None
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)
        _State.installed, _State.armed = False, False


@contextmanager
def interruptible():
    """The block may be stopped by a signal (``Stopped``), including one held since before."""
    if not _State.installed:
        yield
        return
    if _State.pending is not None:
        signum, _State.pending = _State.pending, None
        raise Stopped(signum)
    _State.armed = True
    try:
        yield
    finally:
        _State.armed = False


def held_signal() -> int | None:
    """A signal that arrived outside ``interruptible`` (while outputs were written), once."""
    signum, _State.pending = _State.pending, None
    return signum


@contextmanager
def deferred():
    """Inside ``interruptible``: a signal waits for the end of the block (a part of the rows or
    of the recording being written), then stops the loop."""
    if not _State.armed:
        yield
        return
    _State.armed = False
    try:
        yield
    finally:
        _State.armed = True
    if _State.pending is not None:
        signum, _State.pending, _State.armed = _State.pending, None, False
        raise Stopped(signum)
