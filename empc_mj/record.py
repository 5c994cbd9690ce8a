"""Record one closed-loop run as a rerun ``.rrd`` file, outside jit, one call per control cycle.

All temporal data sits on the single timeline ``sim_time`` (a duration, s). Entities:

    /world/quad                      Transform3D each cycle (position, attitude); static arms
    /world/quad/rotors               static rotor points, labelled with the actuator names
    /world/track                     the flown path so far (one growing LineStrips3D per cycle)
    /world/goal                      the goal position in force (Points3D) each cycle
    /world/goal/waypoints            static: all waypoint positions (only with > 1 waypoint)
    /world/goal/legs                 static: straight legs between consecutive waypoints (ditto)
    /world/ensemble/forecast         members' horizon positions, every ``record_every``-th cycle
    /world/ensemble/tracks           members' predicted tracks over the horizon (ditto), where
                                     the cycle keeps the whole forecast (objective trajectory,
                                     control knots, min_time)
    /world/reference                 static: the reference path (with a ``trajectory``)
    /plots/ctrl/<actuator>           applied command (Scalars)
    /plots/ctrl/<actuator>/trim      the hover trim of that actuator, as a reference line
    /plots/ctrl_spread/<actuator>    posterior ensemble spread of that actuator
    /plots/ctrl_spread/prior_sigma   the spread the prior ensemble was drawn with
    /plots/gain_health/weakest_singular   weakest whitened forecast singular value
    /plots/gain_health/dropped_members    forecasts not finite, left out of the update
    /plots/state/<variable>/value    plant state, one per name in ``state.STATE_NAMES``
    /plots/state/<variable>/goal     that variable's goal
    /plots/error                     position error norm ||p - p_goal||, m

When the world differs from the model (``world.py``), also:

    /world/measured                  the position the controller received (Points3D)
    /world/wind                      the air velocity at the vehicle (Arrows3D, 0.2 m per m/s)
    /plots/state/<variable>/measured that variable as the controller received it
    /plots/wind/<axis>               air velocity along x, y, z, m/s
    /events                          what happened to the world (TextLog), e.g. a rotor failure

With an estimator (``estimator="enkf"``), also:

    /world/estimate                  the filter's posterior mean position (Points3D)
    /plots/state/<variable>/estimate that variable's posterior mean
    /plots/params/<name>/{mean,plus_2sd,minus_2sd}   each parameter with its +-2 sigma band
    /plots/nis                       the normalised innovation squared of each analysis

A default blueprint (3D world beside the time series) is written into the same file; its 3-D
eye frames the flight volume (``view.py``).

The cycles are buffered and sent as columns (``rr.send_columns``, one chunk per entity) at most
``SEND_EVERY_S`` of wall time apart, then flushed to the file: one log call per value and cycle
cost a run half its real-time factor, and a killed run's file still holds all but that last
second (readable without its footer: ``rerun rrd verify --check-footers false``).
"""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .config import RunConfig
from .estimation_settings import EstimationSettings
from .model import Vehicle
from .state import EULER, POS, STATE_NAMES, STATE_UNITS, euler_to_quat
from .update import weakest_singular
from .view import eye_framing, flight_volume, reference_path
from .world_settings import WorldSettings

APPLICATION_ID = "empc-mj"
TIMELINE = "sim_time"
# Chunks are cut every few seconds of wall time rather than rerun's default 200 ms: a slow
# cycle would otherwise get one chunk per entity, and chunk overhead would dominate the file.
BATCHING = rr.ChunkBatcherConfig(flush_tick=5.0)
SEND_EVERY_S = 1.0     # s of wall time between sends of the buffered columns

_GREY, _BLUE, _GREEN, _ORANGE, _RED = (150, 150, 160), (60, 120, 230), (40, 190, 90), \
    (240, 150, 40), (220, 60, 60)
_PURPLE, _CYAN, _YELLOW = (170, 90, 210), (60, 190, 200), (230, 200, 40)
WIND_ARROW_S = 0.2     # m of arrow per m/s of air velocity


