"""The estimator's analysis: an ensemble transform Kalman filter (ETKF) in square-root form
(or, with ``method="cholesky"``, the ensemble square-root filter in Andrews' form).

The sibling of ``update.empc_update``: the same whitened anomalies and SVD (or Gram) algebra of
the paper's section "Ensemble Model Predictive Control" ("Square-root Forms", Eq. "ensvd"), here
conditioning the augmented ensemble [x_e, theta_e] (``ensemble_model``) on a measurement instead
of the controls on a goal. The ensemble, its forecast and the parameter registry live in
``ensemble_model`` and are re-exported here: ``init``, ``forecast``, ``analyse`` are the
estimator.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .ensemble_model import (EnsembleState, forecast, init, make_member_step,  # noqa: F401
                             physical, random_walk)
from .estimation_settings import (NOMINAL, OBSERVE, PARAMETERS, PHYSICAL,  # noqa: F401
                                  EstimatorParams)
from .errors import UserError
from .linalg import cholesky, solve_lower, solve_upper
from .state import ANGLE_MASK, wrap_angle



def observed(observe: str) -> int:
    """The observation's dimension m for ``observe``; a bad name is one ``UserError`` line."""
    if observe not in OBSERVE:
        raise UserError(f"observe must be one of {', '.join(OBSERVE)}, got {observe!r}")
    return OBSERVE[observe]


def _wrap(d, mask):
    return jnp.where(mask, wrap_angle(d), d)


def _augmented(state: EnsembleState):
    """Z (E, n) = [members, theta], n = 12 + P, and its angle mask (n,)."""
    Z = jnp.concatenate([state.members, state.theta], axis=1)
    mask = np.concatenate([ANGLE_MASK, np.zeros(state.theta.shape[1], bool)])
    return Z, mask


def ensemble_mean(state: EnsembleState):
    """(mean state (12,), mean parameters (P,)); angles averaged as differences from member 0
    (wrapped), so an ensemble straddling +-pi averages to its middle, not to 0."""
    Z, mask = _augmented(state)
    z = Z[0] + _wrap(Z - Z[0], mask).mean(axis=0)
    z = _wrap(z, mask)
    return z[:12], z[12:]


def mean_and_anomalies(state: EnsembleState):
    """(z_bar (n,), A (E, n)): the augmented mean and the anomalies A = (Z - z_bar) / sqrt(E-1),
    angles as wrapped differences, so that A^T A is the ensemble's sample covariance."""
    Z, mask = _augmented(state)
    dZ = _wrap(Z - Z[0], mask)                                      # (E, n) contiguous angles
    z_bar = Z[0] + dZ.mean(axis=0)
    A = (dZ - dZ.mean(axis=0)) / jnp.sqrt(Z.shape[0] - 1.0)
    return z_bar, A


