"""The vehicle's rigid-body dynamics in the paper's 12 variables, as CasADi expressions, for the
gradient-based NMPC peer (``nmpc.py``).

State x = [p (3), eta = (phi, theta, psi) (3), p_dot (3), eta_dot (3)]: the body origin's world
position and velocity, ZYX Euler angles (R = Rz(psi) Ry(theta) Rx(phi)) and their rates, as in
``state.py``. Everything physical comes from the analysed model (``model.analyse``): the 6 x 6
free-joint mass matrix at level attitude (mass, inertia about the body origin, centre-of-mass
offset c), the actuators' body-frame wrench per unit control B and its constant bias (thrust and
yaw reaction torques, levers included), and gravity. With omega the body angular velocity and
a = R^T p_ddot (the origin's world acceleration in body axes), Newton-Euler about the origin is

    M [a; omega_dot] = [f - m omega x (omega x c);  tau - omega x I_c omega
                                                    - m c x (omega x (omega x c))],
    f = B_f u + m R^T g,   tau = B_tau u + c x m R^T g,

with M = [[m I, -m [c]x], [m [c]x, I_o]] exactly MuJoCo's free-joint mass matrix at level
attitude (constant in body axes) and I_c = I_o + m [c]x^2 the inertia about the centre of mass.
The Euler rates follow from omega = W(eta) eta_dot (``state.euler_rates_to_body_rates``):
eta_ddot = W^-1 (omega_dot - d(W eta_dot)/d eta  eta_dot).

With ``width`` > 0 the dynamics also take the estimator's canonical parameters (``phys``,
``estimation_settings.PHYSICAL``, then one efficiency per actuator with ``rotors``), as the MJX
members do (``ensemble_model.member_model``): mass and inertia about the COM scaled by s, the
COM moved by d (the inertia about the origin and M follow), each actuator's wrench and bias
scaled by the thrust scale times its efficiency, and the external wrench, a world force at the
COM and a body torque, added. Not modelled: MuJoCo's fluid drag
(``quadrotor_fluid.xml``), joint damping or contacts; the shipped vehicles have none of them
but that one, whose drag is zero at rest. ``tests/test_nmpc.py`` checks the result against
``mj_step``.
"""

from __future__ import annotations

import numpy as np

from .errors import UserError
from .model import Vehicle, _geometry

PEERS_HINT = "pip install 'empc-mj[peers]'"


def casadi_module():
    """CasADi, or one ``UserError`` line saying how to install it (the ``peers`` extra)."""
    try:
        import casadi
    except ImportError:
        raise UserError("controller nmpc needs CasADi, which is not installed: "
                        f"{PEERS_HINT}") from None
    return casadi


def rigid_body_constants(vehicle: Vehicle) -> dict:
    """The numbers the dynamics close over, from the analysed model (NumPy, float64)."""
    model = vehicle.model
    _, origin, com, M = _geometry(model, vehicle.body_id, vehicle.qpos_adr, vehicle.qvel_adr)
    c = com - origin                                    # (3,) COM in body axes (level attitude)
    m = vehicle.mass
    cx = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
    I_o = M[3:, 3:]                                     # (3, 3) about the body origin
    gain, bias = model.actuator_gainprm[:, 0], model.actuator_biasprm[:, 0]
    affine = model.actuator_biastype != 0                # mjBIAS_AFFINE (model.analyse checks)
    per_bias = np.where(affine & (gain != 0), bias / np.where(gain != 0, gain, 1.0), 0.0)
    return {"m": m, "c": c, "I_c": I_o + m * cx @ cx, "M_inv": np.linalg.inv(M),
            "B": vehicle.allocation, "bias": vehicle.wrench_offset,
            "bias_columns": vehicle.allocation * per_bias,   # (6, nu) each actuator's bias
            "g": np.asarray(model.opt.gravity, float)}


