"""Degenerate geometry (issue 10, item 2): nearly parallel and duplicated rows in the
exact volume, lower-dimensional sets (`DEGENERATE`), scale invariance in float32, and
one verdict on emptiness shared by every method, `diagnose` and `cbf_qp`.

References: scipy/qhull (`HalfspaceIntersection` + `ConvexHull`) in float64; for
float32 inputs, the same inputs cast exactly to float64 and recomputed there."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import far_rows, scipy_volume

import fscbf
from fscbf import GeometryStatus, Polytope
from fscbf.geometry import METHODS, flat_tol

#: rows of a near-parallel instance: 6 random + 2m box + a near-parallel copy + a duplicate
NROWS = {2: 12, 3: 14}


def _near_parallel(rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
    """A random bounded polytope with one row repeated exactly and once more rotated by an
    angle `10^U(-12, -2)` (offset moved by up to that much), rows shuffled."""
    th = rng.normal(size=(6, m))
    th /= np.linalg.norm(th, axis=1, keepdims=True)
    A = np.vstack([th, np.eye(m), -np.eye(m)])
    b = np.concatenate([rng.uniform(0.5, 1.5, 6), 2.0 * np.ones(2 * m)])
    k = int(rng.integers(len(A)))
    angle = 10.0 ** rng.uniform(-12, -2)
    d = rng.normal(size=m)
    d -= (d @ A[k]) * A[k]
    d /= np.linalg.norm(d)
    near = A[k] + angle * d
    b_near = b[k] + rng.choice([-1.0, 0.0, 1.0]) * angle * rng.uniform()
    A = np.vstack([A, near, A[k]])
    b = np.concatenate([b, [b_near, b[k]]])
    p = rng.permutation(len(A))
    return A[p], b[p]


@functools.cache
def _exact_batch():
    return jax.jit(jax.vmap(lambda A, b: fscbf.volume_result(Polytope(A, b), "exact")))


@pytest.mark.parametrize("m", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_exact_with_nearly_parallel_and_duplicated_rows(m):
    """120 instances per dimension, angles down to 1e-12: float64 against qhull, float32
    against float64 on the same (float32) numbers."""
    rng = np.random.default_rng(7 + m)
    cases = [_near_parallel(rng, m) for _ in range(120)]
    A = np.stack([c[0] for c in cases])
    b = np.stack([c[1] for c in cases])
    f = _exact_batch()
    r64 = f(jnp.asarray(A), jnp.asarray(b))
    assert np.all(np.asarray(r64.status) == GeometryStatus.OK)
    ref = np.array([scipy_volume(a, c) for a, c in zip(A, b, strict=True)])
    # 2-D: round-off; 3-D: the sqrt(eps) parallel test (see _exact._measure)
    np.testing.assert_allclose(np.asarray(r64.volume), ref, rtol=1e-12 if m == 2 else 1e-8)

    A32, b32 = A.astype(np.float32), b.astype(np.float32)
    r32 = f(jnp.asarray(A32), jnp.asarray(b32))
    assert np.all(np.asarray(r32.status) == GeometryStatus.OK)
    same = f(jnp.asarray(A32.astype(np.float64)), jnp.asarray(b32.astype(np.float64)))
    np.testing.assert_allclose(
        np.asarray(r32.volume), np.asarray(same.volume), rtol=2e-6 if m == 2 else 3e-4
    )


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("angle", [1e-4, 1e-8, 1e-14])
def test_the_reported_near_parallel_square(dtype, angle):
    """The issue's case: rows [1,0], [1,t], [-1,0], [0,1], [0,-1], b = 1 (was 3.49995 in
    float32 at t = 1e-4 and 3.5 in float64 at t ~ 1e-14; the area is 4 - t / 2)."""
    A = jnp.asarray([[1, 0], [1, angle], [-1, 0], [0, 1], [0, -1]], dtype)
    r = fscbf.volume_result(Polytope(A, jnp.ones(5, dtype)), "exact")
    assert int(r.status) == GeometryStatus.OK
    tol = 1e-6 if dtype == jnp.float32 else 1e-12
    assert float(r.volume) == pytest.approx(4.0 - angle / 2, rel=tol)


def _all(P: Polytope) -> dict[str, fscbf.geometry.VolumeResult]:
    return {
        m: fscbf.volume_result(P, m, **({"key": jax.random.key(0)} if m == "monte_carlo" else {}))
        for m in METHODS
    }


@jax.jit
def _flat_checks(A, b, mask):
    """Every method's result and gradient in `b`, `diagnose` and `cbf_qp` on one set
    (4 rows: one compile per dtype)."""
    P = Polytope(A, b, mask)
    grads = {
        n: jax.grad(lambda bb, n=n: fscbf.volume(Polytope(A, bb, mask), n))(b)
        for n in ("exact", "chebyshev", "ellipsoid", "smooth")
    }
    q = fscbf.cbf_qp(P, jnp.asarray([3.0, -1.0], A.dtype))
    return _all(P), grads, fscbf.diagnose(P), q


SQUARE = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


@pytest.mark.slow  # every method and its gradient per dtype, ~17 s of compiling each
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize(
    "A, b",
    [
        (SQUARE, [0.0, 0.0, 0.0, 0.0]),  # the origin
        (SQUARE, [1.0, 1.0, 0.0, 0.0]),  # a segment on an axis
        (SQUARE, [2.0, -2.0, 1.0, 1.0]),  # the segment x = 2
        ([[1.0, -1.0], [-1.0, 1.0], [1.0, 0.0], [-1.0, 0.0]], [0.0, 0.0, 1.0, 1.0]),  # diagonal
        ([[1.0, 1.0], [-1.0, -1.0]], [0.5, -0.5]),  # a line: flat though unbounded
        (  # a point of three rows at 120 degrees through (0.3, 0.7)
            [[1.0, 0.0], [-0.5, 3**0.5 / 2], [-0.5, -(3**0.5) / 2]],
            [0.3, -0.15 + 0.7 * 3**0.5 / 2, -0.15 - 0.7 * 3**0.5 / 2],
        ),
    ],
    ids=["point", "segment", "offset-segment", "diagonal", "line", "tri-point"],
)
def test_lower_dimensional_sets_are_degenerate_everywhere(A, b, dtype):
    """Every method gives volume 0 with status DEGENERATE (smooth gave NaN with OK),
    `diagnose` says not empty, and `cbf_qp` solves it (its verdict agrees)."""
    A, b = np.asarray(A, float), np.asarray(b, float)
    n = len(b)
    mask = np.arange(4) < n
    A = np.concatenate([A, np.zeros((4 - n, 2))])
    b = np.concatenate([b, -np.ones(4 - n)])  # masked: would empty the set if live
    res, grads, d, q = _flat_checks(jnp.asarray(A, dtype), jnp.asarray(b, dtype), mask)
    for name, r in res.items():
        if name == "exact" and n == 3:
            # three lines through one point: whether round-off leaves a vertex is a toss;
            # any verdict within the tolerance band, never a real area
            assert float(r.volume) <= 100 * float(jnp.finfo(dtype).eps), name
            continue
        assert int(r.status) == GeometryStatus.DEGENERATE, name
        assert float(r.volume) == 0.0, name
    assert not bool(d.empty) and int(d.status) == GeometryStatus.DEGENERATE
    assert abs(float(d.margin)) <= flat_tol(dtype) * 2.0
    assert int(q.status) == fscbf.QPStatus.SOLVED
    assert bool(Polytope(jnp.asarray(A, dtype), jnp.asarray(b, dtype), mask).contains(q.u, 1e-4))
    # the gradient of a degenerate volume is zero, not NaN
    for name, g in grads.items():
        assert np.all(np.isfinite(np.asarray(g))), name
        if not (name == "exact" and n == 3):
            assert np.all(np.asarray(g) == 0.0), name


@pytest.mark.slow
@pytest.mark.parametrize("scale", [1e8, 1e-8])
def test_scale_invariance_in_float32(scale):
    """A box of side `2 scale` in float32: every method's volume over `scale^2` matches
    its unit-box value (chebyshev said EMPTY and Monte Carlo 0 at 1e8)."""
    unit = _all(Polytope(jnp.asarray(SQUARE, jnp.float32), jnp.ones(4, jnp.float32)))
    big = _all(Polytope(jnp.asarray(SQUARE, jnp.float32), jnp.full(4, scale, jnp.float32)))
    for name in METHODS:
        assert int(big[name].status) == GeometryStatus.OK, name
        got = float(big[name].volume) / scale**2
        assert got == pytest.approx(float(unit[name].volume), rel=1e-5), name
    b = fscbf.chebyshev_ball(
        Polytope(jnp.asarray(SQUARE, jnp.float32), jnp.full(4, scale, jnp.float32))
    )
    assert float(b.radius) == pytest.approx(scale, rel=1e-6)
    lo, hi, st = fscbf.geometry.bounding_box(
        Polytope(jnp.asarray(SQUARE, jnp.float32), jnp.full(4, scale, jnp.float32))
    )
    np.testing.assert_allclose(np.asarray(hi), [scale, scale], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(lo), [-scale, -scale], rtol=1e-6)
    assert int(st) == GeometryStatus.OK


def test_scale_keeps_gradients_exact():
    """The rescaling carries no gradient of its own: dV/db at scale 1e3 is the unit
    box's times 1e3 (float64, exact: F_i = facet length)."""
    A = jnp.asarray(SQUARE)
    g = jax.grad(lambda b: fscbf.volume(Polytope(A, b), "exact"))(jnp.full(4, 1e3))
    np.testing.assert_allclose(np.asarray(g), 2e3 * np.ones(4), rtol=1e-12)


