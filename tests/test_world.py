"""The world that is not the model, against physics and its own specification.

Each effect is checked against an independent reference written here: drag against its formula
at a given air speed, the turbulence against its std and correlation time, the sensor noise
against its std, a heavier plant's thrust at rest against its weight, the COM offset, gains and
yaw moments against rigid-body torques, the motor lag against 1 - exp(-t / tau), the failure
against its time, and the delay against an undelayed plant's history.
"""

from __future__ import annotations

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from empc_mj.config import RunConfig
from empc_mj.errors import UserError
from empc_mj.model import DEFAULT_MODEL, PACKAGE_MODELS, analyse
from empc_mj.plant import Plant
from empc_mj.scenarios import default_config
from empc_mj.sensor import Sensor
from empc_mj.wind import Turbulence
from empc_mj.world import build_world
from empc_mj.world_settings import SENSOR_PRESETS, SensorNoise

M, G, ARM, YAW_B = 2.0, 9.81, 0.25, 0.2           # the paper's quadrotor, models/quadrotor.xml
I_XX, I_YY, I_ZZ = 1.2, 1.2, 2.3
LINEAR, QUADRATIC = np.array([0.5, 0.5, 0.2]), np.array([0.03, 0.03, 0.15])   # its drag numeric
HOLD = (0.0, 0.0, 1.0) + (0.0,) * 9


def config(**world) -> RunConfig:
    return default_config("climb").replace(initial_state=HOLD, **world)


def world_of(vehicle, **world):
    w = build_world(config(**world), vehicle)
    w.reset(np.asarray(HOLD))
    return w


def forward_qacc(w) -> np.ndarray:
    mujoco.mj_forward(w.model, w.data)
    return w.data.qacc[:6].copy()          # world linear, body angular acceleration


