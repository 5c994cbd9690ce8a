"""The rerun recorder: fly a short closed loop into an .rrd, read it back with RrdReader."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from empc_mj.cycle_call import CycleInfo
from empc_mj.controllers import build_controller
from empc_mj.goals import GoalSchedule
from empc_mj.model import analyse
from empc_mj.record import Recorder, attitude_xyzw, rotor_positions
from empc_mj.scenarios import default_config
from empc_mj.simulate import simulate
from empc_mj.state import STATE_NAMES, euler_to_quat, quat_to_euler

NS = 1e-9


def _flat_floats(col: pa.Array) -> np.ndarray:
    """All leaf values of a (nested) list column, as float, or an empty array if not numeric."""
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) \
            or pa.types.is_large_list(col.type):
        col = col.flatten()
    if pa.types.is_floating(col.type) or pa.types.is_integer(col.type):
        return col.to_numpy(zero_copy_only=False).astype(float)
    return np.zeros(0)


def read_rrd(path):
    """{entity: {"static": set of components, "rows": {column: list}}} plus the reader."""
    reader = RrdReader(path)
    entities = defaultdict(lambda: {"static": set(), "rows": defaultdict(list)})
    for chunk in reader.stream().to_chunks():
        batch = chunk.to_record_batch()
        entry = entities[chunk.entity_path]
        data = [f.name for f in batch.schema if (f.metadata or {}).get(b"rerun:kind") == b"data"]
        if chunk.is_static:
            entry["static"].update(data)
            continue
        assert set(chunk.timeline_names) == {"sim_time"}
        for name in ["sim_time"] + data:
            col = batch.column(name)
            values = (col.cast(pa.int64()).to_pylist() if name == "sim_time" else col.to_pylist())
            entry["rows"][name].extend(values)
        for name in data:
            leaves = _flat_floats(batch.column(name))
            assert np.all(np.isfinite(leaves)), (chunk.entity_path, name)
    return reader, dict(entities)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    cfg = default_config("climb").replace(duration=2.0, ensemble=16, record_every=2)
    vehicle = analyse(cfg.model)
    path = tmp_path_factory.mktemp("record") / "recording.rrd"
    with Recorder(path, vehicle, cfg) as rec:
        result = simulate(cfg, on_cycle=rec.on_cycle, vehicle=vehicle)
    rec.close()                                   # idempotent
    reader, entities = read_rrd(path)
    return cfg, vehicle, result, reader, entities


def _n_rows(entities, path):
    return len(entities[path]["rows"]["sim_time"])


def per_cycle_paths(vehicle):
    paths = ["/world/quad", "/world/track", "/world/goal", "/plots/error",
             "/plots/ctrl_spread/prior_sigma", "/plots/gain_health/weakest_singular"]
    for name in vehicle.actuator_names:
        paths += [f"/plots/ctrl/{name}", f"/plots/ctrl/{name}/trim", f"/plots/ctrl_spread/{name}"]
    for name in STATE_NAMES:
        paths += [f"/plots/state/{name}/value", f"/plots/state/{name}/goal"]
    return paths


def test_file_has_recording_and_blueprint(run):
    cfg, _, result, reader, _ = run
    assert result.status == "ok"
    [rec] = reader.recordings()
    assert rec.application_id == "empc-mj"
    assert len(reader.blueprints()) == 1
    reader.store()                                # the footer/manifest was written on close


def test_every_entity_has_one_row_per_cycle(run):
    cfg, vehicle, result, _, entities = run
    K = cfg.cycles
    assert K == 8 and len(result.trajectory.t) == K
    times = [round(t / NS) for t in result.trajectory.t]
    for path in per_cycle_paths(vehicle):
        assert path in entities, path
        assert _n_rows(entities, path) == K, path
        assert sorted(entities[path]["rows"]["sim_time"]) == times, path
    assert "LineStrips3D:strips" in entities["/world/quad"]["static"]   # the body shape
    assert "/world/quad/rotors" in entities
    strips = entities["/world/track"]["rows"]["LineStrips3D:strips"]
    assert [len(s[0]) for s in strips] == list(range(1, K + 1))       # the path so far


def test_logged_gain_health_equals_the_trajectory(run):
    """The recorder reads the diagnostic each cycle (``CycleInfo.weakest_singular``, solved when
    read); the trajectory's column comes from one batched solve at the end of the run."""
    _, _, result, _, entities = run
    rows = entities["/plots/gain_health/weakest_singular"]["rows"]
    [name] = [n for n in rows if n != "sim_time"]
    logged = np.asarray(rows[name], dtype=float).reshape(-1)[np.argsort(rows["sim_time"])]
    np.testing.assert_allclose(logged, result.trajectory.weakest_singular, rtol=1e-12)
    assert np.all(logged > 1.0)


