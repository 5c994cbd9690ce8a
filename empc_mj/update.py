"""The EMPC update: the posterior control ensemble from the forecast's terminal errors.

This is the whole algorithm of Yamaguchi & Ravela, "Multirotor Ensemble Model Predictive
Control I", section "Ensemble Control"; everything else in the package feeds it or applies it.
"""

from __future__ import annotations

import jax
import jax.scipy.linalg
import jax.numpy as jnp
import numpy as np

from .bounds import box_projection, posterior_covariance
from .linalg import spd_solve

UNROLLED_MAX = 12   # the Gram solve is unrolled (linalg.spd_solve) up to this many variables


def empc_update(U, Z_hat, z_goal, rho, *, angle_mask=None, key=None, perturb_goals=False,
                svd_rtol=0.0, ctrl_lo=None, ctrl_hi=None, method="svd", rho_basis="variables",
                bounds="clip"):
    r"""Posterior control ensemble U+ from prior U and forecast Z_hat (pure, jit-able).

    The performance index (paper, "Ensemble Control") is

        J(u) = 1/2 (z - G_N(x_0, u))^T C_zz^{-1} (z - G_N(x_0, u))
             + 1/2 (u - u_bar)^T C_uu^{-1} (u - u_bar),

    and each member moves by the ensemble gain (paper's per-member update, Eq. "enseq"):

        u+_e = u_e + C_uz (C_zz_hat + C_zz)^{-1} (z_e - z_hat_e),

    with the unbiased sample covariances C_uz = U~ Z~^T / (E-1), C_zz_hat = Z~ Z~^T / (E-1).
    Written for the whole ensemble this is U+ = U M_N (Eq. "enscontroller"), computed here in the
    square-root form (Eq. "ensvd"), generalised from C_zz = rho^2 I to C_zz = diag(rho_i^2) by
    whitening: with S = diag(1/rho) Z~ / sqrt(E-1) = W Sigma V^T (thin SVD) and whitened
    innovations D = diag(1/rho)(Z - Z_hat),

        U+ = U + U~/sqrt(E-1) V Sigma (Sigma^2 + I)^{-1} W^T D.

    No covariance matrix is formed and no Python loop runs over members.

    Args:
      U: (E, nu) prior control ensemble (one member per row).
      Z_hat: (E, O) forecast performance variables at the horizon, z_hat_e = G_N(x_0, u_e).
      z_goal: (O,) the goal z_N.
      rho: (O,) per-variable tolerances, C_zz = diag(rho^2).
      angle_mask: (O,) bool, variables whose differences are wrapped to (-pi, pi].
      key: PRNG key, needed only with ``perturb_goals``.
      perturb_goals: use perturbed goals z_e ~ N(z, C_zz) (paper: "perturbed performance
        variables"); otherwise z_e = z for every member.
      svd_rtol: drop singular values below ``svd_rtol * Sigma_max`` (paper: "one may truncate
        the eigenspectrum"); 0 keeps them all.
      ctrl_lo, ctrl_hi: (nu,) actuator bounds; the posterior is clipped to them.
      method: "svd" (the paper's square-root form) or "gram", the same gain from the small
        (O, O) matrix S^T S = W Sigma^2 W^T: V Sigma (Sigma^2 + I)^{-1} W^T =
        S (S^T S + I)^{-1}, so U+ = U + D (S^T S + I)^{-1} S^T A, one (O, O) Cholesky solve
        (``linalg.spd_solve``, unrolled); with ``svd_rtol`` the truncation needs the spectrum,
        taken from the eigendecomposition of S^T S. Identical in exact arithmetic; far cheaper
        than a tall SVD on GPUs and at large E. Forming S^T S squares the spectrum: float32
        round-off is ~1e-7 Sigma_max^2 on it, which the SVD form avoids (it matters once
        Sigma_max approaches ~1e3, i.e. a forecast spread of ~1e3 rho).
      rho_basis: "variables" (the paper's C_zz = diag(rho^2) on the performance variables) or
        "authors", the authors' reference code: the thin SVD of the unwhitened anomalies
        Z~ / sqrt(E-1) = V Sigma W^T, and rho_i^2 added to the i-th squared singular value,
        U+ = U + U~/sqrt(E-1) V Sigma (Sigma^2 + diag(rho_i^2))^{-1} W^T (Z - Z_hat): rho_i
        weights the i-th direction of spread (ordered by size), not the i-th variable. With
        equal rho_i the two are the same update; with unequal ones the authors' is a rotated
        weighting (why their relaxed waypoint lap completes). SVD only.
      bounds: "clip" (each member clipped to [ctrl_lo, ctrl_hi]) or "project": first the
        members are shifted together so that their mean is the posterior's most probable
        command inside the range (``bounds.box_projection``: the Kalman step projected in the
        posterior covariance's metric, so that a command cut off at its bound is made up by
        those the posterior couples it with), then clipped. Identical while the mean's step
        stays inside the range. Needs ``rho_basis`` "variables".

    Returns:
      (E, nu) posterior control ensemble U+.
    """
    S = whitened_anomalies(Z_hat, rho, angle_mask)                 # (E, O)
    A = (U - U.mean(axis=0)) / jnp.sqrt(U.shape[0] - 1.0)          # (E, nu) control anomalies
    D = _wrapped(z_goal - Z_hat, angle_mask) / rho                  # (E, O) whitened innovations
    if perturb_goals:
        D = D + jax.random.normal(key, D.shape, D.dtype)            # z_e = z + rho * eps_e

    if rho_basis == "authors":
        if method != "svd":
            raise ValueError("rho_basis 'authors' pairs rho with the SVD's directions: svd only")
        S = whitened_anomalies(Z_hat, jnp.ones_like(rho), angle_mask)   # (E, O) unwhitened
        D = D * rho                                                  # (E, O) unwhitened
        V, sig, Wt = jnp.linalg.svd(S, full_matrices=False)        # sig descending, (k,)
        tol = rho[:sig.shape[0]]                                    # rho_i with the i-th
        gain = sig / (sig ** 2 + tol ** 2)
        if svd_rtol > 0.0:
            gain = jnp.where(sig > svd_rtol * sig[0], gain, 0.0)
        U_post = U + ((D @ Wt.T) * gain) @ (V.T @ A)                # (E, nu)
    elif rho_basis != "variables":
        raise ValueError(f"unknown rho_basis {rho_basis!r}")
    elif method == "svd":
        V, sig, Wt = jnp.linalg.svd(S, full_matrices=False)        # S = V diag(sig) Wt
        gain = sig / (sig ** 2 + 1.0)                               # Sigma (Sigma^2 + I)^{-1}
        if svd_rtol > 0.0:
            gain = jnp.where(sig > svd_rtol * sig[0], gain, 0.0)
        # (M_N - I)^T A without forming the (E, E) message: O(E * O) memory at any E.
        U_post = U + ((D @ Wt.T) * gain) @ (V.T @ A)                # (E, nu)
    elif method == "gram" and svd_rtol > 0.0:
        lam, W = jnp.linalg.eigh(S.T @ S)                           # Sigma^2, W (ascending)
        inv = jnp.where(lam > svd_rtol ** 2 * lam[-1], 1.0 / (lam + 1.0), 0.0)
        U_post = U + ((D @ W) * inv) @ (W.T @ (S.T @ A))            # (E, nu)
    elif method == "gram":
        G = S.T @ S + jnp.eye(S.shape[1], dtype=S.dtype)            # (O, O) = W (Sigma^2+I) W^T
        if S.shape[1] <= UNROLLED_MAX:
            U_post = U + D @ spd_solve(G, S.T @ A)                  # (E, nu)
        else:    # a stacked trajectory objective: an unrolled O^3 solve would not compile
            U_post = U + D @ jax.scipy.linalg.solve(G, S.T @ A, assume_a="pos")
    else:
        raise ValueError(f"unknown method {method!r}")
    if bounds == "project":
        if rho_basis != "variables" or ctrl_lo is None or ctrl_hi is None:
            raise ValueError("bounds 'project' needs both bounds and rho_basis 'variables'")
        u_bar = U.mean(axis=0)                                      # (n,) inside the range
        step = U_post.mean(axis=0) - u_bar                          # (n,) the Kalman step
        inside = box_projection(step, posterior_covariance(A, S), ctrl_lo - u_bar,
                                ctrl_hi - u_bar)
        U_post = U_post + (inside - step)                           # (E, n)
    elif bounds != "clip":
        raise ValueError(f"unknown bounds {bounds!r}")
    if ctrl_lo is not None or ctrl_hi is not None:
        U_post = jnp.clip(U_post, ctrl_lo, ctrl_hi)
    return U_post


