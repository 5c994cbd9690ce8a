"""The EMPC update (empc_mj.update.empc_update) on linear-Gaussian problems z = G u + c.

References, all NumPy float64 written here: the per-member Kalman form with explicit unbiased
sample covariances, K = C_uz (C_zz_hat + diag rho^2)^-1, U+ = U + (z_e - Z_hat) K^T; the exact
Gaussian posterior (MAP mean and covariance) for the population statistics; an explicit
truncated-SVD gain; for the Gauss-Newton iterations (``relinearised_outcomes``), the minimiser of
the performance index J found by SciPy's BFGS. The update runs under x64 so that the comparison
measures the algorithm, not float32.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from empc_mj.state import ANGLE_MASK
from empc_mj.update import empc_update, relinearised_outcomes

NU = 4


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def linear_problem(rng, O, spread=0.3):
    G = rng.normal(size=(O, NU))
    c = rng.normal(size=O)
    L = spread * (np.eye(NU) + 0.5 * np.tril(rng.normal(size=(NU, NU)), -1))
    C_uu = L @ L.T                                             # correlated prior
    rho = np.geomspace(0.05, 0.4, O)[rng.permutation(O)]       # different tolerances
    u_bar = np.full(NU, 4.905)
    z = G @ (u_bar + rng.normal(scale=spread, size=NU)) + c    # a reachable goal
    return G, c, L, C_uu, rho, u_bar, z


def kalman_reference(U, Z, Z_goal, rho):
    """Per-member update with explicit sample covariances; Z_goal (E, O) per-member goals."""
    E = U.shape[0]
    Ut, Zt = U - U.mean(0), Z - Z.mean(0)
    C_uz, C_zz = Ut.T @ Zt / (E - 1), Zt.T @ Zt / (E - 1)
    K = C_uz @ np.linalg.inv(C_zz + np.diag(rho ** 2))
    return U + (Z_goal - Z) @ K.T


_update = jax.jit(empc_update, static_argnames=("perturb_goals", "svd_rtol", "method",
                                               "rho_basis"))


def update(U, Z, z, rho, **kw):
    return np.asarray(_update(*(jnp.asarray(a) for a in (U, Z, z, rho)), **kw))


def rel_to_correction(U_post, U_ref, U):
    """Frobenius error relative to the size of the reference correction U_ref - U."""
    return np.linalg.norm(U_post - U_ref) / np.linalg.norm(U_ref - U)


# The Gram path's unrolled 12 x 12 Cholesky takes ~4 s to compile per shape: its E = 10 would
# add nothing that E = 3 (fewer members than variables) and E = 100 (more) do not cover.
@pytest.mark.parametrize("O", [12])
@pytest.mark.parametrize("method, E", [("svd", 3), ("svd", 10), ("svd", 100), ("gram", 3),
                                       ("gram", 100)])
@pytest.mark.parametrize("perturb", [False, True])
def test_matches_explicit_covariance_form(E, O, perturb, method):
    """Square-root (SVD) form, and its Gram fast path (a Cholesky solve of the small Gram
    matrix), == explicit-covariance form to 1e-6 relative to the correction. Float64 round-off
    through a solve of condition <~ 1e5 is ~1e-11 (the Gram path squares it: ~1e-8), so 1e-6 is
    ample."""
    rng = np.random.default_rng(100 * E + O + perturb)
    G, c, L, _, rho, u_bar, z = linear_problem(rng, O)
    U = u_bar + rng.normal(size=(E, NU)) @ L.T
    Z = U @ G.T + c
    key = jax.random.key(E)
    Z_goal = np.broadcast_to(z, (E, O))
    if perturb:   # the same draw the update makes: N(0, 1) of D's shape, scaled by rho
        Z_goal = z + rho * np.asarray(jax.random.normal(key, (E, O), jnp.float64))
    got = update(U, Z, z, rho, key=key, perturb_goals=perturb, method=method)
    assert got.dtype == np.float64
    assert rel_to_correction(got, kalman_reference(U, Z, Z_goal, rho), U) <= 1e-6


@pytest.mark.parametrize("E", [20, 100])
def test_authors_rho_basis_is_the_kalman_gain_with_rho_on_the_spread_directions(E):
    """``rho_basis="authors"`` (the authors' code) is the explicit-covariance Kalman update with
    the tolerance rotated onto the forecast's directions of spread: C_zz_hat = W Lambda W^T,
    eigenvalues descending, and R = W diag(rho_i^2) W^T in place of diag(rho^2). With equal
    rho_i, R = rho^2 I and it is the paper's update. Tolerance 1e-6 as above (float64)."""
    rng = np.random.default_rng(7 + E)
    G, c, L, _, rho, u_bar, z = linear_problem(rng, 12)
    U = u_bar + rng.normal(size=(E, NU)) @ L.T
    Z = U @ G.T + c + 0.01 * rng.normal(size=(E, 12))       # full-rank spread (E > 12)
    Ut, Zt = U - U.mean(0), Z - Z.mean(0)
    C_uz, C_zz = Ut.T @ Zt / (E - 1), Zt.T @ Zt / (E - 1)
    lam, W = np.linalg.eigh(C_zz)
    W = W[:, ::-1]                                          # the SVD's order: largest first
    R = W @ np.diag(rho ** 2) @ W.T
    ref = U + (z - Z) @ (C_uz @ np.linalg.inv(C_zz + R)).T
    got = update(U, Z, z, rho, rho_basis="authors")
    assert rel_to_correction(got, ref, U) <= 1e-6
    assert rel_to_correction(got, update(U, Z, z, rho), U) > 1e-2   # not the paper's weighting
    equal = np.full(12, 0.1)
    assert rel_to_correction(update(U, Z, z, equal, rho_basis="authors"),
                             update(U, Z, z, equal), U) <= 1e-9


def map_solution(G, c, C_uu, rho, u_bar, z):
    S = G @ C_uu @ G.T + np.diag(rho ** 2)
    mean = u_bar + C_uu @ G.T @ np.linalg.solve(S, z - G @ u_bar - c)
    cov = C_uu - C_uu @ G.T @ np.linalg.solve(S, G @ C_uu)
    return mean, cov


def test_posterior_mean_converges_to_map():
    """|mean(U+) - u_MAP| falls like E^-1/2 (sampling error of the ensemble statistics).
    Averaged over 30 seeds at E = 8..2048, the fitted log-log slope must lie in [-0.75, -0.3]
    (theory -0.5), and at E = 2048 the error must be below 5% of the MAP correction."""
    rng = np.random.default_rng(1)
    G, c, L, C_uu, rho, u_bar, z = linear_problem(rng, 6)
    u_map, _ = map_solution(G, c, C_uu, rho, u_bar, z)
    Es, errs = [8, 32, 128, 512, 2048], []
    f = jax.jit(lambda U, Z: empc_update(U, Z, jnp.asarray(z), jnp.asarray(rho)))
    for E in Es:
        e = []
        for seed in range(30):
            U = u_bar + np.random.default_rng(seed).normal(size=(E, NU)) @ L.T
            e.append(np.linalg.norm(np.asarray(f(U, U @ G.T + c)).mean(0) - u_map))
        errs.append(np.mean(e))
    slope = np.polyfit(np.log(Es), np.log(errs), 1)[0]
    print(f"mean error vs E {dict(zip(Es, np.round(errs, 5)))}, slope {slope:.3f}")
    assert -0.75 <= slope <= -0.3
    assert errs[-1] <= 0.05 * np.linalg.norm(u_map - u_bar)


def test_perturbed_goals_give_the_posterior_covariance():
    """With perturbed goals the posterior ensemble's covariance tends to the exact
    C_uu - C_uu G^T (G C_uu G^T + C_zz)^-1 G C_uu. Pooled over 4 ensembles of E = 3000 the
    sampling error of a 4x4 covariance is ~sqrt(2 / 12000) ~ 1.3% per unit of spread, so the
    relative Frobenius tolerance is 6%. Without perturbations the spread collapses well below
    it (the deterministic form underestimates the posterior covariance), which the test also
    checks, so the tolerance does discriminate."""
    rng = np.random.default_rng(2)
    G, c, L, C_uu, rho, u_bar, z = linear_problem(rng, 6)
    rho = rho * 3                                    # posterior clearly between 0 and prior
    _, cov = map_solution(G, c, C_uu, rho, u_bar, z)
    assert np.linalg.norm(cov) < 0.7 * np.linalg.norm(C_uu)
    f = jax.jit(lambda U, Z, k, p: empc_update(U, Z, jnp.asarray(z), jnp.asarray(rho), key=k,
                                               perturb_goals=p), static_argnums=3)
    covs = {True: [], False: []}
    for seed in range(4):
        U = u_bar + np.random.default_rng(seed).normal(size=(3000, NU)) @ L.T
        for p in covs:
            covs[p].append(np.cov(np.asarray(f(U, U @ G.T + c, jax.random.key(seed), p)).T))
    err = {p: np.linalg.norm(np.mean(v, 0) - cov) / np.linalg.norm(cov) for p, v in covs.items()}
    print(f"posterior covariance rel. Frobenius error: perturbed {err[True]:.3f}, "
          f"unperturbed {err[False]:.3f}")
    assert err[True] <= 0.06
    assert err[False] > 0.06


@pytest.mark.parametrize("keep", [1, 2])
@pytest.mark.parametrize("method", ["svd", "gram"])
def test_svd_truncation(keep, method):
    """svd_rtol between sigma_keep+1 / sigma_1 and sigma_keep / sigma_1 keeps only the leading
    ``keep`` directions: U+ - U = D W_k diag(s/(s^2+1)) V_k^T A (explicit SVD here), which has
    rank ``keep``. Float64: agreement to 1e-9 relative."""
    rng = np.random.default_rng(3)
    E, O = 20, 6
    G, c, L, _, rho, u_bar, z = linear_problem(rng, O)
    U = u_bar + rng.normal(size=(E, NU)) @ L.T
    Z = U @ G.T + c
    S = (Z - Z.mean(0)) / rho / np.sqrt(E - 1)
    V, sig, Wt = np.linalg.svd(S, full_matrices=False)
    assert sig[1] / sig[0] < 0.99 and sig[2] / sig[1] < 0.99       # distinct directions
    rtol = 0.999 if keep == 1 else (sig[1] + sig[2]) / 2 / sig[0]
    A = (U - U.mean(0)) / np.sqrt(E - 1)
    D = (z - Z) / rho
    k = slice(0, keep)
    ref = U + ((D @ Wt[k].T) * (sig[k] / (sig[k] ** 2 + 1))) @ V[:, k].T @ A
    got = update(U, Z, z, rho, svd_rtol=rtol, method=method)
    assert rel_to_correction(got, ref, U) <= 1e-9
    s = np.linalg.svd(got - U, compute_uv=False)
    assert np.all(s[keep:] <= 1e-10 * s[0])
    full = update(U, Z, z, rho)
    assert np.linalg.svd(full - U, compute_uv=False)[keep] > 1e-3 * s[0]   # truncation acted


def test_clipping_to_actuator_range():
    """ctrl_lo/ctrl_hi clip the posterior elementwise, exactly, and nothing else changes."""
    rng = np.random.default_rng(4)
    G, c, L, _, rho, _, _ = linear_problem(rng, 6)
    U = 11.8 + 0.1 * rng.normal(size=(10, NU))
    Z = U @ G.T + c
    z = G @ np.full(NU, 13.0) + c                                  # pushes beyond 12
    lo, hi = np.zeros(NU), np.full(NU, 12.0)
    free = update(U, Z, z, rho)
    got = update(U, Z, z, rho, ctrl_lo=jnp.asarray(lo), ctrl_hi=jnp.asarray(hi))
    assert (free > hi).any()                                       # clipping is exercised
    np.testing.assert_array_equal(got, np.clip(free, lo, hi))


@pytest.mark.parametrize("straddle", [False, True])
def test_angle_wrapping_across_pi(straddle):
    """Goal yaw pi - 0.01, forecast yaw near -pi + 0.01 (all members, or straddling the seam):
    the update must act on the true small error (~ -0.02 rad), i.e. equal the same update on
    unwrapped, contiguous yaw without a mask, to 1e-9 relative (float64); without the mask the
    coherent ~2 pi error would move the controls far more (checked on the one-sided case)."""
    rng = np.random.default_rng(5)
    E = 16
    G, c, L, _, _, u_bar, _ = linear_problem(rng, 12, spread=0.02)
    rho = np.full(12, 1.0)                                         # yaw is the tight goal
    rho[5] = 0.05
    U = u_bar + rng.normal(size=(E, NU)) @ L.T
    Z = (U - u_bar) @ G.T                                          # anomalies around 0
    Z[:, 5] *= (0.01 if straddle else 0.004) / np.abs(Z[:, 5]).max()
    Z[:, 5] += np.pi + (0.004 if straddle else 0.01)               # unwrapped yaw
    z = Z.mean(0)                                                  # only yaw is off
    z[5] = np.pi - 0.01
    wrapped = Z.copy()
    wrapped[:, 5] = np.pi - np.mod(np.pi - Z[:, 5], 2 * np.pi)     # as the state reports it
    assert (wrapped[:, 5] > 0).any() == straddle and (wrapped[:, 5] < 0).all() != straddle
    ref = update(U, Z, z, rho)                                     # contiguous yaw, no mask
    got = update(U, wrapped, z, rho, angle_mask=jnp.asarray(ANGLE_MASK))
    assert rel_to_correction(got, ref, U) <= 1e-9
    if not straddle:
        naive = update(U, wrapped, z, rho)
        assert np.abs(naive - U).max() > 50 * np.abs(got - U).max()


def test_weakest_singular_from_the_gram_matrix_in_float32():
    """The cycle's diagnostic (S^T S formed in float32 on the device, its eigenvalues taken on
    the host) against NumPy's float64 SVD of S for forecast-like spreads: whitened singular
    values from 1e3 down to ~0.5 (a poorly resolved direction). The k-th value within 1e-3
    relative for k = 1..4 (float32: ~1e-7 * s_max^2 / s_k^2 relative)."""
    from empc_mj.update import weakest_singular, whitened_anomalies, whitened_gram
    rng = np.random.default_rng(4)
    E, O = 100, 12
    rho = np.full(O, 1e-3)
    Q, _ = np.linalg.qr(rng.standard_normal((O, O)))
    Z = rng.standard_normal((E, O)) @ np.diag(np.geomspace(1.0, 5e-4, O)) @ Q.T
    S = np.asarray(whitened_anomalies(jnp.asarray(Z), jnp.asarray(rho)))
    ref = np.linalg.svd(S, compute_uv=False)
    assert ref[0] > 500 and ref[3] < 200
    with jax.enable_x64(False):
        for k in (1, 2, 3, 4):
            Z32, rho32 = jnp.asarray(Z, jnp.float32), jnp.asarray(rho, jnp.float32)
            gram = whitened_gram(Z32, rho32)
            assert gram.dtype == jnp.float32 and gram.shape == (O, O)
            got = weakest_singular(gram, k)
            assert got == pytest.approx(ref[k - 1], rel=1e-3)
            # a stack of them (the closed loop's one solve at the end of a run), in one call
            stack = np.stack([np.asarray(gram), 4.0 * np.asarray(gram)])
            np.testing.assert_allclose(weakest_singular(stack, k), [got, 2 * got], rtol=1e-6)
    # a blown-up forecast's matrix is NaN, not LAPACK's garbage (NaN) or its error (inf),
    # and leaves the others in a stack alone
    bad = np.stack([np.asarray(gram), np.full((O, O), np.nan), np.full((O, O), np.inf)])
    got = weakest_singular(bad, 4)
    assert got[0] == pytest.approx(ref[3], rel=1e-3) and np.isnan(got[1:]).all()
    assert np.isnan(weakest_singular(bad[1], 4))


@pytest.mark.parametrize("method", ["svd", "gram"])
def test_non_finite_members_take_no_part_in_the_update(method):
    """Members whose forecast is NaN or inf are left out (``finite_members``): the kept members'
    posterior is the explicit-covariance update over the kept members alone, with the sums still
    divided by E - 1 (a gain (E_kept - 1)/(E - 1) weaker), to the same 1e-6 of the correction;
    the command is the kept members' median; an all-finite ensemble passes through unchanged."""
    from empc_mj.sampling import select
    from empc_mj.update import finite_members
    rng = np.random.default_rng(7)
    E, O = 40, 12
    G, c, L, _, rho, u_bar, z = linear_problem(rng, O)
    U = u_bar + rng.normal(size=(E, NU)) @ L.T
    Z = U @ G.T + c
    bad = np.zeros(E, bool)
    bad[[0, 5, 17]] = True
    Z_poisoned = Z.copy()
    Z_poisoned[0, 3], Z_poisoned[5] = np.nan, np.inf
    Z_poisoned[17, 11] = -np.inf
    U_kept, Z_kept, keep = (np.asarray(a) for a in finite_members(jnp.asarray(U),
                                                                  jnp.asarray(Z_poisoned)))
    assert np.array_equal(keep, ~bad)
    got = update(U_kept, Z_kept, z, rho, method=method)
    assert np.all(np.isfinite(got))
    k = ~bad
    Ut, Zt = U[k] - U[k].mean(0), Z[k] - Z[k].mean(0)
    C_uz, C_zz = Ut.T @ Zt / (E - 1), Zt.T @ Zt / (E - 1)
    ref = U[k] + (z - Z[k]) @ (C_uz @ np.linalg.inv(C_zz + np.diag(rho ** 2))).T
    assert rel_to_correction(got[k], ref, U[k]) <= 1e-6
    ctrl = np.asarray(select(jnp.asarray(got), "median", jnp.asarray(keep)))
    assert np.allclose(ctrl, np.median(got[k], axis=0), rtol=0, atol=1e-12)
    same = finite_members(jnp.asarray(U), jnp.asarray(Z))
    assert np.array_equal(np.asarray(same[0]), U) and np.array_equal(np.asarray(same[1]), Z)


@pytest.mark.parametrize("basis", ["full", "wrench"])
def test_relinearised_outcomes_are_a_linear_forecast_of_the_prior(basis):
    """For a forecast linear in the commands, the outcomes of the prior moved to an iterate,
    carried back, are the forecast of the prior members themselves (float64, to 1e-9 of
    outcomes of size ~10: round-off through a 4 x 4 solve of condition ~1e2 is ~1e-13, and the
    ridge's bias 100 ulp of the sensitivities). With perturbations in a 2-dimensional basis of the
    4 commands (a hexarotor's 6 rotors and 4 wrench components, in miniature) the unperturbed
    directions get no sensitivity and the result is still exact for a move within the basis.
    A trailing shape (E, N, 12), the trajectory objective's, is carried through."""
    rng = np.random.default_rng(11)
    G, c, L, _, _, u_bar, _ = linear_problem(rng, 12)
    E = 50
    if basis == "full":
        P = np.eye(NU)
        U0 = u_bar + rng.normal(size=(E, NU)) @ L.T
    else:                                       # every member in the span of P's two columns
        P = rng.normal(size=(NU, 2))
        U0 = u_bar + 0.3 * rng.normal(size=(E, 2)) @ P.T
    move = (rng.normal(size=P.shape[1]) @ P.T) * 0.5                      # within the basis
    U = U0 + move
    forecast = lambda X: np.stack([X @ G.T + c, 2 * (X @ G.T) - c], axis=1)   # noqa: E731
    Z0 = np.asarray(relinearised_outcomes(jnp.asarray(U0), jnp.asarray(U),
                                          jnp.asarray(forecast(U))))
    assert Z0.shape == (E, 2, 12)
    np.testing.assert_allclose(Z0, forecast(U0), rtol=0, atol=1e-9 * np.abs(forecast(U0)).max())


def test_gauss_newton_steps_reach_the_minimum_of_the_performance_index():
    """Iterating the update (each step: the prior moved to the last posterior mean, forecast,
    carried back, and the prior updated) finds the minimiser of the paper's J on a nonlinear
    forecast, z_i = u_i + 0.8 u_{i+1}^2 (float64), far from the prior for its spread (0.3 against
    0.02, rho = 0.01), where one update, linear in its extrapolation, stops 0.036 short.
    Measured: 3.7e-4 after two more steps, fixed from then on, since the iteration's fixed point
    is that of the ensemble's mean forecast, which exceeds the forecast of its mean by
    0.8 sigma^2 = 3.2e-4 per variable: bound 1e-3. J comes within 1e-4 of its minimum."""
    import scipy.optimize
    rng = np.random.default_rng(3)
    E, rho = 200, np.full(4, 0.01)

    def forecast(U):
        return U + 0.8 * np.roll(U, -1, axis=-1) ** 2

    U0 = rng.normal(scale=0.02, size=(E, 4))
    u_bar, C_inv = U0.mean(0), np.linalg.inv(np.cov(U0.T))
    z = forecast(np.array([0.3, -0.2, 0.25, 0.1]))

    def J(u):
        du = u - u_bar
        return 0.5 * np.sum(((z - forecast(u)) / rho) ** 2) + 0.5 * du @ C_inv @ du

    best = scipy.optimize.minimize(J, np.zeros(4), method="BFGS", options={"gtol": 1e-10}).x
    post = update(U0, forecast(U0), z, rho)
    first = np.abs(post.mean(0) - best).max()
    for _ in range(4):
        U = U0 + (post.mean(0) - u_bar)
        Z0 = np.asarray(relinearised_outcomes(*(jnp.asarray(a) for a in (U0, U, forecast(U)))))
        post = update(U0, Z0, z, rho)
    assert first > 0.02
    assert np.abs(post.mean(0) - best).max() <= 1e-3
    assert J(post.mean(0)) <= J(best) * (1 + 1e-4)
