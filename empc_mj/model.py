"""Load a multirotor MJCF and read off what the controller needs: the free body, its actuators,
their allocation matrix and the hover trim."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from .errors import UserError

PACKAGE_MODELS = Path(__file__).resolve().parent.parent / "models"
DEFAULT_MODEL = PACKAGE_MODELS / "quadrotor.xml"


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
    actuator_names: tuple[str, ...]
    ctrl_lo: np.ndarray     # (nu,)
    ctrl_hi: np.ndarray     # (nu,)
    allocation: np.ndarray  # (6, nu): [world force; body torque] per unit control, level attitude
    trim: np.ndarray        # (nu,) hover command: m g up, zero torque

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


def _free_body(model: mujoco.MjModel, path) -> tuple[int, int, int]:
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if not free:
        raise UserError(f"{path}: no free joint: a multirotor needs one free-floating body")
    if len(free) > 1:
        names = ", ".join(model.body(model.jnt_bodyid[j]).name or str(j) for j in free)
        raise UserError(f"{path}: several free bodies ({names}); expected exactly one")
    j = free[0]
    return int(model.jnt_bodyid[j]), int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])


def _probe_allocation(model, qpos_adr, qvel_adr, lo, hi):
    """Body wrench per unit control by probing ``qfrc_actuator`` at two controls inside the
    range (MuJoCo clamps ``ctrl`` to ``ctrlrange``, so probing outside it would lie)."""
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[qpos_adr + 3:qpos_adr + 7] = (1, 0, 0, 0)  # level attitude: body frame = world
    dofs = slice(qvel_adr, qvel_adr + 6)
    c0 = lo + 0.25 * (hi - lo)
    c1 = lo + 0.75 * (hi - lo)

    def wrench(ctrl):
        data.ctrl[:] = ctrl
        mujoco.mj_forward(model, data)
        return data.qfrc_actuator[dofs].copy()

    base = wrench(c0)
    cols = []
    for i in range(model.nu):
        c = c0.copy()
        c[i] = c1[i]
        cols.append((wrench(c) - base) / (c1[i] - c0[i]))
    B = np.stack(cols, axis=1)           # (6, nu)
    offset = base - B @ c0               # wrench at zero control (0 for plain motors)
    return B, offset


def analyse(path: str | Path = DEFAULT_MODEL) -> Vehicle:
    """Load ``path`` and derive the vehicle's constants; errors name the file and the problem."""
    model = load_model(path)
    body_id, qpos_adr, qvel_adr = _free_body(model, path)
    if model.nu == 0:
        raise UserError(f"{path}: the model has no actuators")
    lo = model.actuator_ctrlrange[:, 0].astype(float).copy()
    hi = model.actuator_ctrlrange[:, 1].astype(float).copy()
    unlimited = ~model.actuator_ctrllimited.astype(bool)
    if unlimited.any():
        names = ", ".join(model.actuator(i).name or str(i) for i in np.flatnonzero(unlimited))
        raise UserError(f"{path}: actuators without ctrlrange ({names}); the controller clips "
                        "commands to each actuator's ctrlrange, so every actuator needs one")
    B, offset = _probe_allocation(model, qpos_adr, qvel_adr, lo, hi)
    mass = float(model.body_subtreemass[body_id])
    weight = -mass * model.opt.gravity          # world force that cancels gravity
    target = np.concatenate([weight, np.zeros(3)]) - offset
    if np.linalg.norm(B[2]) == 0.0:
        raise UserError(f"{path}: no actuator produces vertical thrust")
    trim, *_ = np.linalg.lstsq(B, target, rcond=None)   # min-norm hover command
    residual = np.abs(B @ trim - target).max()
    if residual > 1e-9 * max(1.0, np.abs(target).max()):
        raise UserError(f"{path}: hover is not reachable: the actuators cannot produce "
                        f"{mass * np.linalg.norm(model.opt.gravity):.4g} N up with zero torque")
    if np.any(trim < lo - 1e-12) or np.any(trim > hi + 1e-12):
        raise UserError(f"{path}: hover needs commands {np.round(trim, 4).tolist()} outside "
                        f"ctrlrange [{lo.tolist()}, {hi.tolist()}]: too heavy for its rotors?")
    names = tuple(model.actuator(i).name or f"actuator{i}" for i in range(model.nu))
    return Vehicle(path=str(path), sha256=hashlib.sha256(Path(path).read_bytes()).hexdigest(),
                   model=model, body_id=body_id, qpos_adr=qpos_adr, qvel_adr=qvel_adr,
                   mass=mass, actuator_names=names, ctrl_lo=lo, ctrl_hi=hi,
                   allocation=B, trim=np.clip(trim, lo, hi))
