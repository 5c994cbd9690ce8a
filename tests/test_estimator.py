"""The estimator (empc_mj.estimator, empc_mj.ensemble_model) against independent references.

The analysis on linear-Gaussian problems against a dense Kalman filter written here in NumPy
float64 (the ensemble built with exactly the prior mean and covariance, so that the two must
agree to round-off); the NIS against its chi^2 law; the per-member MJX forecast against
closed-form rigid-body physics and against C MuJoCo on models compiled with the same edits; and
short identical-twin runs against C MuJoCo with a heavier plant or an external wrench. The
linear tests run under x64, the MJX ones in the forecast's float32.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from empc_mj.errors import UserError
from empc_mj.estimation_settings import ANALYSES
from empc_mj.estimator import (NOMINAL, EnsembleState, EstimatorParams, analyse, ensemble_mean,
                               forecast, init, make_member_step, mean_and_anomalies, nis_band,
                               parameter_stats, physical, random_walk)
from empc_mj.state import free_joint_to_state, state_to_free_joint

E = 32
PERIOD = 0.25


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def exact_ensemble(rng, mean, cov, E):
    """Members whose sample mean and (ddof 1) covariance are exactly ``mean`` and ``cov``:
    mean + sqrt(E - 1) Q cov^(1/2), Q (E, n) orthonormal columns orthogonal to the ones vector
    (zero-mean anomalies, Q^T Q = I), cov^(1/2) the symmetric square root."""
    n = mean.size
    Q, _ = np.linalg.qr(np.column_stack([np.ones(E), rng.normal(size=(E, n))]))
    lam, U = np.linalg.eigh(cov)
    root = U @ np.diag(np.sqrt(lam)) @ U.T
    return mean + np.sqrt(E - 1.0) * Q[:, 1:] @ root


def linear_problem(rng, P=6, spread=0.05):
    n = 12 + P
    mean = 0.1 * rng.normal(size=n)                     # small angles: no wrapping involved
    L = spread * (np.eye(n) + 0.3 * np.tril(rng.normal(size=(n, n)), -1))
    return mean, L @ L.T


def kalman(mean, cov, y, r, m):
    """The dense Kalman filter update for y = H z + v, H the first m rows of I, R = diag r^2."""
    H = np.eye(mean.size)[:m]
    S = H @ cov @ H.T + np.diag(r ** 2)
    K = cov @ H.T @ np.linalg.inv(S)
    innov = y - H @ mean
    return mean + K @ innov, (np.eye(mean.size) - K @ H) @ cov, innov @ np.linalg.solve(S, innov)


def as_state(Z):
    Z = jnp.asarray(Z)
    return EnsembleState(Z[:, :12], Z[:, 12:])


_analyse = jax.jit(analyse, static_argnames=("observe", "method"))


@pytest.mark.parametrize("method", ANALYSES)
@pytest.mark.parametrize("observe, m", [("state", 12), ("pose", 6)])
def test_analysis_equals_the_kalman_filter(x64, method, observe, m):
    """ETKF mean, covariance and NIS == the dense Kalman filter's, and the posterior anomalies
    have zero mean. Float64 through an SVD / eigensolve / Cholesky factor of condition <~ 1e3:
    round-off ~1e-13, so 1e-9 relative is ample and still far below any algebraic slip
    (O(1))."""
    rng = np.random.default_rng(10 + m + ANALYSES.index(method))
    mean, cov = linear_problem(rng)
    r = np.geomspace(0.01, 0.1, m)[rng.permutation(m)]
    y = mean[:m] + rng.normal(size=m) * np.sqrt(np.diag(cov)[:m] + r ** 2)
    Z = exact_ensemble(rng, mean, cov, E)
    prior_mean, prior_A = (np.asarray(a) for a in mean_and_anomalies(as_state(Z)))
    np.testing.assert_allclose(prior_mean, mean, atol=1e-13)
    np.testing.assert_allclose(prior_A.T @ prior_A, cov, atol=1e-13)

    post, nis = _analyse(as_state(Z), jnp.asarray(y), jnp.asarray(r), observe=observe,
                         method=method)
    ref_mean, ref_cov, ref_nis = kalman(mean, cov, y, r, m)
    z_post = np.concatenate([np.asarray(post.members), np.asarray(post.theta)], axis=1)
    got_mean, A = (np.asarray(a) for a in mean_and_anomalies(post))
    assert np.linalg.norm(got_mean - ref_mean) <= 1e-9 * np.linalg.norm(ref_mean - mean)
    assert np.linalg.norm(A.T @ A - ref_cov) <= 1e-9 * np.linalg.norm(ref_cov)
    assert float(nis) == pytest.approx(ref_nis, rel=1e-9)
    # the anomalies about the posterior mean sum to zero: z_bar+ is the members' own mean
    np.testing.assert_allclose(z_post.mean(axis=0), ref_mean, atol=1e-12)
    assert np.linalg.norm(ref_cov) < 0.9 * np.linalg.norm(cov)       # the update did act


@pytest.mark.parametrize("method", ANALYSES)
def test_analysis_in_float32_is_the_kalman_filter_to_round_off(method):
    """In the filter's float32, at its magnitudes (a prior spread of 0.05 seen through 1e-3 of
    noise, so I + S^T S reaches ~2.5e3 and the update shrinks the observed spread fifty-fold),
    every analysis gives the float64 Kalman filter's mean step, covariance and NIS to 2e-5
    relative: some 300 float32 epsilons, where the three methods measure 1e-7 to 3e-6 over
    these seeds and an algebraic slip is O(1)."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        mean, cov = linear_problem(rng)
        r = np.full(12, 1e-3)
        y = mean[:12] + rng.normal(size=12) * np.sqrt(np.diag(cov)[:12] + r ** 2)
        Z = exact_ensemble(rng, mean, cov, 100)
        post, nis = _analyse(as_state(Z.astype(np.float32)), jnp.asarray(y, jnp.float32),
                             jnp.asarray(r, jnp.float32), method=method)
        ref_mean, ref_cov, ref_nis = kalman(mean, cov, y, r, 12)
        got_mean, A = (np.asarray(a, float) for a in mean_and_anomalies(post))
        assert np.linalg.norm(got_mean - ref_mean) <= 2e-5 * np.linalg.norm(ref_mean - mean)
        assert np.linalg.norm(A.T @ A - ref_cov) <= 2e-5 * np.linalg.norm(ref_cov)
        assert float(nis) == pytest.approx(ref_nis, rel=2e-5)


