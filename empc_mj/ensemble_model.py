"""The estimator's ensemble and its forecast: each member a 12-state and its own model parameters.

The augmented state of member e is [x_e, theta_e]: the paper's 12 variables and P parameters
drawn from the registry ``PARAMETERS`` (the names in ``EstimatorParams.estimate``). One control
period of the forecast, the command u held, is

    x_e+     = F(x_e, u; kappa(theta_e)) + q_x sqrt(T) eps_x,      eps_x ~ N(0, I)
    theta_e+ = theta_e + q_theta sqrt(T) eps_theta,                eps_theta ~ N(0, I)

(the draws centred over the members, ``random_walk``)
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
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco

with contextlib.redirect_stdout(io.StringIO()):   # MJX prints a notice when warp is absent
    from mujoco import mjx

from .dynamics import has_constraints, smooth_qacc
from .errors import UserError
from .integrate import TABLEAUS, JointLayout, rk_step
from .model import Vehicle
from .estimation_settings import NOMINAL, PHYSICAL, EstimatorParams, groups  # noqa: F401
from .plant import steps_per_period
from .sampling import exact_moments
from .state import free_joint_to_state, state_to_free_joint, wrap_angle, ANGLE_MASK

class EnsembleState(NamedTuple):
    """The estimator's ensemble: a pytree, so it passes through ``jit``, ``vmap``, ``scan``."""
    members: jax.Array    # (E, 12) the paper's state of each member
    theta: jax.Array      # (E, P) each member's parameters, columns ``EstimatorParams.names``


def init(params: EstimatorParams, x0, key, ensemble: int) -> EnsembleState:
    """E members around the state x0 (12,) and the nominal parameters, with the prior spreads:
    x_e = x0 + diag(state_std) eps_e, theta_e = theta_nominal + diag(theta_std) eta_e.

    The draws have exact first and second moments where E > 12 + P (zero mean, sample
    covariance I: the centred Gaussian draws' QR factor, scaled): a plain draw's sample
    cross-covariance between state and parameters, ~1/sqrt(E) of their spreads, would let the
    first analysis move the parameters by a state correction alone (seen: 0.4 N of force
    from a 1 N prior at E = 100, before any forecast had informed it)."""
    x0 = jnp.asarray(x0, jnp.result_type(float))
    P = len(params.columns)
    # One draw for both (each jax.random.normal is a ~1 s compile of its own on the CPU).
    eps = jax.random.normal(key, (ensemble, 12 + P), x0.dtype)           # (E, 12 + P)
    eps = exact_moments(eps) if ensemble > 12 + P else eps - eps.mean(axis=0)
    members = x0 + groups(params.state_std) * eps[:, :12]
    members = jnp.where(ANGLE_MASK, wrap_angle(members), members)
    theta = params.nominal[list(params.columns)] + params.theta_std * eps[:, 12:]
    return EnsembleState(members, theta)


def physical(params: EstimatorParams, theta):
    """theta (E, P) -> the canonical physical parameters (E, 11), or (E, 11 + nu) with ``rotors``:
    estimated columns from theta, the rest nominal."""
    phys = jnp.broadcast_to(jnp.asarray(params.nominal, theta.dtype),
                            (theta.shape[0], params.width))
    return phys.at[:, list(params.columns)].set(theta) if params.columns else phys


def random_walk(state: EnsembleState, key, params: EstimatorParams, period: float):
    """The process noise of one period T: x += q_x sqrt(T) eps, theta += q_theta sqrt(T) eta.

    The draws are centred over the members (and scaled by sqrt(E / (E - 1)), so that each
    increment's variance stays q^2 T): the noise widens the ensemble without moving its mean.
    Uncentred, the mean of E increments would walk by q sqrt(T / E) a period (0.005 N of force
    a period at the defaults and E = 100), which the controller, planning with the mean, flies
    as a disturbance that is not there."""
    x, th = state.members, state.theta
    E = x.shape[0]
    sx = jnp.asarray(groups(params.state_rate) * math.sqrt(period), x.dtype)
    st = jnp.asarray(params.theta_rate * math.sqrt(period), th.dtype)
    eps = jax.random.normal(key, (E, 12 + th.shape[1]), x.dtype)         # one draw: init
    eps = (eps - eps.mean(axis=0)) * math.sqrt(E / (E - 1.0))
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
    smooth dynamics do not read it, the world body's is left as loaded). With (11 + nu,)
    parameters each actuator's gear is also scaled by its own efficiency. ``mx`` must come from
    ``member_base_model`` for a COM offset to act fully."""
    b = vehicle.body_id
    s = phys[6]
    gear = mx.actuator_gear * phys[7]
    if phys.shape[-1] > len(PHYSICAL):                        # the per-rotor efficiencies
        gear = gear * phys[len(PHYSICAL):, None]
    return mx.tree_replace({
        "body_mass": mx.body_mass.at[b].multiply(s),
        "body_inertia": mx.body_inertia.at[b].multiply(s),
        "body_subtreemass": mx.body_subtreemass.at[b].multiply(s),
        "actuator_gear": gear,
        "body_ipos": mx.body_ipos.at[b].add(phys[8:11]),
    })


def member_qacc(mx, model: mujoco.MjModel, vehicle: Vehicle, phys) -> Callable:
    """``qacc(data)`` of the member with parameters ``phys`` (11,): MJX's lean dynamics
    (``dynamics.smooth_qacc``, applied forces on) on ``member_model``, with the wrench applied
    at the body's COM: the force in the world frame, the torque given in the body frame and
    rotated by the data's own attitude (each Runge-Kutta stage's)."""
    m = member_model(mx, vehicle, phys)
    qa, b = vehicle.qpos_adr, vehicle.body_id

    def qacc(d):
        torque = _rotate(d.qpos[qa + 3:qa + 7], phys[3:6])
        xfrc = jnp.zeros((model.nbody, 6), d.qpos.dtype).at[b].set(
            jnp.concatenate([phys[0:3], torque]).astype(d.qpos.dtype))
        return smooth_qacc(m, d.replace(xfrc_applied=xfrc), applied=True)
    return qacc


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
    member, (E, 12), (E, 11) (or (E, 11 + nu), ``physical``), (nu,) or (E, nu) -> (E, 12).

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
    qa, va = vehicle.qpos_adr, vehicle.qvel_adr

    def one(x, phys, ctrl):                                   # (12,), (11[+nu],), (nu,)
        q7, v6 = state_to_free_joint(x)
        qpos = rest.qpos.astype(x.dtype).at[qa:qa + 7].set(q7)
        qvel = rest.qvel.astype(x.dtype).at[va:va + 6].set(v6)
        data = rest.replace(qpos=qpos, qvel=qvel, ctrl=ctrl.astype(x.dtype))
        qacc = member_qacc(mx, model, vehicle, phys)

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
