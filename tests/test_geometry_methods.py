"""Chebyshev ball and inscribed ellipsoid vs cvxpy + Clarabel (and scipy's HiGHS),
Monte Carlo's convergence rate, the smooth volume, ordering invariants, diagnostics, and
the estimator registry.

Instances are padded with masked rows to fixed shapes (`helpers.NPAD` for single
instances, `helpers.NBATCH` for batches) and run through module-level functions, so each
compiles once per dimension; the references see the unpadded rows."""

import functools
from unittest import mock

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    CLARABEL_TOL,
    NBATCH,
    NPAD,
    central_diff,
    clarabel_ellipsoid,
    exact_batch,
    highs_chebyshev,
    pad_batch,
    pad_to,
    padded_volume,
    random_polytope,
    run_batched,
    volume_and_grad,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

import fscbf
from fscbf import GeometryStatus, Polytope
from fscbf.geometry import METHODS, Estimator, bounding_box, estimator, unit_ball_volume

CLARABEL = dict(solver=cp.CLARABEL, **CLARABEL_TOL)


def _chebyshev(A, b, mask):
    """The Chebyshev ball, its volume and the diagnostics built on it: one compiled
    function (XLA shares the LP between them) for every test that needs one of them."""
    P = Polytope(A, b, mask)
    return fscbf.chebyshev_ball(P), fscbf.volume_result(P, "chebyshev"), fscbf.diagnose(P)


def _ellipsoid(A, b, mask):
    """The inscribed ellipsoid and its volume."""
    P = Polytope(A, b, mask)
    return fscbf.inscribed_ellipsoid(P), fscbf.volume_result(P, "ellipsoid")


def _smooth(A, b, mask):
    return fscbf.volume_result(Polytope(A, b, mask), "smooth")


def _bbox(A, b, mask):
    return bounding_box(Polytope(A, b, mask))


def _batch(seed, m, N, count, kind="plain"):
    rng = np.random.default_rng(seed)
    data = [random_polytope(rng, m, N, kind) for _ in range(count)]
    return np.stack([d[0] for d in data]), np.stack([d[1] for d in data])


@functools.cache
def _clarabel_chebyshev(m, N):
    """The Chebyshev LP as a parametrised cvxpy problem (canonicalised once)."""
    c, r = cp.Variable(m), cp.Variable()
    A, nrm, b = cp.Parameter((N, m)), cp.Parameter(N), cp.Parameter(N)
    return cp.Problem(cp.Maximize(r), [A @ c + cp.multiply(nrm, r) <= b]), r, A, nrm, b


