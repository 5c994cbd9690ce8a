"""Small dense linear algebra unrolled at trace time: a few dozen element-wise operations that XLA
fuses into one kernel, where a library call (LAPACK on the CPU, cuSOLVER on a GPU) costs a
launch and a workspace per call and dominates at these sizes (n <= 12)."""

from __future__ import annotations

import jax.numpy as jnp


def spd_solve(M, b):
    """x = M^{-1} b by Cholesky, M (n, n) symmetric positive definite, b (n,) or (n, k)."""
    n = M.shape[-1]
    L = [[None] * n for _ in range(n)]                    # lower factor, M = L L^T
    r = [None] * n                                        # 1 / L[j][j]
    for j in range(n):
        r[j] = 1.0 / jnp.sqrt(M[j, j] - sum(L[j][k] ** 2 for k in range(j)))
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) * r[j]
    y = [None] * n                                        # L y = b
    for i in range(n):
        y[i] = (b[i] - sum(L[i][k] * y[k] for k in range(i))) * r[i]
    x = [None] * n                                        # L^T x = y
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) * r[i]
    return jnp.stack(x)
