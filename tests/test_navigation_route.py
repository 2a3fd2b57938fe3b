"""Route progress (one rule for the robot and the humans), closed routes, and the exact
clearance metric against brute force."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import Env, Group
from fscbf.navigation import Route, Walkers, advance, clearance, floor_plan, wall_field


def _advance_reference(route, length, pos, index, reach, loop):
    """Plain-Python reading of the rule, one follower."""
    near = [np.hypot(*(np.asarray(route[i]) - pos)) < reach for i in range(length)]
    for i in range(index, length):
        if not near[i]:
            return i, True
    if loop:
        for i in range(length):
            if not near[i]:
                return i, True
    return length - 1, False


@pytest.mark.parametrize("loop", [False, True])
def test_advance_matches_reference(loop: bool) -> None:
    rng = np.random.default_rng(3)
    n, big_l = 200, 6
    routes = rng.uniform(0, 3, (n, big_l, 2))
    lengths = rng.integers(1, big_l + 1, n)
    routes = np.where(
        (np.arange(big_l)[None, :] >= lengths[:, None])[..., None],
        routes[np.arange(n), lengths - 1][:, None],
        routes,
    )
    pos = rng.uniform(0, 3, (n, 2))
    index = rng.integers(0, lengths)
    got_i, got_g = advance(
        jnp.asarray(routes), jnp.asarray(lengths), jnp.asarray(pos), jnp.asarray(index), 1.2, loop
    )
    for k in range(n):
        ref = _advance_reference(routes[k], lengths[k], pos[k], index[k], 1.2, loop)
        assert (int(got_i[k]), bool(got_g[k])) == ref, k


def test_route_progress_in_the_scene() -> None:
    r = Route(jnp.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]), reach=0.8)
    env = r.observe(Env(0.0, other=Group(jnp.zeros((1, 2)), jnp.zeros((1, 2)))), jnp.zeros(2))
    np.testing.assert_array_equal(r.target(env), [1.0, 0.0])  # waypoint 0 is within reach
    env = r.observe(env, jnp.array([1.5, 0.0]))  # waypoints 1 and 2 within reach
    np.testing.assert_array_equal(r.target(env), [3.0, 0.0])
    assert bool(env["route"].active[0])
    env = r.observe(env, jnp.array([0.0, 0.0]))  # progress never goes back
    np.testing.assert_array_equal(r.target(env), [3.0, 0.0])
    env = r.observe(env, jnp.array([2.9, 0.1]))
    assert not bool(env["route"].active[0])  # done: the goal is within reach
    np.testing.assert_array_equal(r.target(env), [3.0, 0.0])
    with pytest.raises(ValueError, match="pairwise distinct"):
        Route(jnp.array([[0.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="reach"):
        Route(jnp.array([[0.0, 0.0]]), reach=0.0)


@pytest.mark.slow
def test_closed_routes_are_walked_for_ever() -> None:
    """With the hospital scenario's wall repulsion (U0 = 5, R = 0.1) the humans walk
    through the 1.2 m ward doors lap after lap and never leave the free space."""
    m = floor_plan()
    walls = wall_field(m, 5.0, 0.1)
    w, env = Walkers.random(m, 3, 5, legs=1, walls=walls, loop=True, avoid=(((10.0, 20.0), 3.0),))
    assert w.loop
    assert bool(
        jnp.all(jnp.linalg.norm(env["humans"].positions - jnp.array([[10.0, 20.0]]), axis=1) >= 3.0)
    )

    def body(e, _):
        e = w.step(e.time, e, jnp.zeros(4), jnp.zeros(2), 0.05)
        return e, (w.target_index(e), e["humans"].positions, e["humans_target"].active)

    # 150 s: longer than one lap of a one-leg closed route
    env, (idx, pos, going) = jax.jit(lambda e: jax.lax.scan(body, e, None, length=3000))(env)
    idx = np.asarray(idx)
    assert np.all(np.asarray(going))
    assert np.all(np.any(idx[1:] < idx[:-1], axis=0))  # every human came back and walked on
    assert np.all(m.is_free(np.asarray(pos)))
    assert bool(jnp.all(jnp.linalg.norm(env["humans"].velocities, axis=1) > 0.1))


def _clearance_reference(occ, res, origin, pts, cap):
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = pts - np.asarray(origin[:2])[None]
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    r, cc = np.nonzero(occ)
    ex = np.maximum(np.maximum(cc * res - lx[:, None], 0), lx[:, None] - (cc + 1) * res)
    ey = np.maximum(np.maximum(r * res - ly[:, None], 0), ly[:, None] - (r + 1) * res)
    return np.minimum(np.hypot(ex, ey).min(1), cap)


@pytest.mark.parametrize("yaw", [0.0, 0.4])
def test_clearance_is_exact(yaw: float) -> None:
    rng = np.random.default_rng(int(yaw * 10))
    occ = rng.random((30, 40)) < 0.04
    res, origin = 0.1, (-1.0, 2.0, yaw)
    pts = np.stack([rng.uniform(-4, 6, 600), rng.uniform(-1, 8, 600)], 1)  # some off the map
    # inside occupied cells (exact for yaw 0)
    pts[:5] = np.asarray(origin[:2]) + np.argwhere(occ)[:5, ::-1] * res + 0.05
    got = np.asarray(clearance(occ, res, origin, pts, max_distance=0.7, batch_size=64))
    ref = _clearance_reference(occ, res, origin, pts, 0.7)
    np.testing.assert_allclose(got, ref, atol=1e-12)
    assert 0 < np.sum(ref < 0.7) < len(ref)  # both capped and uncapped points were checked
    if yaw == 0.0:
        np.testing.assert_array_equal(got[:5], 0.0)
    with pytest.raises(ValueError, match="max_distance"):
        clearance(occ, res, origin, pts, max_distance=0.0)
