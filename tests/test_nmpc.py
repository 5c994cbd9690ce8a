"""The NMPC peer (``--controller nmpc``, empc_mj/nmpc.py): its CasADi dynamics against C MuJoCo,
closed-loop flights on every shipped model, the warm start, non-converged solves, the solve
statistics in metrics.json and compare's table, and bad input (CasADi missing, bad options).

Bounds from the measured runs (2-core AMD EPYC, CasADi 3.8.2; NMPC is deterministic, so these
are the runs, not a spread over seeds): the climb of Experiment 1 settles (< 0.05 m for good)
at 9.25 s on every shipped model but the fluid one, overshoots by 0.0884 m (z, in the first
2 s) and is 6.0e-4 m from the goal at 20 s, with every solve converged; at 10 s the four
vehicles without air are 0.0368 m from the goal, the fluid quadrotor (whose drag the NMPC's
model leaves out) 0.0479 m. Experiment 2 reaches its waypoints at 2.75, 12.75, 22.75 s.
"""

from __future__ import annotations

import json
import sys

import mujoco
import numpy as np
import pytest

pytest.importorskip("casadi", reason="the peers extra is not installed")

from empc_mj.cli import main  # noqa: E402
from empc_mj.controllers import build_controller, check_options  # noqa: E402
from empc_mj.errors import UserError  # noqa: E402
from empc_mj.metrics import compute_metrics, settle_time  # noqa: E402
from empc_mj.model import PACKAGE_MODELS, analyse  # noqa: E402
from empc_mj.nmpc_dynamics import rk4_period  # noqa: E402
from empc_mj.scenarios import default_config  # noqa: E402
from empc_mj.simulate import controller_coordinates, simulate  # noqa: E402
from empc_mj.solve_stats import Timed  # noqa: E402
from empc_mj.state import free_joint_to_state, state_to_free_joint, wrap_error  # noqa: E402
from empc_mj.world import build_world  # noqa: E402

SHIPPED = sorted(PACKAGE_MODELS.glob("*.xml"))
AIRLESS = [p for p in SHIPPED if p.name != "quadrotor_fluid.xml"]


def nmpc_config(scenario="climb", options=None, **kw):
    kw = {"record": False, "figures": False, **kw}
    return default_config(scenario).replace(controller="nmpc",
                                            controller_options=dict(options or {}), **kw)


def mujoco_period(vehicle, x0, u, period):
    """C MuJoCo (the model's own RK4 and timestep) from state x0 with u held for ``period``."""
    m = vehicle.model
    d = mujoco.MjData(m)
    qpos, qvel = state_to_free_joint(x0)
    d.qpos[vehicle.qpos_adr:vehicle.qpos_adr + 7] = qpos
    d.qvel[vehicle.qvel_adr:vehicle.qvel_adr + 6] = qvel
    d.ctrl[:] = u
    for _ in range(int(round(period / m.opt.timestep))):
        mujoco.mj_step(m, d)
    return free_joint_to_state(d.qpos[vehicle.qpos_adr:vehicle.qpos_adr + 7],
                               d.qvel[vehicle.qvel_adr:vehicle.qvel_adr + 6])


@pytest.mark.parametrize("path", AIRLESS, ids=lambda p: p.stem)
def test_dynamics_match_mujoco(path):
    """One control period (0.25 s) from tilted, spinning, moving states (angles and rates to
    0.76 rad, rad/s) under commands trim + P eps, eps ~ N(0, I) (100 times EMPC's first-guess
    spread: ~2 N per rotor on the quadrotor): the CasADi RK4 on MuJoCo's own 5 ms grid lands
    where ``mj_step`` does to 1e-9 in every variable (measured <= 2.5e-12 m, rad, m/s, rad/s;
    both are RK4, one on quaternions, one on Euler angles, so they agree to the schemes' O(h^4)
    error, not bit for bit). On the NMPC's grid (2 steps of 0.125 s) it is within 2e-5
    (measured <= 1.3e-6), the transcription's own error."""
    v = analyse(path)
    rng = np.random.default_rng(7)
    fine = rk4_period(v, 0.25, int(round(0.25 / v.model.opt.timestep)))
    coarse = rk4_period(v, 0.25, 2)
    for _ in range(6):
        x0 = np.concatenate([rng.normal(0, 1, 3), rng.normal(0, 0.2, 3), rng.normal(0, 1, 3),
                             rng.normal(0, 0.3, 3)])
        u = np.clip(v.trim + v.perturbation @ rng.normal(0, 1, 4), v.ctrl_lo, v.ctrl_hi)
        ref = mujoco_period(v, x0, u, 0.25)
        assert np.abs(wrap_error(np.asarray(fine(x0, u)).ravel() - ref)).max() < 1e-9
        assert np.abs(wrap_error(np.asarray(coarse(x0, u)).ravel() - ref)).max() < 2e-5