def finite_members(U, Z_hat):
    """(U, Z_hat, keep): every member whose command or forecast is not finite replaced by the
    kept members' mean, and the mask (E,) of the members kept (pure, jit-able).

    A replaced member has zero anomalies, so it adds nothing to the sums in ``empc_update``,
    which still divide by E - 1: with E_k members kept, C_uz and C_zz are the kept ensemble's
    times c = (E_k - 1)/(E - 1), and the gain c C_uz (c C_zz + C_vv)^-1 is the kept ensemble's
    own with the tolerance rho widened by 1/sqrt(c) (at most sqrt(2) while over half remain).
    The replaced member itself moves as the mean does.
    """
    keep = jnp.all(jnp.isfinite(Z_hat), axis=1) & jnp.all(jnp.isfinite(U), axis=1)   # (E,)
    return kept_mean_filled(U, keep), kept_mean_filled(Z_hat, keep), keep


def kept_mean_filled(X, keep):
    """X (E, n) with the rows where ``keep`` (E,) is False replaced by the kept rows' mean."""
    mean = jnp.where(keep[:, None], X, 0.0).sum(axis=0) / jnp.maximum(keep.sum(), 1)
    return jnp.where(keep[:, None], X, mean)


def trajectory_update(U, Z_hat, goals, rho, indicators=None, *, angle_mask=None, **options):
    r"""The trajectory-tracking update U+ = U M^traj from every period's forecast (pure).

    The paper's fixed-interval controller ("Finite-Interval Trajectory Tracking Controller")
    specifies z_n over the horizon (0, N] where the indicator o_n = 1 and combines the
    per-period updates, U^traj = U prod_n M_n^sel (M_n^sel = M_n if o_n = 1, else I). Here the
    periods' performance variables are stacked into one vector, the batch form of the same
    Bayesian update: with Z^s = [Z_n]_{o_n = 1} (E, O |o|), z^s = [z_n]_{o_n = 1} and
    C_zz^s = blockdiag(diag(rho^2), ...), the objective

        J(u) = 1/2 sum_{n: o_n = 1} (z_n - G_n(x_0, u))^T C_zz^{-1} (z_n - G_n(x_0, u))
             + 1/2 (u - u_bar)^T C_uu^{-1} (u - u_bar)

    is the terminal one of ``empc_update`` on the stacked variables, so

        u+_e = u_e + C_uz^s (C_zz_hat^s + C_zz^s)^{-1} (z^s - z_hat^s_e),

    one solve on S^s = diag(1/rho^s) Z~^s / sqrt(E-1) (E, O |o|), in the Gram form (the SVD's
    gain identically, ``empc_update``'s ``method="gram"``; ``svd_rtol`` from its spectrum).
    For a linear map u -> z_n and exact (square-root) per-period updates that carry each later
    period's forecast through the earlier updates (Z_m <- Z_m M_n, the smoother's sequential
    form), the product and the stack are the same posterior, independent observations being
    assimilable in any grouping; the stack needs no (E, E) message and no order. With the
    single indicator o = (0, ..., 0, 1) it is ``empc_update`` on the terminal state, bit for
    bit.

    Args:
      U: (E, nu) prior control ensemble (with control knots, the knots flattened: (E, K nu)).
      Z_hat: (E, N, O) forecast performance variables at the end of each period.
      goals: (N, O) the reference z_n at the end of each period.
      rho: (O,) per-variable tolerances, the same in every period.
      indicators: N flags o_n (Python bools or 0/1, static); None: every period.
      angle_mask: (O,) bool, wrapped variables; ``options`` go to ``empc_update``.

    Returns:
      (E, nu) posterior control ensemble.
    """
    E, N, O = Z_hat.shape
    keep = np.asarray([n for n in range(N) if indicators is None or indicators[n]])  # static
    if len(keep) == 1:                                                # M^term, as it is
        return empc_update(U, Z_hat[:, keep[0]], goals[keep[0]], rho, angle_mask=angle_mask,
                           **options)
    if len(keep) < N:
        Z_hat, goals = Z_hat[:, keep], goals[keep]
    stack = lambda a: None if a is None else jnp.tile(jnp.asarray(a), len(keep))  # noqa: E731
    if options.get("method", "svd") == "svd":
        # XLA's CPU SVD of a (100, 48) stack took 30-70 ms against 1.3 ms for the eigensolver
        # of its 48 x 48 Gram matrix (2 loaded cores): the same gain from the Gram form.
        options = {**options, "method": "gram"}
    return empc_update(U, Z_hat.reshape(E, len(keep) * O), goals.reshape(len(keep) * O),
                       stack(rho), angle_mask=stack(angle_mask), **options)   # (E, nu)


