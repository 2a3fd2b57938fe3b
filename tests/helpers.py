"""Shared test helpers: model lists and random polytope instances."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import numpy as np
from jax import Array

import fscbf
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
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    center, r = highs_chebyshev(A, b)
    if not 1e-10 < r < np.inf:  # empty, thinner than qhull can take, or unbounded (unused)
        return 0.0
    hs = HalfspaceIntersection(np.c_[A, -b], center)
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


# Fixed shapes. Compilation dominates the run time of these tests, and `jax.jit` compiles
# once per shape, so instances are padded with masked-out rows to a few fixed N and run
# through functions that live as long as the session (their compiled versions with them).

#: the rows single-instance geometry and QP tests pad to (one compile per m and method)
NPAD = 12
#: the rows batched geometry tests pad to
NBATCH = 40


def exact_batch(A: Array, b: Array, mask: Array):
    """One instance's exact volume, for :func:`run_batched` (shared by the test files)."""
    return fscbf.volume_result(fscbf.Polytope(A, b, mask), "exact")


def pad_to(
    A: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, N: int = NPAD
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One instance `A: (n, m)`, `b: (n,)` (and `mask: (n,)`, default all live) padded to
    `N` rows, returning `(A: (N, m), b: (N,), mask: (N,))`. The padding is masked-out
    junk that would poison the answer if it took part: a NaN row, then rows `u_0 <= -1`
    and `-u_0 <= -1` (together: empty)."""
    A, b = np.asarray(A), np.asarray(b)
    dtype = A.dtype if np.issubdtype(A.dtype, np.floating) else np.float64  # float32 stays
    n, m = A.shape
    if n > N:
        raise ValueError(f"cannot pad {n} rows to {N}")
    mask = np.ones(n, bool) if mask is None else np.asarray(mask, bool)
    junk = np.zeros((N - n, m), dtype)
    junk[:, 0] = np.where(np.arange(N - n) % 2 == 0, 1.0, -1.0)
    if N > n:
        junk[0] = np.nan
    return (
        np.concatenate([A.astype(dtype), junk]),
        np.concatenate([b.astype(dtype), -np.ones(N - n, dtype)]),
        np.concatenate([mask, np.zeros(N - n, bool)]),
    )


def pad_batch(
    A: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, N: int = NPAD
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pad_to` for each of `K` instances: `A: (K, n, m)`, `b: (K, n)` (or lists of
    instances of different `n`) -> `(A: (K, N, m), b: (K, N), mask: (K, N))`."""
    masks = [None] * len(A) if mask is None else mask
    data = [pad_to(a, c, k, N) for a, c, k in zip(A, b, masks, strict=True)]
    return tuple(np.stack([d[j] for d in data]) for j in range(3))  # type: ignore[return-value]


@functools.cache
def _vmapped(fn: Callable) -> Callable:
    return jax.jit(jax.vmap(fn))


def run_batched(fn: Callable, *args: np.ndarray, chunk: int = 100):
    """`fn` (one instance -> a pytree) on each of the `K` instances stacked in `args`
    (leading axis `K`), as `jax.jit(jax.vmap(fn))` over chunks of exactly `chunk`
    instances (the last one filled up with copies of instance 0), so it compiles once per
    instance shape, whatever `K`. `fn` must outlive the call (a module-level function) for
    its compiled version to be reused. Returns the pytree with numpy leaves `(K, ...)`."""
    f = _vmapped(fn)
    K = len(args[0])
    parts = []
    for s in range(0, K, chunk):
        part = [np.asarray(a[s : s + chunk]) for a in args]
        n = len(part[0])
        part = [np.concatenate([p, np.repeat(p[:1], chunk - n, axis=0)]) for p in part]
        parts.append(jax.tree_util.tree_map(lambda x, n=n: np.asarray(x)[:n], f(*part)))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)