@pytest.mark.parametrize("path", [PACKAGE_MODELS / "quadrotor.xml",
                                  PACKAGE_MODELS / "hexarotor.xml"], ids=lambda p: p.stem)
def test_dynamics_with_the_estimators_parameters_match_mujoco(path):
    """The dynamics on the estimator's parameters (``width`` 11 + nu: a world force and body
    torque at the COM, mass and inertia scaled, the COM moved, the thrust scale and each
    rotor's efficiency), every one off nominal at once, against C MuJoCo on a model edited the
    same way (``test_estimator.CPlant``, the estimator's own reference), stepped at 20 us: it
    holds the body torque's world direction over each step, a first-order error that on the
    hexarotor (I = 0.03 kg m^2, torques to 0.16 N m) reached 2e-2 rad/s at the model's 5 ms and
    falls with the step (<= 8.4e-5 at 20 us; the CasADi side moves by < 4e-6 from 5 to 0.5 ms
    steps). One 0.25 s period
    from tilted, turning, moving states, the CasADi RK4 on 5 ms steps: tolerance 2e-4 (as the
    MJX members'), against parameter effects of 1e-2 and more (checked: the nominal dynamics
    miss the reference by more)."""
    from test_estimator import CPlant
    v = analyse(path)
    width = 11 + v.nu
    fine = rk4_period(v, 0.25, int(round(0.25 / v.model.opt.timestep)), width)
    rng = np.random.default_rng(11)
    nominal = np.concatenate([[0.0] * 6, [1.0, 1.0], [0.0] * 3, np.ones(v.nu)])
    for _ in range(4):
        x0 = np.concatenate([rng.normal(0, 0.5, 3), rng.normal(0, 0.2, 3), rng.normal(0, 0.5, 3),
                             rng.normal(0, 0.3, 3)])
        phys = np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 0.1, 3),
                               1 + rng.uniform(-0.15, 0.15, 2), rng.normal(0, 0.02, 3),
                               rng.uniform(0.5, 1.1, v.nu)])
        u = np.clip(v.trim * (1 + 0.1 * rng.normal(size=v.nu)), v.ctrl_lo, v.ctrl_hi)
        plant = CPlant(v, phys, x0)
        plant.m.opt.timestep = 2e-5
        plant.step(u)
        ref = plant.state()
        got = np.asarray(fine(x0, u, phys)).ravel()
        assert np.abs(wrap_error(got - ref)).max() < 2e-4, wrap_error(got - ref)
        assert np.abs(wrap_error(np.asarray(fine(x0, u, nominal)).ravel() - ref)).max() > 1e-2


def test_the_filter_feeds_nmpc_and_the_payload_climb_settles():
    """NMPC takes the estimator like every controller (``estimating.host_filter``, then the
    NLP on the posterior): with the plant 20 % heavier it hangs 0.56 m low without the filter;
    with it the missing weight is found (-3.92 N, within three posterior sigmas) and the climb
    settles (measured: 8.5 s, final 1.4e-6 m), inside the estimator's goal (<= 20 s, <= 5 mm)."""
    runs = [simulate(nmpc_config("climb-payload", duration=30.0, **extra)) for extra in
            ({}, {"estimator": "enkf", "obs_noise": 1e-3})]
    assert all(r.status == "ok" for r in runs)
    err = [np.linalg.norm(r.trajectory.state[:, :3] - r.trajectory.goal[:, :3], axis=1)
           for r in runs]
    assert err[0][-1] > 0.3
    traj = runs[1].trajectory
    fz, sd = traj.params[-1, 2], traj.params_std[-1, 2]
    assert abs(fz + 0.2 * runs[1].vehicle.mass * 9.81) < 3 * sd, (fz, sd)
    settle = settle_time(traj.t, err[1])
    assert settle is not None and settle <= 20.0 and err[1][-1] <= 5e-3, (settle, err[1][-1])
    # one jitted filter per configuration: another run (a seed of compare) compiles nothing new
    a, b = (build_controller(runs[1].config, runs[1].vehicle) for _ in range(2))
    assert a._filter is b._filter
    assert [program._cache_size() for program in a._filter.programs] == [1, 1]