def test_the_cholesky_analysis_calls_no_solver():
    """``method="cholesky"`` lowers to element-wise operations and products only: no library
    call (a custom call: LAPACK here, cuSOLVER on a GPU), where the SVD and the Gram
    eigensolve each make one; on a GPU a library call leaves the cycle's graph."""
    state = as_state(np.random.default_rng(0).normal(size=(64, 18)).astype(np.float32))
    args = (state, jnp.zeros(12), jnp.full(12, 0.1))
    text = {method: jax.jit(lambda s, y, r, method=method: analyse(s, y, r, method=method))
            .lower(*args).as_text() for method in ANALYSES}
    assert "custom_call" not in text["cholesky"]
    assert "custom_call" in text["svd"] and "custom_call" in text["gram"]


def test_inflation_is_the_kalman_filter_on_the_inflated_prior(x64):
    """``inflation`` lambda scales the prior anomalies: the update is the Kalman filter's with
    prior covariance lambda^2 P (float64, 1e-9 relative as above)."""
    rng = np.random.default_rng(2)
    mean, cov = linear_problem(rng)
    r = np.full(12, 0.05)
    y = mean[:12] + 0.1
    post, nis = _analyse(as_state(exact_ensemble(rng, mean, cov, E)), jnp.asarray(y),
                         jnp.asarray(r), inflation=1.3)
    ref_mean, ref_cov, ref_nis = kalman(mean, 1.69 * cov, y, r, 12)
    got_mean, A = (np.asarray(a) for a in mean_and_anomalies(post))
    assert np.linalg.norm(got_mean - ref_mean) <= 1e-9 * np.linalg.norm(ref_mean - mean)
    assert np.linalg.norm(A.T @ A - ref_cov) <= 1e-9 * np.linalg.norm(ref_cov)
    assert float(nis) == pytest.approx(ref_nis, rel=1e-9)


def test_random_rotation_keeps_mean_and_covariance(x64):
    """With a key the posterior members are rotated (Omega 1 = 1, Omega orthogonal): the same
    mean and covariance as without, to float64 round-off (1e-10), but other members."""
    rng = np.random.default_rng(3)
    mean, cov = linear_problem(rng)
    r = np.full(6, 0.05)
    y = mean[:6] + 0.05
    state = as_state(exact_ensemble(rng, mean, cov, E))
    plain, nis0 = _analyse(state, jnp.asarray(y), jnp.asarray(r), observe="pose")
    rotated, nis1 = _analyse(state, jnp.asarray(y), jnp.asarray(r), observe="pose",
                             key=jax.random.key(0))
    m0, A0 = (np.asarray(a) for a in mean_and_anomalies(plain))
    m1, A1 = (np.asarray(a) for a in mean_and_anomalies(rotated))
    np.testing.assert_allclose(m1, m0, atol=1e-10)
    np.testing.assert_allclose(A1.T @ A1, A0.T @ A0, atol=1e-10)
    assert float(nis1) == float(nis0)
    assert np.abs(A1 - A0).max() > 1e-3 * np.abs(A0).max()


