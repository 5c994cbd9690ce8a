"""References (empc_mj.references): the shapes' derivatives against central differences of their
positions, the flat attitude against the thrust direction it must produce, the flat rates
against central differences of the flat angles, and bad input as one line.

Tolerances, float64: a central difference with step h has truncation error h^2/6 |f'''| and
round-off ~eps |f| / h. At h = 1e-4 s, shapes of 1 m and omega <= 2 pi / 4 s (|f'''| <~ 4^3 w^3
~ 250 for the figure-eight's jerk, with its 2 w term) that is <~ 4e-7 + 2e-12: 1e-6 bounds it.
"""

from __future__ import annotations

import numpy as np
import pytest

from empc_mj.config import RunConfig
from empc_mj.errors import UserError
from empc_mj.references import Reference
from empc_mj.scenarios import default_config

H = 1e-4
SHAPES = [
    {"shape": "figure8", "size": 1.0, "period": 12.0},
    {"shape": "figure8", "size": 1.0, "period": 4.0, "yaw": "tangent"},
    {"shape": "circle", "size": 1.0, "period": 4.0, "yaw": "tangent"},
    {"shape": "helix", "size": 0.5, "period": 6.0, "pitch": 0.4, "center": [1, -1, 2]},
    {"shape": "spline", "period": 8.0, "points": [[0, 0, 1], [1, 0, 1.5], [1, 1, 1], [0, 1, 0.8]]},
]


def _times(ref):
    t = np.linspace(0.3, 2 * ref.period - 0.3, 97)
    if ref.shape == "spline":      # its jerk steps at the points: keep h away from them
        seg = ref.period / len(ref.points)
        t = t[np.abs((t + seg / 2) % seg - seg / 2) > 10 * H]
    return t


def _central(f, t):
    return (f(t + H) - f(t - H)) / (2 * H)


@pytest.mark.parametrize("spec", SHAPES, ids=lambda s: f"{s['shape']}-{s['period']}")
def test_derivatives_are_those_of_the_position(spec):
    ref = Reference.from_dict(spec)
    t = _times(ref)
    p, v, a, j = ref.derivatives(t)
    for k, (name, have) in enumerate([("v", v), ("a", a), ("j", j)]):
        want = _central(lambda s: ref.derivatives(s)[k], t)
        np.testing.assert_allclose(have, want, rtol=0, atol=1e-6, err_msg=name)


