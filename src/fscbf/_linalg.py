"""Small dense linear algebra shared across the package: an unrolled Cholesky solve and
inverse for the solvers, and a zero-safe unit vector for the pedestrian models.

The QP's active-set step (`m x m`) and the ellipsoid's Newton steps (up to
`m (m + 1) / 2 + m` unknowns) solve tiny SPD systems inside `while_loop`s. Unrolled
into scalar operations they trace to a handful of fused elementwise kernels, several
times faster on CPU (and under `vmap`) than a batched LAPACK call per iteration.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
from jax import Array

#: largest system that :func:`spd_solve` unrolls; larger ones go to LAPACK
UNROLL_MAX = 6


def cholesky_solve(H: Sequence[Sequence[Array]], r: Sequence[Array]) -> list[Array]:
    """Solve `H x = r` for a small SPD `H` by an unrolled Cholesky factorisation.

    **Arguments:** `H`, `n x n` nested sequences of scalars (only the lower triangle is
    read); `r`, `n` scalars. Under `vmap` every scalar may carry batch dimensions.

    **Returns:** `x` as a list of `n` scalars. Pivots are clamped at the dtype's
    smallest normal number, so a singular `H` gives a finite (meaningless) `x`.
    """
    n = len(r)
    tiny = jnp.finfo(jnp.result_type(r[0])).tiny
    L: list[list[Array]] = [[None] * n for _ in range(n)]  # type: ignore[list-item]
    for j in range(n):
        dj = H[j][j] - sum(L[j][k] ** 2 for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(dj, tiny))
        for i in range(j + 1, n):
            L[i][j] = (H[i][j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y: list[Array] = []
    for i in range(n):  # L y = r
        y.append((r[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x: list[Array] = [None] * n  # type: ignore[list-item]
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return x


def spd_solve(K: Array, rhs: Array) -> Array:
    """Solve `K y = rhs` for an SPD `K: (n, n)`, `rhs: (n,)`; returns `y: (n,)`.

    Unrolled (:func:`cholesky_solve`) for `n <= UNROLL_MAX`, `jnp.linalg.solve` beyond.
    """
    n = K.shape[0]
    if n > UNROLL_MAX:
        return jnp.linalg.solve(K, rhs)
    x = cholesky_solve([[K[i, j] for j in range(n)] for i in range(n)], [rhs[i] for i in range(n)])
    return jnp.stack(x)


def small_inverse(M: Sequence[Sequence[Array]]) -> list[list[Array]]:
    """The inverse of a small square matrix by unrolled Gauss-Jordan elimination with
    partial pivoting.

    **Arguments:** `M`, `n x n` nested sequences of scalars (any batch dimensions).

    **Returns:** `M^{-1}` as nested lists of scalars. A singular `M` gives non-finite
    entries (as `jnp.linalg.inv` would); callers test for them. Traces to elementwise
    ops only, so a `k x k` basis inverse inside a `while_loop` fuses with its neighbours
    instead of being one LAPACK call per solve.
    """
    n = len(M)
    one, zero = jnp.ones_like(M[0][0]), jnp.zeros_like(M[0][0])
    # the augmented rows [M | I], as lists of scalars
    eye = [[one if i == j else zero for j in range(n)] for i in range(n)]
    R = [[M[i][j] for j in range(n)] + eye[i] for i in range(n)]
    for j in range(n):
        for i in range(j + 1, n):  # bring the largest |pivot| into row j
            swap = jnp.abs(R[i][j]) > jnp.abs(R[j][j])
            R[j], R[i] = (
                [jnp.where(swap, ri, rj) for rj, ri in zip(R[j], R[i], strict=True)],
                [jnp.where(swap, rj, ri) for rj, ri in zip(R[j], R[i], strict=True)],
            )
        inv_p = 1.0 / R[j][j]
        R[j] = [v * inv_p for v in R[j]]
        for i in range(n):
            if i != j:
                f = R[i][j]
                R[i] = [vi - f * vj for vi, vj in zip(R[i], R[j], strict=True)]
    return [row[n:] for row in R]


def unit_and_norm(v: Array) -> tuple[Array, Array]:
    """`v / |v|` (0 where `v = 0`) and `|v|`, along the last axis: `v: (..., k)` ->
    `((..., k), (...))`. No `sqrt(0)`, so its derivative stays finite at `v = 0` (a
    standing pedestrian)."""
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    pos = n2 > 0
    n = jnp.sqrt(jnp.where(pos, n2, 1.0))
    return jnp.where(pos, v / n, 0.0), jnp.where(pos, n, 0.0)[..., 0]
