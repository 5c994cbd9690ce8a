"""The estimator's ensemble and its forecast: each member a 12-state and its own model parameters.

The augmented state of member e is [x_e, theta_e]: the paper's 12 variables and P parameters
drawn from the registry ``PARAMETERS`` (the names in ``EstimatorParams.estimate``). One control
period of the forecast, the command u held, is

    x_e+     = F(x_e, u; kappa(theta_e)) + q_x sqrt(T) eps_x,      eps_x ~ N(0, I)
    theta_e+ = theta_e + q_theta sqrt(T) eps_theta,                eps_theta ~ N(0, I)

with F the forecast's engine (``integrate.rk_step`` over MJX's lean dynamics,
``dynamics.smooth_qacc``) on a model whose fields kappa(theta_e) are the member's own: the
parameters ride in as batched ``mjx.Model`` fields under ``vmap`` (``tree_replace`` inside the
vmapped member), never as rebuilt models. The random walk (rates q per square-root second, T the
control period) is the parameters' process model: it keeps their spread from collapsing, so that
a slowly changing plant stays trackable. Every parameter set maps to one canonical physical
vector (``PHYSICAL``), so one compiled step serves every ``estimate``.
"""

from __future__ import annotations

import contextlib
import io
import math
from dataclasses import dataclass, fields
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):   # MJX prints a notice when warp is absent
    from mujoco import mjx

from .dynamics import has_constraints, smooth_qacc
from .errors import UserError
from .integrate import TABLEAUS, JointLayout, rk_step
from .model import Vehicle
from .plant import steps_per_period
from .state import free_joint_to_state, state_to_free_joint, wrap_angle, ANGLE_MASK

# The canonical physical parameters, (E, 11): what the MJX step reads, whatever is estimated.
PHYSICAL = ("force_x", "force_y", "force_z",      # N, world frame, at the vehicle's COM
            "torque_x", "torque_y", "torque_z",   # N m, body frame
            "mass_scale",                         # x body_mass and body_inertia
            "thrust_scale",                       # x actuator_gear (force and reaction torque)
            "com_x", "com_y", "com_z")            # m, body_ipos offset in the body frame
NOMINAL = np.array([0.0] * 6 + [1.0, 1.0] + [0.0] * 3)   # (11,) the model as loaded


class Block(NamedTuple):
    """One name of ``estimate``: its columns of ``PHYSICAL`` and the settings of its spread."""
    columns: tuple[int, ...]      # indices into PHYSICAL
    std: tuple[str, ...]          # EstimatorParams field giving each column's prior std
    rate: tuple[str, ...]         # ... and its random-walk rate (per sqrt(s))


PARAMETERS = {
    "wrench": Block((0, 1, 2, 3, 4, 5), ("force_std",) * 3 + ("torque_std",) * 3,
                    ("force_rate",) * 3 + ("torque_rate",) * 3),
    "mass": Block((6,), ("mass_std",), ("mass_rate",)),
    "thrust": Block((7,), ("thrust_std",), ("thrust_rate",)),
    "com": Block((8, 9, 10), ("com_std",) * 3, ("com_rate",) * 3),
}


@dataclass(frozen=True)
class EstimatorParams:
    """Prior spreads (std of the initial ensemble) and random-walk rates (std per sqrt(s)).

    Defaults for the paper's 2 kg quadrotor (weight 19.6 N): a force prior of 1 N is a 5 % mass
    error's weight; a torque of 0.1 N m is a 2 cm COM offset's; the rates let a parameter drift
    by ~one prior std in a minute or more, slow against the 0.25 s period, so that the filter
    averages many measurements yet follows a change (a payload, wind).
    """

    estimate: tuple[str, ...] = ("wrench",)   # names of PARAMETERS, in the order of theta
    force_std: float = 1.0         # N
    torque_std: float = 0.1        # N m
    mass_std: float = 0.1          # scale
    thrust_std: float = 0.05       # scale
    com_std: float = 0.02          # m
    force_rate: float = 0.1        # N / sqrt(s)
    torque_rate: float = 0.01      # N m / sqrt(s)
    mass_rate: float = 0.005       # 1 / sqrt(s)
    thrust_rate: float = 0.005     # 1 / sqrt(s)
    com_rate: float = 0.001        # m / sqrt(s)
    # The 12-state: prior std and additive process noise, per group (position m, attitude rad,
    # velocity m/s, Euler-angle rate rad/s). The process noise stands for the forecast's own
    # error (integration, unmodelled dynamics); zero position/attitude noise: those are
    # integrals of the velocities, which carry it.
    state_std: tuple[float, float, float, float] = (0.01, 0.01, 0.01, 0.01)
    state_rate: tuple[float, float, float, float] = (0.0, 0.0, 0.01, 0.01)

    def __post_init__(self):
        estimate = (self.estimate,) if isinstance(self.estimate, str) else tuple(self.estimate)
        object.__setattr__(self, "estimate", estimate)
        known = ", ".join(PARAMETERS)
        for name in estimate:
            if name not in PARAMETERS:
                raise UserError(f"estimate: unknown parameter {name!r} (known: {known})")
        if len(set(estimate)) != len(estimate):
            raise UserError(f"estimate: a parameter is named twice in {list(estimate)}")
        for f in fields(self):
            if f.name == "estimate":
                continue
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if f.name.startswith("state_") and len(values) != 4:
                raise UserError(f"{f.name}: 4 values (position, attitude, velocity, rate), "
                                f"got {len(values)}")
            positive = f.name.endswith("_std") or f.name == "state_std"
            for v in values:
                if not (math.isfinite(v) and (v > 0 if positive else v >= 0)):
                    need = "> 0" if positive else ">= 0"
                    raise UserError(f"{f.name} must be finite and {need}, got {v!r}")

    @property
    def columns(self) -> tuple[int, ...]:
        """theta's columns in PHYSICAL, (P,)."""
        return tuple(c for name in self.estimate for c in PARAMETERS[name].columns)

    @property
    def names(self) -> tuple[str, ...]:
        """theta's column names (the ``params`` of a trajectory), (P,)."""
        return tuple(PHYSICAL[c] for c in self.columns)

    def _per_column(self, which: str) -> np.ndarray:
        return np.array([getattr(self, f) for name in self.estimate
                         for f in getattr(PARAMETERS[name], which)], dtype=float)

    @property
    def theta_std(self) -> np.ndarray:
        return self._per_column("std")           # (P,)

    @property
    def theta_rate(self) -> np.ndarray:
        return self._per_column("rate")          # (P,)