@functools.cache
def _verdicts():
    def one(A, b, mask):
        P = Polytope(A, b, mask)
        out = {m: r.status for m, r in _all(P).items()}
        out["margin"] = fscbf.diagnose(P).margin
        out["diag_empty"] = fscbf.diagnose(P).empty
        out["qp"] = fscbf.cbf_qp(P, jnp.zeros(A.shape[1], A.dtype)).status
        return out

    return jax.jit(jax.vmap(one))


@pytest.mark.slow  # every method on 200 polytopes per dtype, ~17 s each
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_emptiness_verdicts_agree_beyond_the_tolerance(dtype):
    """200 random 2-D polytopes around the empty/nonempty boundary (a box shifted so its
    margin is `+-10^U(-7, 0)`, plus random rows): wherever the Chebyshev margin is beyond
    `10 flat_tol` (relative to the scale), every method says EMPTY exactly when the
    margin is negative, `diagnose` agrees and `cbf_qp` says INFEASIBLE / SOLVED."""
    rng = np.random.default_rng(3)
    K, N = 200, 8
    A = np.zeros((K, N, 2))
    b = np.zeros((K, N))
    for k in range(K):
        th = rng.uniform(0, 2 * np.pi, 4)
        A[k, :4] = np.stack([np.cos(th), np.sin(th)], axis=1)
        b[k, :4] = rng.uniform(0.2, 2.0, 4)
        A[k, 4:] = SQUARE
        w = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-7, 0)
        b[k, 4:] = [w, w, 1.0, 1.0]  # the slab |x| <= w: empty for w < 0
    mask = np.ones((K, N), bool)
    out = jax.tree_util.tree_map(
        np.asarray, _verdicts()(jnp.asarray(A, dtype), jnp.asarray(b, dtype), jnp.asarray(mask))
    )
    scale = np.max(np.abs(b), axis=1)
    band = 10.0 * flat_tol(dtype) * scale
    sure_empty = out["margin"] < -band
    sure_full = out["margin"] > band
    assert sure_empty.sum() > 50 and sure_full.sum() > 50
    for name in METHODS:
        st = out[name]
        assert np.all(st[sure_empty] == GeometryStatus.EMPTY), name
        assert np.all(st[sure_full] != GeometryStatus.EMPTY), name
    assert np.all(out["diag_empty"][sure_empty]) and not np.any(out["diag_empty"][sure_full])
    assert np.all(out["qp"][sure_empty] == fscbf.QPStatus.INFEASIBLE)
    assert np.all(out["qp"][sure_full] == fscbf.QPStatus.SOLVED)