@pytest.mark.parametrize("m", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_chebyshev_against_highs_and_clarabel(m):
    A, b = _batch(m, m, 20, 300, "redundant")
    ball, vol, _ = run_batched(_chebyshev, *pad_batch(A, b, N=NBATCH))
    assert np.all(ball.status == GeometryStatus.OK)
    np.testing.assert_allclose(vol.volume, unit_ball_volume(m) * ball.radius**m, rtol=1e-12)
    for i in range(len(A)):
        _, r_ref = highs_chebyshev(A[i], b[i])
        assert float(ball.radius[i]) == pytest.approx(r_ref, abs=1e-9)
        nrm = np.linalg.norm(A[i], axis=1)
        assert np.all(A[i] @ ball.center[i] + nrm * ball.radius[i] <= b[i] + 1e-9)
    prob, r, Ap, nrm_p, bp = _clarabel_chebyshev(m, A.shape[1])
    for i in range(30):  # Clarabel, slower, on a subset
        Ap.value, nrm_p.value, bp.value = A[i], np.linalg.norm(A[i], axis=1), b[i]
        prob.solve(**CLARABEL)
        assert float(ball.radius[i]) == pytest.approx(r.value, abs=1e-6)


@pytest.mark.parametrize("m", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_ellipsoid_against_clarabel(m):
    A, b = _batch(10 + m, m, 16, 25)
    res, vol = run_batched(_ellipsoid, *pad_batch(A, b, N=NBATCH))
    assert np.all(res.status == GeometryStatus.OK)
    np.testing.assert_allclose(
        vol.volume, unit_ball_volume(m) * np.linalg.det(res.B), rtol=1e-12, atol=0
    )
    for i in range(len(A)):
        B, d = clarabel_ellipsoid(A[i], b[i])
        assert float(np.linalg.det(res.B[i])) == pytest.approx(np.linalg.det(B), rel=1e-6)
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
    res, _ = run_batched(_ellipsoid, *pad_batch(A, b, N=NBATCH))
    assert np.all(res.status == GeometryStatus.OK)
    for i in range(0, 400, 40):
        B, _ = clarabel_ellipsoid(A[i], b[i])
        assert float(np.linalg.det(res.B[i])) == pytest.approx(np.linalg.det(B), rel=1e-5)


SMOOTH_BOX = fscbf.Box(-jnp.full(2, 3.5), jnp.full(2, 3.5))


@jax.jit
def _smooth_in_box(A, b, mask):
    """The smooth volume over a fixed box (so that finite differences do not move the
    quadrature nodes), with its gradient."""
    f = lambda A, b: fscbf.volume(Polytope(A, b, mask), "smooth", box=SMOOTH_BOX)  # noqa: E731
    return jax.value_and_grad(f, argnums=(0, 1))(A, b)


def _value_and_grad(method, A, b):
    """`(V, (dV/dA, dV/db))` for the `n` rows given, through the padded functions."""
    if method != "smooth":
        r, g = padded_volume(method, A, b)
        return float(r.volume), g
    n = len(b)
    v, (gA, gb) = _smooth_in_box(*pad_to(A, b))
    return float(v), (np.asarray(gA)[:n], np.asarray(gb)[:n])


@pytest.mark.parametrize("method", ["chebyshev", "ellipsoid", "smooth"])
def test_gradients_against_finite_differences(method):
    rng = np.random.default_rng(5)
    A, b = random_polytope(rng, 2, 10)
    _, (gA, gb) = _value_and_grad(method, A, b)
    fdA = central_diff(lambda x: _value_and_grad(method, x, b)[0], A)
    fdb = central_diff(lambda x: _value_and_grad(method, A, x)[0], b)
    scale = max(np.abs(fdA).max(), np.abs(fdb).max())
    np.testing.assert_allclose(gA, fdA, atol=1e-5 * scale)
    np.testing.assert_allclose(gb, fdb, atol=1e-5 * scale)


@jax.jit
def _center_jacobian(A, b, mask):
    return jax.jacobian(lambda b: fscbf.chebyshev_ball(Polytope(A, b, mask)).center)(b)


@pytest.mark.slow
def test_chebyshev_center_gradient_and_degenerate_rows_finite():
    # the square [-1, 1]^2 with its top row duplicated and a redundant row
    A = np.array([[1.0, 0], [0, 1], [-1, 0], [0, -1], [0, 1], [1, 1]])
    b = np.array([1.0, 1, 1, 1, 1, 5])
    for method in ("chebyshev", "ellipsoid", "exact", "smooth"):
        _, (_, g) = padded_volume(method, A, b)
        assert np.all(np.isfinite(g)), method
        assert float(g[5]) == pytest.approx(0.0, abs=1e-6), method  # the redundant row
    J = np.asarray(_center_jacobian(*pad_to(A, b)))
    assert np.all(np.isfinite(J)) and np.all(J[:, len(b) :] == 0)


@pytest.mark.slow  # every method at m = 2 and 3 on 60 instances, ~50 s alone
def test_ordering_invariants():
    """chebyshev <= ellipsoid <= exact <= bounding box and smooth <= exact, on every one
    of 200 random polytopes in m = 2 and 3."""
    for m in (2, 3):
        A, b = _batch(20 + m, m, 14, 100)
        padded = pad_batch(A, b, N=NBATCH)
        v = {
            "chebyshev": run_batched(_chebyshev, *padded)[1].volume,
            "ellipsoid": run_batched(_ellipsoid, *padded)[1].volume,
            "exact": run_batched(exact_batch, *padded).volume,
            "smooth": run_batched(_smooth, A, b, np.ones(b.shape, bool)).volume,
        }
        lo, hi, _ = run_batched(_bbox, *padded)
        box = np.prod(hi - lo, axis=1)
        assert np.all(v["chebyshev"] <= v["ellipsoid"] * (1 + 1e-9))
        assert np.all(v["ellipsoid"] <= v["exact"] * (1 + 1e-9))
        assert np.all(v["exact"] <= box * (1 + 1e-9))
        assert np.all(v["smooth"] <= v["exact"])
        assert np.all(v["smooth"] > 0.2 * v["exact"])  # and not trivially so


@pytest.mark.slow  # five sample sizes, each compiled, ~17 s
def test_monte_carlo_converges_at_sqrt_rate():
    rng = np.random.default_rng(0)
    A, b = random_polytope(rng, 2, 12)
    P = Polytope(A, b)
    exact = float(padded_volume("exact", A, b)[0].volume)
    keys = jax.random.split(jax.random.key(1), 200)
    Ks = np.array([256, 1024, 4096, 16384])
    rmse = []
    for K in Ks:
        f = jax.jit(
            jax.vmap(
                lambda key, K=int(K): fscbf.volume_result(P, "monte_carlo", key=key, samples=K)
            )
        )
        r = f(keys)
        est, se = np.asarray(r.volume), np.asarray(r.stderr)
        rmse.append(np.sqrt(np.mean((est - exact) ** 2)))
        if K == 4096:
            # the same key gives the same number, and the stderr is honest
            np.testing.assert_array_equal(np.asarray(f(keys).volume), est)
            assert np.all(np.abs(est - exact) < 5 * se)
    slope = np.polyfit(np.log(Ks), np.log(rmse), 1)[0]
    assert -0.62 < slope < -0.38, slope


@jax.jit
@functools.partial(jax.vmap, in_axes=(None, None, 0))
def _smooth_sharpness(A, b, k):
    return fscbf.volume(Polytope(A, b), "smooth", sharpness=k, resolution=400)


@pytest.mark.slow  # a sweep of sharpness, ~7 s
def test_smooth_approaches_exact_as_sharpness_grows():
    A, b = random_polytope(np.random.default_rng(3), 2, 10)
    P = Polytope(A, b)
    exact = float(padded_volume("exact", A, b)[0].volume)
    vs = [float(v) for v in _smooth_sharpness(A, b, jnp.array([10.0, 100.0, 1000.0]))]
    assert vs[0] < vs[1] < vs[2] <= exact
    assert vs[2] > 0.99 * exact
    assert float(fscbf.volume(P, "smooth", step="sigmoid")) < exact
    with pytest.raises(ValueError, match="`step`"):
        fscbf.volume(P, "smooth", step="erf")


@pytest.mark.slow
def test_diagnostics_conflicts_are_irreducible():
    rng = np.random.default_rng(9)
    draws = []
    for _ in range(200):
        m = int(rng.integers(2, 4))
        draws.append((rng.normal(size=(12, m)), rng.normal(size=12) - 0.3))
    diags = {}
    for m in (2, 3):
        idx = [i for i, (A, _) in enumerate(draws) if A.shape[1] == m]
        A, b = np.stack([draws[i][0] for i in idx]), np.stack([draws[i][1] for i in idx])
        res = run_batched(_chebyshev, *pad_batch(A, b, N=NBATCH))[2]
        diags.update(
            {i: jax.tree_util.tree_map(lambda x, j=j: x[j], res) for j, i in enumerate(idx)}
        )
    checked = 0
    for i, (A, b) in enumerate(draws):
        m, d = A.shape[1], diags[i]
        assert not np.any(d.conflict[len(b) :])  # never a padding row
        nrm = np.linalg.norm(A, axis=1)
        feas = linprog(np.zeros(m), A_ub=A, b_ub=b, bounds=[(None, None)] * m).status == 0
        assert bool(d.empty) == (not feas)
        if feas:
            assert float(d.margin) >= -1e-12 and not np.any(d.conflict)
            continue
        assert float(d.margin) < 0
        rows = np.flatnonzero(d.conflict[: len(b)])
        assert 1 <= len(rows) <= m + 1
        sub = linprog(np.zeros(m), A_ub=A[rows], b_ub=b[rows], bounds=[(None, None)] * m)
        assert sub.status == 2  # the subset alone conflicts
        for r in rows:  # and every proper subset is feasible: irreducible
            keep = rows[rows != r]
            if len(keep):
                lp = linprog(np.zeros(m), A_ub=A[keep], b_ub=b[keep], bounds=[(None, None)] * m)
                assert lp.status in (0, 3)
        # the margin: the least-violating centre violates some row by exactly |r|
        assert np.max((A @ d.center - b) / nrm) == pytest.approx(-float(d.margin), abs=1e-9)
        checked += 1
    assert checked > 30


CASES = {
    "empty": GeometryStatus.EMPTY,
    "zero_bad": GeometryStatus.EMPTY,
    "unbounded": GeometryStatus.UNBOUNDED,
    "nan": GeometryStatus.BAD_INPUT,
    "zero_ok": GeometryStatus.OK,
    "masked_nan": GeometryStatus.OK,
}


@pytest.mark.slow
@settings(max_examples=80, deadline=None)
@given(
    method=st.sampled_from(sorted(METHODS)),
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
    pad = NPAD - len(b)
    A = np.r_[A, rng.normal(size=(pad, 2))]
    b = np.r_[b, -np.ones(pad)]
    mask = np.r_[mask, np.zeros(pad, bool)]
    r, grads = volume_and_grad(method)(A, b, mask, jax.random.key(seed))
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
        for g in grads:  # dV/dA and dV/db
            assert np.all(np.isfinite(np.asarray(g)))


def test_unit_ball_volume():
    assert unit_ball_volume(2) == pytest.approx(np.pi)
    assert unit_ball_volume(3) == pytest.approx(4 / 3 * np.pi)


def test_estimator_registry():
    """Each method's properties, and the errors for unknown names and options, raised
    before anything is computed."""
    assert METHODS == ("exact", "monte_carlo", "chebyshev", "ellipsoid", "smooth")
    assert all(isinstance(estimator(n), Estimator) and estimator(n).name == n for n in METHODS)
    assert [n for n in METHODS if not estimator(n).differentiable] == ["monte_carlo"]
    assert estimator("exact").dims == (1, 2, 3)
    assert all(estimator(n).dims is None for n in METHODS if n != "exact")
    assert estimator("exact").supports(3) and not estimator("exact").supports(4)
    mc, smooth = estimator("monte_carlo"), estimator("smooth")
    assert mc.options == {"key", "samples", "box"} and mc.required == ("key",)
    assert smooth.options == {"sharpness", "resolution", "box", "step"} and smooth.required == ()
    for n in ("exact", "chebyshev", "ellipsoid"):
        assert estimator(n).options == frozenset() and estimator(n).required == ()
    # the ellipsoid starts from a given Chebyshev ball (the FS-CBF-QP's margin LP's)
    assert [n for n in METHODS if estimator(n).takes_ball] == ["ellipsoid"]
    with pytest.raises(ValueError, match=r"`method` must be one of \('exact', 'monte_carlo'"):
        estimator("simplex")
    with pytest.raises(ValueError, match="`method`"):
        estimator(None)  # type: ignore[arg-type]

    P = Polytope(jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]), jnp.ones(4))
    with mock.patch("fscbf.geometry._volume._volume_result", side_effect=AssertionError):
        with pytest.raises(ValueError, match=r"unknown option `samples`.*no options"):
            fscbf.volume(P, "exact", samples=10)
        with pytest.raises(ValueError, match=r"unknown option `sharpnes`.*`sharpness`"):
            fscbf.volume_result(P, "smooth", sharpnes=3.0)
        with pytest.raises(ValueError, match="needs `key`"):
            fscbf.volume(P, "monte_carlo")
        with pytest.raises(ValueError, match="needs `key`"):
            fscbf.volume(P, "monte_carlo", key=None, samples=10)
        with pytest.raises(ValueError, match=r"m = 1, 2 or 3 controls; got m = 4\. Use method="):
            fscbf.volume(Polytope(jnp.ones((5, 4)), jnp.ones(5)), "exact")
        with pytest.raises(ValueError, match="`method`"):
            fscbf.volume_result(P, "simplex")
    with pytest.raises(ValueError, match="unknown option `samples`"):
        estimator("chebyshev").check({"samples": 3})
    ball = fscbf.chebyshev_ball(P)
    with pytest.raises(ValueError, match="unknown option `ball`"):
        fscbf.volume(P, "ellipsoid", ball=ball)  # the FS filter's seam, not an option
    with pytest.raises(TypeError, match="`ball`"):
        estimator("exact")(P, ball=ball)
    warm = jax.jit(lambda P, ball: estimator("ellipsoid")(P, ball=ball))(P, ball)
    assert int(warm.status) == GeometryStatus.OK
    assert float(warm.volume) == pytest.approx(float(fscbf.volume(P, "ellipsoid")), rel=1e-6)
    estimator("monte_carlo").check({"key": jax.random.key(0), "samples": 8}, m=7)
    # calling an estimator checks and then estimates (traced here, not run)
    out = jax.eval_shape(lambda: estimator("exact")(P))
    assert isinstance(out, fscbf.geometry.VolumeResult) and out.volume.shape == ()
    with pytest.raises(ValueError, match="unknown option"):
        estimator("exact")(P, box=None)


@pytest.mark.slow  # every method at a shape of its own, ~18 s
def test_no_live_rows_is_the_whole_space():
    """No rows at all (N = 0; padded to one masked row, so the all-masked path too):
    unbounded, for every method and the geometry routines, never a crash (N = 0 used to
    fail in a max over no rows)."""
    rows = 0
    from fscbf.geometry import bounding_box, chebyshev_ball, diagnose, inscribed_ellipsoid

    P = Polytope(jnp.ones((rows, 2)), jnp.ones(rows), jnp.zeros(rows, bool))
    for method in METHODS:
        opts = {"key": jax.random.key(0)} if method == "monte_carlo" else {}
        r = fscbf.volume_result(P, method, **opts)
        assert int(r.status) == GeometryStatus.UNBOUNDED and float(r.volume) == np.inf, method
    assert int(chebyshev_ball(P).status) == GeometryStatus.UNBOUNDED
    assert int(inscribed_ellipsoid(P).status) == GeometryStatus.UNBOUNDED
    assert int(bounding_box(P)[2]) == GeometryStatus.UNBOUNDED
    d = diagnose(P)
    assert not bool(d.empty) and d.conflict.shape == (rows,)
    res = fscbf.cbf_qp(P, jnp.array([0.3, -0.2]))
    np.testing.assert_allclose(res.u, [0.3, -0.2])


@pytest.mark.slow  # both dtypes of the ellipsoid, ~12 s
def test_ellipsoid_in_float32_converges_and_matches_float64():
    """float32 tolerances (duality gap 1e-4, final decrement 1e-3): the unit square and
    random bounded polygons converge with OK to within 1e-4 of float64, and the gradient is
    finite; where float32 cannot finish, the status says NOT_CONVERGED, never OK with a
    wrong value. (It used to be NOT_CONVERGED even on the unit square.)"""
    sq = Polytope(jnp.asarray(np.r_[np.eye(2), -np.eye(2)], jnp.float32), jnp.ones(4, jnp.float32))
    r = fscbf.volume_result(sq, "ellipsoid")
    assert int(r.status) == GeometryStatus.OK and r.volume.dtype == jnp.float32
    assert abs(float(r.volume) / np.pi - 1) < 1e-4
    g = jax.grad(lambda b: fscbf.volume(Polytope(sq.A, b), "ellipsoid"))(sq.b)
    np.testing.assert_allclose(np.asarray(g), np.pi / 2, rtol=1e-3)
    rng = np.random.default_rng(0)
    ok = 0
    for _ in range(30):
        A, b = random_polytope(rng, 2, 8)
        r64 = fscbf.volume_result(Polytope(jnp.asarray(A), jnp.asarray(b)), "ellipsoid")
        P32 = Polytope(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32))
        r32 = fscbf.volume_result(P32, "ellipsoid")
        assert int(r64.status) == GeometryStatus.OK
        assert int(r32.status) in (GeometryStatus.OK, GeometryStatus.NOT_CONVERGED)
        if int(r32.status) == GeometryStatus.OK:
            ok += 1
            assert abs(float(r32.volume) / float(r64.volume) - 1) < 1e-4
    assert ok >= 27
