"""Load a multirotor MJCF and read off what the controller needs: the free body the actuators
move, each actuator's wrench per unit control (the allocation matrix B), the hover trim, and a
perturbation basis that means the same thing on every vehicle.

Conventions a model must follow (models/README.md has a worked example): one free-floating body
carries every actuator; each actuator has a ``ctrlrange``, no activation dynamics, a fixed gain
and at most a constant bias, and acts through a site on that body (``gear`` = force and torque
axes in the site frame, e.g. ``0 0 1 0 0 c`` for a rotor with yaw reaction c) or directly on the
free joint (``gear`` = a 6-vector: only its torque part, which acts in the body frame, is
allowed; the force part acts in the world frame and would not tilt with the vehicle). The
vehicle is one rigid body: no other joints below its free joint.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from .errors import UserError

PACKAGE_MODELS = Path(__file__).resolve().parent.parent / "models"
DEFAULT_MODEL = PACKAGE_MODELS / "quadrotor.xml"

# The paper's vehicle and its first-guess spread, sigma0 = 0.01 per rotor: drawn in the rotor
# modes (collective, two tilts, yaw), it excites these body accelerations per unit of sigma:
# [vertical m/s^2, roll rad/s^2, pitch rad/s^2, yaw rad/s^2] = (2/m, sqrt2 l/Ixx, sqrt2 l/Iyy, 2b/Izz).
_M, _I, _L, _B = 2.0, (1.2, 1.2, 2.3), 0.25, 0.2
PAPER_ACCEL_PER_SIGMA = np.array([2 / _M, np.sqrt(2) * _L / _I[0], np.sqrt(2) * _L / _I[1],
                                  2 * _B / _I[2]])
CONTROLLED = [2, 3, 4, 5]    # rows of B a multirotor must reach: thrust, roll, pitch, yaw torque


@dataclass(frozen=True, eq=False)
class Vehicle:
    """A loaded multirotor model and its derived constants (all NumPy, float64)."""

    path: str
    sha256: str
    model: mujoco.MjModel
    body_id: int            # the free-floating body the actuators move
    qpos_adr: int           # its free joint's first qpos index (7 entries follow)
    qvel_adr: int           # its free joint's first qvel index (6 entries follow)
    mass: float             # subtree mass of that body, kg
    inertia: np.ndarray     # (3,) rotational inertia about the body frame axes, kg m^2
    actuator_names: tuple[str, ...]
    ctrl_lo: np.ndarray     # (nu,)
    ctrl_hi: np.ndarray     # (nu,)
    allocation: np.ndarray  # (6, nu) [world force; body torque] per unit control, level attitude
    wrench_offset: np.ndarray   # (6,) wrench at zero control (constant actuator biases)
    trim: np.ndarray        # (nu,) hover command: m g up, zero torque about the body origin
    perturbation: np.ndarray    # (nu, 4) command perturbation per unit sigma, see sampling.py

    @property
    def nu(self) -> int:
        return self.model.nu

    @property
    def name(self) -> str:
        return Path(self.path).stem


def load_model(path: str | Path) -> mujoco.MjModel:
    """Compile an MJCF file, turning every failure into a one-line ``UserError``."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{path}: model file not found")
    try:
        return mujoco.MjModel.from_xml_path(str(p))
    except Exception as exc:  # MuJoCo raises ValueError with its own parser message
        msg = " ".join(str(exc).split())
        raise UserError(f"{path}: cannot load model: {msg}") from None


def _free_root(model, body: int) -> int | None:
    """The free-jointed ancestor of ``body`` (or itself), None if it is not free-floating."""
    while body > 0:
        j = model.body_jntadr[body]
        if model.body_jntnum[body] and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            return body
        body = model.body_parentid[body]
    return None


def _actuated_body(model, i: int, path) -> int:
    trn, target = model.actuator_trntype[i], model.actuator_trnid[i, 0]
    name = model.actuator(i).name or f"actuator {i}"
    if trn == mujoco.mjtTrn.mjTRN_SITE and model.actuator_trnid[i, 1] < 0:
        return int(model.site_bodyid[target])
    if trn == mujoco.mjtTrn.mjTRN_JOINT and model.jnt_type[target] == mujoco.mjtJoint.mjJNT_FREE:
        if np.any(model.actuator_gear[i, :3] != 0):
            raise UserError(f"{path}: actuator {name!r} pushes the free joint with a world-frame "
                            "force, which does not tilt with the vehicle; put thrust on a site")
        return int(model.jnt_bodyid[target])
    raise UserError(f"{path}: actuator {name!r}: unsupported transmission (use a site on the "
                    "vehicle, or the vehicle's free joint)")


def _check_actuator(model, i: int, path) -> tuple[float, float]:
    """(gain, constant bias) of an affine, dynamics-free actuator."""
    name = model.actuator(i).name or f"actuator {i}"
    if model.actuator_dyntype[i] != mujoco.mjtDyn.mjDYN_NONE:
        raise UserError(f"{path}: actuator {name!r} has activation dynamics, which the "
                        "controller does not model; use dyntype none")
    if model.actuator_gaintype[i] != mujoco.mjtGain.mjGAIN_FIXED:
        raise UserError(f"{path}: actuator {name!r} needs a fixed gain")
    bias = model.actuator_biasprm[i]
    if model.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_NONE:
        return float(model.actuator_gainprm[i, 0]), 0.0
    if model.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE and not bias[1:3].any():
        return float(model.actuator_gainprm[i, 0]), float(bias[0])
    raise UserError(f"{path}: actuator {name!r} has a length or velocity dependent bias")