def attitude_xyzw(euler) -> np.ndarray:
    """ZYX Euler angles (3,) [roll, pitch, yaw] -> unit quaternion in rerun's x y z w order."""
    w, x, y, z = euler_to_quat(np.asarray(euler, dtype=float))
    return np.array([x, y, z, w])


def rotor_positions(vehicle: Vehicle) -> np.ndarray:
    """Body-frame positions (nu, 3) of the sites the actuators act through; a cross sized from
    the model's extent when no actuator acts through a site."""
    import mujoco

    m = vehicle.model
    sites = [int(m.actuator_trnid[i, 0]) for i in range(m.nu)
             if m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_SITE]
    if not sites:
        arm = 0.25 * float(m.stat.extent)
        return arm * np.array([[1.0, 0, 0], [0, -1.0, 0], [-1.0, 0, 0], [0, 1.0, 0]])
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)                # qpos0: the body at rest, level
    b = vehicle.body_id
    rot = data.xmat[b].reshape(3, 3)
    return (data.site_xpos[sites] - data.xpos[b]) @ rot   # world offset -> body frame


def default_blueprint(eye=None) -> rrb.Blueprint:
    """3D world on the left; control, spread, gain health and error, and a grid of states.
    ``eye``: (position, look target) of the 3-D view (``view.eye_framing``), z up."""
    states = [rrb.TimeSeriesView(origin=f"/plots/state/{n}", name=f"{n} [{u}]")
              for n, u in zip(STATE_NAMES, STATE_UNITS)]
    control = rrb.Vertical(
        rrb.TimeSeriesView(origin="/plots/ctrl", name="command (grey: hover trim)"),
        rrb.TimeSeriesView(origin="/plots/ctrl_spread", name="ensemble spread"),
        rrb.TimeSeriesView(origin="/plots/gain_health", name="weakest singular value"),
        rrb.TimeSeriesView(origin="/plots/error", name="position error [m]"),
        rrb.TimeSeriesView(origin="/plots/wind", name="air velocity at the vehicle [m/s]"),
        rrb.TextLogView(origin="/events", name="events"),
        name="control")
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="/world", name="world", eye_controls=None
                                         if eye is None else rrb.EyeControls3D(
                                             position=eye[0], look_target=eye[1],
                                             eye_up=(0.0, 0.0, 1.0))),
                       rrb.Tabs(control, rrb.Grid(*states, grid_columns=3, name="state")),
                       column_shares=[3, 2]),
        collapse_panels=True)


def _path(*parts: str) -> str:
    """The entity path ``rr.log`` gives a list of parts (each escaped, e.g. an actuator name)."""
    return "/" + "/".join(rr.escape_entity_path_part(p) for p in parts)


class _Rows:
    """One entity's buffered rows: their times and, per component, each row's value."""

    def __init__(self, archetype, instances: bool):
        self.archetype, self.instances = archetype, instances
        self.times: list[float] = []
        self.values: dict[str, list] = defaultdict(list)

    def add(self, t: float, values: dict) -> None:
        self.times.append(t)
        for name, value in values.items():
            self.values[name].append(value)

    def columns(self):
        if not self.instances:              # one instance per row (a strip counts as one)
            return self.archetype.columns(**self.values)
        lengths = [len(v) for v in next(iter(self.values.values()))]
        flat = {name: np.concatenate(v) for name, v in self.values.items()}
        return self.archetype.columns(**flat).partition(lengths)


