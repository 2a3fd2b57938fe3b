"""Shared test helpers: model lists and random polytope instances."""

from __future__ import annotations

import numpy as np

from fscbf import dynamics

ALL_DYNAMICS = [
    dynamics.SingleIntegrator2D,
    dynamics.DoubleIntegrator2D,
    dynamics.Unicycle,
    dynamics.DubinsCar,
    dynamics.DynamicUnicycle,
]


def random_qp(
    rng: np.random.Generator, m: int, N: int, infeasible: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random `A u <= b` with a known verdict, and a `u_ref` far enough out that
    several rows are active. Infeasible instances carry a Farkas certificate: the last
    row is minus a positive combination of up to m+1 others, with too small an offset."""
    A = rng.normal(size=(N, m))
    u0 = rng.normal(size=m)
    b = A @ u0 + rng.exponential(1.0, size=N)
    if infeasible:
        k = int(rng.integers(1, min(m + 1, N - 1) + 1))
        S = rng.choice(N - 1, size=k, replace=False)
        y = rng.uniform(0.2, 1.0, size=k)
        A[-1] = -(y @ A[S])
        b[-1] = -(y @ b[S]) - rng.uniform(0.01, 1.0)
        perm = rng.permutation(N)
        A, b = A[perm], b[perm]
    return A, b, 3.0 * rng.normal(size=m)