def _geometry(model, body, qpos_adr, qvel_adr):
    """Kinematics at level attitude: (data, body origin, subtree COM, 6x6 free-dof mass matrix)."""
    data = mujoco.MjData(model)
    data.qpos[qpos_adr + 3:qpos_adr + 7] = (1, 0, 0, 0)   # body frame = world frame
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    dofs = slice(qvel_adr, qvel_adr + 6)
    return data, data.xpos[body].copy(), data.subtree_com[body].copy(), M[dofs, dofs]


def allocation_matrix(model, data, origin, actuators, path):
    """B (6, nu) and the bias wrench (6,), from each actuator's transmission geometry.

    A site actuator with gear (f, t) in the site frame applies force R f at the site and torque
    R t; on the free joint that is world force R f and torque (p - o) x R f + R t about the body
    origin o (at level attitude the body and world axes coincide).
    """
    B = np.zeros((6, model.nu))
    offset = np.zeros(6)
    for i in range(model.nu):
        gain, bias = _check_actuator(model, i, path)
        gear = model.actuator_gear[i].copy()
        if model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_SITE:
            s = model.actuator_trnid[i, 0]
            R = data.site_xmat[s].reshape(3, 3)
            f, t = R @ gear[:3], R @ gear[3:]
            col = np.concatenate([f, np.cross(data.site_xpos[s] - origin, f) + t])
        else:                                   # the free joint itself: gear is the wrench
            col = gear
        B[:, i] = gain * col
        offset += bias * col
    return B, offset


def hover_trim(B, target, lo, hi, iters=20000):
    """A command inside [lo, hi] with B u = target: the min-norm solution if it fits the box,
    else projected gradient descent on ||B u - target||^2 inside the box."""
    u, *_ = np.linalg.lstsq(B, target, rcond=None)
    if np.all(u >= lo) and np.all(u <= hi):
        return u
    u = np.clip(u, lo, hi)
    step = 1.0 / max(np.linalg.norm(B, 2) ** 2, 1e-300)
    for _ in range(iters):
        u = np.clip(u - step * B.T @ (B @ u - target), lo, hi)
    return u


def analyse(path: str | Path = DEFAULT_MODEL) -> Vehicle:
    """Load ``path`` and derive the vehicle's constants; errors name the file and the problem."""
    model = load_model(path)
    if not any(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE for j in range(model.njnt)):
        raise UserError(f"{path}: no free joint: a multirotor needs one free-floating body")
    if model.nu == 0:
        raise UserError(f"{path}: the model has no actuators")
    roots = {_free_root(model, _actuated_body(model, i, path)) for i in range(model.nu)}
    if None in roots:
        raise UserError(f"{path}: an actuator acts on a body that is not free-floating")
    if len(roots) > 1:
        names = ", ".join(model.body(b).name or str(b) for b in sorted(roots))
        raise UserError(f"{path}: the actuators move several free bodies ({names}); expected one")
    body = roots.pop()
    inner = [j for j in range(model.njnt) if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE
             and _free_root(model, int(model.jnt_bodyid[j])) == body]
    if inner:
        names = ", ".join(model.joint(j).name or str(j) for j in inner)
        raise UserError(f"{path}: the vehicle has joints besides its free joint ({names}); "
                        "it must be one rigid body")
    joint = model.body_jntadr[body]
    qpos_adr, qvel_adr = int(model.jnt_qposadr[joint]), int(model.jnt_dofadr[joint])
    lo = model.actuator_ctrlrange[:, 0].astype(float).copy()
    hi = model.actuator_ctrlrange[:, 1].astype(float).copy()
    unlimited = ~model.actuator_ctrllimited.astype(bool)
    if unlimited.any():
        names = ", ".join(model.actuator(i).name or str(i) for i in np.flatnonzero(unlimited))
        raise UserError(f"{path}: actuators without ctrlrange ({names}); every actuator needs one")

    data, origin, com, M = _geometry(model, body, qpos_adr, qvel_adr)
    B, offset = allocation_matrix(model, data, origin, range(model.nu), path)
    if not np.any(B[2] > 0):
        raise UserError(f"{path}: no actuator produces upward thrust")
    if np.linalg.matrix_rank(B[CONTROLLED], tol=1e-9 * np.abs(B).max()) < 4:
        raise UserError(f"{path}: the actuators cannot produce thrust and independent roll, "
                        "pitch and yaw torques")
    mass = float(model.body_subtreemass[body])
    weight = mass * model.opt.gravity                   # (3,) world force of gravity
    target = np.concatenate([-weight, -np.cross(com - origin, weight)]) - offset
    trim = hover_trim(B, target, lo, hi)
    residual = np.abs(B @ trim - target).max()
    if residual > 1e-9 * max(1.0, np.abs(target).max()):
        raise UserError(f"{path}: hover is infeasible within ctrlrange: the actuators cannot "
                        f"hold {mass * np.linalg.norm(model.opt.gravity):.4g} N up with zero "
                        f"torque (best residual {residual:.3g}); too heavy for its rotors?")
    inertia = np.diag(M)[3:].copy()
    # The paper's body accelerations per unit sigma, on this vehicle's mass and inertia.
    wrench_per_sigma = np.diag(M)[CONTROLLED] * PAPER_ACCEL_PER_SIGMA
    perturbation = np.linalg.pinv(B[CONTROLLED]) @ np.diag(wrench_per_sigma)
    names = tuple(model.actuator(i).name or f"actuator{i}" for i in range(model.nu))
    return Vehicle(path=str(path), sha256=hashlib.sha256(Path(path).read_bytes()).hexdigest(),
                   model=model, body_id=int(body), qpos_adr=qpos_adr, qvel_adr=qvel_adr,
                   mass=mass, inertia=inertia, actuator_names=names, ctrl_lo=lo, ctrl_hi=hi,
                   allocation=B, wrench_offset=offset, trim=trim, perturbation=perturbation)