def _rotation(ca, eta):
    """R = Rz(psi) Ry(theta) Rx(phi), body to world (3, 3)."""
    cr, sr = ca.cos(eta[0]), ca.sin(eta[0])
    cp, sp = ca.cos(eta[1]), ca.sin(eta[1])
    cy, sy = ca.cos(eta[2]), ca.sin(eta[2])
    return ca.vertcat(
        ca.horzcat(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        ca.horzcat(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        ca.horzcat(-sp, cp * sr, cp * cr))


def _body_rates(ca, eta, eta_dot):
    """omega = W(eta) eta_dot, the same map as ``state.euler_rates_to_body_rates``."""
    sr, cr, sp, cp = ca.sin(eta[0]), ca.cos(eta[0]), ca.sin(eta[1]), ca.cos(eta[1])
    return ca.vertcat(eta_dot[0] - sp * eta_dot[2],
                      cr * eta_dot[1] + sr * cp * eta_dot[2],
                      -sr * eta_dot[1] + cr * cp * eta_dot[2])


def _euler_rates(ca, eta, omega):
    """W^-1 omega, the same map as ``state.body_rates_to_euler_rates`` (singular at pitch pi/2)."""
    sr, cr, tp, cp = ca.sin(eta[0]), ca.cos(eta[0]), ca.tan(eta[1]), ca.cos(eta[1])
    return ca.vertcat(omega[0] + (sr * omega[1] + cr * omega[2]) * tp,
                      cr * omega[1] - sr * omega[2],
                      (sr * omega[1] + cr * omega[2]) / cp)


def _skew(ca, c):
    return ca.vertcat(ca.horzcat(0, -c[2], c[1]), ca.horzcat(c[2], 0, -c[0]),
                      ca.horzcat(-c[1], c[0], 0))


def continuous_dynamics(vehicle: Vehicle, width: int = 0):
    """``f(x (12), u (nu)) -> x_dot (12)``, a CasADi SX Function; with ``width`` > 0,
    ``f(x, u, phys (width))`` on the estimator's parameters (module docstring)."""
    ca = casadi_module()
    k = rigid_body_constants(vehicle)
    x, u = ca.SX.sym("x", 12), ca.SX.sym("u", vehicle.nu)
    eta, v, eta_dot = x[3:6], x[6:9], x[9:12]
    R = _rotation(ca, eta)
    omega = _body_rates(ca, eta, eta_dot)
    if width:
        phys = ca.SX.sym("phys", width)
        scale = phys[7] * (phys[11:] if width > 11 else ca.DM.ones(vehicle.nu))   # (nu,)
        m, c = k["m"] * phys[6], ca.DM(k["c"]) + phys[8:11]
        I_c = phys[6] * ca.DM(k["I_c"])
        cx = _skew(ca, c)
        M = ca.vertcat(ca.horzcat(m * ca.DM.eye(3), -m * cx), ca.horzcat(m * cx, I_c - m * cx @ cx))
        wrench = (ca.mtimes(ca.DM(k["B"]), scale * u)
                  + ca.mtimes(ca.DM(k["bias_columns"]), scale))            # body; torque at o
        external = ca.mtimes(R.T, phys[0:3])                                # world force, body
        wrench = wrench + ca.vertcat(external, ca.cross(c, external) + phys[3:6])
    else:
        c, m, I_c = ca.DM(k["c"]), k["m"], ca.DM(k["I_c"])
        wrench = ca.mtimes(ca.DM(k["B"]), u) + ca.DM(k["bias"])   # (6,) body force; torque at o
    weight = m * ca.mtimes(R.T, ca.DM(k["g"]))                   # (3,) gravity in body axes
    spin = ca.cross(omega, ca.cross(omega, c))                   # centripetal term of the COM
    rhs = ca.vertcat(wrench[:3] + weight - m * spin,
                     wrench[3:] + ca.cross(c, weight)
                     - ca.cross(omega, ca.mtimes(I_c, omega))
                     - m * ca.cross(c, spin))
    acc = (ca.solve(M, rhs) if width else
           ca.mtimes(ca.DM(k["M_inv"]), rhs))                    # (6,) [a; omega_dot], body
    # omega_dot = W eta_ddot + d(W eta_dot)/d eta eta_dot, solved for eta_ddot
    w_dot = ca.mtimes(ca.jacobian(omega, eta), eta_dot)
    eta_ddot = _euler_rates(ca, eta, acc[3:] - w_dot)
    x_dot = ca.vertcat(v, eta_dot, ca.mtimes(R, acc[:3]), eta_ddot)
    if width:
        return ca.Function("f", [x, u, phys], [x_dot], ["x", "u", "phys"], ["x_dot"])
    return ca.Function("f", [x, u], [x_dot], ["x", "u"], ["x_dot"])


def rk4_period(vehicle: Vehicle, period: float, substeps: int, width: int = 0):
    """``F(x (12), u (nu)) -> x (12)`` after ``period`` s of the command held, ``substeps``
    classical RK4 steps (a CasADi SX Function, inlined where it is called); with ``width``,
    ``F(x, u, phys)`` (``continuous_dynamics``)."""
    ca = casadi_module()
    f = continuous_dynamics(vehicle, width)
    x0, u = ca.SX.sym("x", 12), ca.SX.sym("u", vehicle.nu)
    extra = [ca.SX.sym("phys", width)] if width else []
    h, x = period / substeps, x0
    for _ in range(substeps):
        k1 = f(x, u, *extra)
        k2 = f(x + h / 2 * k1, u, *extra)
        k3 = f(x + h / 2 * k2, u, *extra)
        k4 = f(x + h * k3, u, *extra)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    names = ["x", "u", "phys"][:2 + len(extra)]
    return ca.Function("F", [x0, u, *extra], [x], names, ["x_next"])