def analyse(state: EnsembleState, measurement, obs_noise_std, observe: str = "state",
            key=None, *, inflation: float = 1.0, method: str = "svd"):
    r"""The posterior ensemble given ``measurement`` y, and the NIS (pure, jit-able).

    The observation is y = H z + v, v ~ N(0, R), R = diag(r^2), H selecting the first m
    variables of z = [x, theta] (``observe``: "state", m = 12, or "pose", m = 6). With the
    anomalies A (E, n) (``mean_and_anomalies``, times ``inflation``), the observed anomalies
    whitened by the noise std and the whitened innovation of the ensemble mean,

        S = H A / r  (E, m),      d = (y - H z_bar) / r  (m,)   (attitude wrapped to (-pi, pi]),

    the Kalman update in the ensemble's space (the ETKF, Bishop et al. 2001; Hunt et al. 2007) is

        z_bar+ = z_bar + A^T (I + S S^T)^{-1} S d,      A+ = (I + S S^T)^{-1/2} A,

    which, with P = A^T A, is the Kalman filter's z_bar + K (y - H z_bar), K = P H^T (H P H^T +
    R)^{-1}, and P+ = (I - K H) P. In the square-root form of the paper (Eq. "ensvd"), with the
    thin SVD S = V Sigma W^T,

        z_bar+ = z_bar + A^T V Sigma (Sigma^2 + I)^{-1} W^T d,
        A+     = A + V ((Sigma^2 + I)^{-1/2} - I) V^T A,

    no covariance is formed. The transform is the symmetric square root: the columns of V lie
    in the span of S, whose columns sum to zero over members (S^T 1 = 0), so 1^T A+ = 1^T A = 0:
    the posterior anomalies keep a zero mean and z_bar+ stays the members' mean. ``method=
    "gram"`` takes the same from the (m, m) eigendecomposition S^T S = W Lambda W^T, with
    S (I + S^T S)^{-1} = V Sigma (Sigma^2 + I)^{-1} W^T and V f(Sigma) V^T = S W f Lambda^{-1}
    W^T S^T; its factor ((1 + lambda)^{-1/2} - 1) / lambda = -1 / (sqrt(1 + lambda)
    (1 + sqrt(1 + lambda))) is finite at lambda = 0 (no small singular value is divided by).

    ``method="cholesky"`` is the ensemble square-root filter in Andrews' (1968) form, with the
    lower Cholesky factor I + S^T S = L L^T (m, m), unrolled (``linalg``) so that no solver is
    called:

        z_bar+ = z_bar + A^T S L^{-T} L^{-1} d,      A+ = A - S (L + I)^{-T} L^{-1} S^T A.

    Its transform T = I - S (L + I)^{-T} L^{-1} S^T has T^T T = (I + S S^T)^{-1}, the same
    posterior covariance, and 1^T T = 1^T (S^T 1 = 0), the same mean; it is not symmetric, so
    the members come out rotated against the symmetric transform's (the same ensemble up to an
    orthogonal Omega with Omega 1 = 1). Each pivot of I + S^T S is at least 1, its smallest
    eigenvalue, and is held there against round-off.

    The normalised innovation squared of the ensemble mean,

        NIS = (y - H z_bar)^T (H P H^T + R)^{-1} (y - H z_bar) = d^T (S^T S + I)^{-1} d
            = sum_i (w_i^T d)^2 / (sigma_i^2 + 1) + |(I - W W^T) d|^2 = |L^{-1} d|^2,

    is chi^2 with m degrees of freedom when the forecast's spread is right (``nis_band``).

    Attitude is the paper's ZYX Euler angles, updated as a vector about the ensemble's mean with
    wrapped differences: sound while the spread is small and pitch keeps away from +-pi/2 (the
    state's own singularity, where its Euler rates blow up).

    ``key`` (optional) applies a random mean-preserving rotation A+ <- Omega A+, Omega
    orthogonal with Omega 1 = 1 (Sakov & Oke 2008): the same mean and covariance, the members
    redistributed, which keeps outliers from building up over many analyses. It costs two
    (E, E) QR factorisations; None (the default) is the deterministic symmetric transform.

    Args:
      state: the forecast (prior) ensemble, ``EnsembleState`` (E, 12) and (E, P).
      measurement: (m,) the measured variables, in the paper's state's order.
      obs_noise_std: (m,) or scalar, r.
      observe: "state" or "pose".
      key: PRNG key for the random rotation, or None.
      inflation: multiplies the prior anomalies (>= 1 counters an overconfident forecast).
      method: "svd", "gram" or "cholesky".

    Returns:
      (posterior ``EnsembleState``, NIS scalar).
    """
    m = observed(observe)
    z_bar, A = mean_and_anomalies(state)                              # (n,), (E, n)
    A = A * inflation
    E, n = A.shape
    mask = np.concatenate([ANGLE_MASK, np.zeros(n - 12, bool)])
    r = jnp.broadcast_to(jnp.asarray(obs_noise_std, A.dtype), (m,))
    y = jnp.asarray(measurement, A.dtype)
    S = A[:, :m] / r                                                  # (E, m)
    d = _wrap(y - z_bar[:m], mask[:m]) / r                            # (m,)

    if method == "svd":
        V, sig, Wt = jnp.linalg.svd(S, full_matrices=False)          # (E, k), (k,), (k, m)
        wd = Wt @ d                                                   # (k,)
        z_post = z_bar + (V @ (sig / (sig ** 2 + 1.0) * wd)) @ A      # (n,)
        A_post = A + V @ ((1.0 / jnp.sqrt(sig ** 2 + 1.0) - 1.0)[:, None] * (V.T @ A))
        # NIS as a sum of positive terms (no cancellation of |d|^2 against the resolved part,
        # which costs float32 ~1e-7 sigma_max^2): the span of W, and d's part outside it (zero
        # when E > m, round-off aside).
        nis = jnp.sum(wd ** 2 / (sig ** 2 + 1.0)) + jnp.sum((d - wd @ Wt) ** 2)
    elif method == "gram":
        lam, W = jnp.linalg.eigh(S.T @ S)                             # (m,), (m, m)
        lam = jnp.maximum(lam, 0.0)                                   # round-off below 0
        wd = W.T @ d                                                  # (m,)
        SW = S @ W                                                    # (E, m) = V Sigma
        z_post = z_bar + (SW @ (wd / (1.0 + lam))) @ A
        root = jnp.sqrt(1.0 + lam)
        A_post = A - SW @ ((1.0 / (root * (1.0 + root)))[:, None] * (SW.T @ A))
        nis = jnp.sum(wd ** 2 / (1.0 + lam))
    elif method == "cholesky":
        L, rl = cholesky(jnp.eye(m, dtype=A.dtype) + S.T @ S, pivot_floor=1.0)
        w = solve_lower(L, rl, d)                                     # m scalars, L^{-1} d
        gain = jnp.stack(solve_upper(L, rl, w))                       # (m,) (I + S^T S)^{-1} d
        z_post = z_bar + (S @ gain) @ A
        shifted = [1.0 / (L[j][j] + 1.0) for j in range(m)]           # (L + I)'s diagonal
        Y = jnp.stack(solve_upper(L, shifted, solve_lower(L, rl, S.T @ A)))       # (m, n)
        A_post = A - S @ Y
        nis = sum(wi ** 2 for wi in w)
    else:
        raise ValueError(f"unknown method {method!r}")

    if key is not None:
        A_post = mean_preserving_rotation(key, E, A.dtype) @ A_post
    Z = _wrap(z_post + jnp.sqrt(E - 1.0) * A_post, mask)             # (E, n)
    return EnsembleState(Z[:, :12], Z[:, 12:]), nis