def trajectory_product_update(U, Z_hat, goals, rho, indicators=None, *, angle_mask=None,
                              key=None, ctrl_lo=None, ctrl_hi=None, **options):
    r"""The paper's product form of the trajectory update, U^traj = U prod_n M_n^sel (pure).

    The periods are taken in order; period n's update M_n (``empc_update`` toward z_n) moves the
    controls and every period's forecast alike, the later periods' forecasts being carried
    through the earlier updates as a smoother carries its states:

        X = [U, Z_1, ..., Z_N] (E, nu + N O),
        X <- X + D_n (S_n^T S_n + I)^{-1} S_n^T X~ / sqrt(E-1)

    for each n with o_n = 1, with S_n, D_n the whitened anomalies and innovations of the current
    Z_n; the posterior is then clipped to the actuator range. With member-wise innovations (no
    perturbed goals) each update shrinks the anomalies by (I - K_n G_n), so the spread a later
    period sees is (I - K G) P (I - K G)^T, smaller than the Kalman posterior's by K R K^T:
    the product equals the stack (``trajectory_update``) with one period indicated and departs
    from it with several, its later periods weighing less. Arguments as ``trajectory_update``.
    """
    E, N, O = Z_hat.shape
    nu = U.shape[1]
    X = jnp.concatenate([U, Z_hat.reshape(E, N * O)], axis=1)         # (E, nu + N O)
    for n in range(N):                                                # static, at trace
        if indicators is not None and not indicators[n]:
            continue                                                  # M_n^sel = I
        Zn = X[:, nu + n * O:nu + (n + 1) * O]                        # (E, O), as carried
        step_key = None if key is None else jax.random.fold_in(key, n)
        X = empc_update(X, Zn, goals[n], rho, angle_mask=angle_mask, key=step_key, **options)
    U_post = X[:, :nu]
    if ctrl_lo is not None or ctrl_hi is not None:
        U_post = jnp.clip(U_post, ctrl_lo, ctrl_hi)
    return U_post


