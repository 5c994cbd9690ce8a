"""The forecast's dynamics: qacc = M(q)^{-1} (qfrc_passive - qfrc_bias + qfrc_actuator + ...).

Everything physical comes from MJX (``fwd_position``, ``fwd_velocity``, ``fwd_actuation``, the
mass matrix ``full_m``); for a small model with no constraint rows (a free-flying vehicle,
contacts off) the forecast skips ``mjx.forward``'s last stage, the LAPACK/cuSOLVER Cholesky and
its two triangular solves, and solves M qacc = qfrc_smooth with a Cholesky unrolled at trace
time (``linalg.spd_solve``), which XLA fuses into one kernel: on two CPU cores the library
calls were a fifth of ``mjx.forward``'s time; on a GPU the forecast went from 58 to 24 device
operations per evaluation (BENCHMARKS.md). Models with constraint rows (contacts, equality
constraints, joint limits) or many degrees of freedom take ``mjx.forward`` unchanged. ``tests/test_integrate.py`` checks the first against C MuJoCo's ``mj_forward`` and the second against ``mjx.forward``.
"""

from __future__ import annotations

import contextlib
import io
from typing import Callable

with contextlib.redirect_stdout(io.StringIO()):   # MJX prints a notice when warp is absent
    from mujoco import mjx

from .linalg import spd_solve

UNROLL_MAX_NV = 12   # unroll the Cholesky up to this many dofs (n^3/6 scalar ops at trace time)


def has_constraints(mx) -> bool:
    """Whether MJX would run its constraint solver for this model (any efc rows)."""
    return mjx.make_data(mx)._impl.efc_J.size > 0


def smooth_qacc(mx, d, applied: bool = True):
    """qacc of an unconstrained model from MJX's smooth pipeline and ``spd_solve``.

    ``applied=False`` leaves out ``qfrc_applied`` and ``xfrc_applied`` (zero in the forecast's
    data), whose Jacobian products cost ~7 % of an evaluation on the CPU.
    """
    d = mjx.fwd_velocity(mx, mjx.fwd_position(mx, d))
    d = mjx.fwd_actuation(mx, d)
    qfrc = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator        # as mjx.fwd_acceleration
    if applied:
        qfrc = qfrc + d.qfrc_applied + mjx.xfrc_accumulate(mx, d)
    return spd_solve(mjx.full_m(mx, d), qfrc)             # M's MJX factorisation is dead code


def make_qacc(mx, unroll: bool = True, applied: bool = True) -> Callable:
    """``qacc(data) -> (nv,)`` for the forecast: ``smooth_qacc`` where it applies (``unroll``,
    no constraint rows, nv <= UNROLL_MAX_NV), else ``mjx.forward(...).qacc``. ``applied=False``
    promises that ``data`` holds no applied forces."""
    if unroll and mx.nv <= UNROLL_MAX_NV and not has_constraints(mx):
        return lambda d: smooth_qacc(mx, d, applied)
    return lambda d: mjx.forward(mx, d).qacc
