"""Estimation in the closed loop (``estimator="enkf"``): the settings, the one compiled call,
the outputs, and the goals that are cheap to fly, against physics and against ``"none"``.

One estimating EMPC (Experiment 1's E, horizon and period; obs_noise 1e-3) is compiled once and
flies the identical twin and ``climb-payload``; the CLI runs are short.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_record import read_rrd

from empc_mj.cli import main
from empc_mj.config import RunConfig
from empc_mj.estimation_settings import EstimationSettings, observation_noise
from empc_mj.figures import ESTIMATION_FIGURE
from empc_mj.metrics import settle_time
from empc_mj.scenarios import default_config
from empc_mj.simulate import simulate

ENKF = {"estimator": "enkf", "obs_noise": 1e-3}
G = 9.81


def enkf(scenario: str, **changes) -> RunConfig:
    return dataclasses.replace(default_config(scenario), **ENKF, **changes).validated()


@pytest.fixture(scope="module")
def twin():
    """Experiment 1 flown by the identical twin, without and with the filter."""
    return simulate(default_config("climb")), simulate(enkf("climb"))


@pytest.fixture(scope="module")
def payload():
    return simulate(enkf("climb-payload"))


# --- settings ------------------------------------------------------------------------------------

def test_settings_take_r_from_the_sensor_and_obs_noise_where_it_is_exact():
    px4 = default_config("waypoints-noisy")
    r = observation_noise(dataclasses.replace(px4, obs_noise=0.5))
    assert np.allclose(r, np.repeat([0.02, 0.01, 0.05, 0.015], 3))   # the sensor's own sigma
    partial = dataclasses.replace(default_config("climb"), estimator="enkf",
                                  sensor_noise={"position": 0.02},
                                  obs_noise={"attitude": 1e-3, "velocity": 0.1, "rate": 0.2})
    s = EstimationSettings.from_config(partial)
    assert np.allclose(s.obs_noise, np.repeat([0.02, 1e-3, 0.1, 0.2], 3))
    pose = EstimationSettings.from_config(dataclasses.replace(partial, observe="pose"))
    assert pose.observed == 6 and len(pose.obs_noise) == 6
    assert EstimationSettings.from_config(default_config("climb")).on is False
    assert s.analysis == "svd"
    gram = dataclasses.replace(partial, estimator_options={"analysis": "gram"})
    assert EstimationSettings.from_config(gram).analysis == "gram"


@pytest.mark.parametrize("setting, words", [
    ('estimate=["wrench", "drag"]', "unknown parameter 'drag'"),
    ('estimator="ukf"', "estimator must be one of none, enkf"),
    ('estimator="enkf"', "needs an observation noise for position, attitude, velocity, rate"),
    ('observe="imu"', "observe must be one of state, pose"),
    ('obs_noise={"position": -1}', "obs_noise.position must be a positive number"),
    ('estimator_options={"force_sd": 1}', "unknown estimator_options: force_sd"),
    ('estimator_options={"force_std": 0}', "force_std must be finite and > 0"),
    ('estimator_options={"plan_with": "best"}', "plan_with must be one of mean, members"),
    ('estimator_options={"analysis": "qr"}', "analysis must be one of svd, gram"),
])
def test_bad_estimator_input_is_one_line_exit_2(setting, words, tmp_path, capsys):
    sets = [a for item in ((setting,) if isinstance(setting, str) else setting)
            for a in ("--set", item)]
    assert main(["run", "climb", "--out", str(tmp_path / "r"), "-q", *sets]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and words in err, err
    assert not (tmp_path / "r").exists()          # refused before a run folder is made


# --- the closed loop ---------------------------------------------------------------------------

def test_identical_twin_with_the_filter_flies_as_without(twin):
    """Exact measurements and a filter tolerance of 1 mm: the posterior mean sits within
    ~1e-4 m of the truth and the wrench estimate within ~0.05 N of zero, so the flight stays
    within the issue's 1 mm of the filter-free one."""
    none, with_filter = twin
    assert none.status == with_filter.status == "ok"
    d = np.abs(none.trajectory.state[:, :3] - with_filter.trajectory.state[:, :3]).max()
    assert d <= 1e-3, d
    est = with_filter.trajectory
    assert np.abs(est.estimate[:, :3] - est.state[:, :3]).max() < 2e-3
    assert np.all(np.abs(est.params[-1, :3]) < 3 * est.params_std[-1, :3] + 1e-3)


def test_the_filter_finds_the_payload_and_the_climb_settles(payload):
    """Plant mass x1.2: the missing weight 0.2 m g (3.92 N on the 2 kg model) is found as a
    downward force within three posterior sigmas, and EMPC, planning with it, settles inside
    the goals (<= 20 s, final <= 5 mm) where without it it hovers 4.9 m low."""
    traj = payload.trajectory
    assert payload.status == "ok"
    weight_deficit = 0.2 * payload.vehicle.mass * G
    fz, sd = traj.params[-1, 2], traj.params_std[-1, 2]
    assert abs(fz + weight_deficit) < 3 * sd, (fz, sd)
    err = np.linalg.norm(traj.state[:, :3] - traj.goal[:, :3], axis=1)
    settle_t = settle_time(traj.t, err)                 # within 5 cm from then on
    assert settle_t is not None and settle_t <= 20.0 and err[-1] <= 5e-3, (settle_t, err[-1])


