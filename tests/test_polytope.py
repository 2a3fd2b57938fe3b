import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fscbf
from fscbf.polytope import concatenate, input_polytope, normalize_rows


def test_box_rows_and_contains():
    box = fscbf.Box(jnp.array([-1.0, -3.0]), jnp.array([2.0, 0.5]))
    P = box.as_polytope()
    np.testing.assert_allclose(P.A, [[1, 0], [0, 1], [-1, 0], [0, -1]])
    np.testing.assert_allclose(P.b, [2.0, 0.5, 1.0, 3.0])
    assert bool(P.contains(jnp.array([1.9, -2.9])))
    assert not bool(P.contains(jnp.array([2.1, 0.0])))
    assert float(box.volume()) == pytest.approx(3.0 * 3.5)
    assert input_polytope(box).num_rows == 4


def test_mask_excludes_rows():
    P = fscbf.Polytope(
        jnp.array([[1.0, 0.0], [-1.0, 0.0]]), jnp.array([-1.0, -1.0]), mask=jnp.array([True, False])
    )
    assert bool(P.contains(jnp.array([-2.0, 0.0])))  # the second row would forbid it
    assert np.isneginf(np.asarray(P.residual(jnp.zeros(2)))[1])


def test_concatenate_and_normalized():
    P = fscbf.Polytope(jnp.array([[3.0, 4.0]]), jnp.array([10.0]))
    Q = concatenate(P, fscbf.Box(-jnp.ones(2), jnp.ones(2)).as_polytope())
    assert Q.num_rows == 5 and Q.dim == 2
    n = P.normalized()
    np.testing.assert_allclose(n.A, [[0.6, 0.8]])
    np.testing.assert_allclose(n.b, [2.0])


def test_normalize_rows():
    """The one row normalisation (used by `Polytope.normalized`, the geometry's row
    clean-up and the QP): unit rows, zero and NaN rows kept, finite gradients at zero."""
    A = jnp.array([[3.0, 4.0], [0.0, 0.0], [jnp.nan, 1.0], [0.0, -2.0]])
    b = jnp.array([10.0, -1.0, 2.0, 3.0])
    a_hat, b_hat, norm, nonzero = normalize_rows(A, b)
    np.testing.assert_allclose(np.asarray(a_hat)[[0, 3]], [[0.6, 0.8], [0.0, -1.0]])
    np.testing.assert_allclose(np.asarray(b_hat)[[0, 1, 3]], [2.0, -1.0, 1.5])
    np.testing.assert_array_equal(nonzero, [True, False, False, True])
    np.testing.assert_allclose(norm, [5.0, 1.0, 1.0, 2.0])
    assert np.isnan(a_hat[2, 0]) and float(a_hat[2, 1]) == 1.0  # NaN rows stay as they are
    g = jax.grad(lambda A: jnp.sum(normalize_rows(A, b)[1]))(A.at[2, 0].set(1.0))
    assert np.all(np.isfinite(g)) and np.all(g[1] == 0)
    P = fscbf.Polytope(A, b).normalized()
    np.testing.assert_array_equal(P.A, a_hat)
    np.testing.assert_array_equal(P.b, b_hat)


def test_nice_errors():
    with pytest.raises(ValueError, match="`A`"):
        fscbf.Polytope(jnp.ones(3), jnp.ones(3))
    with pytest.raises(ValueError, match="`b`"):
        fscbf.Polytope(jnp.ones((3, 2)), jnp.ones(2))
    with pytest.raises(ValueError, match="`mask`"):
        fscbf.Polytope(jnp.ones((3, 2)), jnp.ones(3), mask=jnp.ones(3))
    with pytest.raises(ValueError, match="`lo` and `hi`"):
        fscbf.Box(jnp.zeros(2), jnp.ones(3))
    with pytest.raises(ValueError, match="finite"):
        fscbf.Box(jnp.array([-jnp.inf]), jnp.array([1.0]))
    with pytest.raises(ValueError, match="dimension"):
        concatenate(
            fscbf.Polytope(jnp.ones((1, 2)), jnp.ones(1)),
            fscbf.Polytope(jnp.ones((1, 3)), jnp.ones(1)),
        )
