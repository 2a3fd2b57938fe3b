"""The scene: named groups of points, as pytrees, with errors that name the field."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import Env, Group


def test_groups_by_name_and_replace():
    humans = Group(jnp.ones((3, 2)), jnp.zeros((3, 2)))
    env = Env(0.5, humans=humans, hits=Group(jnp.zeros((12, 2))))
    assert env.names == ("hits", "humans") and "humans" in env
    assert env["humans"].size == 3 and bool(env["hits"].active.all())
    moved = env.replace(time=1.0, humans=Group(2 * jnp.ones((3, 2))))
    assert float(moved.time) == 1.0 and float(moved["humans"].positions[0, 0]) == 2.0
    assert moved["hits"] is env["hits"]
    leaves = jax.tree_util.tree_leaves(env)
    assert len(leaves) == 1 + 2 * 3  # time + (positions, velocities, active) per group
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), env, moved)
    np.testing.assert_array_equal(stacked.time, [0.5, 1.0])


def test_nice_errors():
    with pytest.raises(ValueError, match="`positions`"):
        Group(jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="`velocities`"):
        Group(jnp.zeros((3, 2)), jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match="`active`"):
        Group(jnp.zeros((3, 2)), active=jnp.ones(3))
    with pytest.raises(TypeError, match="`humans`"):
        Env(0.0, humans=jnp.zeros((3, 2)))
    env = Env(0.0, humans=Group(jnp.zeros((1, 2))))
    with pytest.raises(KeyError, match=r"no group `hits`.*humans"):
        env["hits"]
    with pytest.raises(KeyError, match="hits"):
        env.replace(hits=Group(jnp.zeros((1, 2))))