@pytest.fixture(scope="module")
def climb_run():
    cfg = nmpc_config(duration=20.0)
    vehicle = analyse(cfg.model)
    controller = Timed(build_controller(cfg, vehicle))
    return simulate(cfg, vehicle=vehicle, controller=controller), controller


def test_climb_settles(climb_run):
    r, controller = climb_run
    m = compute_metrics(r.trajectory, r.config, wall_time_s=r.wall_time_s,
                        waypoints_reached=r.waypoints_reached)
    assert r.status == "ok"
    assert m["settle_time_s"] is not None and m["settle_time_s"] <= 10.5       # 9.25 s
    assert m["max_overshoot_m"] < 0.1                                          # 0.0884 m
    assert m["final_pos_err_m"] < 2e-3 and m["final_yaw_err_rad"] < 1e-3      # 6.0e-4 m
    assert m["max_tilt_rad"] < 0.1                                             # 0.056 rad
    ctrl = r.trajectory.ctrl
    assert np.all(np.isfinite(ctrl)) and np.all(ctrl >= 0) and np.all(ctrl <= 12)
    stats = controller.stats(len(r.trajectory.t))
    assert stats["solver_failures"] == 0 and stats["solver_success_rate"] == 1.0
    # one entry per flown cycle: the untimed first call was replaced by the loop's
    assert sorted(controller.step_ms) == list(range(len(r.trajectory.t)))
    assert 0 < stats["solve_time_ms_median"] <= stats["solve_time_ms_p99"]
    assert m["min_weakest_singular"] is None       # no ensemble, no gain-health diagnostic


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_model_flies(path):
    """10 s of the climb: the error shrinks every cycle after the first 2 s and ends within
    0.05 m (the vehicles without air: 0.0368 m; the fluid one 0.0479 m)."""
    r = simulate(nmpc_config(duration=10.0, model=str(path)))
    tr = r.trajectory
    err = np.linalg.norm(tr.state[:, :3] - tr.goal[:, :3], axis=1)
    assert r.status == "ok"
    assert np.all(np.diff(err[8:]) <= 0) and err[-1] < 0.05, err[-1]
    assert np.all(np.abs(tr.state[:, 3:5]) < 0.1)


def test_waypoints_are_reached():
    r = simulate(nmpc_config("waypoints", duration=25.0))
    switches = np.flatnonzero(np.diff(r.trajectory.waypoint_index) > 0) + 1
    assert r.status == "ok" and r.waypoints_reached == 3
    np.testing.assert_allclose(r.trajectory.t[switches], [2.75, 12.75, 22.75], atol=0.5)


def _mid_climb(options=None, cycles=6):
    """A controller and its state after ``cycles`` cycles of the climb, with the plant's
    coordinates then."""
    cfg = nmpc_config(options=options)
    v = analyse(cfg.model)
    c = build_controller(cfg, v)
    world = build_world(cfg, v)
    world.reset(np.asarray(cfg.initial_state))
    state, goal = c.init(), np.asarray(cfg.waypoints[0])
    for k in range(cycles):
        ctrl, state, _ = c.step(state, world.plant.qpos, world.plant.qvel, goal, None, k)
        world.step(ctrl)
    return c, state, world.plant.qpos.copy(), world.plant.qvel.copy(), goal