def _volume_and_grad(method: str, A: Array, b: Array, mask: Array, key: Array):
    def vol(A: Array, b: Array):
        opts = {"key": key} if method == "monte_carlo" else {}
        P = fscbf.Polytope(A, b, mask)
        # Monte Carlo refuses to be differentiated; its zero derivative is asked for
        P = jax.lax.stop_gradient(P) if method == "monte_carlo" else P
        r = fscbf.volume_result(P, method, **opts)
        return r.volume, r

    (_, r), g = jax.value_and_grad(vol, argnums=(0, 1), has_aux=True)(A, b)
    return r, g


@functools.cache
def volume_and_grad(method: str) -> Callable:
    """`f(A, b, mask, key) -> (VolumeResult, (dV/dA, dV/db))` for one instance of
    `method` with default options (`key` is used by Monte Carlo only), jitted once per
    method for the whole session: pad instances to :data:`NPAD` rows to share it."""
    return jax.jit(functools.partial(_volume_and_grad, method))


def padded_volume(
    method: str, A: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, key=None
):
    """`(VolumeResult, (dV/dA, dV/db))` of one instance, padded to :data:`NPAD` rows and
    run by :func:`volume_and_grad`; the gradients come back for the `n` given rows only
    (the padding's are checked to be zero). numpy leaves."""
    n = len(b)
    Ap, bp, kp = pad_to(A, b, mask)
    key = jax.random.key(0) if key is None else key
    r, (gA, gb) = volume_and_grad(method)(Ap, bp, kp, key)
    gA, gb = np.asarray(gA), np.asarray(gb)
    assert np.all(gA[n:] == 0) and np.all(gb[n:] == 0), "gradient leaks into masked rows"
    return jax.tree_util.tree_map(np.asarray, r), (gA[:n], gb[:n])


#: cvxpy + Clarabel at tight tolerances, the interior-point reference
CLARABEL_TOL = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)


@functools.cache
def _clarabel_ellipsoid_problem(m: int, N: int):
    """The max-volume inscribed ellipsoid as a parametrised cvxpy problem (once per shape)."""
    import cvxpy as cp

    B, d = cp.Variable((m, m), PSD=True), cp.Variable(m)
    A, b = cp.Parameter((N, m)), cp.Parameter(N)
    cons = [cp.norm(B @ A[i]) + A[i] @ d <= b[i] for i in range(N)]
    return cp.Problem(cp.Maximize(cp.log_det(B)), cons), B, d, A, b


