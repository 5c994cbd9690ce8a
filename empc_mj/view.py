"""What the recording's 3-D view frames: the flight volume of a run (its waypoints, its start and
its reference path), and an eye that sees all of it.

Rerun's default eye for a 3-D view frames the scene's bounding box as it stands when the viewer
opens: at the first cycle, that is the vehicle alone, and the flight plan a far-off sliver. The
blueprint sets the eye from the plan instead (``record.default_blueprint``).
"""

from __future__ import annotations

import math

import numpy as np

from .state import POS

SAMPLE_S = 0.02              # s between the points of a drawn reference path
MIN_HALF_EXTENT_M = 0.5      # the smallest volume framed, half a side (a hover at one point)
VIEW_DIRECTION = np.array([-1.0, -1.6, 0.9])   # from the target toward the eye: behind-left,
#                                                above, so that x runs right and y away
FOV_Y_RAD = math.radians(55.0)   # rerun's default vertical field of view (approximately)
MARGIN = 1.3                 # room around the volume


def reference_path(config, duration: float | None = None) -> np.ndarray | None:
    """The reference's positions over the run, every ``SAMPLE_S``: (T, 3), or None."""
    if config.trajectory is None:
        return None
    from .references import Reference
    end = config.duration if duration is None else duration
    t = np.linspace(0.0, end, max(2, int(math.ceil(end / SAMPLE_S)) + 1))
    return Reference.from_dict(config.trajectory).goals(t)[:, POS]


def flight_volume(config) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (3,) of everything the run is planned to visit, at least ``MIN_HALF_EXTENT_M``
    about its middle along each axis."""
    points = [np.asarray(config.initial_state, float)[None, POS]]
    if config.waypoints:
        points.append(np.asarray(config.waypoints, float)[:, POS])
    path = reference_path(config)
    if path is not None:
        points = [path]                  # the run starts on the reference
    pts = np.vstack(points)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, MIN_HALF_EXTENT_M)
    return mid - half, mid + half


def eye_framing(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """(eye position, look target) (3,) that frame the box lo..hi: the target its centre, the
    eye along ``VIEW_DIRECTION`` at the distance where the box's bounding sphere fills the
    vertical field of view (with ``MARGIN``)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    target = (lo + hi) / 2
    radius = np.linalg.norm(hi - lo) / 2
    distance = MARGIN * radius / math.sin(FOV_Y_RAD / 2)
    return target + distance * VIEW_DIRECTION / np.linalg.norm(VIEW_DIRECTION), target