def whitened_anomalies(Z_hat, rho, angle_mask=None):
    """S = diag(1/rho) Z~ / sqrt(E-1), (E, O): the forecast spread in units of the tolerance.

    Its singular values measure how well the ensemble resolves each direction of the goal: the
    update corrects a fraction sigma^2 / (sigma^2 + 1) of the error along a direction with
    singular value sigma, so values near or below 1 mean a weak gain there.
    """
    # Anomalies about member 0 first, so an ensemble straddling +-pi stays contiguous.
    dZ = _wrapped(Z_hat - Z_hat[0], angle_mask)
    return (dZ - dZ.mean(axis=0)) / rho / jnp.sqrt(Z_hat.shape[0] - 1.0)


def whitened_gram(Z_hat, rho, angle_mask=None):
    """S^T S (O, O) of ``whitened_anomalies``: its eigenvalues are the squared whitened singular
    values, the cycle's gain-health diagnostic (``weakest_singular`` reads it on the host)."""
    S = whitened_anomalies(Z_hat, rho, angle_mask)                 # (E, O)
    return S.T @ S                                                  # (O, O)


def weakest_singular(gram, k):
    """The k-th largest whitened singular value (k = the perturbed directions) from
    ``whitened_gram`` (O, O), in NumPy on the host: a float; for a stack (..., O, O) of them,
    an array (...) from one batched solve (the closed loop's, at the end of a run).

    On the host because a 12 x 12 eigensolver inside the compiled cycle is a cuSOLVER call that
    costs ~0.6 ms on an H100 (a third of the cycle), against ~10 us in LAPACK here. Float32
    round-off in the device's Gram matrix is ~1e-7 of its largest eigenvalue, so values near 1
    (where the gain sigma^2 / (sigma^2 + 1) halves) are resolved to ~1 % while sigma_max <~ 1e3.
    A matrix with a non-finite entry (a member's forecast blew up) gives NaN.
    """
    gram = np.asarray(gram, dtype=np.float64)
    finite = np.isfinite(gram).all(axis=(-2, -1))    # LAPACK: garbage from NaN, an error from inf
    lam = np.linalg.eigvalsh(np.where(finite[..., None, None], gram, 0.0))   # ascending Sigma^2
    O = lam.shape[-1]
    s = np.where(finite, np.sqrt(np.maximum(lam[..., O - min(k, O)], 0.0)), np.nan)
    return float(s) if s.ndim == 0 else s


