"""Chebyshev ball and inscribed ellipsoid vs cvxpy + Clarabel (and scipy's HiGHS),
Monte Carlo's convergence rate, the smooth volume, ordering invariants, diagnostics."""

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_diff, random_polytope
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

import fscbf
from fscbf import GeometryStatus, Polytope
from fscbf.geometry import bounding_box, unit_ball_volume

CLARABEL = dict(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
cheb = jax.jit(jax.vmap(lambda A, b: fscbf.chebyshev_ball(Polytope(A, b))))
ell = jax.jit(jax.vmap(lambda A, b: fscbf.inscribed_ellipsoid(Polytope(A, b))))


def _batch(seed, m, N, count, kind="plain"):
    rng = np.random.default_rng(seed)
    data = [random_polytope(rng, m, N, kind) for _ in range(count)]
    return np.stack([d[0] for d in data]), np.stack([d[1] for d in data])


@pytest.mark.parametrize("m", [2, 3])
def test_chebyshev_against_highs_and_clarabel(m):
    A, b = _batch(m, m, 20, 300, "redundant")
    res = cheb(A, b)
    assert np.all(np.asarray(res.status) == GeometryStatus.OK)
    for i in range(len(A)):
        nrm = np.linalg.norm(A[i], axis=1)
        lp = linprog(
            np.r_[np.zeros(m), -1],
            A_ub=np.c_[A[i], nrm],
            b_ub=b[i],
            bounds=[(None, None)] * (m + 1),
            method="highs",
        )
        assert float(res.radius[i]) == pytest.approx(lp.x[-1], abs=1e-9)
        c = np.asarray(res.center[i])
        assert np.all(A[i] @ c + nrm * float(res.radius[i]) <= b[i] + 1e-9)
    for i in range(30):  # Clarabel, slower, on a subset
        c, r = cp.Variable(m), cp.Variable()
        prob = cp.Problem(cp.Maximize(r), [A[i] @ c + np.linalg.norm(A[i], axis=1) * r <= b[i]])
        prob.solve(**CLARABEL)
        assert float(res.radius[i]) == pytest.approx(r.value, abs=1e-6)


def _clarabel_ellipsoid(A, b):
    m = A.shape[1]
    B, d = cp.Variable((m, m), PSD=True), cp.Variable(m)
    cons = [cp.norm(B @ A[i]) + A[i] @ d <= b[i] for i in range(len(b))]
    cp.Problem(cp.Maximize(cp.log_det(B)), cons).solve(**CLARABEL)
    return B.value, d.value


@pytest.mark.parametrize("m", [2, 3])
def test_ellipsoid_against_clarabel(m):
    A, b = _batch(10 + m, m, 16, 25)
    res = ell(A, b)
    assert np.all(np.asarray(res.status) == GeometryStatus.OK)
    for i in range(len(A)):
        B, d = _clarabel_ellipsoid(A[i], b[i])
        assert float(jnp.linalg.det(res.B[i])) == pytest.approx(np.linalg.det(B), rel=1e-6)
        np.testing.assert_allclose(res.B[i], B, atol=1e-5)
        np.testing.assert_allclose(res.d[i], d, atol=1e-5)


def test_ellipsoid_converges_on_thin_slivers():
    """Slivers of width 1e-3..0.3 across the input box: the final centring used to stall at
    the float64 round-off floor (about 26 of these 400 ended NOT_CONVERGED)."""
    rng = np.random.default_rng(0)
    A, b = [], []
    for _ in range(400):
        th, w, c = rng.uniform(0, np.pi), 10 ** rng.uniform(-3, -0.5), rng.uniform(-1, 1)
        n = np.array([np.cos(th), np.sin(th)])
        A.append(np.vstack([np.eye(2), -np.eye(2), n, -n]))
        b.append(np.array([2, 2, 2, 2, c + w, w - c]))
    A, b = np.asarray(A), np.asarray(b)
    res = ell(A, b)
    assert np.all(np.asarray(res.status) == GeometryStatus.OK)
    for i in range(0, 400, 40):
        B, _ = _clarabel_ellipsoid(A[i], b[i])
        assert float(jnp.linalg.det(res.B[i])) == pytest.approx(np.linalg.det(B), rel=1e-5)


@pytest.mark.parametrize("method", ["chebyshev", "ellipsoid", "smooth"])
def test_gradients_against_finite_differences(method):
    rng = np.random.default_rng(5)
    A, b = random_polytope(rng, 2, 10)
    opts = {"box": fscbf.Box(-jnp.full(2, 3.5), jnp.full(2, 3.5))} if method == "smooth" else {}
    f = jax.jit(lambda A, b: fscbf.volume(Polytope(A, b), method, **opts))
    gA, gb = jax.grad(f, argnums=(0, 1))(A, b)
    fdA = central_diff(lambda x: float(f(x, b)), A)
    fdb = central_diff(lambda x: float(f(A, x)), b)
    scale = max(np.abs(fdA).max(), np.abs(fdb).max())
    np.testing.assert_allclose(gA, fdA, atol=1e-5 * scale)
    np.testing.assert_allclose(gb, fdb, atol=1e-5 * scale)


def test_chebyshev_center_gradient_and_degenerate_rows_finite():
    # the square [-1, 1]^2 with its top row duplicated and a redundant row
    A = jnp.array([[1.0, 0], [0, 1], [-1, 0], [0, -1], [0, 1], [1, 1]])
    b = jnp.array([1.0, 1, 1, 1, 1, 5])
    for method in ("chebyshev", "ellipsoid", "exact", "smooth"):
        g = jax.jit(jax.grad(lambda b, k=method: fscbf.volume(Polytope(A, b), k)))(b)
        assert np.all(np.isfinite(g)), method
        assert float(g[5]) == pytest.approx(0.0, abs=1e-6), method  # the redundant row
    J = jax.jit(jax.jacobian(lambda b: fscbf.chebyshev_ball(Polytope(A, b)).center))(b)
    assert np.all(np.isfinite(J))


def test_ordering_invariants():
    """chebyshev <= ellipsoid <= exact <= bounding box and smooth <= exact, on every one
    of 200 random polytopes in m = 2 and 3."""
    for m in (2, 3):
        A, b = _batch(20 + m, m, 14, 100)
        vol = {
            k: jax.jit(jax.vmap(lambda A, b, k=k: fscbf.volume(Polytope(A, b), k)))(A, b)
            for k in ("chebyshev", "ellipsoid", "exact", "smooth")
        }
        lo, hi, _ = jax.vmap(lambda A, b: bounding_box(Polytope(A, b)))(A, b)
        box = np.prod(np.asarray(hi - lo), axis=1)
        v = {k: np.asarray(x) for k, x in vol.items()}
        assert np.all(v["chebyshev"] <= v["ellipsoid"] * (1 + 1e-9))
        assert np.all(v["ellipsoid"] <= v["exact"] * (1 + 1e-9))
        assert np.all(v["exact"] <= box * (1 + 1e-9))
        assert np.all(v["smooth"] <= v["exact"])
        assert np.all(v["smooth"] > 0.2 * v["exact"])  # and not trivially so


def test_monte_carlo_converges_at_sqrt_rate():
    rng = np.random.default_rng(0)
    A, b = random_polytope(rng, 2, 12)
    P = Polytope(A, b)
    exact = float(fscbf.volume(P, "exact"))
    Ks = np.array([256, 1024, 4096, 16384])
    rmse = []
    for K in Ks:
        f = jax.jit(
            jax.vmap(lambda key, K=int(K): fscbf.volume(P, "monte_carlo", key=key, samples=K))
        )
        est = np.asarray(f(jax.random.split(jax.random.key(1), 200)))
        rmse.append(np.sqrt(np.mean((est - exact) ** 2)))
    slope = np.polyfit(np.log(Ks), np.log(rmse), 1)[0]
    assert -0.62 < slope < -0.38, slope
    # the same key gives the same number, and the stderr is honest
    r1 = fscbf.volume_result(P, "monte_carlo", key=jax.random.key(7), samples=4096)
    r2 = fscbf.volume_result(P, "monte_carlo", key=jax.random.key(7), samples=4096)
    assert float(r1.volume) == float(r2.volume)
    assert abs(float(r1.volume) - exact) < 5 * float(r1.stderr)


def test_smooth_approaches_exact_as_sharpness_grows():
    A, b = random_polytope(np.random.default_rng(3), 2, 10)
    P = Polytope(A, b)
    exact = float(fscbf.volume(P, "exact"))
    vs = [float(fscbf.volume(P, "smooth", sharpness=k, resolution=400)) for k in (10, 100, 1000)]
    assert vs[0] < vs[1] < vs[2] <= exact
    assert vs[2] > 0.99 * exact
    assert float(fscbf.volume(P, "smooth", step="sigmoid")) < exact
    with pytest.raises(ValueError, match="`step`"):
        fscbf.volume(P, "smooth", step="erf")


def test_diagnostics_conflicts_are_irreducible():
    rng = np.random.default_rng(9)
    diag = jax.jit(lambda A, b: fscbf.diagnose(Polytope(A, b)))
    checked = 0
    for _ in range(200):
        m = int(rng.integers(2, 4))
        A = rng.normal(size=(12, m))
        b = rng.normal(size=12) - 0.3
        d = diag(A, b)
        nrm = np.linalg.norm(A, axis=1)
        feas = linprog(np.zeros(m), A_ub=A, b_ub=b, bounds=[(None, None)] * m).status == 0
        assert bool(d.empty) == (not feas)
        if feas:
            assert float(d.margin) >= -1e-12 and not np.any(d.conflict)
            continue
        assert float(d.margin) < 0
        rows = np.flatnonzero(np.asarray(d.conflict))
        assert 1 <= len(rows) <= m + 1
        sub = linprog(np.zeros(m), A_ub=A[rows], b_ub=b[rows], bounds=[(None, None)] * m)
        assert sub.status == 2  # the subset alone conflicts
        for r in rows:  # and every proper subset is feasible: irreducible
            keep = rows[rows != r]
            if len(keep):
                lp = linprog(np.zeros(m), A_ub=A[keep], b_ub=b[keep], bounds=[(None, None)] * m)
                assert lp.status in (0, 3)
        # the margin: the least-violating centre violates some row by exactly |r|
        c = np.asarray(d.center)
        assert np.max((A @ c - b) / nrm) == pytest.approx(-float(d.margin), abs=1e-9)
        checked += 1
    assert checked > 30


def _case_jits(method):
    def value(A, b, mask, key):
        opts = {"key": key} if method == "monte_carlo" else {}
        return fscbf.volume_result(Polytope(A, b, mask), method, **opts)

    def grad(A, b, mask, key):
        return jax.grad(lambda b: value(A, b, mask, key).volume)(b)

    return jax.jit(value), jax.jit(grad)


CASE_JITS = {m: _case_jits(m) for m in ("exact", "chebyshev", "ellipsoid", "smooth", "monte_carlo")}
CASES = {
    "empty": GeometryStatus.EMPTY,
    "zero_bad": GeometryStatus.EMPTY,
    "unbounded": GeometryStatus.UNBOUNDED,
    "nan": GeometryStatus.BAD_INPUT,
    "zero_ok": GeometryStatus.OK,
    "masked_nan": GeometryStatus.OK,
}


@settings(max_examples=80, deadline=None)
@given(
    method=st.sampled_from(sorted(CASE_JITS)),
    case=st.sampled_from(sorted(CASES)),
    seed=st.integers(0, 1000),
)
def test_bad_input_gives_defined_result(method, case, seed):
    """Empty, unbounded, zero rows, NaN rows (live or masked): a defined value, the right
    status and a finite gradient, for every method (rows padded to a fixed N = 12)."""
    rng = np.random.default_rng(seed)
    A, b = random_polytope(rng, 2, 8)
    mask = np.ones(len(b), bool)
    if case == "empty":
        A, b = np.r_[A, [[1.0, 0.0], [-1.0, 0.0]]], np.r_[b, -2.0, -2.0]
    if case == "unbounded":
        A, b = A[:1], b[:1]
    if case in ("zero_ok", "zero_bad"):
        A, b = np.r_[A, [[0.0, 0.0]]], np.r_[b, 1.0 if case == "zero_ok" else -1.0]
    mask = np.ones(len(b), bool)
    if case in ("nan", "masked_nan"):
        A, b, mask = np.r_[A, [[np.nan, 1.0]]], np.r_[b, 1.0], np.r_[mask, case == "nan"]
    pad = 12 - len(b)
    A = np.r_[A, rng.normal(size=(pad, 2))]
    b = np.r_[b, -np.ones(pad)]
    mask = np.r_[mask, np.zeros(pad, bool)]
    value, grad = CASE_JITS[method]
    r = value(A, b, mask, jax.random.key(seed))
    expected = CASES[case]
    assert int(r.status) == expected
    v = float(r.volume)
    if expected == GeometryStatus.EMPTY:
        assert v == 0.0
    elif expected == GeometryStatus.UNBOUNDED:
        assert v == np.inf
    elif expected == GeometryStatus.BAD_INPUT:
        assert np.isnan(v)
    else:
        assert 0 < v < np.inf
    if expected != GeometryStatus.BAD_INPUT:
        assert np.all(np.isfinite(np.asarray(grad(A, b, mask, jax.random.key(seed)))))


def test_unit_ball_volume():
    assert unit_ball_volume(2) == pytest.approx(np.pi)
    assert unit_ball_volume(3) == pytest.approx(4 / 3 * np.pi)
