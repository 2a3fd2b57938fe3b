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


def random_polytope(
    rng: np.random.Generator, m: int, N: int, kind: str = "plain"
) -> tuple[np.ndarray, np.ndarray]:
    """A random bounded polytope: `N - 2m` random rows around an interior point plus a
    box. `kind`: "plain", "redundant" (duplicated and dominated rows) or "parallel"
    (a pair of rows 1e-5 rad apart; closer pairs make their shared vertex
    ill-conditioned, with errors ~ eps / angle)."""
    k = N - 2 * m
    A = rng.normal(size=(k, m))
    b = rng.exponential(1.0, size=k) + 0.05
    if kind == "redundant" and k >= 2:
        A[-1], b[-1] = A[0], b[0]  # duplicate
        A[-2], b[-2] = A[1], b[1] + 0.5  # dominated
    if kind == "parallel" and k >= 2:
        A[-1] = A[0] * (1 + 1e-5) + 1e-5 * rng.normal(size=m)
        b[-1] = b[0] * (1 + 1e-5)
    A = np.concatenate([A, np.eye(m), -np.eye(m)])
    b = np.concatenate([b, rng.uniform(1.0, 3.0, size=2 * m)])
    return A, b


def scipy_volume(A: np.ndarray, b: np.ndarray) -> float:
    """Reference volume: scipy HalfspaceIntersection + ConvexHull (0 if empty)."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    m = A.shape[1]
    nrm = np.linalg.norm(A, axis=1)
    lp = linprog(
        np.r_[np.zeros(m), -1.0],
        A_ub=np.c_[A, nrm],
        b_ub=b,
        bounds=[(None, None)] * m + [(0, None)],
        method="highs",
    )
    if lp.status != 0 or lp.x[-1] <= 1e-10:
        return 0.0
    hs = HalfspaceIntersection(np.c_[A, -b], lp.x[:m])
    return float(ConvexHull(hs.intersections).volume)


def pad_rows(A: np.ndarray, b: np.ndarray, N: int, rng: np.random.Generator):
    """Pad to `N` rows with masked-out garbage (NaN included), returning `(A, b, mask)`."""
    k = N - A.shape[0]
    junk = rng.normal(size=(k, A.shape[1]))
    if k:
        junk[0, 0] = np.nan
    A2 = np.concatenate([A, junk])
    b2 = np.concatenate([b, -np.ones(k)])  # would make the polytope empty if live
    mask = np.arange(N) < A.shape[0]
    return A2, b2, mask


def central_diff(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += eps
        xm[idx] -= eps
        g[idx] = (f(xp) - f(xm)) / (2 * eps)
    return g
