"""Trajectory tracking: the stacked update (empc_mj.update.trajectory_update) against explicit
covariances in float64, its single-indicator case against the terminal update bit for bit, and
one closed-loop acceptance run of a circle.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from empc_mj.cli import main
from empc_mj.state import ANGLE_MASK
from empc_mj.update import empc_update, trajectory_update

E, NU, N, O = 40, 4, 5, 12


def linear_periods(rng):
    """A linear map per period, z_n = G_n u + c_n, an ensemble U (E, NU), its forecasts
    (E, N, O), reachable goals (N, O) and unequal tolerances (O,)."""
    G = rng.normal(size=(N, O, NU))
    c = rng.normal(size=(N, O))
    U = 4.905 + 0.3 * rng.normal(size=(E, NU))
    Z = np.einsum("noj,ej->eno", G, U) + c
    goals = np.einsum("noj,j->no", G, 4.905 + 0.3 * rng.normal(size=NU)) + c
    rho = np.geomspace(0.05, 0.4, O)[rng.permutation(O)]
    return U, Z, goals, rho


def explicit_reference(U, Z, goals, rho, keep):
    """u+_e = u_e + C_uz (C_zz_hat + C_zz)^-1 (z - z_hat_e), all periods in ``keep`` stacked,
    with the sample covariances and the block-diagonal C_zz written out."""
    Zs = Z[:, keep].reshape(len(U), -1)
    zs = goals[keep].reshape(-1)
    Ut, Zt = U - U.mean(0), Zs - Zs.mean(0)
    C_uz, C_zz_hat = Ut.T @ Zt / (len(U) - 1), Zt.T @ Zt / (len(U) - 1)
    C_zz = np.diag(np.tile(rho, len(keep)) ** 2)
    return U + (zs - Zs) @ np.linalg.solve(C_zz_hat + C_zz, C_uz.T)


@pytest.mark.parametrize("indicators", [None, (1, 0, 1, 0, 1), (0, 1, 1, 0, 0)])
@pytest.mark.parametrize("method", ["svd", "gram"])
def test_stacked_update_is_the_explicit_covariance_update(rng, indicators, method):
    U, Z, goals, rho = linear_periods(rng)
    keep = [n for n in range(N) if indicators is None or indicators[n]]
    with jax.enable_x64(True):
        got = np.asarray(trajectory_update(jnp.asarray(U), jnp.asarray(Z), jnp.asarray(goals),
                                           jnp.asarray(rho), indicators, method=method))
    want = explicit_reference(U, Z, goals, rho, keep)
    # float64 (eps 2e-16) through an SVD or Cholesky of a problem conditioned ~1e4 (rho spans 8x,
    # the spread ~0.3 / 0.05): errors ~1e-11 of the correction; 1e-9 leaves room, not bugs.
    assert np.linalg.norm(got - want) <= 1e-9 * np.linalg.norm(want - U)


def test_single_indicator_is_the_terminal_update(rng):
    U, Z, goals, rho = linear_periods(rng)
    U, Z, goals, rho = (jnp.asarray(a, jnp.float32) for a in (U, Z, goals, rho))
    mask = jnp.asarray(ANGLE_MASK)
    got = trajectory_update(U, Z, goals, rho, (0, 0, 0, 0, 1), angle_mask=mask)
    assert np.array_equal(got, empc_update(U, Z[:, -1], goals[-1], rho, angle_mask=mask))


def test_angles_wrap_in_every_period(rng):
    """A yaw goal across +-pi from the forecast is a small error, not 2 pi, in each period."""
    U, Z, goals, rho = linear_periods(rng)
    with jax.enable_x64(True):
        args = [jnp.asarray(a) for a in (U, Z, goals, rho)]
        base = trajectory_update(*args, angle_mask=jnp.asarray(ANGLE_MASK))
        shifted = goals.copy()
        shifted[:, 5] += 2 * np.pi
        turned = trajectory_update(args[0], args[1], jnp.asarray(shifted), args[3],
                                   angle_mask=jnp.asarray(ANGLE_MASK))
    np.testing.assert_allclose(turned, base, rtol=0, atol=1e-9)


@pytest.fixture(scope="module")
def circle_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "circle"
    assert main(["run", "circle", "--duration", "12", "--out", str(out), "-q",
                 "--no-record"]) == 0
    with np.load(out / "trajectory.npz") as f:
        traj = {k: f[k] for k in f.files}
    return traj, json.loads((out / "metrics.json").read_text())


def test_circle_is_tracked(circle_run):
    """The ``circle`` scenario (2 s horizon, 8 knots, every period against the reference),
    12 s. Measured, seeds 0, 1, 2: RMS 4.83 / 5.06 / 5.33 mm and max 14.1 / 14.6 / 15.4 mm from
    the end of the first lap (the tail of the catching up from rest: the error falls tenfold
    every ~2.5 s), 0.41 / 0.46 / 0.51 mm over the last 2 s. The held command over climb's 1 s
    horizon gave 172 mm (docs/tracking.md). Bounds ~15 % above the seeds: a regression of the
    update, the knots or the goals fails them by far; round-off moves a run as a seed does."""
    traj, m = circle_run
    assert m["tracking_from_s"] == 6.0
    assert m["tracking_rms_m"] < 0.006 and m["tracking_max_m"] < 0.018
    err = np.linalg.norm(traj["state"][:, :3] - traj["goal"][:, :3], axis=1)
    assert err[-8:].max() < 0.0006
    assert m["status"] == "ok" and m["mujoco_warnings"] == 0
    # the rows' goal is the reference at each cycle: on the circle of radius 1 m about (0, 0, 1)
    g = traj["goal"]
    np.testing.assert_allclose(np.linalg.norm(g[:, :2], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(g[:, 2], 1.0)


def sequential_reference(U, Z, goals, rho, keep):
    """The product of per-period updates written out: for each period in order, the Kalman
    form with explicit sample covariances moving [U, Z_1..Z_N] together."""
    X = np.concatenate([U, Z.reshape(len(U), -1)], axis=1)
    for n in keep:
        Zn = X[:, NU + n * O:NU + (n + 1) * O]
        Xt, Zt = X - X.mean(0), Zn - Zn.mean(0)
        C_xz, C_zz_hat = Xt.T @ Zt / (len(U) - 1), Zt.T @ Zt / (len(U) - 1)
        X = X + (goals[n] - Zn) @ np.linalg.solve(C_zz_hat + np.diag(rho ** 2), C_xz.T)
    return X[:, :NU]


@pytest.mark.parametrize("indicators", [None, (0, 1, 0, 1, 1)])
def test_product_form_is_the_sequence_of_period_updates(rng, indicators):
    from empc_mj.update import trajectory_product_update
    U, Z, goals, rho = linear_periods(rng)
    keep = [n for n in range(N) if indicators is None or indicators[n]]
    with jax.enable_x64(True):
        got = np.asarray(trajectory_product_update(
            *(jnp.asarray(a) for a in (U, Z, goals, rho)), indicators))
    want = sequential_reference(U, Z, goals, rho, keep)
    assert np.linalg.norm(got - want) <= 1e-9 * np.linalg.norm(want - U)   # as the stack's
    stacked = explicit_reference(U, Z, goals, rho, keep)
    # not the stack with several periods: the later periods see a contracted spread
    assert np.linalg.norm(got - stacked) > 1e-3 * np.linalg.norm(stacked - U)
