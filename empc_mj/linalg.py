"""Small dense linear algebra unrolled at trace time: a few dozen element-wise operations that XLA
fuses into one kernel, where a library call (LAPACK on the CPU, cuSOLVER on a GPU) costs a
launch and a workspace per call and dominates at these sizes (n <= 12).

A factor is nested lists of traced scalars: ``L[i][j]`` for j <= i, the diagonal included,
and ``r[j] = 1 / L[j][j]``; a right-hand side b is (n,) or (n, k), read and solved by rows."""

from __future__ import annotations

import jax.numpy as jnp


def cholesky(M, pivot_floor: float | None = None):
    """(L, r): the lower factor of M (n, n) symmetric positive definite, M = L L^T.

    ``pivot_floor`` bounds each pivot M_jj - sum_k L_jk^2 from below: a matrix known to have
    every eigenvalue >= f has every pivot >= f (a pivot is a Schur complement's diagonal), so
    the floor costs nothing exact and keeps round-off from taking a square root below zero."""
    n = M.shape[-1]
    L = [[None] * n for _ in range(n)]
    r = [None] * n
    for j in range(n):
        pivot = M[j, j] - sum(L[j][k] ** 2 for k in range(j))
        if pivot_floor is not None:
            pivot = jnp.maximum(pivot, pivot_floor)
        L[j][j] = jnp.sqrt(pivot)
        r[j] = 1.0 / L[j][j]
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) * r[j]
    return L, r


def solve_lower(L, r, b):
    """The rows of y = L^{-1} b (forward substitution)."""
    y = [None] * len(r)
    for i in range(len(r)):
        y[i] = (b[i] - sum(L[i][k] * y[k] for k in range(i))) * r[i]
    return y


def solve_upper(L, r, b):
    """The rows of x = L^{-T} b (back substitution with the transposed factor); with ``r`` the
    reciprocals of a shifted diagonal, L + c I."""
    n = len(r)
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (b[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) * r[i]
    return x


def spd_solve(M, b):
    """x = M^{-1} b by Cholesky, M (n, n) symmetric positive definite, b (n,) or (n, k)."""
    L, r = cholesky(M)
    return jnp.stack(solve_upper(L, r, solve_lower(L, r, b)))
