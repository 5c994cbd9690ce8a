"""The plant (C MuJoCo, RK4, 5 ms) on models/quadrotor.xml against an independent rigid body.

Reference: Newton-Euler for the paper's vehicle written here in the paper's state
[position, ZYX Euler angles, world velocity, Euler-angle rates]:
    m p'' = R e3 sum(u) - m g e3,
    I w'  = tau - w x I w              (body frame; w = W(eta) eta'),
    eta'' = W^-1 (w' - W'(eta, eta') eta'),
tau = [l(u4 - u2), l(u3 - u1), b(-u1 + u2 - u3 + u4)], integrated with fixed-step RK4 at 0.5 ms
in NumPy. This is exact rigid-body dynamics (unlike the small-tilt Lagrangian form in the paper).
"""

import math

import mujoco
import numpy as np

from empc_mj.plant import Plant

MASS, INERTIA, G, ARM, DRAG = 2.0, (1.2, 1.2, 2.3), 9.81, 0.25, 0.2
PERIOD, H_REF = 0.25, 0.0005          # command hold; reference step (500 per hold)


def rot(eul):
    r, p, y = eul
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return (np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
            @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
            @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]]))


def body_rates(eul, eul_rate):
    """w = W(eta) eta' for R = Rz Ry Rx (rows: e1, Rx^T e2, Rx^T Ry^T e3 with signs)."""
    r, p, _ = eul
    dr, dp, dy = eul_rate
    return np.array([dr - math.sin(p) * dy,
                     math.cos(r) * dp + math.sin(r) * math.cos(p) * dy,
                     -math.sin(r) * dp + math.cos(r) * math.cos(p) * dy])


def deriv(x, thrust, tau):
    r, p, y = x[3], x[4], x[5]
    dr, dp, dy = x[9], x[10], x[11]
    sr, cr, sp, cp, sy, cy = (math.sin(r), math.cos(r), math.sin(p), math.cos(p),
                              math.sin(y), math.cos(y))
    a = thrust / MASS                                   # along body z = R e3
    acc = (a * (cy * sp * cr + sy * sr), a * (sy * sp * cr - cy * sr), a * cp * cr - G)
    wx, wy, wz = dr - sp * dy, cr * dp + sr * cp * dy, -sr * dp + cr * cp * dy
    Ix, Iy, Iz = INERTIA
    wdot = ((tau[0] - (Iz - Iy) * wy * wz) / Ix,        # Euler's equation, body frame
            (tau[1] - (Ix - Iz) * wz * wx) / Iy,
            (tau[2] - (Iy - Ix) * wx * wy) / Iz)
    wd_eta = (-cp * dp * dy,                            # W'(eta, eta') eta'
              -sr * dr * dp + (cr * cp * dr - sr * sp * dp) * dy,
              -cr * dr * dp - (sr * cp * dr + cr * sp * dp) * dy)
    b0, b1, b2 = (wdot[i] - wd_eta[i] for i in range(3))
    k = sr * b1 + cr * b2                                # eta'' = W^-1 b
    edd = (b0 + k * sp / cp, cr * b1 - sr * b2, k / cp)
    return np.array([x[6], x[7], x[8], dr, dp, dy, *acc, *edd])


