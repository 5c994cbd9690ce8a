"""Prior spread rule, prior sampling and command selection (empc_mj.sampling).

References: the rules' definitions (constant sigma0; clip(sqrt(sum post_std^2 / trace P P^T),
floor sigma0, sigma0)), sample moments against the requested Gaussian N(center, sigma^2 P P^T),
the paper's rotor-mode sampling, NumPy median/mean.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from empc_mj.sampling import SpreadRule, exact_moments, sample_knots, sample_prior, select
from empc_mj.update import empc_update

SCALE = jnp.asarray([1.0, 1.0, 2.0, 0.5])     # per-actuator scale (not all equal on purpose)
P = jnp.diag(SCALE)                           # a diagonal perturbation basis
F32 = 1e-6                                    # float32 round-off on O(1e-2) spreads


def test_constant_rule_ignores_posterior():
    rule = SpreadRule("constant", sigma0=0.01)
    for post in (0.0, 1e-6, 0.01, 3.0):
        s = rule.next_sigma(jnp.float32(0.004), jnp.full(4, post) * SCALE, P)
        assert float(s) == pytest.approx(0.01, abs=F32)


@pytest.mark.parametrize("post, expected", [
    ([0.007] * 4, 0.007),                                   # inside the band: followed
    ([0.006, 0.008, 0.006, 0.008],                          # variance-weighted RMS
     np.sqrt((0.006 ** 2 * 1 + 0.008 ** 2 * 1 + 0.006 ** 2 * 4 + 0.008 ** 2 * 0.25) / 6.25)),
    ([0.02] * 4, 0.01),                                     # above: capped at sigma0
    ([0.001] * 4, 0.005),                                   # below: held at the floor
])
def test_posterior_rule_follows_inside_band(post, expected):
    rule = SpreadRule("posterior", sigma0=0.01, floor=0.5)
    s = rule.next_sigma(jnp.float32(0.01), jnp.asarray(post) * SCALE, P)
    assert float(s) == pytest.approx(expected, abs=F32)


def test_posterior_rule_never_collapses():
    """1000 cycles of a posterior shrinking as 0.9^k (to float32 zero): sigma stays in
    [floor sigma0, sigma0] every cycle and settles on the floor."""
    rule = SpreadRule("posterior", sigma0=0.01, floor=0.5)
    step = jax.jit(lambda s, k: rule.next_sigma(s, 0.01 * 0.9 ** k * SCALE, P))
    s, hist = jnp.float32(0.01), []
    for k in range(1000):
        s = step(s, jnp.float32(k))
        hist.append(float(s))
    hist = np.array(hist)
    lo = np.float32(0.5 * 0.01)
    assert hist.min() >= lo and hist.max() <= np.float32(0.01)     # exact: clip bounds
    assert hist[-1] == lo
    assert np.all(np.diff(hist) <= 0)                              # follows the shrinkage


def test_sample_prior_moments():
    """E = 200000 draws of N(center, (sigma scale)^2): the sample mean is within 5 standard
    errors (sigma scale / sqrt(E)) and the sample std within 5 relative standard errors
    (1 / sqrt(2E)) of the request; center is >= 10 sigma from the bounds so clipping is moot."""
    E, sigma = 200_000, 0.1
    center = jnp.asarray([4.0, 5.0, 6.0, 7.0])
    U = np.asarray(sample_prior(jax.random.key(0), center, sigma, P, E,
                                jnp.zeros(4), jnp.full(4, 12.0)), float)
    assert U.shape == (E, 4)
    std = sigma * np.asarray(SCALE)
    np.testing.assert_array_less(np.abs(U.mean(0) - np.asarray(center)), 5 * std / np.sqrt(E))
    np.testing.assert_array_less(np.abs(U.std(0, ddof=1) / std - 1), 5 / np.sqrt(2 * E))


def test_sample_prior_covariance_in_wrench_space():
    """A non-diagonal basis P (4 x 3): the draws' covariance is sigma^2 P P^T (rank 3), to the
    sampling error of 200000 draws (5 standard errors of each entry, bounded by 5 sigma^2 |P|^2
    / sqrt(E))."""
    Pm = jnp.asarray(np.random.default_rng(2).normal(size=(4, 3)))
    E, sigma = 200_000, 0.1
    U = np.asarray(sample_prior(jax.random.key(3), jnp.full(4, 6.0), sigma, Pm, E,
                                jnp.zeros(4), jnp.full(4, 12.0)), float)
    C = np.cov(U.T)
    ref = sigma ** 2 * np.asarray(Pm @ Pm.T)
    assert np.abs(C - ref).max() < 5 * sigma ** 2 * float((Pm ** 2).sum()) / np.sqrt(E)
    assert np.linalg.matrix_rank(C, tol=1e-6 * np.abs(C).max()) == 3


def test_paper_vehicle_basis_is_the_authors_rotor_modes(vehicle):
    """On the paper's quadrotor the wrench-space basis gives sigma per rotor, independent across
    rotors, i.e. P P^T = I (equal spread in the four orthogonal rotor modes), to 1e-12."""
    Pv = vehicle.perturbation
    np.testing.assert_allclose(Pv @ Pv.T, np.eye(4), atol=1e-12)


def test_sample_prior_respects_bounds():
    """Centers on and beyond the bounds with a wide spread: every draw lies in [lo, hi] and
    draws do land on the bounds (the clip is active; P = 0.84 for the center 0.5 sd above hi)."""
    lo, hi = jnp.asarray([0.0, 1.0, 0.0, 0.0]), jnp.asarray([12.0, 12.0, 3.0, 12.0])
    center = jnp.asarray([0.0, 1.5, 3.0, 12.5])
    U = np.asarray(sample_prior(jax.random.key(1), center, 1.0, P, 5000, lo, hi))
    assert np.all(U >= np.asarray(lo)) and np.all(U <= np.asarray(hi))
    assert (U[:, 0] == 0).any() and (U[:, 2] == 3).any() and (U[:, 3] == 12).mean() > 0.7


def test_exact_moments():
    """E = 41 draws of 40 directions (the least E allows, where the draws' own covariance is
    nearly singular): mean 0 and covariance I, to float32 round-off on O(1) sums of 41 terms
    (1e-5; measured 5e-7 and 4e-7); the random draws it starts from are 0.4 off in the mean."""
    eps = jax.random.normal(jax.random.key(4), (41, 40))
    out = np.asarray(exact_moments(eps), float)
    assert np.abs(np.asarray(eps).mean(0)).max() > 0.1
    np.testing.assert_allclose(out.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(np.cov(out.T), np.eye(40), atol=1e-5)
    # the held command's draws: mean the centre, covariance sigma^2 P P^T, to float32 on 6 and
    # on sigma^2 scale^2 <= 0.04
    U = np.asarray(sample_prior(jax.random.key(5), jnp.full(4, 6.0), 0.1, P, 8, jnp.zeros(4),
                                jnp.full(4, 12.0), exact=True), float)
    np.testing.assert_allclose(U.mean(0), 6.0, atol=4e-6)
    np.testing.assert_allclose(np.cov(U.T), 0.01 * np.asarray(P @ P.T), atol=1e-6)


def test_exact_knots_gain_is_the_kalman_gain():
    """On a linear forecast z = z0 + G u of 5 knots x 4 rotors (d = 20, E = 30), the update's
    mean is the exact Kalman step with C_uu = sigma^2 I, u+ = c + s^2 G^T (s^2 G G^T + R)^-1
    (z - z0 - G c), once the first guess's moments are exact (``sample_knots(exact=True)``);
    from random draws it is off by 0.8 of the step. Float32 on a well-conditioned gain (the
    whitened spread's eigenvalues 0.2 to 5.8): 1e-4 of the step (measured 2e-6)."""
    rng = np.random.default_rng(5)
    K, nu, E, sigma = 5, 4, 30, 0.1
    G = rng.normal(size=(12, K * nu)).astype(np.float32)               # (O, d)
    z0, goal = rng.normal(size=(2, 12)).astype(np.float32)
    rho = np.full(12, 0.3, np.float32)
    center = np.full((K, nu), 6.0)
    c = center.reshape(-1)
    G64 = G.astype(float)
    gain = sigma ** 2 * G64.T @ np.linalg.inv(sigma ** 2 * G64 @ G64.T + np.diag(rho ** 2.0))
    want = c + gain @ (goal - z0 - G64 @ c)

    @jax.jit
    def posterior_mean(eps):               # one program for both draws
        U = jnp.clip(6.0 + sigma * eps, 0.0, 12.0)                     # sample_knots, P = I
        flat = U.reshape(E, -1)
        post = empc_update(flat, z0 + flat @ G.T, goal, rho)
        return post.mean(axis=0)

    def step(exact):
        U = sample_knots(jax.random.key(6), jnp.asarray(center, jnp.float32), sigma,
                         jnp.eye(nu), E, jnp.zeros(nu), jnp.full(nu, 12.0), exact=exact)
        return np.asarray(posterior_mean((U - 6.0) / sigma), float)

    size = np.abs(want - c).max()
    assert np.abs(step(True) - want).max() < 1e-4 * size
    assert np.abs(step(False) - want).max() > 0.1 * size


def test_select():
    U = np.random.default_rng(0).normal(size=(11, 4)).astype(np.float32)
    U[0] = 100.0                                                   # an outlier member
    np.testing.assert_allclose(np.asarray(select(jnp.asarray(U), "median")),
                               np.median(U, 0), rtol=0)            # odd E: an actual member
    np.testing.assert_allclose(np.asarray(select(jnp.asarray(U), "mean")), U.mean(0),
                               rtol=1e-6)                          # float32 summation order
    with pytest.raises(ValueError):
        select(jnp.asarray(U), "mode")