def clarabel_ellipsoid(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference `(B, d)` of the maximum-volume inscribed ellipsoid, by cvxpy + Clarabel."""
    import cvxpy as cp

    prob, B, d, Ap, bp = _clarabel_ellipsoid_problem(A.shape[1], A.shape[0])
    Ap.value, bp.value = A, b
    prob.solve(solver=cp.CLARABEL, **CLARABEL_TOL)
    return B.value, d.value


def highs_chebyshev(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Reference Chebyshev centre and signed radius by HiGHS (`max r` with `r` free);
    radius `inf` when unbounded."""
    from scipy.optimize import linprog

    m = A.shape[1]
    nrm = np.linalg.norm(A, axis=1)
    lp = linprog(
        np.r_[np.zeros(m), -1.0],
        A_ub=np.c_[A, nrm],
        b_ub=b,
        bounds=[(None, None)] * (m + 1),
        method="highs",
    )
    if lp.status != 0:  # unbounded (or failed): no finite ball
        return np.full(m, np.nan), np.inf if lp.status == 3 else np.nan
    return lp.x[:m], float(lp.x[-1])


def cast_floats(tree, dtype):
    """Every floating JAX array leaf of `tree` (a filter, a scene) cast to `dtype`."""
    import jax.numpy as jnp

    return jax.tree_util.tree_map(
        lambda a: (
            a.astype(dtype)
            if isinstance(a, jax.Array) and jnp.issubdtype(a.dtype, jnp.floating)
            else a
        ),
        tree,
    )


#: set in a child pytest started by :func:`run_in_child`
CHILD = "FSCBF_TEST_CHILD"
#: set by `make test-all`: the child pytests run their tests marked `slow` too
FULL = "FSCBF_TEST_ALL"


def in_child() -> bool:
    """Whether this pytest is a child of :func:`run_in_child`."""
    import os

    return bool(os.environ.get(CHILD))


def requires(module: str, extra: str):
    """Import `module`, or skip the test: it needs fscbf's `extra`, which `make test-all`
    installs and `make test` does not (the skip's reason says so in the summary)."""
    import importlib
    import importlib.util

    import pytest

    if importlib.util.find_spec(module) is None:
        pytest.skip(f"needs {module}: fscbf[{extra}], installed by `make test-all`")
    return importlib.import_module(module)


def run_in_child(*node_ids: str, timeout: float = 600) -> None:
    """Run the tests `node_ids` (`path::name`) in a pytest process of their own and fail
    with its output if any fails.

    For tests that load native runtimes which stay in the process: Ray (imported, its
    C++ gRPC/absl/protobuf beside XLA's) and ROS 2 (DDS participants' threads). Beside
    Ray, a later XLA compilation on the same xdist worker segfaulted (in
    tests/test_warm_start.py, three times, never alone; the crash's module list showed
    `ray._raylet` loaded). The tests themselves are marked `child_only` and deselected
    in the parent (pyproject's `addopts`).

    tests/test_warm_start.py runs so too: with Ray and ROS 2 out of the workers, XLA's
    compiler still segfaulted in one of its tests late in a full run on 2 workers
    (`backend_compile_and_load`, twice in two runs, in a different test of the file each
    time; every one passes alone and in a fresh process)."""
    import os
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:randomly",
         "-m", "child_only" if os.environ.get(FULL) else "child_only and not slow", *node_ids],
        env={**os.environ, CHILD: "1"}, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    if r.returncode == 0 and " passed" not in r.stdout and " skipped" in r.stdout:
        import pytest

        pytest.skip(f"every child test was skipped: {r.stdout.strip().splitlines()[-1]}")
    if r.returncode != 0 or " passed" not in r.stdout:
        raise AssertionError(f"child pytest failed ({r.returncode}):\n{r.stdout[-6000:]}\n"
                             f"{r.stderr[-3000:]}")  # fmt: skip


def far_rows(rng: np.random.Generator, n: int, m: int, k_max: int = 8):
    """`n` sets in R^m: 3..k_max random rows (offsets 0.05..2, the origin inside) and the
    box `|u_i| <= 0.5`, padded to one shape with masked rows, one row of each set made far:
    by its gain, scaled by `10^U(-9, -2)` (a gain at round-off; kind 0), or by its offset,
    scaled by `10^U(2, 8)` (kind 1), both redundant; or (kind 2) a tiny-gain row with a
    negative offset, beyond the box: the set is empty. `A (n, K, m)`, `b`, `mask`, `kind`."""
    K = k_max + 2 * m
    A, b, mask = np.zeros((n, K, m)), np.ones((n, K)), np.zeros((n, K), bool)
    kind = rng.integers(0, 3, size=n)
    for i in range(n):
        k = int(rng.integers(3, k_max + 1))
        A[i, :k] = rng.normal(size=(k, m))
        b[i, :k] = rng.uniform(0.05, 2.0, size=k)
        j = int(rng.integers(k))
        if kind[i] == 1:
            b[i, j] *= 10.0 ** rng.uniform(2, 8)
        else:
            A[i, j] *= 10.0 ** rng.uniform(-9, -2) / np.linalg.norm(A[i, j])
            if kind[i] == 2:  # `a u <= -|b|` needs `|u| >= 5`: outside the box
                b[i, j] = -b[i, j]
        A[i, k_max:] = np.vstack([np.eye(m), -np.eye(m)])
        b[i, k_max:] = 0.5
        mask[i, :k] = mask[i, k_max:] = True
    return A, b, mask, kind
