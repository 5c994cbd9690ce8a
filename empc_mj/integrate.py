"""A fourth-order Runge-Kutta step over MJX's dynamics, for the forecast.

MJX's own RK4 (``mjx.step`` with ``integrator="RK4"``) advances a free joint's quaternion from the
RK-weighted body rate, which is only second-order accurate in attitude: over a 1 s horizon at
50 ms steps it sits ~3e-5 m from C MuJoCo's RK4. Here RK4 runs on the position coordinates
themselves, with the quaternion rate q' = 1/2 q (0, w) as the derivative and the quaternion
renormalised after the step, so the error is fourth order: ~4e-6 m at 125 ms steps. Each step
costs the same four evaluations of the dynamics as MJX's RK4; the forecast gets the accuracy of
a 2.5x finer grid for free. The dynamics are MJX's (``dynamics.make_qacc``); only the quadrature
is ours.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


def quat_rate(q, w):
    """q' = 1/2 q (x) (0, w) for a unit quaternion q (wxyz) and body angular velocity w."""
    return 0.5 * jnp.stack([-q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
                            q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
                            q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
                            q[0] * w[2] + q[1] * w[1] - q[2] * w[0]])


class JointLayout:
    """Static per-joint map from qvel to the time derivative of qpos.

    Built from slices and concatenations in qpos order.
    """

    def __init__(self, model: mujoco.MjModel):
        self.nq = model.nq
        self.blocks = []        # (kind, qpos address, qvel address), in qpos order
        for j in np.argsort(model.jnt_qposadr):
            qa, va, typ = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j]), model.jnt_type[j]
            if typ == mujoco.mjtJoint.mjJNT_FREE:
                self.blocks += [("linear3", qa, va), ("quat", qa + 3, va + 3)]
            elif typ == mujoco.mjtJoint.mjJNT_BALL:
                self.blocks.append(("quat", qa, va))
            else:                                   # hinge, slide: qpos' = qvel
                self.blocks.append(("scalar", qa, va))

    def qpos_rate(self, qpos, qvel):
        parts = []
        for kind, qa, va in self.blocks:
            if kind == "quat":
                parts.append(quat_rate(qpos[qa:qa + 4], qvel[va:va + 3]))
            else:
                parts.append(qvel[va:va + (3 if kind == "linear3" else 1)])
        return jnp.concatenate(parts)

    def normalise(self, qpos):
        parts = []
        for kind, qa, _ in self.blocks:
            n = {"quat": 4, "linear3": 3, "scalar": 1}[kind]
            block = qpos[qa:qa + n]
            parts.append(block / jnp.linalg.norm(block) if kind == "quat" else block)
        return jnp.concatenate(parts)


RK4_NODES = (0.0, 0.5, 0.5, 1.0)           # stage i evaluates at q0 + dt * node_i * k_{i-1}
RK4_WEIGHTS = (1 / 6, 1 / 3, 1 / 3, 1 / 6)  # the step is dt * sum_i weight_i * k_i


def rk4_step(qacc, layout: JointLayout, data, dt: float, loop_stages: bool = False):
    """One classical RK4 step of (qpos, qvel) with the controls in ``data`` held; ``qacc(data)``
    gives the accelerations (``dynamics.make_qacc``).

    ``loop_stages`` runs the four stages as a loop over one traced evaluation of the dynamics
    instead of four: the same arithmetic (to round-off in the weighted sum), a quarter of the
    program to trace and compile (the forecast's cold compile on two CPU cores drops by more
    than half), at the cost of three more loop iterations a step; ``forecast`` says where it
    is used (``STAGE_LOOP_MIN_E``).
    """
    q0, v0 = data.qpos, data.qvel

    def f(q, v):
        return layout.qpos_rate(q, v), qacc(data.replace(qpos=q, qvel=v))

    if loop_stages:
        nodes, weights = jnp.asarray(RK4_NODES, q0.dtype), jnp.asarray(RK4_WEIGHTS, q0.dtype)

        def stage(i, carry):
            kq, kv, sq, sv = carry
            kq, kv = f(q0 + nodes[i] * dt * kq, v0 + nodes[i] * dt * kv)
            return kq, kv, sq + weights[i] * kq, sv + weights[i] * kv
        zq, zv = jnp.zeros_like(q0), jnp.zeros_like(v0)
        _, _, sq, sv = jax.lax.fori_loop(0, 4, stage, (zq, zv, zq, zv))
        return data.replace(qpos=layout.normalise(q0 + dt * sq), qvel=v0 + dt * sv)

    k1q, k1v = f(q0, v0)
    k2q, k2v = f(q0 + 0.5 * dt * k1q, v0 + 0.5 * dt * k1v)
    k3q, k3v = f(q0 + 0.5 * dt * k2q, v0 + 0.5 * dt * k2v)
    k4q, k4v = f(q0 + dt * k3q, v0 + dt * k3v)
    q = layout.normalise(q0 + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q))
    v = v0 + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return data.replace(qpos=q, qvel=v)