def test_attitude_innovation_is_wrapped(x64):
    """Yaw members around pi - 0.005 straddling the seam, measured yaw pi + 0.005 reported as
    -pi + 0.005: the posterior equals the same problem shifted away from the seam (yaw - 1,
    members and measurement), shifted back and wrapped, to 1e-10 (float64). Without the
    wrapping the 2 pi innovation would throw the yaw mean by ~pi."""
    rng = np.random.default_rng(4)
    mean, cov = linear_problem(rng)
    mean[5] = np.pi - 0.005
    cov[5, :] *= 0.2
    cov[:, 5] *= 0.2                                           # yaw spread ~0.01 rad
    Z = exact_ensemble(rng, mean, cov, E)
    y = mean[:6] + 0.01
    r = jnp.full(6, 0.02)
    shifted = Z.copy()
    shifted[:, 5] -= 1.0
    y_shift = y.copy()
    y_shift[5] -= 1.0
    wrapped, y_wrapped = Z.copy(), y.copy()
    wrapped[:, 5] = np.pi - np.mod(np.pi - Z[:, 5], 2 * np.pi)
    y_wrapped[5] = np.pi - np.mod(np.pi - y[5], 2 * np.pi)
    assert (wrapped[:, 5] < 0).any() and (wrapped[:, 5] > 0).any() and y_wrapped[5] < 0
    ref, nis_ref = _analyse(as_state(shifted), jnp.asarray(y_shift), r, observe="pose")
    got, nis = _analyse(as_state(wrapped), jnp.asarray(y_wrapped), r, observe="pose")
    ref_yaw = np.asarray(ref.members[:, 5]) + 1.0
    diff = np.asarray(got.members[:, 5]) - ref_yaw
    np.testing.assert_allclose(np.pi - np.mod(np.pi - diff, 2 * np.pi), 0.0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(got.members[:, :5]), np.asarray(ref.members[:, :5]),
                               atol=1e-10)
    assert float(nis) == pytest.approx(float(nis_ref), rel=1e-10)
    yaw_mean = float(ensemble_mean(got)[0][5])
    assert abs(np.pi - np.mod(np.pi - (yaw_mean - mean[5]), 2 * np.pi)) < 0.05


def test_nis_is_chi2_on_a_consistent_problem(x64):
    """Truth z ~ N(mean, cov), y = H z + v: with the ensemble exactly N(mean, cov), each NIS is
    chi^2(m), so the mean of K = 2000 independent ones lies in chi^2_{.0005, .9995}(K m) / K
    (a 99.9 % band: [5.73, 6.28] for m = 6). A filter told half the noise std (R / 4) is
    inconsistent and must fall outside it (its NIS averages 9.9 here)."""
    rng = np.random.default_rng(5)
    mean, cov = linear_problem(rng)
    state = as_state(exact_ensemble(rng, mean, cov, E))
    m, K = 6, 2000
    r = np.full(m, 0.05)
    truth = rng.multivariate_normal(mean, cov, size=K)
    Y = truth[:, :m] + r * rng.normal(size=(K, m))
    batch = jax.jit(jax.vmap(lambda y, r: analyse(state, y, r, "pose")[1], in_axes=(0, None)))
    lo, hi = nis_band(m, K, level=0.999)
    good = float(np.mean(batch(jnp.asarray(Y), jnp.asarray(r))))
    bad = float(np.mean(batch(jnp.asarray(Y), jnp.asarray(r / 2))))
    print(f"mean NIS {good:.3f} (band {lo:.3f}..{hi:.3f}), with R/4: {bad:.3f}")
    assert lo <= good <= hi
    assert bad > hi


def test_nis_band_matches_the_chi2_table():
    """chi^2_{0.025}(10) = 3.247, chi^2_{0.975}(10) = 20.483 (standard tables, 3 decimals)."""
    lo, hi = nis_band(10)
    assert lo == pytest.approx(3.247, abs=1e-3) and hi == pytest.approx(20.483, abs=1e-3)
    lo, hi = nis_band(5, 2)                       # chi^2(10) / 2
    assert lo == pytest.approx(3.247 / 2, abs=1e-3) and hi == pytest.approx(20.483 / 2, abs=1e-3)