@pytest.mark.slow
@pytest.mark.parametrize("dtype, far", [(jnp.float64, 1e10), (jnp.float32, 1e5)])
def test_a_far_redundant_row_keeps_the_interior(dtype, far):
    """A triangle with a redundant row `x <= far`: every method keeps its answer (the
    flatness tolerance follows the rows that bind, not the largest offset)."""
    A = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0], [1.0, 0.0]], dtype)
    b = jnp.asarray([1.0, 1.0, 1.0, far], dtype)
    res, _, d, q = _flat_checks(A, b, np.ones(4, bool))
    ref, _, _, _ = _flat_checks(A, b, np.arange(4) < 3)
    for name in METHODS:
        assert int(res[name].status) == GeometryStatus.OK, name
        assert float(res[name].volume) == pytest.approx(float(ref[name].volume), rel=1e-4), name
    assert not bool(d.empty) and int(q.status) == fscbf.QPStatus.SOLVED


def test_a_thin_wedge_keeps_its_exact_area_in_float32():
    """x <= 0 and a row 1e-3 rad from its opposite, |y| <= 1: a wedge of area 5e-4 (not a
    pinched pair)."""
    th = 1e-3
    A = jnp.asarray([[1.0, 0.0], [-np.cos(th), -np.sin(th)], [0.0, 1.0], [0.0, -1.0]], jnp.float32)
    r = fscbf.volume_result(Polytope(A, jnp.asarray([0.0, 0.0, 1.0, 1.0], jnp.float32)), "exact")
    assert int(r.status) == GeometryStatus.OK
    assert float(r.volume) == pytest.approx(np.tan(th) * 0.5, rel=1e-3)  # y in [0, 1]