def relinearised_outcomes(U0, U, Z, angle_mask=None):
    r"""The outcomes Z of the ensemble U = U0 + (u_i - u_bar0), the prior's members moved to
    the iterate u_i, carried back to the prior members along the ensemble's own linearisation:

        Z0_e = Z_e + (u_bar0 - u_i) H^T,   H^T = (U~^T U~ + eps I)^{-1} U~^T Z~   (least squares),

    so that one ``empc_update`` of U0 with Z0 is the Gauss-Newton step of the performance index J
    about u_i, with the prior's C_uu and the Jacobian H taken at u_i (the iterative ensemble
    Kalman smoother's form, Sakov, Oliver and Bertino 2012):

        u+ = u_bar0 + K_i (z - G(u_i) - H (u_bar0 - u_i)),   K_i = C_uu H^T (H C_uu H^T + C_zz)^-1.

    For a forecast linear in the commands Z0 = G(U0): the step is the first update again.

    Args:
      U0: (E, n) the cycle's prior members; U: (E, n) the members forecast, U0 moved (and
        clipped to the actuator range); Z: (E, ...) their forecast, any trailing shape.
      angle_mask: (...) bool, Z's variables whose differences wrap to (-pi, pi].
    Returns Z0, Z's shape.
    """
    E = Z.shape[0]
    flat = Z.reshape(E, -1)                                                  # (E, O)
    mask = None if angle_mask is None else jnp.broadcast_to(angle_mask, Z.shape[1:]).reshape(-1)
    dZ = _wrapped(flat - flat[0], mask)
    Zt = dZ - dZ.mean(axis=0)                                                # (E, O)
    Ut = U - U.mean(axis=0)                                                  # (E, n)
    # A command direction the prior never perturbs (a vehicle with more rotors than wrench
    # components, ``Vehicle.perturbation``) has no anomaly: a ridge of 100 ulp of the mean
    # diagonal keeps the solve positive definite and gives that direction no sensitivity.
    M = Ut.T @ Ut                                                            # (n, n)
    ridge = 100 * jnp.finfo(M.dtype).eps * jnp.trace(M) / M.shape[0] + jnp.finfo(M.dtype).tiny
    M = M + ridge * jnp.eye(M.shape[0], dtype=M.dtype)
    Ht = (spd_solve(M, Ut.T @ Zt) if M.shape[0] <= UNROLLED_MAX
          else jax.scipy.linalg.solve(M, Ut.T @ Zt, assume_a="pos"))         # (n, O)
    shift = U0.mean(axis=0) - U.mean(axis=0)                                 # (n,)
    return (flat + shift @ Ht).reshape(Z.shape)


def _wrapped(d, angle_mask):
    if angle_mask is None:
        return d
    return jnp.where(angle_mask, jnp.pi - jnp.mod(jnp.pi - d, 2 * jnp.pi), d)
