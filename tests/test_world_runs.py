"""The world's scenarios end to end through the CLI: what the controller saw, the air, the events,
the metrics on the true state, the recording, and reproducibility from the seed.

The runs are short and keep the scenarios' E and periods, so that they share the compiled cycles
of the closed-loop and model tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_record import read_rrd

from empc_mj.cli import main
from empc_mj.scenarios import SCENARIOS, default_config
from empc_mj.world_settings import SENSOR_PRESETS, SensorNoise

WORLD_SCENARIOS = ("climb-payload", "hover-wind", "waypoints-noisy", "hexa-rotor-out")


def fly(tmp_path, name, *extra):
    out = tmp_path / name
    assert main(["run", name, "--out", str(out), "-q", *extra]) == 0
    with np.load(out / "trajectory.npz") as f:
        traj = {k: f[k] for k in f.files}
    return out, traj, json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def noisy_windy(tmp_path_factory):
    """hover-wind on the px4 sensor with a rotor that loses half its force at 1 s, recorded."""
    return fly(tmp_path_factory.mktemp("world"), "hover-wind", "--duration", "2",
               "--set", 'sensor_noise="px4"',
               "--set", 'rotor_failure={"rotor": 1, "time": 1.0, "efficiency": 0.5}')


def test_scenarios_are_registered_and_the_old_ones_kept_their_world():
    assert set(WORLD_SCENARIOS) <= set(SCENARIOS)
    for name in ("climb", "waypoints", "waypoints-relaxed"):
        cfg = default_config(name)
        assert (cfg.plant_model, cfg.plant_scale, cfg.wind, cfg.sensor_noise, cfg.latency,
                cfg.rotor_failure, cfg.actuator_tau) == (None, {}, None, None, 0.0, None, 0.0)
    assert default_config("climb-payload").plant_scale == {"mass": 1.2}
    assert default_config("hexa-rotor-out").rotor_failure["time"] == 20.0


def test_hover_wind_80hz_is_hover_wind_measured_filtered_and_controlled_at_80_hz():
    base, fast = default_config("hover-wind"), default_config("hover-wind-80hz").validated()
    assert (fast.model, fast.wind, fast.initial_state, fast.waypoints, fast.duration) == (
        base.model, base.wind, base.initial_state, base.waypoints, base.duration)
    assert (fast.sensor_noise, fast.estimator, fast.estimate) == ("px4", "enkf", ("wrench",))
    assert fast.control_period == fast.forecast_max_dt == 0.0125
    assert fast.horizon == pytest.approx(1.0) and fast.objective == "trajectory"
    # The goal every 0.025 s from 0.125 s on: the ends of periods 10, 12, ..., 80.
    ends = fast.control_period * (1 + np.flatnonzero(fast.objective_indicators))
    np.testing.assert_allclose(ends, np.arange(0.125, 1.0 + 1e-9, 0.025), rtol=0, atol=1e-12)


def test_hover_wind_80hz_flies_on_its_filtered_estimate(tmp_path):
    # 40 cycles from rest into the 3 m/s wind. The px4 sensor's position noise is 2 cm an axis
    # (3.5 cm in 3-D); after 20 analyses the filter's estimate is ~1 cm off the truth (seeds
    # 0-2: 0.96-1.23 cm against the measurement's 3.3-3.6 cm), and a 20-sample RMS scatters by
    # ~10 %, so 0.6 of the measurement's error is a margin of ~1.7x. The wind pushes the
    # vehicle 7-11 cm before the loop holds it.
    _, traj, m = fly(tmp_path, "hover-wind-80hz", "--duration", "0.5", "--no-record",
                     "--no-figures")
    assert m["status"] == "ok" and len(traj["t"]) == 40 and np.all(np.isfinite(traj["state"]))
    def off(key):        # 3-D RMS position error over the last 20 cycles
        return np.sqrt(np.mean(np.sum((traj[key][20:, :3] - traj["state"][20:, :3]) ** 2, 1)))

    assert off("estimate") < 0.6 * off("measured")
    assert np.abs(traj["state"][:, :3] - traj["goal"][:, :3]).max() < 0.25


def test_hexa_rotor_out_80hz_is_the_failure_at_80_hz_with_every_rotor_and_the_range():
    base, fast = default_config("hexa-rotor-out"), default_config("hexa-rotor-out-80hz").validated()
    changed = {k for k, v in fast.to_dict().items() if base.to_dict()[k] != v}
    assert changed == {"scenario", "estimator", "estimate", "obs_noise", "estimator_options",
                       "control_period", "horizon_steps", "forecast_max_dt", "rho",
                       "perturbation_basis", "posterior_bounds"}
    assert fast.control_period * fast.horizon_steps == pytest.approx(0.5)
    assert fast.rotor_failure == base.rotor_failure and fast.rho[5] == 1e3   # the yaw free


def test_hexa_rotor_out_80hz_survives_the_failure_on_its_rotor_estimates(tmp_path):
    # Rotor 0 dies at 0.25 s. In the second after it (80 analyses) the body tilts at most
    # 0.10 rad and strays 0.23 m (seed 0), and the filter has rotor 0 at 0.32 and the live ones
    # at 0.93-1.13. With the paper's first guess and clipping (perturbation_basis wrench,
    # posterior_bounds clip) the same second flips it (3.3 rad, 4.1 m off): the bounds of
    # 0.3 rad and 0.6 m hold only with the two options the scenario sets.
    _, traj, m = fly(tmp_path, "hexa-rotor-out-80hz", "--duration", "1.25", "--no-record",
                     "--no-figures", "--set",
                     'rotor_failure={"rotor": 0, "time": 0.25, "efficiency": 0.0}')
    assert m["status"] == "ok" and np.all(np.isfinite(traj["state"]))
    assert np.hypot(traj["state"][:, 3], traj["state"][:, 4]).max() < 0.3
    assert np.linalg.norm(traj["state"][:, :3] - traj["goal"][:, :3], axis=1).max() < 0.6
    assert traj["params"][-1, 0] < 0.6 and traj["params"][-1, 1:].min() > 0.8


def test_measured_is_the_truth_plus_the_sensors_noise(noisy_windy):
    _, traj, _ = noisy_windy
    err = traj["measured"] - traj["state"]
    assert traj["measured"].shape == traj["state"].shape == (8, 12)
    sigma = np.asarray(SensorNoise.parse("px4").sigma)
    assert np.all(np.abs(err) < 5 * sigma + 1e-3)        # white noise plus a tiny walked bias
    assert np.all(np.abs(err[:, :9]) > 0)


def test_wind_is_logged_and_felt(noisy_windy):
    _, traj, _ = noisy_windy
    wind = traj["wind"]
    assert wind.shape == (8, 3)
    assert np.all(np.abs(wind[:, 0] - 3.0) < 5 * 0.5)      # 3 m/s mean, 0.5 m/s turbulence
    assert np.all(traj["state"][1:, 6] > 0)                 # pushed downwind from rest


def test_metrics_stay_on_the_true_state_and_name_the_failure(noisy_windy):
    _, traj, m = noisy_windy
    true_err = np.linalg.norm(traj["state"][-1, :3] - traj["goal"][-1, :3])
    assert m["final_pos_err_m"] == pytest.approx(true_err, rel=1e-12)
    assert m["rms_pos_err_m"] == pytest.approx(
        np.sqrt(np.mean(np.sum((traj["state"][:, :3] - traj["goal"][:, :3]) ** 2, axis=1))))
    [event] = m["events"]
    assert event["t"] == pytest.approx(1.0) and "rotor 1" in event["text"]


def test_recording_shows_the_world(noisy_windy):
    out, _, _ = noisy_windy
    _, entities = read_rrd(out / "recording.rrd")
    for path in ("/world/measured", "/world/wind", "/plots/wind/x", "/plots/state/x/measured"):
        assert len(entities[path]["rows"]["sim_time"]) == 8, path
    [t_event] = entities["/events"]["rows"]["sim_time"]
    assert t_event == 1_000_000_000                          # ns on the sim_time timeline
    assert (out / "figures" / "states.png").is_file()


def test_world_is_reproduced_from_its_seed(noisy_windy, tmp_path):
    out, traj, _ = noisy_windy
    again = tmp_path / "again"
    assert main(["run", "--config", str(out / "config.json"), "--out", str(again), "-q",
                 "--no-record", "--no-figures"]) == 0
    with np.load(again / "trajectory.npz") as f:
        for key in ("state", "measured", "wind", "ctrl"):
            np.testing.assert_array_equal(f[key], traj[key], err_msg=key)
    _, other, _ = fly(tmp_path, "hover-wind", "--duration", "2", "--seed", "1", "--no-record",
                      "--no-figures", "--set", 'sensor_noise="px4"')
    assert not np.array_equal(other["wind"], traj["wind"])


@pytest.mark.parametrize("name", WORLD_SCENARIOS)
def test_each_world_scenario_flies(name, tmp_path):
    extra = ["--set", 'rotor_failure={"rotor": 0, "time": 1.0}'] if name == "hexa-rotor-out" else []
    out, traj, m = fly(tmp_path, name, "--duration", "2", "--no-record", "--no-figures", *extra)
    assert m["status"] == "ok" and np.all(np.isfinite(traj["state"]))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["scenario"] == name
    if name == "climb-payload":          # 20 % heavier on the model's trim: it sinks at first
        assert traj["state"][-1, 2] < 0
    if name == "waypoints-noisy":
        assert np.std(traj["measured"][:, 0] - traj["state"][:, 0]) == pytest.approx(
            SENSOR_PRESETS["px4"]["position"], rel=0.6)
    if name == "hexa-rotor-out":
        assert [e["t"] for e in m["events"]] == [pytest.approx(1.0)]


@pytest.mark.parametrize("setting, words", [
    ('plant_scale={"mass": -1}', "plant_scale.mass must be"),
    ('sensor_noise={"rate": -0.01}', "sensor_noise.rate must be >= 0"),
    ('rotor_failure={"rotor": 9, "time": 1}', "out of range"),
    ('rotor_failure={"rotor": 0, "time": 1, "efficiency": -0.5}', "efficiency must be >= 0"),
    ('wind={"gusts": 3}', "unknown keys"),
    ('plant_model="models/hexarotor.xml"', "same order"),
])
def test_bad_world_input_is_one_line_exit_2(setting, words, tmp_path, capsys):
    code = main(["run", "climb", "--duration", "1", "-q", "--set", setting,
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and words in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()                 # refused before a folder is made


def test_another_mjcf_as_the_plant(tmp_path):
    """The paper's quadrotor flown as its fluid twin (air drag, implicitfast at 2.5 ms): the
    controller keeps its drag-free model and reads the fluid plant's state."""
    fluid = "models/quadrotor_fluid.xml"
    out, traj, m = fly(tmp_path, "climb", "--duration", "2", "--no-record", "--no-figures",
                       "--set", f'plant_model="{fluid}"')
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["plant_model"].endswith(fluid) and cfg["model"].endswith("quadrotor.xml")
    np.testing.assert_array_equal(traj["measured"], traj["state"])
    with np.load(Path(__file__).parent / "data" / "identical_twin_reference.npz") as ref:
        twin = ref["climb_state"][:len(traj["state"])]
    # The climb through air the twin does not have (~1 N of drag on 2 kg at 0.5 m/s up) parts
    # the tracks by centimetres in 2 s (5 cm measured), not by the 1e-6 m of round-off.
    assert 1e-3 < np.abs(traj["state"][:, :3] - twin[:, :3]).max() < 0.2
    assert m["status"] == "ok"