class EnsembleState(NamedTuple):
    """The estimator's ensemble: a pytree, so it passes through ``jit``, ``vmap``, ``scan``."""
    members: jax.Array    # (E, 12) the paper's state of each member
    theta: jax.Array      # (E, P) each member's parameters, columns ``EstimatorParams.names``


def _groups(four) -> np.ndarray:
    """Per-group values (position, attitude, velocity, rate) -> (12,)."""
    return np.repeat(np.asarray(four, dtype=float), 3)


def init(params: EstimatorParams, x0, key, ensemble: int) -> EnsembleState:
    """E members around the state x0 (12,) and the nominal parameters, with the prior spreads:
    x_e = x0 + diag(state_std) eps_e, theta_e = theta_nominal + diag(theta_std) eta_e."""
    x0 = jnp.asarray(x0, jnp.result_type(float))
    P = len(params.columns)
    # One draw for both (each jax.random.normal is a ~1 s compile of its own on the CPU).
    eps = jax.random.normal(key, (ensemble, 12 + P), x0.dtype)           # (E, 12 + P)
    members = x0 + _groups(params.state_std) * eps[:, :12]
    members = jnp.where(ANGLE_MASK, wrap_angle(members), members)
    theta = NOMINAL[list(params.columns)] + params.theta_std * eps[:, 12:]
    return EnsembleState(members, theta)


def physical(params: EstimatorParams, theta):
    """theta (E, P) -> the canonical physical parameters (E, 11): estimated columns from theta,
    the rest nominal."""
    phys = jnp.broadcast_to(jnp.asarray(NOMINAL, theta.dtype), (theta.shape[0], len(PHYSICAL)))
    return phys.at[:, list(params.columns)].set(theta) if params.columns else phys


def random_walk(state: EnsembleState, key, params: EstimatorParams, period: float):
    """The process noise of one period T: x += q_x sqrt(T) eps, theta += q_theta sqrt(T) eta."""
    x, th = state.members, state.theta
    sx = jnp.asarray(_groups(params.state_rate) * math.sqrt(period), x.dtype)
    st = jnp.asarray(params.theta_rate * math.sqrt(period), th.dtype)
    eps = jax.random.normal(key, (x.shape[0], 12 + th.shape[1]), x.dtype)   # one draw: init
    x = x + sx * eps[:, :12]
    th = th + st * eps[:, 12:]
    return EnsembleState(jnp.where(ANGLE_MASK, wrap_angle(x), x), th)