def test_a_controller_without_the_diagnostic_still_gives_its_run(run):
    """A controller passed to ``simulate`` whose info lacks the Gram matrix flies the same run
    with NaN for the diagnostic (no error after the loop that would lose the rows); one that
    lacks only ``directions`` gets the diagnostic from the vehicle's."""
    cfg, vehicle, result, _, _ = run
    inner = build_controller(cfg, vehicle)

    class Stripped:
        def __init__(self, **missing):
            self.missing = missing

        def init(self):
            return inner.init()

        def step(self, *args):
            ctrl, state, info = inner.step(*args)
            return ctrl, state, info._replace(**self.missing)
    bare = simulate(cfg, vehicle=vehicle, controller=Stripped(spread_gram=None, directions=None))
    assert bare.status == "ok"
    np.testing.assert_array_equal(bare.trajectory.ctrl, result.trajectory.ctrl)
    assert bare.trajectory.weakest_singular.shape == result.trajectory.weakest_singular.shape
    assert np.all(np.isnan(bare.trajectory.weakest_singular))
    no_k = simulate(cfg, vehicle=vehicle, controller=Stripped(directions=None))
    np.testing.assert_array_equal(no_k.trajectory.weakest_singular,
                                  result.trajectory.weakest_singular)


def test_forecast_honours_record_every(run):
    cfg, _, result, _, entities = run
    K, every = cfg.cycles, cfg.record_every
    rows = entities["/world/ensemble/forecast"]["rows"]
    assert len(rows["sim_time"]) == math.ceil(K / every)
    expected = [round(result.trajectory.t[k] / NS) for k in range(0, K, every)]
    assert sorted(rows["sim_time"]) == expected
    assert all(len(p) == cfg.ensemble for p in rows["Points3D:positions"])


def test_logged_values_match_the_trajectory(run):
    cfg, vehicle, result, _, entities = run
    traj = result.trajectory
    k = cfg.cycles - 1
    t_ns = round(traj.t[k] / NS)

    def at(path, column):
        rows = entities[path]["rows"]
        return rows[column][rows["sim_time"].index(t_ns)]

    [quat] = at("/world/quad", "Transform3D:quaternion")
    wxyz = euler_to_quat(traj.state[k, 3:6])
    np.testing.assert_allclose(quat, wxyz[[1, 2, 3, 0]], atol=1e-6)
    [trans] = at("/world/quad", "Transform3D:translation")
    np.testing.assert_allclose(trans, traj.state[k, :3], atol=1e-6)
    name = vehicle.actuator_names[0]
    assert at(f"/plots/ctrl/{name}", "Scalars:scalars") == pytest.approx([traj.ctrl[k, 0]])
    assert at(f"/plots/ctrl/{name}/trim", "Scalars:scalars") == pytest.approx([vehicle.trim[0]])
    assert at("/plots/state/z/goal", "Scalars:scalars") == pytest.approx([traj.goal[k, 2]])
    err = np.linalg.norm(traj.state[k, :3] - traj.goal[k, :3])
    assert at("/plots/error", "Scalars:scalars") == pytest.approx([err], rel=1e-6)


def test_attitude_xyzw_reorders_the_plant_quaternion():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)                     # a plant attitude, MuJoCo's w x y z
        xyzw = attitude_xyzw(quat_to_euler(q))
        same = np.allclose(xyzw, q[[1, 2, 3, 0]], atol=1e-9)
        assert same or np.allclose(xyzw, -q[[1, 2, 3, 0]], atol=1e-9)   # q and -q agree
    yaw = 0.7
    np.testing.assert_allclose(attitude_xyzw([0, 0, yaw]), [0, 0, np.sin(yaw / 2),
                                                            np.cos(yaw / 2)], atol=1e-12)


def test_rotor_positions_are_the_actuator_sites():
    vehicle = analyse()
    np.testing.assert_allclose(rotor_positions(vehicle),
                               [[0.25, 0, 0], [0, -0.25, 0], [-0.25, 0, 0], [0, 0.25, 0]],
                               atol=1e-12)