# ------------------------------------------------- far redundant rows (issue 27, item 1)


@pytest.mark.slow  # ~7 s cold
def test_a_far_row_leaves_the_float32_ball_inside():
    """A redundant row whose input gain is round-off (`0.001338 u <= 2.024`, 1513 away)
    beside the rows that bind at 0.5: solved in units of the farthest row, float32's LP
    tolerance left the ball 0.0056 over `u <= 0.5` with status OK; in units of the rows
    that bind it is the interval's own ball, and the bounding box is the interval."""
    A = np.array([[2.241], [0.001338], [2.790], [1.0], [-1.0]])
    b = np.array([1.133, 2.024, 5.659, 0.5, 0.5])
    P = Polytope(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32))
    ball = fscbf.chebyshev_ball(P)
    assert int(ball.status) == GeometryStatus.OK
    c, r = float(ball.center[0]), float(ball.radius)
    # float64's answer is c = 0, r = 0.5 (the rows u <= 0.5 and -u <= 0.5 bind)
    assert abs(c) <= 1e-6 and abs(r - 0.5) <= 1e-6
    assert np.all(A[:, 0] * c + r * np.abs(A[:, 0]) <= b + 1e-6)
    lo, hi, status = fscbf.geometry.bounding_box(P)
    assert int(status) == GeometryStatus.OK
    np.testing.assert_allclose([float(lo[0]), float(hi[0])], [-0.5, 0.5], atol=1e-6)
    # a row only 35 times farther out, beside two that differ by 2e-4 (the review's case)
    A = np.array([[1.0], [1.0], [-1.0], [1.0 / 35.0]])
    b = np.array([0.5, 0.5002, 0.5, 1.0])
    P = Polytope(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32))
    ball = fscbf.chebyshev_ball(P)
    reach = A[:, 0] * float(ball.center[0]) + float(ball.radius) * np.abs(A[:, 0])
    assert int(ball.status) == GeometryStatus.OK and np.all(reach <= b + 1e-6)
    assert abs(float(fscbf.geometry.bounding_box(P)[1][0]) - 0.5) <= 1e-6


#: float32 against float64 on the same numbers, relative, where float32 says OK
FAR_ROW_TOL = {"chebyshev": 1e-5, "smooth": 1e-5, "exact": 1e-5, "ellipsoid": 2e-4}


def _volumes(method: str, A: np.ndarray, b: np.ndarray, mask: np.ndarray):
    """`volume_result` of every set, vmapped (in the arrays' dtype)."""
    one = lambda A, b, M: fscbf.volume_result(Polytope(A, b, M), method)  # noqa: E731
    return jax.jit(jax.vmap(one))(jnp.asarray(A), jnp.asarray(b), jnp.asarray(mask))


