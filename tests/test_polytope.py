import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fscbf
from fscbf.polytope import RowLabel, concatenate, input_polytope, input_row_labels, normalize_rows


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


def test_box_rows_are_labelled_in_their_own_order():
    """Each label names the bound its row is: `u_j <= hi_j` is the row `e_j`, `hi_j`."""
    lo, hi = jnp.array([-1.0, -3.0, 0.5]), jnp.array([2.0, 0.5, 4.0])
    box = fscbf.Box(lo, hi, names=("a", "omega", "j"))
    P, labels = box.as_polytope(), box.row_labels()
    assert len(labels) == P.num_rows == 6
    for i, lab in enumerate(labels):
        assert lab.is_input and lab.member == i
        name, op, side = str(lab).split()
        j = ("a", "omega", "j").index(name)
        sign = 1.0 if op == "<=" else -1.0
        assert side == ("max" if op == "<=" else "min")
        np.testing.assert_array_equal(P.A[i], sign * np.eye(3)[j])
        assert float(P.b[i]) == (float(hi[j]) if op == "<=" else -float(lo[j]))
    # unnamed inputs are u[j]; a polytope's rows are numbered
    assert str(fscbf.Box(-jnp.ones(2), jnp.ones(2)).row_labels()[3]) == "u[1] >= min"
    poly = fscbf.Polytope(jnp.ones((3, 2)), jnp.ones(3))
    assert [str(lab) for lab in input_row_labels(poly)] == ["input 0", "input 1", "input 2"]
    assert str(RowLabel("humans", 3)) == "humans 3" and not RowLabel("humans", 3).is_input
    with pytest.raises(ValueError, match="`names`"):
        fscbf.Box(-jnp.ones(2), jnp.ones(2), names=("a",))