def test_a_weak_rotor_is_found_by_its_efficiency_and_the_climb_holds():
    """Rotor 1 at 90 % of its thrust from the start (``rotor_failure`` at t = 0, efficiency 0.9):
    without an estimate the climb ends 1.3 m off its goal; with ``rotors`` (an efficiency per
    actuator among the filter's parameters) the filter puts rotor 1 at 0.9 within three
    posterior sigmas (~0.01; the others at 1) and the climb ends within 5 mm (30 s; measured
    1.1 mm, 1.31 m without).
    The weak rotor costs 0.49 N of thrust at the arm, so a miss of ~1 m is the vehicle's own
    answer to an unmodelled torque of 0.12 N m, not a marginal effect."""
    weak = {"rotor_failure": {"rotor": 1, "time": 0.0, "efficiency": 0.9}, "duration": 30.0}
    without = simulate(dataclasses.replace(default_config("climb"), **weak).validated())
    found = simulate(enkf("climb", estimate=("rotors",), **weak))
    assert without.status == found.status == "ok"
    miss = [np.linalg.norm(r.trajectory.state[-1, :3] - r.trajectory.goal[-1, :3])
            for r in (without, found)]
    assert miss[0] > 0.5 and miss[1] <= 5e-3, miss
    traj = found.trajectory
    assert traj.params.shape[1] == 4
    truth = np.array([1.0, 0.9, 1.0, 1.0])
    assert np.all(np.abs(traj.params[-1] - truth) < 3 * traj.params_std[-1]), traj.params[-1]
    assert np.all(np.abs(traj.params[-1] - truth) < 0.02)


def test_a_non_finite_posterior_stops_the_run_with_its_cause():
    """A posterior that is not finite (a tumbling vehicle's forecast, seen with NMPC on the
    hexarotor) stops the run as diverged, naming the estimator, with the rows before it kept;
    it is never carried on silently. A stand-in controller (no compile) returns the trim and,
    from cycle 3, a NaN estimate."""
    from empc_mj.cycle_call import CycleInfo
    from empc_mj.estimating import Estimate

    class NaNFilter:
        rollouts_per_cycle = 1

        def init(self):
            return None

        def step(self, state, qpos, qvel, goal, key, index=0):
            bad = np.nan if index >= 3 else 0.0
            est = Estimate(np.full(12, bad), np.zeros(6), np.ones(6), 1.0)
            info = CycleInfo(posterior_std=np.zeros(4), prior_sigma=0.01,
                             forecast_pos=np.zeros((1, 3)), forecast_mean=np.zeros(12),
                             estimate=est)
            return np.full(4, 4.905), state, info

    r = simulate(enkf("climb", duration=2.0), controller=NaNFilter())
    assert r.status == "diverged" and "estimator's posterior became non-finite" in r.message
    assert "t = 0.750 s" in r.message and len(r.trajectory.t) == 3


def test_one_compiled_call_per_cycle(payload):
    """Estimation and control share one compiled program, compiled once for the run."""
    from empc_mj.controllers import build_controller
    controller = build_controller(payload.config, payload.vehicle)
    programs = controller.compiled()
    assert len(programs) == 1 and programs[0]._cache_size() == 1


def test_cli_run_writes_the_estimate_its_figure_and_recording(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "climb-payload", "--out", str(out), "-q", "--duration", "2",
                 "--set", 'estimator="enkf"', "--set", "obs_noise=0.001"]) == 0
    with np.load(out / "trajectory.npz") as f:
        K = len(f["t"])
        assert f["estimate"].shape == (K, 12) and f["nis"].shape == (K,)
        assert f["params"].shape == f["params_std"].shape == (K, 6)
        assert np.all(np.isfinite(f["params"])) and np.all(f["params_std"] > 0)
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["params_final"]) == {"force_x", "force_y", "force_z",
                                            "torque_x", "torque_y", "torque_z"}
    assert len(metrics["nis_band_95"]) == 2 and metrics["estimate_rms_pos_err_m"] < 0.01
    assert (out / "figures" / ESTIMATION_FIGURE).is_file()
    _, entities = read_rrd(out / "recording.rrd")
    for path in ("/world/estimate", "/plots/params/force_z/mean",
                 "/plots/params/force_z/plus_2sd", "/plots/nis", "/plots/state/z/estimate"):
        assert path in entities, path


def test_compare_sets_the_estimator_on_every_run(tmp_path, capsys):
    """``compare --set`` reaches every run of the grid; a bad key is refused before any run."""
    from empc_mj.compare import CompareSpec, plan
    spec = CompareSpec(scenarios=["climb", "climb-payload"], controllers=["empc", "mppi"],
                       seeds=2, settings={"estimator": "enkf", "obs_noise": 1e-3})
    configs = plan(spec)
    assert len(configs) == 8 and all(c.estimator == "enkf" for c in configs)
    assert spec.to_dict()["settings"] == {"estimator": "enkf", "obs_noise": 1e-3}
    assert main(["compare", "--scenarios", "climb", "--controllers", "empc", "--seeds", "1",
                 "--out", str(tmp_path / "c"), "--set", "estimater=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "unknown keys ['estimater']" in err, err