@pytest.mark.parametrize("spec", SHAPES, ids=lambda s: f"{s['shape']}-{s['period']}")
def test_flat_attitude_points_the_thrust_along_the_acceleration(spec):
    """R(phi, theta, psi) e3 must be the direction of a + g e3 (thrust along body z), and the
    goal's rates the angles' time derivatives."""
    ref = Reference.from_dict(spec)
    t = _times(ref)
    g = ref.goals(t)                                                    # (T, 12)
    phi, theta, psi = g[:, 3], g[:, 4], g[:, 5]
    body_z = np.stack([np.cos(psi) * np.sin(theta) * np.cos(phi) + np.sin(psi) * np.sin(phi),
                       np.sin(psi) * np.sin(theta) * np.cos(phi) - np.cos(psi) * np.sin(phi),
                       np.cos(theta) * np.cos(phi)], -1)   # third column of Rz Ry Rx
    f = ref.derivatives(t)[2] + [0, 0, ref.gravity]
    np.testing.assert_allclose(body_z, f / np.linalg.norm(f, axis=1, keepdims=True),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(g[:, 6:9], ref.derivatives(t)[1], rtol=0, atol=0)
    unwrap = lambda s: np.unwrap(ref.goals(s)[:, 3:6], axis=0)          # noqa: E731
    rates = (unwrap(t + H) - unwrap(t - H)) / (2 * H)
    np.testing.assert_allclose(g[:, 9:12], rates, rtol=0, atol=1e-6)
    if ref.yaw == "tangent":
        v = ref.derivatives(t)[1]
        np.testing.assert_allclose(np.cos(psi) * v[:, 1] - np.sin(psi) * v[:, 0], 0, atol=1e-12)


def test_shapes_have_their_size_and_period():
    f8 = Reference.from_dict({"shape": "figure8", "size": 1.5, "period": 10.0})
    t = np.linspace(0, 10, 2001)
    p = f8.derivatives(t)[0]
    np.testing.assert_allclose([p[:, 0].max(), p[:, 1].max()], [1.5, 0.75], rtol=1e-5)
    np.testing.assert_allclose(f8.goals([0.0]), f8.goals([10.0]), atol=1e-12)   # periodic
    c = Reference.from_dict({"shape": "circle", "size": 2.0, "period": 5.0})
    np.testing.assert_allclose(np.linalg.norm(c.derivatives(t)[0][:, :2], axis=1), 2.0)
    np.testing.assert_allclose(c.derivatives(t)[0][:, 2], 1.0)                  # center z
    helix = Reference.from_dict({"shape": "helix", "period": 4.0, "pitch": 0.5})
    assert helix.goals([8.0])[0, 2] == pytest.approx(1.0 + 2 * 0.5)
    pts = np.array(SHAPES[-1]["points"], float)
    sp = Reference.from_dict(SHAPES[-1])
    np.testing.assert_allclose(sp.derivatives(np.arange(4) * 2.0)[0], pts, atol=1e-12)
    for k in range(3):       # C2 at the points: position, velocity and acceleration continuous
        below, above = (sp.derivatives(np.arange(4) * 2.0 + d)[k] for d in (-1e-9, 1e-9))
        np.testing.assert_allclose(below, above, atol=1e-6)
    start = sp.start_state()
    assert np.array_equal(start[:3], pts[0]) and not np.any(start[6:])


BAD = [
    ({"shape": "square"}, "shape must be one of"),
    ({"shape": "circle", "period": 0}, "period must be a positive number"),
    ({"shape": "circle", "size": -1}, "size must be a positive number"),
    ({"shape": "circle", "center": [0, 1]}, "center must be 3 numbers"),
    ({"shape": "circle", "yaw": "forward"}, "yaw must be one of"),
    ({"shape": "circle", "speed": 2}, "unknown keys"),
    ({"shape": "spline", "points": [[0, 0, 1], [1, 0, 1]]}, "3 or more"),
    ({"shape": "spline", "points": [[0, 0, 1], [1, 0, 1], [0, 1, 1]], "size": 2}, "no center"),
    ({"shape": "circle", "pitch": 1}, "pitch is for a helix"),
    ({"shape": "spline", "points": [[0, 0, 1], [1, 0, 1], [2, 0, 1], [1, 0, 1]],
      "yaw": "tangent"}, "never vanishes"),     # back and forth along x: it stops to turn
    ("figure8", "must be a JSON object"),
]


@pytest.mark.parametrize("trajectory, why", BAD, ids=[w for _, w in BAD])
def test_bad_trajectories_are_one_line(trajectory, why):
    with pytest.raises(UserError, match=why) as exc:
        default_config("figure8").replace(trajectory=trajectory)
    assert "\n" not in str(exc.value)


def test_bad_tracking_settings_are_one_line():
    f8 = default_config("figure8")
    cases = [
        (lambda: default_config("climb").replace(trajectory={"shape": "circle"}),
         "scenario with a fixed goal"),
        (lambda: f8.replace(initial_state=(1.0,) + (0.0,) * 11), "leave initial_state"),
        (lambda: f8.replace(objective="path"), "objective must be one of"),
        (lambda: f8.replace(objective_indicators=(1, 0)), "objective_indicators must be 8"),
        (lambda: f8.replace(objective_indicators=(0, 0, 0, 0)), "not all 0"),
        (lambda: f8.replace(forecast_max_dt=1.0), "needs a state every period"),
        (lambda: f8.replace(control_knots=3), "control_knots must be"),
        (lambda: f8.replace(control_knots=0), "control_knots must be"),
    ]
    for make, why in cases:
        with pytest.raises(UserError, match=why) as exc:
            make()
        assert "\n" not in str(exc.value)
    assert RunConfig.from_dict(f8.to_dict()) == f8            # round-trips through JSON


def test_cli_rejects_bad_trajectory_with_status_2(capsys):
    from empc_mj.cli import main
    assert main(["run", "figure8", "--set", 'trajectory={"shape": "square"}', "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "shape must be one of" in err
    assert main(["run", "climb", "--set", 'trajectory={"shape": "circle"}', "-q"]) == 2
    assert "fixed goal" in capsys.readouterr().err