def rk4_hold(x, u, duration, h):
    thrust = float(np.sum(u))
    tau = (ARM * (u[3] - u[1]), ARM * (u[2] - u[0]), DRAG * (-u[0] + u[1] - u[2] + u[3]))
    for _ in range(int(round(duration / h))):
        k1 = deriv(x, thrust, tau)
        k2 = deriv(x + h / 2 * k1, thrust, tau)
        k3 = deriv(x + h / 2 * k2, thrust, tau)
        k4 = deriv(x + h * k3, thrust, tau)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def commands(trim):
    """20 holds of 0.25 s: pitch, roll and yaw doublets in the rotor modes."""
    pitch, roll, yaw = np.array([-1, 0, 1, 0.]), np.array([0, -1, 0, 1.]), np.array([-1, 1, -1, 1.])
    p = [1, 1, -1, -1, 0, 0, -1, -1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    r = [0, 0, 0, 0, 1, 1, -1, -1, 0, 0, -1, -1, 1, 1, 0, 0, 0, 0, 0, 0]
    y = [1, 1, 1, 1, 0, 0, 0, 0, -1, -1, -1, -1, 0, 0, 0, 0, 1, 1, 0, 0]
    return [trim * 1.02 + 0.6 * p[k] * pitch + 0.6 * r[k] * roll + 1.0 * y[k] * yaw
            for k in range(20)]


def test_plant_matches_rigid_body_reference(vehicle):
    """5 s of piecewise-constant commands from a moving, tilted, yawing start.

    Tolerances: RK4 at 5 ms on this smooth flow has a global error ~1e-10 (measured 4e-10 m),
    and the 0.5 ms reference is ~600x more accurate still, so 1e-6 m / 1e-6 m/s and 1e-8 rad /
    1e-8 rad/s bound a correct model with margin while any modelling error (wrong arm, inertia,
    gear sign, missing gyroscopic term) shows at >= 1e-3.
    """
    x = np.array([0.1, -0.2, 1.0, 0.05, -0.03, 0.4, 0.3, -0.1, 0.2, 0.1, -0.05, 0.2])
    plant = Plant(vehicle, control_period=PERIOD)
    assert plant.substeps == 50 and abs(plant.timestep - 0.005) < 1e-15
    plant.reset(x)
    R_plant = np.zeros(9)
    max_tilt, yaw0 = 0.0, x[5]
    errs = {"pos": 0.0, "att": 0.0, "vel": 0.0, "rate": 0.0}
    for u in commands(vehicle.trim):
        assert np.all(u >= 0) and np.all(u <= 12)        # never clipped by ctrlrange
        for _ in range(5):                               # tilt sampled every 50 ms
            x = rk4_hold(x, u, PERIOD / 5, H_REF)
            max_tilt = max(max_tilt, math.acos(min(1.0, rot(x[3:6])[2, 2])))
        plant.step(u)
        qpos, qvel = plant.qpos, plant.qvel
        mujoco.mju_quat2Mat(R_plant, qpos[3:7])
        D = rot(x[3:6]).T @ R_plant.reshape(3, 3)         # relative rotation, ~I
        errs["pos"] = max(errs["pos"], np.abs(qpos[:3] - x[:3]).max())
        errs["att"] = max(errs["att"], np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0],
                                                       D[1, 0] - D[0, 1]]) / 2)
        errs["vel"] = max(errs["vel"], np.abs(qvel[:3] - x[6:9]).max())
        errs["rate"] = max(errs["rate"], np.abs(qvel[3:6] - body_rates(x[3:6], x[9:12])).max())
    print(f"plant vs rigid body over 5 s: {errs}, max tilt {max_tilt:.3f} rad, "
          f"yaw change {x[5] - yaw0:.3f} rad")
    assert abs(plant.time - 5.0) < 1e-9
    assert max_tilt >= 0.2                    # the test really exercises large tilts
    assert abs(x[5] - yaw0) >= 0.5            # ... and yaw motion
    assert errs["pos"] <= 1e-6 and errs["vel"] <= 1e-6
    assert errs["att"] <= 1e-8 and errs["rate"] <= 1e-8


def test_model_constants(vehicle):
    """The MJCF carries the paper's vehicle: m = 2, I = diag(1.2, 1.2, 2.3), l = 0.25, b = 0.2,
    ctrlrange 0..12, hover trim m g / 4 = 4.905, RK4 at 5 ms. Exact up to float64 round-off."""
    m = vehicle.model
    assert vehicle.mass == 2.0 and vehicle.nu == 4
    np.testing.assert_allclose(m.body_inertia[vehicle.body_id], [1.2, 1.2, 2.3], rtol=1e-12)
    np.testing.assert_allclose(m.opt.gravity, [0, 0, -9.81], rtol=0)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and m.opt.timestep == 0.005
    assert vehicle.actuator_names == ("rotor1", "rotor2", "rotor3", "rotor4")
    np.testing.assert_allclose(m.actuator_gear[:, :6],
                               [[0, 0, 1, 0, 0, s * 0.2] for s in (-1, 1, -1, 1)], rtol=0)
    np.testing.assert_allclose(vehicle.ctrl_lo, 0.0, rtol=0)
    np.testing.assert_allclose(vehicle.ctrl_hi, 12.0, rtol=0)
    np.testing.assert_allclose(vehicle.trim, 4.905, rtol=1e-12)
    expected = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1],          # world force
                         [0, -ARM, 0, ARM], [-ARM, 0, ARM, 0],              # body torque
                         [-DRAG, DRAG, -DRAG, DRAG]])
    np.testing.assert_allclose(vehicle.allocation, expected, atol=1e-12)