def test_warm_start_is_the_shifted_solution():
    """Six cycles into the climb the guess is the last solution shifted by one period, and it is
    closer to the new solution than the cold guess (the measured state held, the last command):
    measured 0.80 N against 3.2 N in the commands, 0.12 against 0.54 in the states. The SQP
    needs about as many iterations either way (5 against 6: each Gauss-Newton step lands in the
    same neighbourhood from both), so that is not what is checked."""
    c, state, qpos, qvel, goal = _mid_climb()
    x0 = free_joint_to_state(qpos[:7], qvel[:6])
    X, U = c.initial_guess(state, x0)
    np.testing.assert_array_equal(X[0], x0)
    np.testing.assert_array_equal(X[1:-1], state.X[2:])
    np.testing.assert_array_equal(U[:-1], state.U[1:])
    np.testing.assert_array_equal(U[-1], state.U[-1])
    # the identical twin: the last plan's second node is where the plant went, to RK4's error
    assert np.abs(state.X[1] - x0).max() < 1e-4
    X_cold, U_cold = c.initial_guess(state._replace(warm=False), x0)
    np.testing.assert_array_equal(X_cold, np.tile(x0, (5, 1)))
    np.testing.assert_array_equal(U_cold, np.tile(state.center, (4, 1)))
    warm = c.step(state, qpos, qvel, goal, None, 100)
    cold = c.step(state._replace(warm=False), qpos, qvel, goal, None, 101)
    new = warm[1]
    assert np.abs(U - new.U).max() < 0.5 * np.abs(U_cold - new.U).max()
    assert np.abs(X - new.X).max() < 0.5 * np.abs(X_cold - new.X).max()
    assert c.solve_log[100]["success"] and c.solve_log[101]["success"]
    assert c.solve_log[100]["iterations"] <= c.solve_log[101]["iterations"]
    np.testing.assert_allclose(warm[0], cold[0], atol=1e-5)     # the same optimum
    # warm_start = false: every solve starts cold
    c_off, s_off, *_ = _mid_climb({"warm_start": False}, cycles=1)
    X, U = c_off.initial_guess(s_off, x0)
    np.testing.assert_array_equal(X, np.tile(x0, (5, 1)))
    np.testing.assert_array_equal(U, np.tile(s_off.center, (4, 1)))


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_unconverged_solves_are_counted_and_still_command(solver):
    """One iteration a cycle cannot converge the first cycles of the climb: each is counted, and
    its command is finite and within ctrlrange."""
    cfg = nmpc_config(options={"max_iter": 1, "solver": solver}, duration=2.0)
    v = analyse(cfg.model)
    controller = Timed(build_controller(cfg, v))
    r = simulate(cfg, vehicle=v, controller=controller)
    stats = controller.stats(len(r.trajectory.t))
    assert r.status == "ok" and stats["solver_failures"] >= 1
    assert stats["solver_success_rate"] == 1 - stats["solver_failures"] / 8
    ctrl = r.trajectory.ctrl
    assert np.all(np.isfinite(ctrl)) and np.all(ctrl >= v.ctrl_lo) and np.all(ctrl <= v.ctrl_hi)


