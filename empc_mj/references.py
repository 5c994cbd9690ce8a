"""Time-parameterised references for trajectory tracking, as 12-variable goals.

A shape gives position p(t) and its derivatives v, a, j (jerk) in closed form; the yaw is fixed
or follows the horizontal velocity. The rest of the paper's state follows by differential
flatness of a multirotor whose thrust acts along its body z axis, m a = T R e3 - m g e3 (drag
neglected): the body z axis is the direction of the specific force f = a + g e3, and with
R = Rz(psi) Ry(theta) Rx(phi) (the paper's ZYX angles), w = Rz(psi)^T f satisfies

    w = |f| [cos phi sin theta, -sin phi, cos phi cos theta],
    theta = atan2(w1, w3),    phi = atan2(-w2, sqrt(w1^2 + w3^2)).

Their rates need the jerk: since d/dt Rz(psi)^T = psi_dot [[0, 1, 0], [-1, 0, 0], [0, 0, 0]]
Rz(psi)^T,

    w_dot = Rz(psi)^T j + psi_dot [w2, -w1, 0],
    theta_dot = (w3 w1_dot - w1 w3_dot) / (w1^2 + w3^2),
    phi_dot = (w2 r_dot - r w2_dot) / |w|^2,
    r = sqrt(w1^2 + w3^2),   r_dot = (w1 w1_dot + w3 w3_dot) / r.

A tangent yaw is psi = atan2(vy, vx), psi_dot = (vx ay - vy ax) / (vx^2 + vy^2). The goal is
then [p, phi, theta, psi, v, phi_dot, theta_dot, psi_dot] (Euler-angle rates, as the state).

Shapes (``trajectory`` in the config), omega = 2 pi / period:

* ``circle``: p = c + size [cos wt, sin wt, 0];
* ``helix``: the circle, climbing ``pitch`` m per turn (default size / 4);
* ``figure8``: p = c + size [sin wt, sin(2 wt) / 2, 0] (a lemniscate of Gerono, ``size`` wide
  on each side of the centre);
* ``spline``: a closed (periodic) C2 cubic through ``points`` (absolute positions), one segment
  per point, equal times; its jerk is constant per segment, so the rates step at the points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import UserError

SHAPES = ("figure8", "circle", "helix", "spline")
YAWS = ("fixed", "tangent")
KEYS = ("shape", "size", "period", "center", "yaw", "points", "pitch")
DEFAULT_CENTER = (0.0, 0.0, 1.0)
GRAVITY = 9.81


def _bad(msg):
    raise UserError(f"invalid configuration: trajectory {msg}")


def _number(d, key, default):
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        _bad(f"{key} must be a positive number, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class Reference:
    """A shape's derivatives in closed form; ``goals(t)`` is the flat 12-variable reference."""

    shape: str
    size: float = 1.0
    period: float = 12.0
    center: tuple = DEFAULT_CENTER
    yaw: str = "fixed"
    points: tuple = ()
    pitch: float = 0.25
    gravity: float = GRAVITY

    @classmethod
    def from_dict(cls, d, gravity: float = GRAVITY) -> "Reference":
        """The reference of a config's ``trajectory`` object; bad input is one ``UserError``."""
        if not isinstance(d, dict):
            _bad(f"must be a JSON object with a shape ({', '.join(SHAPES)}), got {d!r}")
        unknown = sorted(set(d) - set(KEYS))
        if unknown:
            _bad(f"has unknown keys {unknown} (known: {', '.join(KEYS)})")
        shape = d.get("shape")
        if shape not in SHAPES:
            _bad(f"shape must be one of {', '.join(SHAPES)}, got {shape!r}")
        size = _number(d, "size", 1.0)
        period = _number(d, "period", 12.0)
        center = d.get("center", list(DEFAULT_CENTER))
        if (not isinstance(center, (list, tuple)) or len(center) != 3
                or not all(isinstance(c, (int, float)) and math.isfinite(c) for c in center)):
            _bad(f"center must be 3 numbers, got {center!r}")
        yaw = d.get("yaw", "fixed")
        if yaw not in YAWS:
            _bad(f"yaw must be one of {', '.join(YAWS)}, got {yaw!r}")
        points = d.get("points", [])
        if shape == "spline":
            if "center" in d or "size" in d:
                _bad("spline goes through absolute points: it takes no center or size")
            ok = isinstance(points, (list, tuple)) and len(points) >= 3 and all(
                isinstance(p, (list, tuple)) and len(p) == 3
                and all(isinstance(c, (int, float)) and math.isfinite(c) for c in p)
                for p in points)
            if not ok:
                _bad(f"spline needs points: 3 or more [x, y, z] positions, got {points!r}")
        elif points:
            _bad(f"points are for a spline, not a {shape}")
        if "pitch" in d and shape != "helix":
            _bad(f"pitch is for a helix, not a {shape}")
        pitch = d.get("pitch", size / 4) if shape == "helix" else 0.0
        if isinstance(pitch, bool) or not isinstance(pitch, (int, float)) \
                or not math.isfinite(pitch):
            _bad(f"pitch must be a number (m climbed per turn), got {pitch!r}")
        ref = cls(shape=shape, size=size, period=period, center=tuple(map(float, center)),
                  yaw=yaw, points=tuple(tuple(map(float, p)) for p in points), pitch=float(pitch),
                  gravity=float(gravity))
        if yaw == "tangent" and np.min(np.linalg.norm(ref.derivatives(
                np.linspace(0.0, period, 721))[1][:, :2], axis=1)) < 1e-6:
            _bad("yaw tangent needs a horizontal velocity that never vanishes")
        return ref

    # --- the shape ------------------------------------------------------------------------------
    def derivatives(self, t):
        """(p, v, a, j), each (T, 3), at times ``t`` (T,) s."""
        t = np.atleast_1d(np.asarray(t, float))
        if self.shape == "spline":
            return _periodic_cubic(np.asarray(self.points), self.period, t)
        w = 2 * np.pi / self.period
        c, s = np.cos(w * t), np.sin(w * t)
        zero = np.zeros_like(t)
        if self.shape == "figure8":
            c2, s2 = np.cos(2 * w * t), np.sin(2 * w * t)
            rows = [(s, s2 / 2), (w * c, w * c2), (-w ** 2 * s, -2 * w ** 2 * s2),
                    (-w ** 3 * c, -4 * w ** 3 * c2)]
            out = [self.size * np.stack([x, y, zero], -1) for x, y in rows]
        else:                                             # circle, helix
            rows = [(c, s), (-w * s, w * c), (-w ** 2 * c, -w ** 2 * s), (w ** 3 * s, -w ** 3 * c)]
            out = [self.size * np.stack([x, y, zero], -1) for x, y in rows]
            out[0][:, 2] += self.pitch * t / self.period   # helix: the climb (0 for a circle)
            out[1][:, 2] += self.pitch / self.period
        out[0] = out[0] + np.asarray(self.center)
        return tuple(out)

    def yaw_of(self, v, a):
        """(psi, psi_dot), each (T,)."""
        if self.yaw == "fixed":
            return np.zeros(len(v)), np.zeros(len(v))
        psi = np.arctan2(v[:, 1], v[:, 0])
        psi_dot = (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / np.sum(v[:, :2] ** 2, axis=1)
        return psi, psi_dot

    def goals(self, t) -> np.ndarray:
        """The flat 12-variable reference at times ``t``: (T, 12) (the paper's state order)."""
        p, v, a, j = self.derivatives(t)
        psi, psi_dot = self.yaw_of(v, a)
        return np.concatenate([p, *flat_attitude(a, j, psi, psi_dot, self.gravity), v], axis=1)[
            :, [0, 1, 2, 3, 4, 5, 9, 10, 11, 6, 7, 8]]

    def start_state(self) -> np.ndarray:
        """At rest where the reference starts, on its yaw: (12,)."""
        g = self.goals([0.0])[0]
        x = np.zeros(12)
        x[:3], x[5] = g[:3], g[5]
        return x


def flat_attitude(a, j, psi, psi_dot, gravity):
    """(euler (T, 3), euler_rates (T, 3)) of a thrust-along-z multirotor flying acceleration
    ``a`` and jerk ``j`` (T, 3) on yaw ``psi`` (T,) (module docstring)."""
    f = a + np.array([0.0, 0.0, gravity])
    fd = j
    cs, sn = np.cos(psi), np.sin(psi)
    w1, w2, w3 = cs * f[:, 0] + sn * f[:, 1], -sn * f[:, 0] + cs * f[:, 1], f[:, 2]   # Rz^T f
    w1d = cs * fd[:, 0] + sn * fd[:, 1] + psi_dot * w2
    w2d = -sn * fd[:, 0] + cs * fd[:, 1] - psi_dot * w1
    w3d = fd[:, 2]
    r = np.sqrt(w1 ** 2 + w3 ** 2)
    theta, phi = np.arctan2(w1, w3), np.arctan2(-w2, r)
    theta_dot = (w3 * w1d - w1 * w3d) / r ** 2
    r_dot = (w1 * w1d + w3 * w3d) / r
    phi_dot = (w2 * r_dot - r * w2d) / (r ** 2 + w2 ** 2)
    return (np.stack([phi, theta, psi], -1), np.stack([phi_dot, theta_dot, psi_dot], -1))


def _periodic_cubic(points, period, t):
    """The closed C2 cubic through ``points`` (M, 3) at times k * period / M: (p, v, a, j)."""
    M = len(points)
    h = period / M
    # Second derivatives m_k from the cyclic tridiagonal system (h/6)(m_{k-1} + 4 m_k + m_{k+1})
    # = (P_{k+1} - 2 P_k + P_{k-1}) / h; M is small, so one dense solve.
    A = 4 * np.eye(M) + np.roll(np.eye(M), 1, axis=1) + np.roll(np.eye(M), -1, axis=1)
    rhs = 6 / h ** 2 * (np.roll(points, -1, 0) - 2 * points + np.roll(points, 1, 0))
    m = np.linalg.solve(A, rhs)                                        # (M, 3)
    s = np.mod(t, period)
    k = np.minimum((s // h).astype(int), M - 1)
    u = (s - k * h)[:, None]                                           # time into segment k
    P0, P1, m0, m1 = points[k], points[(k + 1) % M], m[k], m[(k + 1) % M]
    jerk = (m1 - m0) / h
    acc = m0 + jerk * u
    vel = (P1 - P0) / h - h * (2 * m0 + m1) / 6 + m0 * u + jerk * u ** 2 / 2
    pos = P0 + ((P1 - P0) / h - h * (2 * m0 + m1) / 6) * u + m0 * u ** 2 / 2 + jerk * u ** 3 / 6
    return pos, vel, acc, jerk


def reference_of(config, gravity: float = GRAVITY) -> Reference | None:
    """The config's reference, or None without a ``trajectory``."""
    if config.trajectory is None:
        return None
    return Reference.from_dict(config.trajectory, gravity)


def horizon_goals(reference: Reference, t: float, control_period: float, periods: int):
    """The reference at the ends of the horizon's periods, t + n dT for n = 1..N: (N, 12)."""
    return reference.goals(t + control_period * np.arange(1, periods + 1))
