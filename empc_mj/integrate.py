"""Explicit Runge-Kutta steps over MJX's dynamics, for the forecast: RK4, and a sixth-order
method for long steps (``TABLEAUS``).

MJX's own RK4 (``mjx.step`` with ``integrator="RK4"``) before mujoco-mjx 4.1 advances a free
joint's quaternion from the RK-weighted body rate, which is only second-order accurate in
attitude: over a 1 s horizon at 50 ms steps it sits ~3e-5 m from C MuJoCo's RK4. (From 4.1 it
integrates orientations as C MuJoCo 4.1 does, Runge-Kutta-Munthe-Kaas, fourth order; the steps
here are kept for the same result on every version, the sixth-order tableau and the lean
dynamics, none of which ``mjx.step`` offers.) Here RK4 runs on the position coordinates
themselves, with the quaternion rate q' = 1/2 q (0, w) as the derivative and the quaternion
renormalised after the step, so the error is fourth order: ~4e-6 m at 125 ms steps. Each step
costs the same four evaluations of the dynamics as MJX's RK4; the forecast gets the accuracy of
a 2.5x finer grid for free. The same holds for the sixth-order tableau. The dynamics are MJX's
(``dynamics.make_qacc``); only the quadrature is ours.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class Tableau:
    """An explicit Runge-Kutta method: stage i evaluates the dynamics at
    y0 + dt * sum_j a[i][j] k_j (j < i); the step is y0 + dt * sum_i b[i] k_i."""

    order: int
    a: tuple      # rows of the strictly lower-triangular Butcher matrix, row i of length i
    b: tuple      # weights, one a stage

    @property
    def stages(self) -> int:
        return len(self.b)

    @property
    def chain(self) -> bool:
        """Each stage uses the one before only (RK4): a stage loop need carry only that one."""
        return all(not any(row[:-1]) for row in self.a[1:])


TABLEAUS = {
    # Classical fourth-order Runge-Kutta: 4 evaluations a step.
    "rk4": Tableau(4, ((), (1 / 2,), (0, 1 / 2), (0, 0, 1)), (1 / 6, 1 / 3, 1 / 3, 1 / 6)),
    # Butcher's (1964) sixth-order method, 7 evaluations a step. Over the paper's 1 s horizon
    # it buys accuracy where RK4 buys steps: one 1 s step (7 evaluations) sits 2.9e-4 m from the
    # plant, two 0.5 s steps (14) 6.0e-6 m, against 7.6e-5 m for RK4's 4 x 0.25 s (16) and
    # 5.1e-6 m for its 8 x 0.125 s (32) (float32, the paper's quadrotor; BENCHMARKS.md).
    "rk6": Tableau(6, ((), (1 / 3,), (0, 2 / 3), (1 / 12, 1 / 3, -1 / 12),
                       (-1 / 16, 9 / 8, -3 / 16, -3 / 8), (0, 9 / 8, -3 / 8, -3 / 4, 1 / 2),
                       (9 / 44, -9 / 11, 63 / 44, 18 / 11, 0, -16 / 11)),
                   (11 / 120, 0, 27 / 40, 27 / 40, -4 / 15, -4 / 15, 11 / 120)),
}


def rk_step(qacc, layout: JointLayout, data, dt: float, loop_stages: bool = False,
            method: str = "rk4"):
    """One explicit Runge-Kutta step (``TABLEAUS[method]``) of (qpos, qvel) with the controls in
    ``data`` held; ``qacc(data)`` gives the accelerations (``dynamics.make_qacc``).

    ``loop_stages`` runs the stages as a loop over one traced evaluation of the dynamics
    instead of one each: the same arithmetic (to round-off in the weighted sums), a quarter of
    RK4's program (a seventh of RK6's) to trace and compile (RK4's forecast's cold compile on two
    CPU cores drops by more than half), at the cost of a loop iteration a stage; ``forecast``
    says where it is used (``STAGE_LOOP_MAX_E``). A chain (RK4) carries the last stage's
    derivative and a running sum; any other tableau carries all of them, (stages, n).
    """
    tab = TABLEAUS[method]
    q0, v0 = data.qpos, data.qvel

    def f(q, v):
        return layout.qpos_rate(q, v), qacc(data.replace(qpos=q, qvel=v))

    # A chain (RK4) has its own loop: faster than the general one below (E = 1024, 2 cores:
    # forecast 20-21 against 23-26 ms).
    if loop_stages and tab.chain:
        nodes = jnp.asarray([0.0] + [row[-1] for row in tab.a[1:]], q0.dtype)
        weights = jnp.asarray(tab.b, q0.dtype)

        def stage(i, carry):
            kq, kv, sq, sv = carry
            kq, kv = f(q0 + nodes[i] * dt * kq, v0 + nodes[i] * dt * kv)
            return kq, kv, sq + weights[i] * kq, sv + weights[i] * kv
        # Zeros made from the state (x - x is +0 for finite x), so that under vmap the carry
        # is batched from the start and the loop's body is batched once, not twice.
        zq, zv = q0 - q0, v0 - v0
        _, _, sq, sv = jax.lax.fori_loop(0, tab.stages, stage, (zq, zv, zq, zv))
        return data.replace(qpos=layout.normalise(q0 + dt * sq), qvel=v0 + dt * sv)

    if loop_stages:
        s = tab.stages
        A = jnp.asarray([row + (0.0,) * (s - len(row)) for row in tab.a], q0.dtype)   # (s, s)
        b = jnp.asarray(tab.b, q0.dtype)                                               # (s,)

        def stage(i, K):
            Kq, Kv = K                                          # (s, nq), (s, nv); rows >= i 0
            kq, kv = f(q0 + dt * (A[i] @ Kq), v0 + dt * (A[i] @ Kv))
            return Kq.at[i].set(kq), Kv.at[i].set(kv)
        zeros = (jnp.broadcast_to(q0 - q0, (s, *q0.shape)),              # batched, as above
                 jnp.broadcast_to(v0 - v0, (s, *v0.shape)))
        Kq, Kv = jax.lax.fori_loop(0, s, stage, zeros)
        return data.replace(qpos=layout.normalise(q0 + dt * (b @ Kq)), qvel=v0 + dt * (b @ Kv))

    def combine(y0, ks, coefs):                  # y0 + dt * sum_j c_j k_j, zero terms skipped
        terms = [c * k for c, k in zip(coefs, ks) if c]
        return y0 + dt * sum(terms[1:], terms[0]) if terms else y0

    kq, kv = [], []
    for row in tab.a:
        q, v = f(combine(q0, kq, row), combine(v0, kv, row))
        kq.append(q)
        kv.append(v)
    return data.replace(qpos=layout.normalise(combine(q0, kq, tab.b)), qvel=combine(v0, kv, tab.b))