def rot_zyx(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


# --- drag ------------------------------------------------------------------------------------

def test_body_drag_at_rest_in_3_m_s_of_wind(vehicle):
    w = world_of(vehicle, wind={"mean": [3.0, 0.0, 0.0]})
    w._apply_air()
    # Still body, air at +3 m/s: v_b = -3 x, F = +(0.5 * 3 + 0.03 * 9) = 1.77 N along +x.
    f = LINEAR[0] * 3.0 + QUADRATIC[0] * 9.0
    w.data.ctrl[:] = vehicle.trim
    qacc = forward_qacc(w)
    np.testing.assert_allclose(qacc[:3], [f / M, 0.0, 0.0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qacc[3:], 0.0, atol=1e-12)     # at the COM: no torque


def test_body_drag_on_a_tilted_moving_body(vehicle):
    attitude, velocity, air = (0.2, -0.1, 0.7), np.array([1.0, -2.0, 0.5]), [-1.0, 0.5, 0.3]
    w = world_of(vehicle, wind={"mean": air})
    w.reset(np.array([0, 0, 1, *attitude, *velocity, 0, 0, 0]))
    w._apply_air()
    R = rot_zyx(*attitude)
    v_b = R.T @ (velocity - np.asarray(air))
    expected = R @ -(LINEAR * v_b + QUADRATIC * np.abs(v_b) * v_b)
    np.testing.assert_allclose(w.data.xfrc_applied[vehicle.body_id, :3], expected,
                               rtol=1e-12, atol=1e-12)


def test_mujoco_fluid_model_feels_the_wind():
    fluid = analyse(PACKAGE_MODELS / "quadrotor_fluid.xml")
    w = build_world(replace(config(), model=fluid.path).replace(wind={"mean": [3.0, 0, 0]}),
                    fluid)
    w.reset(np.asarray(HOLD))
    w._apply_air()
    w.data.ctrl[:] = fluid.trim
    # MuJoCo's inertia box: dims from the inertia, quadratic 0.5 rho A v^2 on the face normal to
    # the flow plus the viscous 3 pi mu d v of the mean dimension d.
    box = np.sqrt(6.0 * (np.array([I_YY + I_ZZ - I_XX, I_XX + I_ZZ - I_YY,
                                   I_XX + I_YY - I_ZZ])) / M)
    rho, mu = 1.225, 1.8e-5
    f = 0.5 * rho * box[1] * box[2] * 9.0 + 3 * math.pi * mu * box.mean() * 3.0
    np.testing.assert_allclose(forward_qacc(w)[0], f / M, rtol=1e-9)


# --- turbulence --------------------------------------------------------------------------------

def test_turbulence_std_and_correlation_time():
    sigma, tau, dt, n = 0.5, 1.0, 0.05, 200_000
    turb = Turbulence(sigma, length_scale=3.0, mean_speed=3.0, dt=dt,
                      rng=np.random.default_rng(7))
    assert turb.tau == pytest.approx(tau)
    w = np.array([turb.step() for _ in range(n)])                # (n, 3)
    # 10,000 correlation times: the std is known to ~1 %, each autocorrelation to ~0.015.
    np.testing.assert_allclose(w.std(axis=0), sigma, rtol=0.05)
    np.testing.assert_allclose(w.mean(axis=0), 0.0, atol=0.05 * sigma)
    lag = int(round(tau / dt))
    for k, expected in ((lag, math.exp(-1)), (2 * lag, math.exp(-2))):
        acf = np.mean(w[:-k] * w[k:], axis=0) / w.var(axis=0)
        np.testing.assert_allclose(acf, expected, atol=0.06)
    cross = np.corrcoef(w.T)[np.triu_indices(3, 1)]
    assert np.all(np.abs(cross) < 0.05)
    still = Turbulence(sigma, length_scale=3.0, mean_speed=0.0, dt=dt, rng=np.random.default_rng(0))
    assert still.tau == pytest.approx(3.0)               # V floored at 1 m/s


# --- the sensor ---------------------------------------------------------------------------------

def test_white_noise_std_per_group():
    noise = SensorNoise.parse({k: v for k, v in SENSOR_PRESETS["px4"].items() if k != "bias_walk"})
    sensor = Sensor(noise, 0.25, np.random.default_rng(3))
    truth = np.array(HOLD)
    y = np.array([sensor.measure(truth) for _ in range(20_000)]) - truth
    # 20,000 draws: the std is known to 0.5 %, the mean to 0.7 % of sigma.
    np.testing.assert_allclose(y.std(axis=0), noise.sigma, rtol=0.03)
    np.testing.assert_allclose(y.mean(axis=0), 0.0, atol=0.03 * max(noise.sigma))


def test_bias_walks_with_its_rate():
    sensor = Sensor(SensorNoise(bias_walk=(0.0, 0.0, 0.0, 1e-3)), 0.25, np.random.default_rng(4))
    y = np.array([sensor.measure(np.zeros(12)) for _ in range(20_000)])
    steps = np.diff(y, axis=0)                                   # (K - 1, 12)
    np.testing.assert_allclose(steps[:, 9:].std(axis=0), 1e-3 * math.sqrt(0.25), rtol=0.03)
    assert np.all(steps[:, :9] == 0)


def test_no_noise_is_the_state_itself():
    sensor = Sensor(SensorNoise(), 0.25, np.random.default_rng(0))
    x = np.arange(12.0)
    assert sensor.measure(x) is x


def test_latency_gives_the_state_from_that_long_ago(vehicle):
    w = world_of(vehicle, latency=0.3)                           # 1 period + 10 plant steps
    reference = Plant(vehicle, control_period=0.005)             # one plant step per call
    reference.reset(np.asarray(HOLD))
    history = [reference.state()]
    rng = np.random.default_rng(1)
    for k in range(8):
        delayed = w.measure(k)
        n = k * 50 - 60
        np.testing.assert_array_equal(delayed, history[max(n, 0)])
        u = vehicle.trim + rng.normal(0, 0.3, 4)
        w.step(u)
        for _ in range(50):
            reference.step(u)
            history.append(reference.state())


# --- the plant's own model -----------------------------------------------------------------------

def test_heavier_plant_hovers_on_its_weight_and_falls_on_the_models_trim(vehicle):
    heavy = world_of(vehicle, plant_scale={"mass": 1.2})
    assert heavy.model.body_subtreemass[vehicle.body_id] == pytest.approx(2.4)
    heavy.data.ctrl[:] = 1.2 * M * G / 4                          # summed thrust = its weight
    np.testing.assert_allclose(forward_qacc(heavy), 0.0, atol=1e-12)
    for _ in range(4):
        heavy.step(np.full(4, 1.2 * M * G / 4))
    np.testing.assert_allclose(heavy.state(), HOLD, atol=1e-9)
    falling = world_of(vehicle, plant_scale={"mass": 1.2})
    for _ in range(4):                                             # 1 s on the model's trim
        falling.step(vehicle.trim)
    a = G * (1 - 1 / 1.2)
    assert falling.state()[2] == pytest.approx(1.0 - a / 2, abs=1e-9)
    assert analyse(DEFAULT_MODEL).mass == M                       # the model is untouched


def test_com_offset_tips_the_vehicle_on_the_trim(vehicle):
    w = world_of(vehicle, plant_scale={"com_offset": [0.01, 0.0, 0.0]})
    w.data.ctrl[:] = vehicle.trim
    # The four thrusts about the COM at x = 0.01: T (-0.24 + 0.26 + 2 * 0.01) about +y.
    alpha = np.array([0.0, vehicle.trim[0] * 0.04 / I_YY, 0.0])
    # The COM stays put, so the body origin (what qacc tracks) swings: a = alpha x (0 - r).
    origin = np.cross(alpha, -np.array([0.01, 0.0, 0.0]))
    np.testing.assert_allclose(forward_qacc(w), [*origin, *alpha], atol=1e-12)
    assert origin[2] > 0


def test_gains_efficiency_and_yaw_moment(vehicle):
    w = world_of(vehicle, plant_scale={"thrust": 0.9, "rotor_efficiency": [1, 1, 1, 0.5],
                                       "yaw_moment": 2.0})
    u = vehicle.trim
    w.data.ctrl[:] = u
    thrust = 0.9 * u * np.array([1, 1, 1, 0.5])                     # rotor forces, N
    expected = [0, 0, thrust.sum() / M - G,
                ARM * (thrust[3] - thrust[1]) / I_XX,             # the paper's torques
                ARM * (thrust[2] - thrust[0]) / I_YY,
                2.0 * YAW_B * (-thrust[0] + thrust[1] - thrust[2] + thrust[3]) / I_ZZ]
    np.testing.assert_allclose(forward_qacc(w), expected, rtol=1e-12, atol=1e-12)


def test_motor_lag_is_first_order(vehicle):
    tau = 0.05
    w = world_of(vehicle, actuator_tau=tau)
    step = vehicle.trim + 1.0
    w.step(step)
    # After 0.25 s (5 tau) from the trim, each rotor is 1 - e^-5 of the way, on the plant's grid.
    np.testing.assert_allclose(w.actuation, vehicle.trim + 1.0 - math.exp(-0.25 / tau),
                               rtol=1e-12)
    np.testing.assert_allclose(w.data.actuator_force,
                               vehicle.trim + 1.0 - math.exp(-(0.25 - 0.005) / tau), rtol=1e-12)


def test_rotor_fails_at_its_time(vehicle):
    w = world_of(vehicle, rotor_failure={"rotor": 2, "time": 0.3, "efficiency": 0.25})
    w.step(vehicle.trim)
    np.testing.assert_allclose(w.data.actuator_force, vehicle.trim)      # t = 0.25: intact
    assert w.failed_at is None
    w.step(vehicle.trim)
    assert w.failed_at == pytest.approx(0.3, abs=1e-9)                  # the step starting there
    np.testing.assert_allclose(w.data.actuator_force, vehicle.trim * [1, 1, 0.25, 1])
    assert len(w.events) == 1 and "rotor 2" in w.events[0][1]


# --- bad input -----------------------------------------------------------------------------------

@pytest.mark.parametrize("world, words", [
    ({"plant_scale": {"mass": 1.2, "colour": 1}}, "unknown keys"),
    ({"sensor_noise": {"position": -0.1}}, "sensor_noise.position must be >= 0"),
    ({"sensor_noise": "nasa"}, "preset"),
    ({"rotor_failure": {"rotor": 0, "time": 1.0, "efficiency": 1.5}}, "<= 1"),
    ({"rotor_failure": {"time": 1.0}}, "needs 'rotor'"),
    ({"wind": {"mean": [1, 2]}}, "wind.mean"),
    ({"wind": {"turbulence": -1}}, "wind.turbulence"),
    ({"latency": -0.1}, "latency"),
    ({"actuator_tau": float("nan")}, "actuator_tau"),
    ({"plant_scale": {"rotor_efficiency": [1, 1, 2, 1]}}, "<= 1"),
])
def test_bad_world_settings_are_one_line(world, words):
    with pytest.raises(UserError, match=words):
        config(**world)


@pytest.mark.parametrize("world, words", [
    ({"rotor_failure": {"rotor": 4, "time": 1.0}}, "out of range"),
    ({"plant_scale": {"rotor_efficiency": [1, 1, 1]}}, "one factor per actuator"),
    ({"plant_model": str(PACKAGE_MODELS / "hexarotor.xml")}, "same order"),
])
def test_world_settings_checked_against_the_model(vehicle, world, words):
    with pytest.raises(UserError, match=words):
        build_world(config(**world), vehicle)


def test_wind_needs_a_model_with_drag(tmp_path):
    text = DEFAULT_MODEL.read_text()
    start, end = text.index("  <custom>"), text.index("</custom>") + len("</custom>")
    bare = tmp_path / "no_drag.xml"
    bare.write_text(text[:start] + text[end:])
    vehicle = analyse(bare)
    with pytest.raises(UserError, match="a wind setting needs a model with drag"):
        build_world(replace(config(), model=str(bare)).replace(wind={"mean": [3, 0, 0]}),
                    vehicle)


def test_reset_restores_a_failed_rotor(vehicle):
    w = world_of(vehicle, rotor_failure={"rotor": 0, "time": 0.0})
    w.step(vehicle.trim)
    assert w.data.actuator_force[0] == 0 and w.events
    w.reset(np.asarray(HOLD))
    assert w.failed_at is None and not w.events
    w.data.ctrl[:] = vehicle.trim
    np.testing.assert_allclose(forward_qacc(w), 0.0, atol=1e-12)      # hovers on the trim again


def test_a_dead_hexarotor_rotor_leaves_no_margin_at_hover():
    """docs/estimation.md's claim, from ``scripts/rotor_out_authority.py``: with rotor 0 of the
    "+" hexarotor dead, every command that hovers has rotor 3 (the opposite one) at zero too,
    and at full weight with zero roll and yaw torque the pitch torque is one-sided. By hand,
    in the model comment's 1-based u_1..u_6 (rotor 0 is u_1, rotor 3 u_4): with u_1 = 0,
    zero yaw gives u_2 + u_4 + u_6 = u_3 + u_5 = m g / 2,
    and zero pitch, l u_4 + h (u_3 + u_5 - u_2 - u_6) = 0, then gives 3 u_4 = 0 (l = 2 h);
    a pitch torque below zero would need u_4 < 0. Left free to yaw, it spans both signs."""
    import subprocess
    import sys
    from pathlib import Path
    script = Path(__file__).resolve().parents[1] / "scripts" / "rotor_out_authority.py"
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         check=True).stdout
    assert "rotor 3 over the hovering commands: 0 .. 0 N" in out
    pitch = next(line for line in out.splitlines() if line.strip().startswith("pitch torque at"))
    assert pitch.split(": ")[1].startswith("0 .. ") and "(intact -4.5 .. 4.5)" in pitch
    free = next(line for line in out.splitlines() if "yaw torque free" in line)
    low, high = (float(x) for x in free.split(": ")[1].removesuffix(" N m").split(" .. "))
    assert low < 0 < high


def test_the_rotor_out_trim_is_out_of_reach_of_the_intact_basis(tmp_path):
    """docs/estimation.md's claim: the step from the intact hexarotor's trim to the trim with
    rotor 0 dead lies in the null space of the intact allocation, so the perturbation basis
    P = B_c^+ diag(.) (the span of B_c^T) has no component along it, and the hover that the
    basis can reach with rotor 0 dead is out of bounds. The dead trim is the model analysis's
    own, on the model with rotor 0's gear zeroed."""
    path = PACKAGE_MODELS / "hexarotor.xml"
    intact = analyse(str(path))
    text = path.read_text()
    old = '<motor name="rotor1" site="rotor1" gear="0 0 1 0 0 -0.02"'
    assert old in text
    dead_path = tmp_path / "hexarotor-dead.xml"
    dead_path.write_text(text.replace(old, '<motor name="rotor1" site="rotor1" gear="0 0 0 0 0 0"'))
    dead = analyse(str(dead_path))
    # Trims of 4.09 and 6.13 N; round-off of the trim solve is ~1e-12 N.
    np.testing.assert_allclose(dead.trim[[0, 3]], 0.0, atol=1e-9)
    step = dead.trim - intact.trim                                          # (6,)
    np.testing.assert_allclose(step / step[1], [-2, 1, 1, -2, 1, 1], atol=1e-9)
    np.testing.assert_allclose(intact.allocation @ step, 0.0, atol=1e-9)
    # The step's component in the basis's span, relative to the step: zero to round-off.
    Q, _ = np.linalg.qr(intact.perturbation)                               # (6, 4)
    assert np.linalg.norm(Q.T @ step) < 1e-9 * np.linalg.norm(step)
    # Nor does knowing only the lost wrench help: the one command in trim + span(P) whose live
    # rotors give the hover wrench (Fz and the three torques) asks dead rotor 0 for three times
    # the trim, 12.26 N, above its 10 N bound, the live ones for the dead trim's 6.13 N. The
    # 4 x 4 solve has a condition number of ~2e3: round-off ~1e-12 N.
    rows = [2, 3, 4, 5]
    reach = dead.allocation[rows] @ intact.perturbation                     # (4, 4)
    c = np.linalg.solve(reach, intact.allocation[rows] @ intact.trim
                        - dead.allocation[rows] @ intact.trim)
    u = intact.trim + intact.perturbation @ c
    t = intact.trim[0]
    np.testing.assert_allclose(u, [3 * t, 1.5 * t, 1.5 * t, 0, 1.5 * t, 1.5 * t], atol=1e-9)
    assert u[0] > intact.ctrl_hi[0]
