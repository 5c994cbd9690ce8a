"""The posterior kept in the actuators' range (empc_mj.bounds, ``empc_update(bounds="project")``)
and the first guess over every actuator (``sampling.actuator_basis``).

References written here: SciPy's bounded least squares (``scipy.optimize.lsq_linear``) for the
projection in the metric M^-1, which it solves as min ||M^-1/2 (Delta - step)|| over the box;
NumPy float64 for the posterior covariance A^T (I + S S^T)^-1 A. The projection's comparisons run
under x64, so that they measure the active-set method; the covariance's runs in float32, where
the form matters.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from empc_mj.bounds import box_projection, posterior_covariance
from empc_mj.model import CONTROLLED, analyse
from empc_mj.sampling import actuator_basis
from empc_mj.update import empc_update

HEXAROTOR = "models/hexarotor.xml"


def random_problem(rng, n, condition):
    """A positive definite M of the given condition number, a step and a box around 0."""
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    M = Q @ np.diag(np.geomspace(1.0, 1.0 / condition, n)) @ Q.T
    step = rng.normal(scale=2.0, size=n)
    lower, upper = -rng.uniform(0.1, 1.5, n), rng.uniform(0.1, 1.5, n)
    return M, step, lower, upper


def test_projection_is_the_bounded_least_squares_minimiser():
    """On 200 random problems (6 commands, conditions 1 to 1e6), the active-set projection is
    the minimiser SciPy finds, to 1e-6 of the box's size (float64; SciPy's own tolerance is
    1e-10 on the objective's gradient), and its objective is no larger."""
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        project = jax.jit(box_projection)          # one compilation for the 200
        for k in range(200):
            M, step, lower, upper = random_problem(rng, 6, 10.0 ** rng.uniform(0, 6))
            got = np.asarray(project(jnp.asarray(step), jnp.asarray(M), jnp.asarray(lower),
                                     jnp.asarray(upper)))
            w, V = np.linalg.eigh(M)
            root_inv = V @ np.diag(w ** -0.5) @ V.T                     # M^-1/2
            want = lsq_linear(root_inv, root_inv @ step, bounds=(lower, upper),
                              method="bvls", tol=1e-12).x
            assert np.all(got >= lower) and np.all(got <= upper), k
            objective = lambda d: np.sum((root_inv @ (d - step)) ** 2)  # noqa: E731
            assert objective(got) <= objective(want) * (1 + 1e-9) + 1e-12, k
            np.testing.assert_allclose(got, want, atol=1e-6, err_msg=str(k))


def test_a_step_inside_the_box_is_returned_bit_for_bit():
    rng = np.random.default_rng(1)
    M, _, _, _ = random_problem(rng, 6, 100.0)
    step = jnp.asarray(rng.uniform(-0.05, 0.05, 6), jnp.float32)
    got = box_projection(step, jnp.asarray(M, jnp.float32), -jnp.ones(6), jnp.ones(6))
    assert np.array_equal(np.asarray(got), np.asarray(step))


def test_a_rotor_cut_off_at_its_bound_is_made_up_by_those_coupled_with_it():
    """With M coupling commands 0 and 1 (correlation 0.9) and a step taking command 0 below its
    bound, the projection holds 0 at the bound and moves 1 by the Gaussian's conditional mean,
    M_10 / M_00 times the part of the step cut off; clipping would leave 1 where it was."""
    M = np.array([[1.0, 0.9, 0.0], [0.9, 1.0, 0.0], [0.0, 0.0, 1.0]])
    step = np.array([-2.0, 0.0, 0.3])
    lower, upper = np.full(3, -1.0), np.full(3, 1.0)
    with jax.enable_x64(True):
        got = np.asarray(box_projection(*map(jnp.asarray, (step, M, lower, upper))))
    np.testing.assert_allclose(got, [-1.0, 0.9 * 1.0, 0.3], atol=1e-12)


def test_posterior_covariance_holds_in_float32_where_the_spread_is_wide():
    """Whitened spreads up to 1e4 (tolerances of 1e-3 on a forecast spread of metres): the SVD
    form matches NumPy's float64 A^T (I + S S^T)^-1 A to 1e-3 of its norm, where float32's
    round-off on the largest terms (A ~ 0.1, S ~ 1e4) is ~1e-7 of them, and stays symmetric
    positive semidefinite; a Cholesky factor of I + S S^T (condition 1e8) fails in float32."""
    rng = np.random.default_rng(2)
    E, O, n = 100, 12, 6
    S = rng.normal(size=(E, O)) @ np.diag(np.geomspace(1e4, 1e-2, O)) / np.sqrt(E - 1)
    A = rng.normal(scale=0.1, size=(E, n)) / np.sqrt(E - 1)
    want = A.T @ np.linalg.solve(np.eye(E) + S @ S.T, A)
    got = np.asarray(posterior_covariance(jnp.asarray(A, jnp.float32),
                                          jnp.asarray(S, jnp.float32)), float)
    assert np.abs(got - want).max() <= 1e-3 * np.abs(want).max()
    assert np.linalg.eigvalsh((got + got.T) / 2).min() >= -1e-6 * np.abs(want).max()
    chol = np.asarray(jnp.linalg.cholesky(jnp.eye(E) + jnp.asarray(S @ S.T, jnp.float32)))
    assert not np.isfinite(chol).all() or not np.allclose(chol @ chol.T, np.eye(E) + S @ S.T,
                                                          rtol=1e-3, atol=1e-3)


