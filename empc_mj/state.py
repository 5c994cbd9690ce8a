"""The paper's 12-variable state and MuJoCo's free-joint qpos/qvel, both ways.

Paper state (Luukkonen's notation): [x y z  phi theta psi  xdot ydot zdot  phidot thetadot psidot]
with ZYX Euler angles (R = Rz(psi) Ry(theta) Rx(phi)) and Euler-angle *rates*.

MuJoCo free joint: qpos = [position (3), quaternion w x y z (4)], qvel = [linear velocity in the
world frame (3), angular velocity in the body frame (3)].

Every function works on NumPy and JAX arrays alike (it picks the array module from its input) and
broadcasts over leading batch axes, so the plant (NumPy) and the forecast (JAX, under jit) share
one definition.
"""

from __future__ import annotations

import numpy as np

STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw",
               "vx", "vy", "vz", "roll_rate", "pitch_rate", "yaw_rate")
STATE_UNITS = ("m", "m", "m", "rad", "rad", "rad",
               "m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s")
NSTATE = 12
ANGLE_MASK = np.array([False] * 3 + [True] * 3 + [False] * 6)  # which variables are angles
POS, EULER, VEL, EULER_RATE = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


def _xp(a):
    if isinstance(a, np.ndarray) or np.isscalar(a):
        return np
    import jax.numpy as jnp
    return jnp


def wrap_angle(a):
    """Wrap angles to (-pi, pi]."""
    xp = _xp(a)
    return np.pi - xp.mod(np.pi - a, 2 * np.pi)


def wrap_error(diff, mask=ANGLE_MASK):
    """Wrap the angle entries (``mask``) of a difference of state vectors (..., n)."""
    xp = _xp(diff)
    return xp.where(mask, wrap_angle(diff), diff)


def quat_to_euler(q):
    """Unit quaternion (..., 4) wxyz -> ZYX Euler angles (..., 3) [roll, pitch, yaw]."""
    xp = _xp(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = xp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = xp.arcsin(xp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return xp.stack([roll, pitch, yaw], axis=-1)


def euler_to_quat(eul):
    """ZYX Euler angles (..., 3) -> unit quaternion (..., 4) wxyz."""
    xp = _xp(eul)
    h = eul / 2
    cr, cp, cy = xp.cos(h[..., 0]), xp.cos(h[..., 1]), xp.cos(h[..., 2])
    sr, sp, sy = xp.sin(h[..., 0]), xp.sin(h[..., 1]), xp.sin(h[..., 2])
    return xp.stack([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy], axis=-1)


def body_rates_to_euler_rates(eul, omega):
    """Body angular velocity (..., 3) -> ZYX Euler-angle rates (..., 3). Singular at pitch = ±pi/2."""
    xp = _xp(omega)
    r, p = eul[..., 0], eul[..., 1]
    wx, wy, wz = omega[..., 0], omega[..., 1], omega[..., 2]
    sr, cr, tp, cp = xp.sin(r), xp.cos(r), xp.tan(p), xp.cos(p)
    return xp.stack([wx + (sr * wy + cr * wz) * tp,
                     cr * wy - sr * wz,
                     (sr * wy + cr * wz) / cp], axis=-1)


def euler_rates_to_body_rates(eul, eul_rate):
    """ZYX Euler-angle rates (..., 3) -> body angular velocity (..., 3)."""
    xp = _xp(eul_rate)
    r, p = eul[..., 0], eul[..., 1]
    dr, dp, dy = eul_rate[..., 0], eul_rate[..., 1], eul_rate[..., 2]
    sr, cr, sp, cp = xp.sin(r), xp.cos(r), xp.sin(p), xp.cos(p)
    return xp.stack([dr - sp * dy,
                     cr * dp + sr * cp * dy,
                     -sr * dp + cr * cp * dy], axis=-1)


def free_joint_to_state(qpos7, qvel6):
    """Free-joint qpos (..., 7) and qvel (..., 6) -> paper state (..., 12)."""
    xp = _xp(qpos7)
    eul = quat_to_euler(qpos7[..., 3:7])
    eul_rate = body_rates_to_euler_rates(eul, qvel6[..., 3:6])
    return xp.concatenate([qpos7[..., 0:3], eul, qvel6[..., 0:3], eul_rate], axis=-1)


def state_to_free_joint(state):
    """Paper state (..., 12) -> free-joint qpos (..., 7), qvel (..., 6)."""
    xp = _xp(state)
    eul = state[..., EULER]
    qpos = xp.concatenate([state[..., POS], euler_to_quat(eul)], axis=-1)
    qvel = xp.concatenate([state[..., VEL], euler_rates_to_body_rates(eul, state[..., EULER_RATE])],
                          axis=-1)
    return qpos, qvel