def test_waypoints_static_and_closed_recorder(tmp_path):
    wps = ((0.0,) * 12, (1.0, 0, 1) + (0.0,) * 9, (1.0, 1, 1) + (0.0,) * 9)
    cfg = default_config("climb").replace(waypoints=wps, switch_mae=0.1, record_every=3)
    vehicle = analyse(cfg.model)
    schedule = GoalSchedule(cfg.waypoints, cfg.switch_mae)
    E = 5
    path = tmp_path / "synthetic.rrd"
    rec = Recorder(path, vehicle, cfg)
    for k in range(4):
        forecast = np.full((E, 3), 0.1 * k)
        forecast[0] = np.nan                       # a member that blew up is left out
        info = CycleInfo(posterior_std=np.full(vehicle.nu, 0.01), prior_sigma=np.array(0.01),
                         forecast_pos=forecast, forecast_mean=np.zeros(12),
                         spread_gram=9.0 * np.eye(12), directions=4)   # weakest 3.0
        state = np.zeros(12)
        state[2] = 0.1 * k
        rec.on_cycle(k, 0.25 * k, state, vehicle.trim.copy(), schedule.goal, info, schedule)
    rec.close()
    rec.close()
    with pytest.raises(RuntimeError):
        rec.on_cycle(4, 1.0, state, vehicle.trim, schedule.goal, info, schedule)
    _, entities = read_rrd(path)
    assert "Points3D:positions" in entities["/world/goal/waypoints"]["static"]
    assert "LineStrips3D:strips" in entities["/world/goal/legs"]["static"]
    forecast_rows = entities["/world/ensemble/forecast"]["rows"]
    assert len(forecast_rows["sim_time"]) == 2                # k = 0 and 3
    assert all(len(p) == E - 1 for p in forecast_rows["Points3D:positions"])
    assert rec.skipped == 2


def test_trajectory_recording_has_the_reference_and_the_predicted_tracks(tmp_path):
    """A cycle that keeps the whole forecast (E, N, 3) is drawn as each member's track from the
    vehicle over the horizon, beside the end points; the reference path is static."""
    cfg = default_config("figure8").replace(duration=2.0, record_every=2)
    vehicle = analyse(cfg.model)
    E, N = 5, cfg.horizon_steps
    path = tmp_path / "tracks.rrd"
    with Recorder(path, vehicle, cfg) as rec:
        for k in range(4):
            tracks = np.cumsum(np.full((E, N, 3), 0.01), axis=1) + [0.0, 0.0, 1.0]
            tracks[1, -1] = np.nan                    # a member that blew up is left out
            info = CycleInfo(posterior_std=np.full(vehicle.nu, 0.01), prior_sigma=np.array(0.01),
                             forecast_pos=tracks, forecast_mean=np.zeros(12),
                             spread_gram=9.0 * np.eye(12), directions=4)
            state = np.zeros(12)
            state[2] = 1.0
            rec.on_cycle(k, 0.25 * k, state, vehicle.trim.copy(), state, info, None)
    _, entities = read_rrd(path)
    assert "LineStrips3D:strips" in entities["/world/reference"]["static"]
    rows = entities["/world/ensemble/tracks"]["rows"]
    assert len(rows["sim_time"]) == 2                         # k = 0 and 2
    for strips in rows["LineStrips3D:strips"]:
        assert len(strips) == E - 1 and all(len(s) == N + 1 for s in strips)
        np.testing.assert_allclose(strips[0][0], [0, 0, 1])   # from the vehicle
    ends = entities["/world/ensemble/forecast"]["rows"]["Points3D:positions"]
    assert all(len(p) == E - 1 for p in ends)


@pytest.mark.parametrize("scenario", ["waypoints", "climb", "figure8", "helix"])
def test_the_3d_view_frames_the_flight_volume(scenario):
    """Every point the run is planned to visit lies inside the view cone of the blueprint's
    eye (rerun's ~55 degree vertical field of view, the narrower one at 1600 x 1000)."""
    from empc_mj.view import FOV_Y_RAD, eye_framing, flight_volume, reference_path
    cfg = default_config(scenario)
    lo, hi = flight_volume(cfg)
    planned = [np.asarray(cfg.initial_state)[None, :3]] if cfg.trajectory is None else []
    if cfg.waypoints:
        planned.append(np.asarray(cfg.waypoints)[:, :3])
    if cfg.trajectory is not None:
        planned.append(reference_path(cfg))
    pts = np.vstack(planned)
    assert np.all(pts >= lo - 1e-12) and np.all(pts <= hi + 1e-12)
    eye, target = eye_framing(lo, hi)
    corners = np.array([[a[0], b[1], c[2]] for a in (lo, hi) for b in (lo, hi) for c in (lo, hi)])
    to_target = (target - eye) / np.linalg.norm(target - eye)
    to_corner = (corners - eye) / np.linalg.norm(corners - eye, axis=1, keepdims=True)
    assert np.all(np.arccos(np.clip(to_corner @ to_target, -1, 1)) < FOV_Y_RAD / 2)
    assert eye[2] > hi[2]                                     # from above the flight
