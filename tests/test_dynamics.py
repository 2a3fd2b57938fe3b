import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ALL_DYNAMICS

import fscbf
from fscbf import dynamics


@pytest.mark.parametrize("cls", ALL_DYNAMICS)
def test_shapes_and_bounds(cls):
    d = cls()
    x = jnp.arange(1.0, d.n + 1.0) / 10
    u = jnp.ones(d.m) * 0.3
    assert d.f(x).shape == (d.n,)
    assert d.g(x).shape == (d.n, d.m)
    np.testing.assert_allclose(d(x, u), d.f(x) + d.g(x) @ u)
    assert d.input_set.dim == d.m
    assert d.position(x).shape == (2,)
    # jit and vmap
    xs = jnp.stack([x, 2 * x])
    out = jax.jit(jax.vmap(d, in_axes=(0, None)))(xs, u)
    np.testing.assert_allclose(out[1], d(xs[1], u))


def test_hand_formulas():
    x = jnp.array([0.3, -0.2, 0.7, 1.5])
    du = dynamics.DynamicUnicycle()
    np.testing.assert_allclose(
        du(x, jnp.array([0.4, -0.9])),
        [1.5 * np.cos(0.7), 1.5 * np.sin(0.7), -0.9, 0.4],
    )
    dub = dynamics.DubinsCar(speed=2.0)
    np.testing.assert_allclose(
        dub(x[:3], jnp.array([0.25])), [2 * np.cos(0.7), 2 * np.sin(0.7), 0.25]
    )
    uni = dynamics.Unicycle()
    np.testing.assert_allclose(
        uni(x[:3], jnp.array([0.2, 1.0])), [0.2 * np.cos(0.7), 0.2 * np.sin(0.7), 1.0]
    )
    di = dynamics.DoubleIntegrator2D()
    np.testing.assert_allclose(di(x, jnp.array([0.1, 0.2])), [0.7, 1.5, 0.1, 0.2])
    np.testing.assert_allclose(dynamics.DubinsCar().input_set.hi, [0.5])
    np.testing.assert_allclose(du.input_set.lo, [-2.0, -2.0])


def test_custom_model_and_polytope_bounds():
    A_u = jnp.array([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    U = fscbf.Polytope(A_u, jnp.array([1.0, 0.0, 0.0]))  # a triangle
    d = dynamics.ControlAffine(
        f=lambda x: -x, g=lambda x: jnp.eye(2), state_dim=2, control_dim=2, input_set=U
    )
    assert d.n == 2 and d.m == 2
    np.testing.assert_allclose(d(jnp.array([1.0, 2.0]), jnp.array([0.5, 0.5])), [-0.5, -1.5])


def test_nice_errors():
    with pytest.raises(ValueError, match="`g`"):
        dynamics.ControlAffine(
            f=lambda x: x,
            g=lambda x: jnp.eye(3),
            state_dim=2,
            control_dim=2,
            input_set=fscbf.Box(-jnp.ones(2), jnp.ones(2)),
        )
    with pytest.raises(ValueError, match="`f`"):
        dynamics.ControlAffine(
            f=lambda x: x[:1],
            g=lambda x: jnp.eye(2),
            state_dim=2,
            control_dim=2,
            input_set=fscbf.Box(-jnp.ones(2), jnp.ones(2)),
        )
    with pytest.raises(ValueError, match="`input_set`"):
        dynamics.DubinsCar(input_set=fscbf.Box(-jnp.ones(2), jnp.ones(2)))
    with pytest.raises(ValueError, match="inverted"):
        fscbf.Box(jnp.array([1.0, 0.0]), jnp.array([-1.0, 1.0]))