@pytest.mark.slow  # 4 methods x 2 dims x 2 dtypes, vmapped over 300 sets each (~2 min)
@pytest.mark.parametrize("m", [1, 2])
def test_far_redundant_rows_in_both_precisions(m):
    """300 random sets per dimension with a far row (`helpers.far_rows`: a tiny gain
    1e-9..1e-2 or an offset 1e2..1e8 times the set's, redundant, or a tiny-gain row no
    input in the box meets): in float32 and float64 every method says OK for the nonempty
    sets and EMPTY for the empty ones, every Chebyshev ball lies inside P, and every
    float32 volume agrees with float64's on the same numbers within the README's float32
    table."""
    A, b, mask, kind = far_rows(np.random.default_rng(27 + m), 300, m)
    A32, b32 = A.astype(np.float32), b.astype(np.float32)
    A64, b64 = A32.astype(np.float64), b32.astype(np.float64)  # the same numbers
    want = np.where(kind == 2, GeometryStatus.EMPTY, GeometryStatus.OK)
    for Ad, bd, eps in ((A32, b32, 1e-6), (A64, b64, 1e-12)):
        one = lambda A, b, M: fscbf.chebyshev_ball(Polytope(A, b, M))  # noqa: E731
        balls = jax.jit(jax.vmap(one))(jnp.asarray(Ad), jnp.asarray(bd), jnp.asarray(mask))
        status = np.asarray(balls.status)
        assert np.array_equal(status, want), (Ad.dtype, np.flatnonzero(status != want))
        c, r = np.asarray(balls.center, float), np.asarray(balls.radius, float)
        assert np.all(r[kind == 2] < 0)
        reach = np.einsum("nkm,nm->nk", A64, c) + r[:, None] * np.linalg.norm(A64, axis=2)
        over = np.where(mask, reach - b64, -np.inf).max(axis=1)
        assert np.all(over[kind != 2] <= eps), (Ad.dtype, over[kind != 2].max())
    for method, tol in FAR_ROW_TOL.items():
        ref = _volumes(method, A64, b64, mask)
        assert np.array_equal(np.asarray(ref.status), want), method
        got = _volumes(method, A32, b32, mask)
        status = np.asarray(got.status)
        assert np.array_equal(status, want), (method, np.flatnonzero(status != want))
        ok = kind != 2
        v64 = np.asarray(ref.volume)[ok]
        rel = np.abs(np.asarray(got.volume, float)[ok] - v64) / v64
        assert np.all(rel <= tol), (method, rel.max())
        assert np.all(np.asarray(got.volume)[~ok] == 0.0), method


@pytest.mark.parametrize(
    ("dtype", "every_method"),
    [
        (jnp.float32, False),
        pytest.param(jnp.float32, True, marks=pytest.mark.slow),
        pytest.param(jnp.float64, True, marks=pytest.mark.slow),
    ],
)
def test_a_row_on_its_offset_alone(dtype, every_method):
    """A gain below what the dtype resolves beside its offset (`||a||^2` underflows, or
    `b / ||a||` overflows) is a row on its offset alone: beside the triangle `u_1, u_2,
    -u_1 - u_2 <= 0.5` it is vacuous when `b >= 0` (every method gives the triangle's
    answer, status OK) and empties the set when `b < 0` (EMPTY, volume 0, a negative
    Chebyshev radius; the CBF-QP says infeasible) -- never the scale of a row at infinity.
    The default tier checks exact, the ball and the QP; `every_method` all of them.
    """
    tri = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    inradius = 2 * 1.125 / (3.0 + 1.5 * np.sqrt(2.0))  # 2 area / perimeter
    tiny = 1e-44 if dtype == jnp.float32 else 1e-320  # subnormal: `||a||^2` is 0
    cases = [(tiny, 1.0), (tiny, -1.0), (0.0, -1.0)]
    if dtype == jnp.float32:  # `b / ||a||` beyond float32's largest number
        cases += [(1e-9, 1e30), (1e-9, -1e30)]
    for g, off in cases:
        A = jnp.asarray(np.r_[tri, [[g, g]]], dtype)
        P = Polytope(A, jnp.asarray(np.r_[0.5 * np.ones(3), off], dtype))
        expected = GeometryStatus.OK if off >= 0 else GeometryStatus.EMPTY
        for method, r in (_all(P) if every_method else {}).items():
            assert int(r.status) == expected, (g, off, method)
            if off < 0:
                assert float(r.volume) == 0.0, (g, off, method)
        r = fscbf.volume_result(P, "exact")
        assert int(r.status) == expected, (g, off)
        exact = float(r.volume)
        assert exact == pytest.approx(1.125 if off >= 0 else 0.0, rel=1e-6)
        ball = fscbf.chebyshev_ball(P)
        assert int(ball.status) == expected
        assert float(ball.radius) == pytest.approx(inradius if off >= 0 else -inradius, rel=1e-5)
        qp = fscbf.cbf_qp(P, jnp.asarray([0.3, 0.3], dtype))
        assert bool(qp.feasible) == (off >= 0), (g, off)
        if off >= 0:
            np.testing.assert_allclose(np.asarray(qp.u), [0.3, 0.3], atol=1e-6)