def test_params_validation_is_one_line():
    for bad, words in [(dict(estimate=("wrench", "drag")), "unknown parameter 'drag'"),
                       (dict(estimate=("mass", "mass")), "named twice"),
                       (dict(mass_std=0.0), "mass_std"),
                       (dict(force_rate=-1.0), "force_rate"),
                       (dict(state_rate=(0.0, 0.0, 0.01)), "state_rate"),
                       (dict(com_std=float("nan")), "com_std")]:
        with pytest.raises(UserError) as err:
            EstimatorParams(**bad)
        assert words in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(UserError, match="observe"):
        analyse(EnsembleState(jnp.zeros((4, 12)), jnp.zeros((4, 0))), jnp.zeros(3), 0.1, "position")
    p = EstimatorParams(estimate=("mass", "wrench", "com"))
    assert p.names == ("mass_scale", "force_x", "force_y", "force_z", "torque_x", "torque_y",
                       "torque_z", "com_x", "com_y", "com_z")
    np.testing.assert_array_equal(p.theta_std, [0.1] + [1.0] * 3 + [0.1] * 3 + [0.02] * 3)
    assert EstimatorParams(estimate="thrust").estimate == ("thrust",)
    # theta's columns land in their PHYSICAL places, the rest nominal
    phys = np.asarray(physical(EstimatorParams(estimate=("com", "mass")),
                               jnp.asarray([[0.01, 0.02, 0.03, 1.1]])))
    want = NOMINAL.copy()
    want[[8, 9, 10, 6]] = [0.01, 0.02, 0.03, 1.1]
    np.testing.assert_allclose(phys, want[None], rtol=1e-6)
    # rotors: one efficiency per actuator, after the 11 canonical columns, the spread shared
    with pytest.raises(UserError, match="actuator count"):
        EstimatorParams(estimate=("rotors",))
    p = EstimatorParams(estimate=("rotors", "mass"), actuators=3, rotor_std=0.2)
    assert p.names == ("efficiency_0", "efficiency_1", "efficiency_2", "mass_scale")
    assert p.columns == (11, 12, 13, 6) and p.width == 14
    np.testing.assert_array_equal(p.theta_std, [0.2, 0.2, 0.2, 0.1])
    phys = np.asarray(physical(p, jnp.asarray([[0.5, 0.9, 1.0, 1.2]])))
    np.testing.assert_allclose(phys, np.concatenate([NOMINAL, [0.5, 0.9, 1.0]])[None]
                               + np.eye(14)[6] * 0.2, rtol=1e-6)
    assert EstimatorParams(estimate=("mass",), actuators=3).width == 11   # no rotors: as before


def test_prior_and_random_walk_have_the_stated_spreads():
    """Increments over one period have std rate * sqrt(T): E = 4096 samples estimate a std to
    1 / sqrt(2 E) = 1.1 %, so 5 % relative is a 4.5-sigma band; position and attitude get none."""
    p = EstimatorParams(estimate=("wrench", "mass"))
    state = EnsembleState(jnp.zeros((4096, 12)), jnp.zeros((4096, 7)))
    walked = jax.jit(random_walk, static_argnums=(2, 3))(state, jax.random.key(1), p, PERIOD)
    got = np.concatenate([np.std(walked.members, axis=0), np.std(walked.theta, axis=0)])
    want = np.concatenate([np.repeat(p.state_rate, 3), p.theta_rate]) * np.sqrt(PERIOD)
    np.testing.assert_array_equal(got[want == 0], 0.0)
    np.testing.assert_allclose(got[want > 0], want[want > 0], rtol=0.05)
    # init: the prior about x0 and the nominal parameters, with the stated spreads (same band;
    # the means to 5 standard errors, 5 / sqrt(E) std)
    x0 = np.linspace(-0.5, 0.5, 12)
    prior = jax.jit(init, static_argnums=(0, 3))(p, jnp.asarray(x0), jax.random.key(2), 4096)
    want = np.concatenate([np.repeat(p.state_std, 3), p.theta_std])
    Z = np.concatenate([np.asarray(prior.members), np.asarray(prior.theta)], axis=1)
    np.testing.assert_allclose(Z.std(axis=0), want, rtol=0.05)
    nominal = np.concatenate([x0, NOMINAL[list(p.columns)]])
    assert np.all(np.abs(Z.mean(axis=0) - nominal) <= 5 * want / np.sqrt(4096))


def test_the_first_prior_is_drawn_around_the_measurement_with_the_cycles_key():
    """``estimating.first_prior``, the host's draw before the first cycle: ``init`` around the
    measured pose (velocities and rates, unobserved, at rest) with the key the cycle would fold,
    bit for bit, its members' mean the measurement to float32 round-off (the draws have exact
    moments); a started state comes back as it is."""
    from empc_mj.controller_base import ControllerState
    from empc_mj.estimating import FILTER_STREAM, first_prior, initial_state
    from empc_mj.estimation_settings import EstimationSettings
    settings = EstimationSettings(kind="enkf", observe="pose", obs_noise=(1e-3,) * 6,
                                  params=EstimatorParams(estimate=("wrench",)))
    draw = first_prior(settings, 64)
    y = np.linspace(0.1, 1.2, 12).astype(np.float32)
    state = initial_state(ControllerState(np.ones(4, np.float32), np.float32(0.01)), settings, 64)
    key = jax.random.key(7)
    drawn = draw(state, y, key, 5)
    k_init, _ = jax.random.split(jax.random.fold_in(jax.random.fold_in(key, 5), FILTER_STREAM))
    x0 = np.where(np.arange(12) < 6, y, 0.0)
    want = jax.jit(init, static_argnums=(0, 3))(settings.params, jnp.asarray(x0), k_init, 64)
    np.testing.assert_array_equal(drawn.members, want.members)
    np.testing.assert_array_equal(drawn.theta, want.theta)
    np.testing.assert_allclose(drawn.members.mean(axis=0), x0, atol=1e-6)
    started = drawn._replace(started=np.ones((), np.float32))
    assert draw(started, y + 1.0, key, 6) is started