def test_run_writes_solve_stats(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "climb", "--controller", "nmpc", "--duration", "3", "--no-record",
                 "--no-figures", "-q", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["cycles"] == 12 and m["solver_failures"] == 0 and m["solver_success_rate"] == 1.0
    assert 0 < m["solve_time_ms_median"] <= m["solve_time_ms_p99"]
    assert "solve time per cycle" in capsys.readouterr().out


def test_compare_table_has_solve_columns(tmp_path):
    out = tmp_path / "cmp"
    assert main(["compare", "--scenarios", "climb", "--controllers", "nmpc", "--seeds", "1",
                 "--duration", "3", "-q", "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    header = next(line for line in table.splitlines() if line.startswith("| controller"))
    row = next(line for line in table.splitlines() if line.startswith("| nmpc "))
    cells = dict(zip([c.strip() for c in header.split("|")[1:-1]],
                     [c.strip() for c in row.split("|")[1:-1]]))
    m = json.loads((out / "runs" / "climb-nmpc-seed0" / "metrics.json").read_text())
    assert cells["budget"] == "1 × 4" and cells["solves converged"] == "1"
    assert cells["solve time median [ms]"] == f"{m['solve_time_ms_median']:.3g}"
    assert cells["solve time p99 [ms]"] == f"{m['solve_time_ms_p99']:.3g}"


def test_without_casadi_one_line_exit_2(monkeypatch, tmp_path, capsys):
    """``import casadi`` failing (``sys.modules`` entry None) as on an install without the extra."""
    monkeypatch.setitem(sys.modules, "casadi", None)
    out = tmp_path / "never"
    assert main(["run", "climb", "--controller", "nmpc", "-q", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "pip install 'empc-mj[peers]'" in err and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err and not out.exists()


@pytest.mark.parametrize("options, needle", [
    ({"bogus": 1}, "unknown controller_options for nmpc: bogus"),
    ({"solver": "snopt"}, "nmpc.solver must be one of ipopt, sqp"),
    ({"substeps": 0}, "nmpc.substeps must be an integer >= 1"),
    ({"tol": -1}, "nmpc.tol must be a positive number"),
])
def test_bad_options_one_line(options, needle):
    with pytest.raises(UserError, match=needle.replace(".", r"\.")) as exc:
        check_options(nmpc_config(options=options))
    assert "\n" not in str(exc.value)


def test_goal_angles_are_wrapped():
    """A yaw goal of pi/2 + 2 pi is the same goal: the same first command."""
    cfg = nmpc_config()
    v = analyse(cfg.model)
    c = build_controller(cfg, v)
    qpos, qvel = controller_coordinates(v, np.zeros(12))
    goal = np.asarray(cfg.waypoints[0])
    turned = goal.copy()
    turned[5] += 2 * np.pi
    a = c.step(c.init(), qpos, qvel, goal, None)[0]
    b = c.step(c.init(), qpos, qvel, turned, None)[0]
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_trajectory_objective_is_the_stacked_sum_over_periods():
    """With ``objective: trajectory`` the NLP's cost is, by hand in NumPy,
    min(rho)^2 [1/2 sum_{n=1..N} ||(x_n - z_n) / rho||^2 + 1/2 sum_k ||L (u_k - u_{k-1})||^2]
    at any point w = [x_0..x_N, v_0..v_{N-1}] (commands scaled to their ranges) and parameter
    [x_meas, z_1..z_N, u_prev]: each period's end meets its own goal, in the order given."""
    from empc_mj.nmpc import effort_weight
    cfg = default_config("circle").replace(controller="nmpc", record=False, figures=False)
    v = analyse(cfg.model)
    c = build_controller(cfg, v)
    N, nu = cfg.horizon_steps, v.nu
    assert c.params.per_period_goal and N == 8
    rng = np.random.default_rng(0)
    X = rng.normal(size=(N + 1, 12))
    Vs = rng.uniform(size=(N, nu))
    Z = rng.normal(size=(N, 12))
    x_meas, u_prev = rng.normal(size=12), rng.uniform(v.ctrl_lo, v.ctrl_hi)
    w = np.concatenate([X.ravel(), Vs.ravel()])
    par = np.concatenate([x_meas, Z.ravel(), u_prev])
    got = float(c.problem.cost(w, par))
    rho = np.asarray(cfg.rho, float)
    U = v.ctrl_lo + (v.ctrl_hi - v.ctrl_lo) * Vs
    L = effort_weight(v, cfg.sigma0)
    dU = np.diff(np.vstack([u_prev, U]), axis=0)                        # (N, nu)
    want = 0.5 * np.sum(((X[1:] - Z) / rho) ** 2) + 0.5 * np.sum((dU @ L.T) ** 2)
    np.testing.assert_allclose(got, want * np.min(rho) ** 2, rtol=1e-12)


def test_tracks_a_moving_reference():
    """The 6 s circle (1.05 m/s) on its 2 s horizon, every period against the reference: the
    tracking RMS after the first lap is 2.5 mm over 18 s (EMPC: 3.4 mm), every solve converged;
    NMPC is deterministic, so the bound is the run's with room for another machine's
    rounding."""
    cfg = nmpc_config("circle")
    vehicle = analyse(cfg.model)
    controller = Timed(build_controller(cfg, vehicle))
    r = simulate(cfg, vehicle=vehicle, controller=controller)
    m = compute_metrics(r.trajectory, r.config, wall_time_s=1.0,
                        waypoints_reached=r.waypoints_reached)
    assert r.status == "ok" and m["tracking_rms_m"] < 3e-3, m["tracking_rms_m"]
    assert controller.stats(len(r.trajectory.t))["solver_failures"] == 0


def test_per_period_goal_angles_are_wrapped():
    """Every period's yaw goal moved by a whole turn is the same objective: the same command."""
    cfg = nmpc_config("circle")
    v = analyse(cfg.model)
    c = build_controller(cfg, v)
    qpos, qvel = controller_coordinates(v, np.asarray(cfg.initial_state))
    from empc_mj.goals import Goals
    from empc_mj.references import reference_of
    goal = Goals(cfg, reference_of(cfg)).at(0.0)[1].reshape(-1, 12)
    turned = goal.copy()
    turned[:, 5] += 2 * np.pi * np.arange(1, len(goal) + 1)
    a = c.step(c.init(), qpos, qvel, goal.ravel(), None)[0]
    b = c.step(c.init(), qpos, qvel, turned.ravel(), None)[0]
    np.testing.assert_allclose(a, b, atol=1e-9)
