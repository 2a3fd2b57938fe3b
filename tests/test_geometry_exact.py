"""Exact volume against scipy; its analytic gradient against finite differences.

Instances are padded with masked rows to fixed shapes (`helpers.NPAD`, `NMAX`), so each
function compiles once per dimension for the whole session."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    NBATCH,
    NPAD,
    central_diff,
    exact_batch,
    pad_rows,
    pad_to,
    padded_volume,
    random_polytope,
    run_batched,
    scipy_volume,
)

import fscbf
from fscbf import GeometryStatus, Polytope
from fscbf.viz import polygon_vertices

NMAX = NBATCH


@pytest.mark.parametrize(
    ("m", "kind"),
    [
        (2, "plain"),
        (2, "redundant"),
        (2, "parallel"),
        pytest.param(3, "plain", marks=pytest.mark.slow),
        pytest.param(3, "redundant", marks=pytest.mark.slow),
        pytest.param(3, "parallel", marks=pytest.mark.slow),
    ],
)  # m = 3 (~11 s cold for the first) in `make test-all`
def test_against_scipy(m, kind):
    """3 kinds x 2 dims x 400 = 2400 random bounded polytopes, N = 2m+1 .. 40."""
    rng = np.random.default_rng(100 * m + len(kind))
    data = [
        pad_rows(*random_polytope(rng, m, int(rng.integers(2 * m + 2, NMAX + 1)), kind), NMAX, rng)
        for _ in range(400)
    ]
    A, b, mask = (np.stack([d[k] for d in data]) for k in range(3))
    res = run_batched(exact_batch, A, b, mask)
    assert np.all(res.status == GeometryStatus.OK)
    ref = np.array([scipy_volume(A[i][mask[i]], b[i][mask[i]]) for i in range(len(A))])
    np.testing.assert_allclose(res.volume, ref, rtol=1e-9)


def test_interval_m1():
    A, b = np.array([[2.0], [-1.0], [1.0], [-4.0]]), np.array([3.0, 1.0, 5.0, 8.0])
    # u <= 1.5, u >= -1, u <= 5, u >= -2  ->  [-1, 1.5]
    r, (_, g) = padded_volume("exact", A, b)
    assert float(r.volume) == pytest.approx(2.5)
    np.testing.assert_allclose(g, [0.5, 1.0, 0.0, 0.0])  # 1 / |a_i| on the binding rows


def _grad_check(A, b, rtol=1e-5):
    """The analytic gradient against central differences of the same (padded) function."""
    _, (gA, gb) = padded_volume("exact", A, b)
    fdA = central_diff(lambda x: float(padded_volume("exact", x, b)[0].volume), A)
    fdb = central_diff(lambda x: float(padded_volume("exact", A, x)[0].volume), b)
    scale = max(np.abs(fdA).max(), np.abs(fdb).max())
    np.testing.assert_allclose(gA, fdA, atol=rtol * scale)
    np.testing.assert_allclose(gb, fdb, atol=rtol * scale)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_gradient_against_finite_differences(m):
    rng = np.random.default_rng(m)
    for _ in range(3):
        A, b = random_polytope(rng, m, 2 * m + 6)  # <= NPAD rows
        _grad_check(A, b)


def test_gradient_formula_square():
    # unit square [0, 1]^2: dV/db_i = facet length / |a_i| = 1; dV/da_i = -centroid of facet
    A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    b = np.array([1.0, 1.0, 0.0, 0.0])
    _, (gA, gb) = padded_volume("exact", A, b)
    np.testing.assert_allclose(gb, [1, 1, 1, 1])
    np.testing.assert_allclose(gA, -np.array([[1.0, 0.5], [0.5, 1.0], [0.0, 0.5], [0.5, 0.0]]))


def test_degenerate_gradients_are_finite():
    box = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]
    # a redundant row, a duplicated row, and a row through the vertex (1, 1)
    A = np.array([*box, [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    b = np.array([1.0, 1.0, 1.0, 1.0, 3.0, 2.0, 1.0])
    r, (gA, gb) = padded_volume("exact", A, b)
    assert float(r.volume) == pytest.approx(4.0)
    assert np.all(np.isfinite(gA)) and np.all(np.isfinite(gb))
    assert float(gb.sum()) == pytest.approx(8.0)  # the perimeter, counted once
    assert float(gb[4]) == 0.0  # the redundant row has no facet


def test_empty_unbounded_and_bad_input():
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    empty, (_, g) = padded_volume("exact", A, np.array([-1.0, -1.0, 1.0, 1.0]))
    assert float(empty.volume) == 0.0 and int(empty.status) == GeometryStatus.EMPTY
    np.testing.assert_array_equal(g, 0.0)
    half = padded_volume("exact", A[:3], np.ones(3))[0]
    assert np.isinf(float(half.volume)) and int(half.status) == GeometryStatus.UNBOUNDED
    none = padded_volume("exact", np.zeros((2, 2)), np.ones(2))[0]
    assert int(none.status) == GeometryStatus.UNBOUNDED  # zero rows with b >= 0 are vacuous
    zero_neg = np.concatenate([A, np.zeros((1, 2))]), np.array([1.0, 1, 1, 1, -1])
    assert int(padded_volume("exact", *zero_neg)[0].status) == GeometryStatus.EMPTY
    A_nan = A.copy()
    A_nan[0, 0] = np.nan
    nan = padded_volume("exact", A_nan, np.ones(4))[0]
    assert int(nan.status) == GeometryStatus.BAD_INPUT and np.isnan(float(nan.volume))
    masked = padded_volume("exact", A_nan, np.ones(4), np.array([False, True, True, True]))[0]
    assert int(masked.status) == GeometryStatus.UNBOUNDED
    with pytest.raises(ValueError, match="m = 1, 2 or 3"):
        fscbf.volume(Polytope(jnp.ones((5, 4)), jnp.ones(5)), "exact")
    with pytest.raises(ValueError, match="`method`"):
        fscbf.volume(Polytope(A, jnp.ones(4)), "simplex")


def test_polygon_vertices_match_the_exact_area():
    """`viz.polygon_vertices` (the library's Chebyshev centre, then scipy's vertex
    enumeration): its shoelace area is the exact area; empty, thin and unbounded
    polygons give no vertices."""
    rng = np.random.default_rng(4)
    for i in range(30):
        A, b = random_polytope(
            rng, 2, int(rng.integers(5, NPAD + 1)), ("plain", "redundant")[i % 2]
        )
        A, b, mask = pad_to(A, b)
        v = polygon_vertices(A, b, mask)
        x, y = v[:, 0], v[:, 1]
        area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)  # > 0: counter-clockwise
        exact = float(padded_volume("exact", A[mask], b[mask])[0].volume)
        assert area == pytest.approx(exact, rel=1e-9)
    box = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    for A, b in [
        (box, np.array([-1.0, 1.0, -1.0, 1.0])),  # empty
        (box, np.array([1e-13, 1.0, 1e-13, 1.0])),  # zero width
        (box[:3], np.ones(3)),  # unbounded
        (np.r_[box, [[0.0, 0.0]]], np.r_[np.ones(4), -1.0]),  # a zero row with b < 0
    ]:
        assert polygon_vertices(*pad_to(A, b)).shape == (0, 2)
    np.testing.assert_allclose(
        polygon_vertices(box, np.ones(4)), [[-1, -1], [1, -1], [1, 1], [-1, 1]], atol=1e-12
    )