@pytest.fixture(scope="module")
def step(vehicle):
    """The estimator's one-period step (RK4, 2 x 0.125 s), compiled once for E members."""
    return make_member_step(vehicle, PERIOD, max_dt=0.125)


def test_member_parameters_change_the_mjx_forecast(vehicle, step):
    """One period from hover at rest, the trim held (1.1 x for the COM member), each member with
    its own parameters, against rigid-body physics: all the accelerations below are constant
    over the period (a body-frame torque about a principal axis from rest keeps its axis), and
    RK4 integrates a constant acceleration exactly, so only float32 round-off remains: ~1e-6 on
    these sizes; tolerance 2e-5 m/s (rad/s), 1e-3 of the smallest effect (0.025)."""
    m, (Ixx, Iyy, Izz), g, t = vehicle.mass, vehicle.inertia, 9.81, PERIOD
    x = np.zeros((E, 12))
    phys = np.tile(NOMINAL, (E, 1))
    phys[1, 6] = 1.2                  # mass x 1.2: a = g (1 / 1.2 - 1)
    phys[2, 7] = 0.9                  # thrust x 0.9: a = -0.1 g
    phys[3, 2] = 2.0                  # 2 N up (world): a = F / m
    phys[4, 5] = 0.23                 # yaw torque (body): psi'' = tau / Izz
    phys[5, 3] = 0.12                 # roll torque (body): phi'' = tau / Ixx
    phys[6, 8] = 0.01                 # COM 1 cm forward: the thrust T pitches it, c T / Iyy
    ctrl = np.tile(vehicle.trim, (E, 1))
    ctrl[6] *= 1.1                    # T = 1.1 m g (at T = m g a lever of gravity would do too)
    phys[7, 3], x[7, 5] = 0.12, np.pi / 2   # roll torque in the body frame of a yawed vehicle
    out = np.asarray(step(jnp.asarray(x, jnp.float32), jnp.asarray(phys, jnp.float32),
                          jnp.asarray(ctrl, jnp.float32)))
    tol = 2e-5
    np.testing.assert_allclose(out[0], 0.0, atol=tol)                        # hover holds
    np.testing.assert_allclose(out[8:], 0.0, atol=tol)
    for e, a in [(1, g * (1 / 1.2 - 1)), (2, -0.1 * g), (3, 2.0 / m)]:
        assert out[e, 8] == pytest.approx(a * t, abs=tol)                    # vz
        assert out[e, 2] == pytest.approx(a * t ** 2 / 2, abs=tol)           # z
        np.testing.assert_allclose(out[e, [3, 4, 5, 9, 10, 11]], 0.0, atol=tol)
    assert out[4, 11] == pytest.approx(0.23 / Izz * t, abs=tol)             # yaw rate
    assert out[4, 5] == pytest.approx(0.23 / Izz * t ** 2 / 2, abs=tol)
    assert out[5, 9] == pytest.approx(0.12 / Ixx * t, abs=tol)              # roll rate
    assert out[6, 10] == pytest.approx(0.01 * 1.1 * m * g / Iyy * t, abs=tol)   # pitch rate
    np.testing.assert_allclose(out[6, [9, 11]], 0.0, atol=tol)
    assert out[7, 9] == pytest.approx(0.12 / Ixx * t, abs=tol)              # roll, not pitch
    assert abs(out[7, 10]) <= tol and out[7, 5] == pytest.approx(np.pi / 2, abs=tol)


def edited_model(vehicle, phys):
    """The C MuJoCo model with the member's parameters (``member_model``'s edits), made from the
    model's spec and compiled: editing an MjModel in place leaves its derived constants stale
    (``body_subtreemass``, and a body compiled as "sameframe" ignores a new ``body_ipos``), which
    C MuJoCo reads (it gave the nominal mass's acceleration, and no COM offset at all)."""
    spec = mujoco.MjSpec.from_file(vehicle.path)
    body = spec.body(vehicle.model.body(vehicle.body_id).name)
    body.mass = body.mass * phys[6]
    body.inertia = body.inertia * phys[6]
    body.ipos = body.ipos + phys[8:11]
    for i, act in enumerate(spec.actuators):
        act.gear = act.gear * phys[7] * (phys[11 + i] if len(phys) > 11 else 1.0)
    return spec.compile()