def mean_preserving_rotation(key, E: int, dtype=jnp.float32):
    """A random orthogonal Omega (E, E) with Omega 1 = 1: Q1 Q2^T, each Q a QR factor of a
    Gaussian matrix whose first column is replaced by ones (signs fixed so Q[:, 0] = 1 /
    sqrt(E)); then Q2^T 1 = sqrt(E) e_1 and Q1 sqrt(E) e_1 = 1."""
    def basis(k):
        G = jax.random.normal(k, (E, E), dtype).at[:, 0].set(1.0)
        Q, R = jnp.linalg.qr(G)
        return Q * jnp.sign(jnp.diag(R))
    k1, k2 = jax.random.split(key)
    return basis(k1) @ basis(k2).T


def parameter_stats(state: EnsembleState):
    """(mean (P,), std (P,)) of the parameter members, the ``params`` and ``params_std`` of a
    trajectory (unbiased std, ddof = 1, as the analysis' covariance)."""
    return state.theta.mean(axis=0), state.theta.std(axis=0, ddof=1)


def nis_band(dof: int, periods: int = 1, level: float = 0.95):
    """The two-sided ``level`` band of the NIS averaged over ``periods`` independent analyses
    of ``dof`` observed variables: K * mean NIS ~ chi^2(K m), so the band is
    chi^2_{(1 -+ level)/2}(K m) / K. (SciPy comes with JAX.)"""
    from scipy.stats import chi2
    k = dof * periods
    lo, hi = chi2.ppf([(1 - level) / 2, (1 + level) / 2], k)
    return float(lo / periods), float(hi / periods)
