"""The shipped models (models/*.xml): what analyse() derives from each, a climb flown with each
through the CLI, and the one-line errors for models that break the conventions (tests/models/)."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from empc_mj.cli import main
from empc_mj.model import CONTROLLED, PACKAGE_MODELS, PAPER_ACCEL_PER_SIGMA, analyse

SHIPPED = sorted(PACKAGE_MODELS.glob("*.xml"))
BAD = Path(__file__).resolve().parent / "models"
FLUID = PACKAGE_MODELS / "quadrotor_fluid.xml"


def test_the_expected_models_are_shipped():
    names = {p.stem for p in SHIPPED}
    assert {"quadrotor", "quadrotor_x", "hexarotor", "microquad", "quadrotor_fluid"} <= names


@pytest.fixture(scope="module", params=SHIPPED, ids=lambda p: p.stem)
def shipped(request):
    return analyse(request.param)


def _level_data(v):
    data = mujoco.MjData(v.model)
    data.qpos[v.qpos_adr + 3:v.qpos_adr + 7] = (1, 0, 0, 0)
    mujoco.mj_forward(v.model, data)
    return data


def test_trim_holds_the_weight_with_zero_torque(shipped):
    v = shipped
    data = _level_data(v)
    weight = v.mass * v.model.opt.gravity                       # world force of gravity
    lever = data.subtree_com[v.body_id] - data.xpos[v.body_id]   # COM about the body origin
    needed = np.concatenate([-weight, -np.cross(lever, weight)])
    wrench = v.allocation @ v.trim + v.wrench_offset
    np.testing.assert_allclose(wrench, needed, rtol=0, atol=1e-9 * max(1.0, np.abs(needed).max()))
    assert needed[2] == pytest.approx(v.mass * 9.81)
    assert np.all(v.trim >= v.ctrl_lo) and np.all(v.trim <= v.ctrl_hi)


def test_allocation_matches_finite_differences_of_qfrc_actuator(shipped):
    """B column i = d qfrc_actuator[free dofs] / d ctrl_i at level attitude; ctrl kept inside
    ctrlrange, because MuJoCo clamps it there."""
    v = shipped
    data = _level_data(v)
    dofs = slice(v.qvel_adr, v.qvel_adr + 6)
    c0 = v.ctrl_lo + 0.25 * (v.ctrl_hi - v.ctrl_lo)
    h = 0.5 * (v.ctrl_hi - v.ctrl_lo)

    def wrench(ctrl):
        data.ctrl[:] = ctrl
        mujoco.mj_forward(v.model, data)
        return data.qfrc_actuator[dofs].copy()

    base = wrench(c0)
    B = np.stack([(wrench(c0 + h[i] * np.eye(v.nu)[i]) - base) / h[i] for i in range(v.nu)],
                 axis=1)
    np.testing.assert_allclose(B, v.allocation, rtol=0, atol=1e-9 * np.abs(B).max())
    np.testing.assert_allclose(base - B @ c0, v.wrench_offset, rtol=0, atol=1e-9)


def test_perturbation_gives_the_papers_body_accelerations(shipped):
    """B_c P = diag(m, Ixx, Iyy, Izz) a_ref: one sigma excites the paper's vehicle's
    accelerations on every vehicle, each direction alone."""
    v = shipped
    assert v.perturbation.shape == (v.nu, 4)
    np.testing.assert_allclose(v.inertia, v.model.body_inertia[v.body_id], rtol=1e-12)
    target = np.array([v.mass, *v.inertia]) * PAPER_ACCEL_PER_SIGMA
    got = v.allocation[CONTROLLED] @ v.perturbation
    np.testing.assert_allclose(got / target[:, None], np.eye(4), rtol=0, atol=1e-9)


CLIMB_SECONDS = 30


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_climb_meets_the_criteria(path, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "climb", "--model", str(path), "--duration", str(CLIMB_SECONDS),
                 "--no-record", "--no-figures", "-q", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok"
    assert m["settle_time_s"] is not None and m["settle_time_s"] <= 25, m
    assert m["max_overshoot_m"] < 0.03, m
    assert m["final_pos_err_m"] < 0.01, m
    assert m["max_abs_roll_rad"] < 0.2 and m["max_abs_pitch_rad"] < 0.2, m
    overrides = [line for line in capsys.readouterr().out.splitlines()
                 if line.startswith("forecast:")]
    assert bool(overrides) == (path == FLUID), overrides


def test_fluid_model_announces_the_forecast_integrator(tmp_path, capsys):
    assert main(["run", "climb", "--model", str(FLUID), "--duration", "0.5", "--no-record",
                 "--no-figures", "-q", "--out", str(tmp_path / "run")]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines()
             if "forecast" in line and "RK4" in line]
    assert len(lines) == 1, lines
    assert "implicitfast" in lines[0]
    v = analyse(FLUID)            # the plant keeps the model's own integrator
    assert v.model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


BAD_CASES = [
    ("malformed.xml", "cannot load model"),
    ("no_free_body.xml", "no free joint"),
    ("torque_only.xml", "no actuator produces upward thrust"),
    ("horizontal_thrust.xml", "no actuator produces upward thrust"),
    ("no_yaw.xml", "cannot produce thrust and independent roll, pitch and yaw torques"),
    ("too_heavy.xml", "hover is infeasible within ctrlrange"),
    ("two_free_bodies.xml", "the actuators move several free bodies (left, right)"),
    ("no_ctrlrange.xml", "actuators without ctrlrange (r3)"),
    ("activation_dynamics.xml", "has activation dynamics"),
    ("mjx_box_cylinder.xml", "MJX forecast cannot use this model (unsupported by MJX: "
                             "(mjtGeom.mjGEOM_CYLINDER, mjtGeom.mjGEOM_BOX) collisions"),
    ("mjx_pgs_solver.xml", "MJX forecast cannot use this model (unsupported by MJX: "
                           "mjtSolver.mjSOL_PGS"),
    ("hinged_rotor.xml", "the vehicle has joints besides its free joint (tilt)"),
    ("free_joint_force.xml", "pushes the free joint with a world-frame force"),
]
MJX_CASES = {"mjx_box_cylinder.xml", "mjx_pgs_solver.xml"}


def _bad_run(name, tmp_path, capsys, *extra):
    path = BAD / name
    assert main(["run", "climb", "--model", str(path), *extra, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert not (tmp_path / "out").exists()          # rejected before any output is made
    return path, err


def _assert_one_line(path, err, needle):
    assert len(err.strip().splitlines()) == 1, err
    assert str(path) in err and needle in err, err
    assert "Traceback" not in err


@pytest.mark.parametrize("name, needle", BAD_CASES, ids=[c[0].removesuffix(".xml") for c in BAD_CASES])
def test_bad_model_one_line_exit_2_quiet(name, needle, tmp_path, capsys):
    path, err = _bad_run(name, tmp_path, capsys, "-q")
    _assert_one_line(path, err, needle)


@pytest.mark.parametrize("name, needle", BAD_CASES, ids=[c[0].removesuffix(".xml") for c in BAD_CASES])
def test_bad_model_one_line_exit_2(name, needle, tmp_path, capsys):
    path, err = _bad_run(name, tmp_path, capsys)
    _assert_one_line(path, err, needle)


def test_mjx_rejects_what_analyse_accepts():
    """The MJX cases pass the model analysis; only the forecast refuses them."""
    for name in sorted(MJX_CASES):
        v = analyse(BAD / name)
        assert v.nu == 4 and np.all(v.trim > 0)