class CPlant:
    """C MuJoCo (the model's RK4 at 5 ms) on ``edited_model``, one control period a ``step``,
    the body-frame torque rotated to the world at every step from the body's attitude (C
    MuJoCo's xfrc_applied is a world wrench, held over a step)."""

    def __init__(self, vehicle, phys, x):
        self.m, self.phys = edited_model(vehicle, phys), np.asarray(phys, float)
        self.d = mujoco.MjData(self.m)
        self.b, self.qa, self.va = vehicle.body_id, vehicle.qpos_adr, vehicle.qvel_adr
        q7, v6 = state_to_free_joint(np.asarray(x, float))
        self.d.qpos[self.qa:self.qa + 7], self.d.qvel[self.va:self.va + 6] = q7, v6
        mujoco.mj_forward(self.m, self.d)

    def step(self, ctrl):
        self.d.ctrl[:] = ctrl
        torque = np.zeros(3)
        for _ in range(round(PERIOD / self.m.opt.timestep)):
            mujoco.mju_rotVecQuat(torque, self.phys[3:6], self.d.xquat[self.b])
            self.d.xfrc_applied[self.b] = np.concatenate([self.phys[0:3], torque])
            mujoco.mj_step(self.m, self.d)

    def state(self):
        return free_joint_to_state(self.d.qpos[self.qa:self.qa + 7],
                                   self.d.qvel[self.va:self.va + 6])


@pytest.mark.parametrize("rotors", [False, True], ids=["physical", "with-rotors"])
def test_member_step_matches_c_mujoco_with_every_parameter(vehicle, step, rotors):
    """Members in generic states (tilted, turning, moving) with every parameter off nominal at
    once, against C MuJoCo on a model edited the same way (``CPlant``). The forecast's
    RK4 at 0.125 s sits ~1e-5 from the plant's at 5 ms on such a period (integrate.py), the
    torque's per-step hold in the reference another ~1e-5 rad/s (tau / I * omega * dt * T), and
    float32 ~1e-6: tolerance 2e-4 on every variable (measured: 5.0e-5 at most), against effects
    of the parameters of 1e-2 and more (checked: the nominal model's step differs by more).
    ``with-rotors``: each actuator's efficiency too (``rotors``, 0.5 to 1.1, the gear scaled)."""
    rng = np.random.default_rng(8)
    n = 4
    x = np.zeros((E, 12))
    x[:n] = np.concatenate([rng.normal(scale=0.5, size=(n, 3)), rng.normal(scale=0.2, size=(n, 3)),
                            rng.normal(scale=0.5, size=(n, 3)), rng.normal(scale=0.3, size=(n, 3))],
                           axis=1)
    phys = np.tile(NOMINAL, (E, 1))
    phys[:n, 0:3] = rng.normal(scale=1.0, size=(n, 3))
    phys[:n, 3:6] = rng.normal(scale=0.1, size=(n, 3))
    phys[:n, 6:8] = 1.0 + rng.uniform(-0.15, 0.15, size=(n, 2))
    phys[:n, 8:11] = rng.normal(scale=0.02, size=(n, 3))
    ctrl = vehicle.trim * (1.0 + 0.1 * rng.normal(size=vehicle.nu))
    nominal_phys = np.tile(NOMINAL, (E, 1))
    if rotors:
        phys = np.concatenate([phys, np.ones((E, vehicle.nu))], axis=1)
        phys[:n, 11:] = rng.uniform(0.5, 1.1, size=(n, vehicle.nu))
        nominal_phys = np.concatenate([nominal_phys, np.ones((E, vehicle.nu))], axis=1)
    out = np.asarray(step(jnp.asarray(x, jnp.float32), jnp.asarray(phys, jnp.float32),
                          jnp.asarray(ctrl, jnp.float32)))
    nominal = np.asarray(step(jnp.asarray(x, jnp.float32), jnp.asarray(nominal_phys,
                              jnp.float32), jnp.asarray(ctrl, jnp.float32)))
    worst = 0.0
    for e in range(n):
        plant = CPlant(vehicle, phys[e], x[e])
        plant.step(ctrl)
        ref = plant.state()
        diff = out[e] - ref
        diff[3:6] = np.pi - np.mod(np.pi - diff[3:6], 2 * np.pi)
        worst = max(worst, np.abs(diff).max())
        assert np.abs(diff).max() <= 2e-4, (e, diff)
        assert np.abs(nominal[e] - ref).max() > 1e-2
    print(f"largest difference from C MuJoCo {worst:.2e}")


def test_forecast_and_analysis_trace_as_one_program(vehicle, step):
    """The estimator's cycle, forecast then analysis, traces as one program under the closed
    loop's ``runtime.jit`` (the step's own jit nests), so the loop can keep one compiled call
    per cycle; traced only (a jaxpr), not compiled, to keep the test cheap."""
    from empc_mj.runtime import jit
    params = EstimatorParams(estimate=("wrench", "mass"))

    def cycle(state, u, y, key):
        kf, ka = jax.random.split(key)
        return analyse(forecast(state, u, kf, step, params, PERIOD), y, 0.01, "pose", ka)
    state = init(params, jnp.zeros(12), jax.random.key(0), E)
    args = (state, jnp.asarray(vehicle.trim, jnp.float32), jnp.zeros(6), jax.random.key(1))
    out = jax.eval_shape(jit(cycle), *args)
    assert out[0].members.shape == (E, 12) and out[0].theta.shape == (E, 7) and out[1].shape == ()