def _rotate(q, v):
    """v (3,) from the frame of the quaternion q (wxyz) to the world: R(q) v. q is normalised
    first: a Runge-Kutta stage's quaternion is off unit length by O((omega dt)^2), which would
    scale the torque by its squared norm (MJX's kinematics normalise theirs too)."""
    q = q / jnp.linalg.norm(q)
    w, u = q[0], q[1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def member_model(mx, vehicle: Vehicle, phys):
    """The member's ``mjx.Model``: the vehicle body's mass and inertia scaled together (a uniform
    change of density: the same radii of gyration), the actuators' gear scaled (force and yaw
    reaction alike), the body's inertial frame shifted. ``phys`` (11,) may be a vmapped tracer,
    so the fields come out batched. Only the vehicle's own body changes: the models it accepts
    are one rigid body (model.py); ``body_subtreemass`` of the body follows its mass (MJX's
    smooth dynamics do not read it, the world body's is left as loaded). ``mx`` must come from
    ``member_base_model`` for a COM offset to act fully."""
    b = vehicle.body_id
    s = phys[6]
    return mx.tree_replace({
        "body_mass": mx.body_mass.at[b].multiply(s),
        "body_inertia": mx.body_inertia.at[b].multiply(s),
        "body_subtreemass": mx.body_subtreemass.at[b].multiply(s),
        "actuator_gear": mx.actuator_gear * phys[7],
        "body_ipos": mx.body_ipos.at[b].add(phys[8:11]),
    })


def member_base_model(vehicle: Vehicle) -> mujoco.MjModel:
    """The model the members' fields are edited from: the vehicle's, compiled with no body
    "simple". MuJoCo compiles a body whose COM sits at its frame's origin as simple, with a
    diagonal, sparse mass matrix (``M_rownnz`` 1 a row); MJX keeps that sparsity, so a batched
    ``body_ipos`` offset would lose the linear-angular coupling it creates (seen: a 2 cm offset's
    pitch acceleration off by 5 % at rest, more in motion). Non-simple bodies get the full
    6 x 6 structure; the nominal dynamics are the same (the couplings are zero)."""
    spec = mujoco.MjSpec.from_file(vehicle.path)
    for body in spec.bodies:
        body.simple = False
    return spec.compile()


def make_member_step(vehicle: Vehicle, control_period: float, max_dt: float = 0.125,
                     integrator: str = "rk4") -> Callable:
    """Return ``step(members, phys, ctrl) -> members``, jitted: one control period for every
    member, (E, 12), (E, 11), (nu,) or (E, nu) -> (E, 12).

    The period is covered by whole steps of at most ``max_dt`` (``plant.steps_per_period``) of
    ``integrate.rk_step`` (``"rk4"`` or ``"rk6"``) over ``dynamics.smooth_qacc`` with applied
    forces on: the lean path sums ``qfrc_applied`` and ``xfrc_applied`` (``xfrc_accumulate``,
    force and torque at the body's COM ``xipos``) when ``applied=True``, which this step uses;
    the wrench is set at every stage because its torque is in the body frame, rotated to the
    world by the stage's own attitude (the free joint's quaternion is the body's). The stages
    run as a loop (``loop_stages``): a quarter of the unrolled program to compile, the same
    arithmetic. Members are vmapped on one device (the closed loop's member split,
    ``runtime.member_mesh``, is the caller's).
    """
    if integrator not in TABLEAUS:
        raise UserError(f"estimator integrator must be one of {', '.join(TABLEAUS)}, "
                        f"got {integrator!r}")
    model = member_base_model(vehicle)
    substeps, dt = steps_per_period(max_dt, control_period)
    model.opt.timestep = dt
    mx = mjx.put_model(model)
    if model.nv > 12 or has_constraints(mx):
        raise UserError(f"{vehicle.path}: the estimator's forecast needs an unconstrained "
                        "model of at most 12 dofs (the lean dynamics)")
    layout, rest = JointLayout(model), mjx.make_data(mx)
    qa, va, b = vehicle.qpos_adr, vehicle.qvel_adr, vehicle.body_id

    def one(x, phys, ctrl):                                   # (12,), (11,), (nu,) -> (12,)
        m = member_model(mx, vehicle, phys)
        q7, v6 = state_to_free_joint(x)
        qpos = rest.qpos.astype(x.dtype).at[qa:qa + 7].set(q7)
        qvel = rest.qvel.astype(x.dtype).at[va:va + 6].set(v6)
        data = rest.replace(qpos=qpos, qvel=qvel, ctrl=ctrl.astype(x.dtype))

        def qacc(d):
            torque = _rotate(d.qpos[qa + 3:qa + 7], phys[3:6])
            xfrc = jnp.zeros((model.nbody, 6), x.dtype).at[b].set(
                jnp.concatenate([phys[0:3], torque]))
            return smooth_qacc(m, d.replace(xfrc_applied=xfrc), applied=True)

        def substep(_, qv):
            d = rk_step(qacc, layout, data.replace(qpos=qv[0], qvel=qv[1]), dt, True,
                        integrator)
            return d.qpos, d.qvel
        q, v = jax.lax.fori_loop(0, substeps, substep, (qpos, qvel))
        return free_joint_to_state(q[qa:qa + 7], v[va:va + 6])

    # Plain jax.jit, so that it nests: inside the closed loop's one compiled cycle it is
    # inlined, and the cycle's own ``runtime.jit`` sets the XLA options (which JAX accepts on
    # a top-level jit only); called alone it compiles once per shape.
    members_step = jax.jit(jax.vmap(one))

    def step(members, phys, ctrl):
        # One command for all, or one each: always (E, nu) into one compiled program.
        ctrl = jnp.broadcast_to(jnp.asarray(ctrl, members.dtype), (members.shape[0], model.nu))
        return members_step(members, phys, ctrl)

    return step


def forecast(state: EnsembleState, ctrl, key, step: Callable, params: EstimatorParams,
             period: float) -> EnsembleState:
    """One control period of the augmented ensemble (module docstring): every member through
    ``step`` (``make_member_step``, made for the same ``period``) with its own parameters, the
    command ``ctrl`` (nu,) held (or one per member, (E, nu)), then the random walk."""
    members = step(state.members, physical(params, state.theta), ctrl)       # (E, 12)
    return random_walk(EnsembleState(members, state.theta), key, params, period)