def hover_problem(rng, G, E=100, sigma=0.05):
    """A hexarotor-like linear forecast z = G u about a hover at 4.1 N per rotor."""
    U = np.clip(4.1 + sigma * rng.normal(size=(E, G.shape[1])), 0.0, 10.0)
    return U, U @ G.T


def test_project_is_clip_while_the_step_stays_in_range():
    """A small correction: the posterior ensemble with ``bounds="project"`` is the clipped one,
    bit for bit (the projection returns the step itself)."""
    rng = np.random.default_rng(3)
    G = rng.normal(size=(12, 6))
    U, Z = hover_problem(rng, G)
    goal = Z.mean(axis=0) + 0.01 * rng.normal(size=12)
    args = (jnp.asarray(U, jnp.float32), jnp.asarray(Z, jnp.float32),
            jnp.asarray(goal, jnp.float32), jnp.full(12, 1.0, jnp.float32))
    kw = dict(ctrl_lo=jnp.zeros(6), ctrl_hi=jnp.full(6, 10.0))
    clip = empc_update(*args, **kw)
    project = empc_update(*args, bounds="project", **kw)
    assert np.array_equal(np.asarray(clip), np.asarray(project))


def test_project_keeps_the_posterior_mean_in_range_and_closer_to_the_goal():
    """A goal that only rotor 0 below zero reaches: clipped, the mean command leaves rotor 0 at
    0 and the others where they were, and misses; projected, rotor 0 stays at its bound and the
    others make up part of the cut, so that the linear model's forecast of the mean lands nearer
    the goal in the tolerances' metric (seen: 0.55 of the clipped miss)."""
    rng = np.random.default_rng(4)
    G = rng.normal(size=(12, 6))
    U, Z = hover_problem(rng, G)
    goal = G @ np.array([-1.0, 4.1, 4.1, 4.1, 4.1, 4.1])     # out of range
    rho = np.full(12, 0.01)
    with jax.enable_x64(True):
        args = tuple(map(jnp.asarray, (U, Z, goal, rho)))
        kw = dict(ctrl_lo=jnp.zeros(6), ctrl_hi=jnp.full(6, 10.0))
        clip = np.asarray(empc_update(*args, **kw)).mean(axis=0)
        project = np.asarray(empc_update(*args, bounds="project", **kw)).mean(axis=0)
    assert np.all(project >= 0.0) and np.all(project <= 10.0)
    assert project[0] < 1e-3 and np.abs(project[1:] - clip[1:]).max() > 0.3
    miss = lambda u: np.sum(((G @ u - goal) / rho) ** 2)      # noqa: E731
    assert miss(project) < 0.7 * miss(clip), (miss(project), miss(clip))


def test_actuator_basis_adds_the_allocation_null_space_at_the_same_scale():
    """On the hexarotor the six directions are the four wrench ones (unchanged) and two that move
    no wrench (B_c N = 0 to 1e-12 of B_c's size), orthogonal, of the wrench ones' mean norm; on
    the quadrotor the basis is the wrench basis itself."""
    hexa = analyse(HEXAROTOR)
    B_c, P = hexa.allocation[CONTROLLED], hexa.perturbation
    full = actuator_basis(P, B_c)
    assert full.shape == (6, 6)
    np.testing.assert_array_equal(full[:, :4], P)
    null = full[:, 4:]
    assert np.abs(B_c @ null).max() <= 1e-12 * np.abs(B_c).max() * np.abs(null).max()
    scale = np.linalg.norm(P, axis=0).mean()
    np.testing.assert_allclose(null.T @ null, scale ** 2 * np.eye(2), rtol=1e-12, atol=1e-15)
    assert np.linalg.matrix_rank(full) == 6
    quad = analyse()
    assert actuator_basis(quad.perturbation, quad.allocation[CONTROLLED]) is quad.perturbation


@pytest.mark.parametrize("options, needle", [
    ({"posterior_bounds": "project", "rho_basis": "authors"}, "posterior_bounds project"),
    ({"posterior_bounds": "box"}, "posterior_bounds"),
    ({"perturbation_basis": "rotors"}, "perturbation_basis"),
])
def test_bad_bounds_and_basis_options_are_refused(options, needle):
    import dataclasses

    from empc_mj.controllers import controller_params
    from empc_mj.errors import UserError
    from empc_mj.scenarios import default_config
    cfg = dataclasses.replace(default_config("hexa-rotor-out"), controller_options=options)
    with pytest.raises(UserError, match=needle):
        controller_params(cfg.validated())