def test_the_filters_cycle_has_no_library_call_with_the_cholesky_analysis(vehicle):
    """The filter's part of every cycle (``estimating.filter_update``: forecast, analysis,
    mean), lowered: with the Cholesky analysis no custom call at all, so that on a GPU it stays
    in the cycle's graph. The first prior's QR factorisation is drawn on the host before the
    first cycle (``estimating.first_prior``), not in this program; traced, not compiled."""
    from empc_mj.estimating import EstimatingState, filter_update
    from empc_mj.estimation_settings import EstimationSettings
    settings = EstimationSettings(kind="enkf", obs_noise=(1e-3,) * 12, analysis="cholesky",
                                  params=EstimatorParams(estimate=("wrench", "mass")))
    update = filter_update(vehicle, settings, PERIOD, 0.125, "rk4", E)
    f32 = np.float32
    state = EstimatingState(None, np.zeros((E, 12), f32), np.zeros((E, 7), f32), f32(1),
                            np.asarray(vehicle.trim, f32))
    text = jax.jit(update).lower(state, np.zeros(12, f32), jax.random.key(0)).as_text()
    assert "custom_call" not in text


# The twin's truths (PHYSICAL's columns): a plant 10 % heavier than the model (body mass and
# inertia), or an external wrench (a world force and a body yaw torque); the collective that
# makes each hover on average; the estimate's tolerances (scale; force N, torque N m).
TWINS = {
    "mass": dict(truth={6: 1.1}, lift=1.1, tol=[0.005]),
    "wrench": dict(truth={0: 0.5, 2: -1.5, 5: 0.05}, lift=1.0, tol=[0.1] * 3 + [0.01] * 3),
    # rotor 1 at 80 %, flown at trim / efficiency so that the plant hovers on average: one
    # steady command identifies all four efficiencies (B diag(u) eta = the wrench, B 4 x 4)
    "rotors": dict(truth={11: 1.0, 12: 0.8, 13: 1.0, 14: 1.0}, lift=1.0, tol=[0.01] * 4),
}


@pytest.mark.parametrize("case", list(TWINS))
def test_identical_twin_learns_the_parameter(vehicle, step, case):
    """Identical twin against the C MuJoCo plant (``CPlant``: its 5 ms RK4 sits within 5e-5 of
    the forecast's 0.125 s steps over a period, test above, far below the noise), the truth as
    in TWINS, the filter's prior
    mean a draw from its prior about the true state (so the truth is a draw from the prior),
    noisy pose measurements (5 mm, 5 mrad), 40 periods (10 s) of a varying collective, E = 32.
    The filter's random walks are small (the truth has none). Each parameter converges within
    its tolerance and 3 posterior std, the position within 3 noise std, and the NIS averaged over
    the run lies in its 95 % chi^2 band (K m = 240 dof: [4.97, 7.12]), a consistent filter.
    Measured over seeds 0-9 (the test runs seed 0): mean NIS 5.81 (mass; 8 of 10 runs inside
    the band, the others at 4.88 and 4.83: the filter's random walks, which the truth lacks, make
    it a little underconfident), 5.96 (wrench; 8 of 10, the others at 4.89 and 7.14) and 5.71
    (rotors; 9 of 10, the other at 4.77); mass within 1.1e-3 of 1.1 (posterior std ~1e-3), force
    within 0.034 N (std ~0.022 N), every efficiency within 2.2e-3 (std ~1.4e-3), every error
    within 2 std."""
    twin = TWINS[case]
    params = EstimatorParams(estimate=(case,), state_rate=(0.0, 0.0, 1e-3, 1e-3),
                             force_rate=1e-2, torque_rate=1e-3, mass_rate=1e-3,
                             rotor_rate=1e-3, actuators=vehicle.nu)
    phys = params.nominal.copy()
    phys[list(twin["truth"])] = list(twin["truth"].values())
    plant = CPlant(vehicle, phys, np.zeros(12))
    truth = phys[list(params.columns)]
    flown = vehicle.trim / phys[11:] if case == "rotors" else vehicle.trim
    r = np.full(6, 0.005)
    rng = np.random.default_rng(0)
    key = jax.random.key(0)
    x0 = plant.state() + np.repeat(params.state_std, 3) * rng.normal(size=12)
    ens = init(params, x0, key, E)
    nis, K = [], 40
    for k in range(K):
        u = flown * (twin["lift"] + 0.05 * np.sin(0.7 * k))
        plant.step(u)
        key, kf = jax.random.split(key)
        ens = forecast(ens, jnp.asarray(u, jnp.float32), kf, step, params, PERIOD)
        y = plant.state()[:6] + r * rng.normal(size=6)
        ens, n = _analyse(ens, jnp.asarray(y, jnp.float32), jnp.asarray(r, jnp.float32),
                          observe="pose")
        nis.append(float(n))
    mean, std = (np.asarray(a, float) for a in parameter_stats(ens))
    err = np.abs(np.asarray(ensemble_mean(ens)[0][:3]) - plant.state()[:3]).max()
    lo, hi = nis_band(6, K)
    print(f"{case}: {np.round(mean, 4)} +- {np.round(std, 4)} (truth {truth}), "
          f"position error {err:.4f} m, mean NIS {np.mean(nis):.2f} (band {lo:.2f}..{hi:.2f})")
    assert np.all(np.abs(mean - truth) <= np.minimum(twin["tol"], 3 * std))
    assert lo <= np.mean(nis) <= hi
    assert err <= 3 * r[0]


