"""State conversions (empc_mj.state) against independent references.

References: rotation matrices built here as R = Rz(yaw) Ry(pitch) Rx(roll); MuJoCo's own
``mju_quat2Mat`` for what a quaternion means; body rates from a central finite difference of R
along a path, omega^ = R^T dR/dt. Every conversion is checked on NumPy and on JAX arrays.
"""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from empc_mj import state as S

# float64 conversions are a handful of trig calls; |pitch| < 1.3 keeps 1/cos(pitch) < 3.8, so
# round-off stays near 1e-15 and 1e-12 leaves three orders of margin.
TOL64 = 1e-12
# float32 (JAX default): eps = 1.2e-7, amplified by tan/sec(pitch) < 3.8 and by |rates| ~ 3.
TOL32 = 2e-5


def rot(eul):
    r, p, y = eul
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def quat_mat(q):
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def random_states(rng, n):
    x = rng.uniform(-3, 3, (n, 12))
    x[:, 3] = rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, n)     # roll, away from the +-pi seam
    x[:, 4] = rng.uniform(-1.3, 1.3, n)                        # pitch
    x[:, 5] = rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, n)     # yaw
    return x


def test_euler_to_quat_is_the_zyx_rotation_and_unit(rng):
    """The quaternion is unit norm and means (per MuJoCo) the rotation Rz Ry Rx built here."""
    eul = rng.uniform(-10, 10, (200, 3))          # any angles, not only the principal range
    q = S.euler_to_quat(eul)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=TOL64)
    for e, qq in zip(eul, q):
        np.testing.assert_allclose(quat_mat(qq), rot(e), atol=TOL64)


def test_round_trip_state_free_joint(rng):
    """state -> (qpos, qvel) -> state is the identity for |pitch| < 1.3 (batched call)."""
    x = random_states(rng, 500)
    qpos, qvel = S.state_to_free_joint(x)
    assert qpos.shape == (500, 7) and qvel.shape == (500, 6)
    np.testing.assert_allclose(S.free_joint_to_state(qpos, qvel), x, atol=TOL64)


def test_round_trip_free_joint_state(rng):
    """(qpos, qvel) -> state -> (qpos, qvel) is the identity up to the quaternion's sign;
    q and -q give the same state."""
    q = rng.normal(size=(2000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = q[np.abs(S.quat_to_euler(q)[:, 1]) < 1.3][:300]
    qpos = np.concatenate([rng.normal(size=(len(q), 3)), q], axis=1)
    qvel = rng.normal(size=(len(q), 6))
    x = S.free_joint_to_state(qpos, qvel)
    qpos2, qvel2 = S.state_to_free_joint(x)
    sign = np.sign(np.sum(qpos2[:, 3:] * q, axis=1, keepdims=True))
    np.testing.assert_allclose(qpos2[:, 3:] * sign, q, atol=TOL64)
    np.testing.assert_allclose(qpos2[:, :3], qpos[:, :3], atol=TOL64)
    np.testing.assert_allclose(qvel2, qvel, atol=TOL64)
    flipped = qpos.copy()
    flipped[:, 3:] *= -1
    x_flip = S.free_joint_to_state(flipped, qvel)
    np.testing.assert_allclose(S.wrap_error(x_flip - x), 0.0, atol=TOL64)


def test_euler_rates_to_body_rates_against_finite_difference(rng):
    """omega = vee(R^T dR/dt), dR/dt by a central difference along eta(t) = eta0 + eta_dot t."""
    h = 1e-5   # central difference: truncation ~h^2 |R'''| ~ 1e-9, round-off ~eps/h ~ 1e-11
    for _ in range(100):
        eta = np.array([rng.uniform(-3, 3), rng.uniform(-1.3, 1.3), rng.uniform(-3, 3)])
        eta_dot = rng.uniform(-2, 2, 3)
        dR = (rot(eta + h * eta_dot) - rot(eta - h * eta_dot)) / (2 * h)
        W = rot(eta).T @ dR
        omega_ref = np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]]) / 2
        np.testing.assert_allclose(S.euler_rates_to_body_rates(eta, eta_dot), omega_ref,
                                   atol=1e-8)   # FD error above, times |eta_dot|^2 <~ 12
        np.testing.assert_allclose(S.body_rates_to_euler_rates(eta, omega_ref), eta_dot,
                                   atol=5e-8)   # same, through W^-1 (||W^-1|| < 4 here)


def test_rate_maps_are_inverse(rng):
    eul = random_states(rng, 300)[:, 3:6]
    w = rng.normal(size=(300, 3))
    np.testing.assert_allclose(
        S.euler_rates_to_body_rates(eul, S.body_rates_to_euler_rates(eul, w)), w, atol=TOL64)


def test_jax_matches_numpy(rng):
    """The same functions on jax arrays (float32) return jax arrays equal to the NumPy result."""
    x = random_states(rng, 64)
    x[:, 4] = np.clip(x[:, 4], -1.2, 1.2)
    qpos, qvel = S.state_to_free_joint(x)
    qpos_j, qvel_j = S.state_to_free_joint(jnp.asarray(x))
    assert isinstance(qpos_j, jnp.ndarray) and not isinstance(qpos_j, np.ndarray)
    np.testing.assert_allclose(np.asarray(qpos_j), qpos, atol=TOL32)
    np.testing.assert_allclose(np.asarray(qvel_j), qvel, atol=TOL32)
    x_j = S.free_joint_to_state(jnp.asarray(qpos), jnp.asarray(qvel))
    np.testing.assert_allclose(np.asarray(x_j), x, atol=TOL32)
    np.testing.assert_allclose(np.asarray(S.wrap_angle(jnp.asarray(x[:, 5] * 7))),
                               S.wrap_angle(x[:, 5] * 7), atol=TOL32)


@pytest.mark.parametrize("a, expected", [(np.pi, np.pi), (-np.pi, np.pi), (3 * np.pi, np.pi),
                                         (-3 * np.pi, np.pi), (0.0, 0.0),
                                         (2 * np.pi + 0.5, 0.5), (-np.pi + 1e-9, -np.pi + 1e-9)])
def test_wrap_angle_edges(a, expected):
    """(-pi, pi]: the +pi end is kept, -pi maps onto it; exact in float64 for these inputs."""
    assert S.wrap_angle(np.float64(a)) == pytest.approx(expected, abs=1e-15)
    assert S.wrap_angle(np.array([a]))[0] == pytest.approx(expected, abs=1e-15)
    # float32: the input itself carries a rounding error up to |a| * 6e-8 (so -pi + 1e-9 is
    # -pi in float32 and lands on +pi): compare modulo 2 pi, and check the range.
    w32 = float(S.wrap_angle(jnp.float32(a)))
    assert abs(S.wrap_angle(w32 - expected)) < 1e-6
    assert -np.float32(np.pi) < w32 <= np.float32(np.pi)


def test_wrap_angle_range_and_congruence(rng):
    a = rng.uniform(-30, 30, 10000)
    w = S.wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    k = (a - w) / (2 * np.pi)
    np.testing.assert_allclose(k, np.round(k), atol=1e-13)   # a - w is a multiple of 2 pi


def test_wrap_error_touches_only_angles():
    d = np.full((5, 12), 7.0)
    expect = d.copy()
    expect[:, 3:6] = 7.0 - 2 * np.pi
    np.testing.assert_allclose(S.wrap_error(d), expect, atol=1e-15)
    np.testing.assert_allclose(np.asarray(S.wrap_error(jnp.asarray(d))), expect, atol=1e-6)
    assert S.ANGLE_MASK.tolist() == [False] * 3 + [True] * 3 + [False] * 6
