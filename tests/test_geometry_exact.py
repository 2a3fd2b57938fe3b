"""Exact volume against scipy; its analytic gradient against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_diff, pad_rows, random_polytope, scipy_volume

import fscbf
from fscbf import GeometryStatus, Polytope

NMAX = 40
batched = jax.jit(jax.vmap(lambda A, b, k: fscbf.volume_result(Polytope(A, b, k), "exact")))


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("kind", ["plain", "redundant", "parallel"])
def test_against_scipy(m, kind):
    """3 kinds x 2 dims x 400 = 2400 random bounded polytopes, N = 2m+1 .. 40."""
    rng = np.random.default_rng(100 * m + len(kind))
    data = [
        pad_rows(*random_polytope(rng, m, int(rng.integers(2 * m + 2, NMAX + 1)), kind), NMAX, rng)
        for _ in range(400)
    ]
    A, b, mask = (np.stack([d[k] for d in data]) for k in range(3))
    res = batched(A, b, mask)
    assert np.all(np.asarray(res.status) == GeometryStatus.OK)
    ref = np.array([scipy_volume(A[i][mask[i]], b[i][mask[i]]) for i in range(len(A))])
    np.testing.assert_allclose(res.volume, ref, rtol=1e-9)


def test_interval_m1():
    P = Polytope(jnp.array([[2.0], [-1.0], [1.0], [-4.0]]), jnp.array([3.0, 1.0, 5.0, 8.0]))
    # u <= 1.5, u >= -1, u <= 5, u >= -2  ->  [-1, 1.5]
    assert float(fscbf.volume(P, "exact")) == pytest.approx(2.5)
    g = jax.grad(lambda b: fscbf.volume(Polytope(P.A, b), "exact"))(P.b)
    np.testing.assert_allclose(g, [0.5, 1.0, 0.0, 0.0])  # 1 / |a_i| on the binding rows


def _grad_check(A, b, rtol=1e-5):
    f = jax.jit(lambda A, b: fscbf.volume(Polytope(A, b), "exact"))
    gA, gb = jax.grad(f, argnums=(0, 1))(A, b)
    fdA = central_diff(lambda x: float(f(x, b)), A)
    fdb = central_diff(lambda x: float(f(A, x)), b)
    scale = max(np.abs(fdA).max(), np.abs(fdb).max())
    np.testing.assert_allclose(gA, fdA, atol=rtol * scale)
    np.testing.assert_allclose(gb, fdb, atol=rtol * scale)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_gradient_against_finite_differences(m):
    rng = np.random.default_rng(m)
    for _ in range(3):
        A, b = random_polytope(rng, m, 2 * m + 6)
        _grad_check(A, b)


def test_gradient_formula_square():
    # unit square [0, 1]^2: dV/db_i = facet length / |a_i| = 1; dV/da_i = -centroid of facet
    A = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    b = jnp.array([1.0, 1.0, 0.0, 0.0])
    gA, gb = jax.grad(lambda A, b: fscbf.volume(Polytope(A, b), "exact"), (0, 1))(A, b)
    np.testing.assert_allclose(gb, [1, 1, 1, 1])
    np.testing.assert_allclose(gA, -np.array([[1.0, 0.5], [0.5, 1.0], [0.0, 0.5], [0.5, 0.0]]))


def test_degenerate_gradients_are_finite():
    box = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]
    # a redundant row, a duplicated row, and a row through the vertex (1, 1)
    A = jnp.array([*box, [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    b = jnp.array([1.0, 1.0, 1.0, 1.0, 3.0, 2.0, 1.0])
    v, (gA, gb) = jax.value_and_grad(lambda A, b: fscbf.volume(Polytope(A, b), "exact"), (0, 1))(
        A, b
    )
    assert float(v) == pytest.approx(4.0)
    assert np.all(np.isfinite(gA)) and np.all(np.isfinite(gb))
    assert float(gb.sum()) == pytest.approx(8.0)  # the perimeter, counted once
    assert float(gb[4]) == 0.0  # the redundant row has no facet


def test_empty_unbounded_and_bad_input():
    A = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    empty = fscbf.volume_result(Polytope(A, jnp.array([-1.0, -1.0, 1.0, 1.0])), "exact")
    assert float(empty.volume) == 0.0 and int(empty.status) == GeometryStatus.EMPTY
    g = jax.grad(lambda b: fscbf.volume(Polytope(A, b), "exact"))(jnp.array([-1.0, -1, 1, 1]))
    np.testing.assert_array_equal(g, 0.0)
    half = fscbf.volume_result(Polytope(A[:3], jnp.ones(3)), "exact")
    assert np.isinf(float(half.volume)) and int(half.status) == GeometryStatus.UNBOUNDED
    none = fscbf.volume_result(Polytope(jnp.zeros((2, 2)), jnp.ones(2)), "exact")
    assert int(none.status) == GeometryStatus.UNBOUNDED  # zero rows with b >= 0 are vacuous
    zero_neg = Polytope(jnp.concatenate([A, jnp.zeros((1, 2))]), jnp.array([1.0, 1, 1, 1, -1]))
    assert int(fscbf.volume_result(zero_neg, "exact").status) == GeometryStatus.EMPTY
    nan = fscbf.volume_result(Polytope(A.at[0, 0].set(jnp.nan), jnp.ones(4)), "exact")
    assert int(nan.status) == GeometryStatus.BAD_INPUT and np.isnan(float(nan.volume))
    masked = Polytope(A.at[0, 0].set(jnp.nan), jnp.ones(4), jnp.array([False, True, True, True]))
    assert int(fscbf.volume_result(masked, "exact").status) == GeometryStatus.UNBOUNDED
    with pytest.raises(ValueError, match="m = 1, 2 or 3"):
        fscbf.volume(Polytope(jnp.ones((5, 4)), jnp.ones(5)), "exact")
    with pytest.raises(ValueError, match="`method`"):
        fscbf.volume(Polytope(A, jnp.ones(4)), "simplex")