def test_the_filter_forecasts_with_the_command_flown_not_the_next_plan(vehicle, monkeypatch):
    """With control knots the controller's next centre is its plan shifted a period, not the
    command the plant flew; the filter's forecast takes the flown one (``applied``). The cycle
    runs eagerly here, on a fake controller and a recording forecast (nothing compiles)."""
    from empc_mj import estimating
    from empc_mj.controller_base import ControllerState
    from empc_mj.cycle_call import CycleInfo
    from empc_mj.estimation_settings import EstimationSettings
    from empc_mj.scenarios import default_config
    config = default_config("climb").replace(estimator="enkf", obs_noise=1e-3)
    settings = EstimationSettings.from_config(config)
    trim = np.asarray(vehicle.trim, np.float32)
    flown = []

    def recording(state, ctrl, key, step, params, period):
        flown.append(np.asarray(ctrl))
        return state

    def controller(state, qpos, qvel, goal, key, phys):     # a plan of 4 knots
        plan = state.center + 0.1
        shifted = np.concatenate([plan[1:], plan[-1:]]) + 1.0
        return plan[0], ControllerState(shifted, state.sigma), CycleInfo(
            posterior_std=np.zeros(4), prior_sigma=0.01, forecast_pos=np.zeros((1, 3)),
            forecast_mean=np.zeros(12), spread_gram=np.eye(12))
    monkeypatch.setattr(estimating, "forecast", recording)
    cycle = estimating.estimating_cycle(controller, vehicle, settings, 0.25, 0.125, "rk4", 8)
    state = estimating.initial_state(ControllerState(np.tile(trim, (4, 1)), np.float32(0.01)),
                                     settings, 8)
    hover = state_to_free_joint(np.r_[0.0, 0, 1, np.zeros(9)])
    qpos, qvel = (a.astype(np.float32) for a in hover)
    applied = []
    for k in range(3):
        ctrl, state, _ = cycle(state, qpos, qvel, np.zeros(12), jax.random.key(k))
        applied.append(np.asarray(ctrl))
    np.testing.assert_array_equal(flown[0], trim)               # the trim before the first
    for got, want in zip(flown[1:], applied[:-1]):
        assert got.shape == (vehicle.nu,)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("analysis", ANALYSES)
def test_the_cycle_analyses_with_the_configured_method(vehicle, monkeypatch, analysis):
    """``estimator_options.analysis`` reaches the cycle's ETKF (``estimator.analyse``'s
    ``method``); eager, on a fake controller and an identity forecast (nothing compiles)."""
    from empc_mj import estimating
    from empc_mj.controller_base import ControllerState
    from empc_mj.cycle_call import CycleInfo
    from empc_mj.estimation_settings import EstimationSettings
    from empc_mj.scenarios import default_config
    config = default_config("climb").replace(estimator="enkf", obs_noise=1e-3,
                                             estimator_options={"analysis": analysis})
    settings = EstimationSettings.from_config(config)
    methods, real = [], estimating.analyse

    def analyse(*args, **kwargs):
        methods.append(kwargs.get("method"))
        return real(*args, **kwargs)

    def controller(state, qpos, qvel, goal, key, phys):
        return state.center, state, CycleInfo(
            posterior_std=np.zeros(4), prior_sigma=0.01, forecast_pos=np.zeros((1, 3)),
            forecast_mean=np.zeros(12), spread_gram=np.eye(12))
    monkeypatch.setattr(estimating, "forecast", lambda state, *a: state)
    monkeypatch.setattr(estimating, "analyse", analyse)
    cycle = estimating.estimating_cycle(controller, vehicle, settings, 0.25, 0.125, "rk4", 16)
    trim = np.asarray(vehicle.trim, np.float32)
    state = estimating.initial_state(ControllerState(trim, np.float32(0.01)), settings, 16)
    qpos, qvel = (a.astype(np.float32) for a in state_to_free_joint(np.r_[0.0, 0, 1, np.zeros(9)]))
    cycle(state, qpos, qvel, np.zeros(12), jax.random.key(0))
    assert methods == [analysis]