class Recorder:
    """Writes ``path`` while a run is flown: pass ``on_cycle`` to ``simulate()``, then ``close()``
    (or use it as a context manager)."""

    def __init__(self, path, vehicle: Vehicle, config: RunConfig, *,
                 recording_id: str | None = None, send_every_s: float = SEND_EVERY_S,
                 clock=time.monotonic):
        self.path, self.vehicle, self.config = str(path), vehicle, config
        self.stream = rr.RecordingStream(application_id=APPLICATION_ID,
                                         recording_id=recording_id, batcher_config=BATCHING)
        self.stream.set_log_time_enabled(False)
        self.stream.set_log_tick_enabled(False)
        self.stream.save(self.path, default_blueprint=default_blueprint(
            eye_framing(*flight_volume(config))))
        self.stream.send_recording_name(f"{config.scenario} ({vehicle.name}, seed {config.seed})")
        self.skipped = 0          # values not logged because they were not finite
        self._track: list[np.ndarray] = []
        self._closed = False
        self._pending: dict[str, _Rows] = {}   # entity -> its rows not yet sent
        self._grams: list[tuple] = []        # (t, spread_gram, directions): solved when sent
        self.send_every_s, self._clock = send_every_s, clock
        self._last_send = clock()
        self._ctrl_paths = [(_path("plots", "ctrl", n), _path("plots", "ctrl", n, "trim"),
                             _path("plots", "ctrl_spread", n)) for n in vehicle.actuator_names]
        self.world = not WorldSettings.from_config(config).is_identical_twin
        estimation = EstimationSettings.from_config(config)
        self.estimating, self.param_names = estimation.on, estimation.params.names
        self._log_static()

    # --- helpers --------------------------------------------------------------------------------
    def _log(self, path, *archetypes, static: bool = False) -> None:
        self.stream.log(path, *archetypes, static=static)

    def _row(self, path: str, t: float, archetype, instances: bool = False, **values) -> None:
        """Buffer one row of ``path`` at time ``t``: component name -> that row's value (with
        ``instances``, each value is an array of that row's instances, e.g. points)."""
        rows = self._pending.get(path)
        if rows is None:
            rows = self._pending[path] = _Rows(archetype, instances)
        rows.add(t, values)

    def _scalar(self, path: str, t: float, value) -> None:
        value = float(value)
        if np.isfinite(value):
            self._row(path, t, rr.Scalars, scalars=value)
        else:
            self.skipped += 1

    def _log_static(self) -> None:
        v, cfg = self.vehicle, self.config
        rotors = rotor_positions(v)
        self._log("/world/quad", rr.LineStrips3D([[np.zeros(3), r] for r in rotors],
                                                 radii=0.01, colors=_GREY), static=True)
        self._log("/world/quad/rotors", rr.Points3D(rotors, radii=0.04, colors=_RED,
                                                    labels=list(v.actuator_names)), static=True)
        waypoints = np.asarray(cfg.waypoints, dtype=float).reshape(-1, 12)[:, POS]
        if len(waypoints) > 1:
            self._log("/world/goal/waypoints", rr.Points3D(waypoints, radii=0.03, colors=_GREY),
                      static=True)
            loop = np.vstack([waypoints, waypoints[:1]]) if len(waypoints) > 2 else waypoints
            self._log("/world/goal/legs", rr.LineStrips3D([loop], radii=0.005, colors=_GREY),
                      static=True)
        path = reference_path(cfg)
        if path is not None:
            self._log("/world/reference", rr.LineStrips3D([path], radii=0.005, colors=_RED),
                      static=True)
        self._log("/world/track", rr.LineStrips3D.from_fields(radii=0.008, colors=_BLUE), static=True)
        for name in v.actuator_names:
            self._log(["plots", "ctrl", name], rr.SeriesLines(names=name), static=True)
            self._log(["plots", "ctrl", name, "trim"],
                      rr.SeriesLines(names=f"{name} trim", colors=_GREY, widths=1.0),
                      static=True)
            self._log(["plots", "ctrl_spread", name], rr.SeriesLines(names=name), static=True)
        self._log("/plots/ctrl_spread/prior_sigma",
                  rr.SeriesLines(names="prior sigma", colors=_GREY), static=True)
        self._log("/plots/gain_health/dropped_members",
                  rr.SeriesLines(names="dropped members", colors=_RED), static=True)
        self._log("/plots/gain_health/weakest_singular",
                  rr.SeriesLines(names="weakest singular value"), static=True)
        for name in STATE_NAMES:
            self._log(f"/plots/state/{name}/value", rr.SeriesLines(names=name, colors=_BLUE),
                      static=True)
            self._log(f"/plots/state/{name}/goal",
                      rr.SeriesLines(names=f"{name} goal", colors=_GREEN, widths=1.0),
                      static=True)
        self._log("/plots/error", rr.SeriesLines(names="|p - p_goal|", colors=_RED), static=True)
        # The styles of the per-cycle points, once: the columns carry positions only.
        self._log("/world/goal", rr.Points3D.from_fields(radii=0.04, colors=_GREEN), static=True)
        self._log("/world/ensemble/forecast", rr.Points3D.from_fields(radii=0.01, colors=_ORANGE),
                  static=True)
        self._log("/world/ensemble/tracks", rr.LineStrips3D.from_fields(
            radii=0.002, colors=(*_ORANGE, 90)), static=True)
        if self.world:
            for name in STATE_NAMES:
                self._log(f"/plots/state/{name}/measured",
                          rr.SeriesPoints(names=f"{name} measured", colors=_PURPLE,
                                          marker_sizes=1.5), static=True)
            for axis in "xyz":
                self._log(f"/plots/wind/{axis}", rr.SeriesLines(names=f"wind {axis}"),
                          static=True)
            self._log("/world/measured", rr.Points3D.from_fields(radii=0.02, colors=_PURPLE),
                      static=True)
            self._log("/world/wind", rr.Arrows3D.from_fields(colors=_CYAN), static=True)

        if self.estimating:
            self._log("/world/estimate", rr.Points3D.from_fields(radii=0.02, colors=_YELLOW),
                      static=True)
            for name in STATE_NAMES:
                self._log(f"/plots/state/{name}/estimate",
                          rr.SeriesLines(names=f"{name} estimate", colors=_YELLOW, widths=1.0),
                          static=True)
            for name in self.param_names:
                self._log(f"/plots/params/{name}/mean", rr.SeriesLines(names=name), static=True)
                for band in ("plus_2sd", "minus_2sd"):
                    self._log(f"/plots/params/{name}/{band}",
                              rr.SeriesLines(names=f"{name} {band.replace('_', ' ')}",
                                             colors=_GREY, widths=1.0), static=True)
            self._log("/plots/nis", rr.SeriesLines(names="NIS"), static=True)

    def _log_estimate(self, t, est) -> None:
        x = np.asarray(est.state, dtype=float)
        if np.all(np.isfinite(x[POS])):
            self._row("/world/estimate", t, rr.Points3D, positions=x[POS].copy())
        for i, name in enumerate(STATE_NAMES):
            self._scalar(f"/plots/state/{name}/estimate", t, x[i])
        mean, std = np.asarray(est.params, float), np.asarray(est.params_std, float)
        for i, name in enumerate(self.param_names):
            self._scalar(f"/plots/params/{name}/mean", t, mean[i])
            self._scalar(f"/plots/params/{name}/plus_2sd", t, mean[i] + 2 * std[i])
            self._scalar(f"/plots/params/{name}/minus_2sd", t, mean[i] - 2 * std[i])
        self._scalar("/plots/nis", t, np.asarray(est.nis, float))

    # --- per cycle ------------------------------------------------------------------------------
    def on_cycle(self, k, t, state, ctrl, goal, info, schedule, sensed=None) -> None:
        """Log cycle ``k`` at time ``t`` (s); the arguments are those ``simulate()`` passes."""
        if self._closed:
            raise RuntimeError(f"{self.path}: recorder is closed")
        state = np.asarray(state, dtype=float)
        ctrl = np.asarray(ctrl, dtype=float)
        goal = np.asarray(goal, dtype=float)
        t = float(t)

        pos = state[POS].copy()
        if np.all(np.isfinite(state[:6])):
            self._row("/world/quad", t, rr.Transform3D, translation=pos, quaternion=attitude_xyzw(state[EULER]))
            self._track.append(pos)
        else:
            self.skipped += 1
        self._row("/world/track", t, rr.LineStrips3D, strips=np.asarray(self._track).reshape(-1, 3))
        if np.all(np.isfinite(goal[POS])):
            self._row("/world/goal", t, rr.Points3D, positions=goal[POS].copy())
        else:
            self.skipped += 1
        if k % self.config.record_every == 0:
            self._log_forecast(t, pos, np.asarray(info.forecast_pos, dtype=float))

        post_std = np.asarray(info.posterior_std, dtype=float)
        for i, (command, trim, spread) in enumerate(self._ctrl_paths):
            self._scalar(command, t, ctrl[i])
            self._scalar(trim, t, self.vehicle.trim[i])
            self._scalar(spread, t, post_std[i])
        self._scalar("/plots/ctrl_spread/prior_sigma", t, np.asarray(info.prior_sigma))
        self._scalar("/plots/gain_health/dropped_members", t,
                     float(getattr(info, "dropped_members", 0)))
        if info.spread_gram is not None and info.directions is not None:
            self._grams.append((t, info.spread_gram, info.directions))
        for i, name in enumerate(STATE_NAMES):
            self._scalar(f"/plots/state/{name}/value", t, state[i])
            self._scalar(f"/plots/state/{name}/goal", t, goal[i])
        self._scalar("/plots/error", t, np.linalg.norm(state[POS] - goal[POS]))
        if self.world and sensed is not None:
            self._log_world(t, state, sensed)
        if self.estimating and info.estimate is not None:
            self._log_estimate(t, info.estimate)
        if self._clock() - self._last_send >= self.send_every_s:
            self.flush()

    def _log_forecast(self, t, pos, forecast) -> None:
        """The members' positions at the horizon (E, 3) or, where the cycle kept them, at the
        end of every period (E, N, 3): then also each member's predicted track from ``pos``."""
        tracks = forecast if forecast.ndim == 3 else None
        members = forecast[:, -1] if tracks is not None else forecast.reshape(-1, 3)
        finite = np.all(np.isfinite(members), axis=1)
        self.skipped += int((~finite).sum())
        self._row("/world/ensemble/forecast", t, rr.Points3D, instances=True,
                  positions=members[finite])
        if tracks is not None:
            whole = np.all(np.isfinite(tracks), axis=(1, 2)) & np.all(np.isfinite(pos))
            strips = np.concatenate([np.broadcast_to(pos, (len(tracks), 1, 3)), tracks], 1)
            self._row("/world/ensemble/tracks", t, rr.LineStrips3D, instances=True,
                      strips=strips[whole])                           # (E', N + 1, 3)

    def _log_world(self, t, state, sensed) -> None:
        measured = np.asarray(sensed.measured, dtype=float)
        air = np.asarray(sensed.air_velocity, dtype=float)
        if np.all(np.isfinite(measured[POS])):
            self._row("/world/measured", t, rr.Points3D, positions=measured[POS].copy())
        if np.all(np.isfinite(air)) and np.all(np.isfinite(state[POS])):
            self._row("/world/wind", t, rr.Arrows3D, origins=state[POS].copy(),
                      vectors=WIND_ARROW_S * air)
        for i, name in enumerate(STATE_NAMES):
            self._scalar(f"/plots/state/{name}/measured", t, measured[i])
        for i, axis in enumerate("xyz"):
            self._scalar(f"/plots/wind/{axis}", t, air[i])
        for t_event, text in sensed.events:       # rare: logged at once
            self.stream.set_time(TIMELINE, duration=float(t_event))
            self._log("/events", rr.TextLog(text, level=rr.TextLogLevel.WARN))

    def _solve_gain_health(self) -> None:
        """The buffered Gram matrices' weakest singular values, one batched solve per k."""
        by_k: dict[int, list] = defaultdict(list)
        for t, gram, k in self._grams:
            by_k[int(k)].append((t, gram))
        for k, rows in by_k.items():
            values = weakest_singular(np.stack([g for _, g in rows]), k)
            for (t, _), value in zip(rows, np.atleast_1d(values)):
                self._scalar("/plots/gain_health/weakest_singular", t, value)
        self._grams = []

    def flush(self) -> None:
        """Send the buffered rows as columns and wait until they are in the file."""
        self._solve_gain_health()
        for path, rows in self._pending.items():
            self.stream.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=rows.times)],
                                     columns=rows.columns())
        self._pending = {}
        self.stream.flush()
        self._last_send = self._clock()

    # --- lifetime -------------------------------------------------------------------------------
    def close(self) -> None:
        """Flush everything to ``path`` and close the file; calling it again does nothing."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        self.stream.disconnect()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
