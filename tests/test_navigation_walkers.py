"""Tests of the map walkers (case study 3): wall field, routes, robot-agnostic dynamics."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf.dynamics import DynamicUnicycle
from fscbf.humans import Crowd
from fscbf.navigation import floor_plan
from fscbf.navigation._walkers import WALL_R, WALL_U0, Walkers, wall_field
from fscbf.scene import Group


@functools.cache
def _plan():
    m = floor_plan()
    return m, wall_field(m)


@functools.cache
def _walkers(seed: int = 0, n: int = 8):
    m, walls = _plan()
    return Walkers.random(m, n, seed, walls=walls)


def _exact_nearest(m, p: np.ndarray) -> tuple[float, np.ndarray]:
    """Brute force: distance (m) from `p` to the union of the non-free cells' squares and
    the nearest point of it."""
    res = m.resolution
    rc = np.argwhere(~np.asarray(m.free))
    lo = rc[:, ::-1] * res  # (x, y) lower-left corners
    q = np.clip(p[None], lo, lo + res)
    d = np.linalg.norm(p[None] - q, axis=1)
    k = np.argmin(d)
    return float(d[k]), q[k]


@pytest.mark.slow
def test_wall_force_points_away_and_decays() -> None:
    m, walls = _plan()
    rng = np.random.default_rng(1)
    free = np.argwhere(np.asarray(m.free))
    rc = free[rng.choice(len(free), 60, replace=False)]
    p = (rc[:, ::-1] + rng.uniform(0.0, 1.0, rc.shape)) * m.resolution  # random points
    f = np.asarray(walls.repulsion(jnp.asarray(p)))
    d_field = np.asarray(walls.distance(jnp.asarray(p)))
    for k in range(len(p)):
        d, _ = _exact_nearest(m, p[k])
        mag = np.linalg.norm(f[k])
        assert mag == pytest.approx(WALL_U0 / WALL_R * np.exp(-d_field[k] / WALL_R), rel=1e-9)
        assert d <= d_field[k] + 1e-9 and d_field[k] <= d + 1.5 * m.resolution
        # the force points from a nearest wall point: stepping back along it hits the wall
        q = p[k] - d_field[k] * f[k] / mag
        dq, _ = _exact_nearest(m, q)
        assert dq < 1e-6
        assert mag <= WALL_U0 / WALL_R * np.exp(-(d - 1.5 * m.resolution) / WALL_R)
    # exact at cell centres
    centres = (rc[:, ::-1] + 0.5) * m.resolution
    dc = np.asarray(walls.distance(jnp.asarray(centres)))
    exact = np.array([_exact_nearest(m, c)[0] for c in centres])
    np.testing.assert_allclose(dc, exact, atol=1e-9)
    # decay: walking east away from the main corridor's west wall (x = 8.5),
    # along y = 5.025 (a row of cell centres)
    xs = np.linspace(8.55, 9.9, 30)
    line = np.stack([xs, np.full_like(xs, 5.025)], -1)
    fl = np.asarray(walls.repulsion(jnp.asarray(line)))
    assert np.all(fl[:, 0] > 0) and np.all(np.abs(fl[:, 1]) < 1e-12)
    assert np.all(np.diff(fl[:, 0]) < 0)
    np.testing.assert_allclose(fl[:, 0], WALL_U0 / WALL_R * np.exp(-(xs - 8.5) / WALL_R))
    # off the map and inside walls: zero; jit/vmap-able
    out = jnp.array([[-1.0, 5.0], [5.0, 0.1], [30.0, 50.0]])
    assert np.all(np.asarray(jax.jit(lambda q: walls.repulsion(q))(out)) == 0.0)
    vm = jax.vmap(walls.repulsion)(jnp.asarray(line)[:, None, :])[:, 0]
    np.testing.assert_allclose(vm, fl)


@pytest.mark.slow  # a long walk, ~11 s
def test_long_run_stays_free_and_progresses() -> None:
    m, walls = _plan()
    walkers, env = _walkers(0)
    x, u, dt = jnp.zeros(4), jnp.zeros(2), 0.02

    @jax.jit
    def run(env):
        def body(e, _):
            e = walkers.step(e.time, e, x, u, dt)
            return e, (e["humans"].positions, walkers.target_index(e))

        return jax.lax.scan(body, env, None, length=2000)

    _, (traj, index) = run(env)
    traj = traj.reshape(-1, 2)
    assert bool(jnp.all(m.is_free(traj)))
    clearance = float(jnp.min(walls.distance(traj)))
    assert clearance > 0.05
    advanced = np.asarray(index[-1] - walkers.target_index(env))
    assert np.all(advanced >= 1), advanced
    print(f"min wall clearance {clearance:.3f} m; waypoints advanced {advanced.tolist()}")


@pytest.mark.slow
def test_random_is_reproducible() -> None:
    m, walls = _plan()
    small = functools.partial(Walkers.random, m, 3, legs=2, walls=walls)
    (a, ea), (b, eb), (c, _) = small(0), small(0), small(1)
    assert a.seed == 0 and c.seed == 1
    np.testing.assert_array_equal(a.routes, b.routes)
    np.testing.assert_array_equal(ea["humans"].positions, eb["humans"].positions)
    np.testing.assert_array_equal(ea["humans_target"].positions, eb["humans_target"].positions)
    assert a.routes.shape != c.routes.shape or not np.array_equal(a.routes, c.routes)
    a, ea = _walkers(0)  # the 8 humans with 4 legs of the long run
    routes = [np.asarray(a.routes[i, : int(a.lengths[i])]) for i in range(a.size)]
    assert bool(jnp.all(m.is_free(np.concatenate(routes))))  # one shape: one compilation
    for i, real in enumerate(routes):
        assert len(real) >= 1 + 4  # a start and at least one waypoint per leg (4 legs)
        np.testing.assert_allclose(ea["humans"].positions[i], real[0])
    speed = np.linalg.norm(np.asarray(ea["humans"].velocities), axis=1)
    np.testing.assert_allclose(speed, 1.0)


@pytest.mark.slow
def test_robot_does_not_affect_humans() -> None:
    walkers, env = _walkers(0)
    e1 = walkers.step(env.time, env, jnp.array([5.0, 5.0, 0.0, 1.0]), jnp.zeros(2), 0.02)
    e2 = walkers.step(env.time, env, jnp.array([-3.0, 1.0, 2.0, 0.0]), jnp.ones(2), 0.02)
    for name in env.names:
        np.testing.assert_array_equal(e1[name].positions, e2[name].positions)
        np.testing.assert_array_equal(e1[name].velocities, e2[name].velocities)
    r1 = walkers.rate(env.time, env, jnp.array([5.0, 5.0, 0.0, 1.0]))
    r2 = walkers.rate(env.time, env, jnp.array([-3.0, 1.0, 2.0, 0.0]))
    np.testing.assert_array_equal(r1["humans"].velocities, r2["humans"].velocities)


@pytest.mark.slow
def test_rate_matches_finite_difference_and_others_pass_through() -> None:
    walkers, env0 = _walkers(0)
    # a few steps in, so that the humans are mid-leg (away from events)
    x, u = jnp.zeros(4), jnp.zeros(2)
    env = env0
    for _ in range(10):
        env = walkers.step(env.time, env, x, u, 0.02)
    obst = Group(jnp.array([[1.0, 2.0], [3.0, 4.0]]), jnp.array([[0.5, -1.0], [0.0, 2.0]]))
    env = env.replace(time=env.time)
    env = type(env)(env.time, obstacles=obst, **env.groups)
    dt = 1e-6
    nxt = walkers.step(env.time, env, x, u, dt)
    rate = walkers.rate(env.time, env, x)
    np.testing.assert_array_equal(walkers.target_index(nxt), walkers.target_index(env))
    h0, h1, hr = env["humans"], nxt["humans"], rate["humans"]
    np.testing.assert_allclose((h1.positions - h0.positions) / dt, hr.positions, atol=1e-4)
    np.testing.assert_allclose((h1.velocities - h0.velocities) / dt, hr.velocities, atol=1e-6)
    assert float(rate.time) == 1.0 and float(nxt.time - env.time) == pytest.approx(dt)
    np.testing.assert_allclose(
        nxt["obstacles"].positions, obst.positions + dt * obst.velocities, rtol=0, atol=1e-15
    )
    np.testing.assert_array_equal(nxt["obstacles"].velocities, obst.velocities)
    np.testing.assert_array_equal(rate["obstacles"].positions, obst.velocities)
    np.testing.assert_array_equal(rate["obstacles"].velocities, 0.0)
    np.testing.assert_array_equal(rate["humans_target"].positions, 0.0)


def test_route_end_stops_and_validation() -> None:
    _, walls = _plan()
    routes = jnp.array(
        [[[10.0, 5.0], [10.0, 6.0], [10.0, 7.0]], [[10.0, 30.0], [10.0, 29.0], [0, 0]]]
    )
    w = Walkers(walls, routes, jnp.array([3, 2]))
    np.testing.assert_array_equal(w.routes[1, 2], [10.0, 29.0])  # padded with the last point
    env = w.initial_env()
    np.testing.assert_array_equal(w.target_index(env), [1, 1])
    step = jax.jit(lambda e: w.step(e.time, e, jnp.zeros(4), jnp.zeros(2), 0.02))
    for _ in range(400):
        env = step(env)
    assert not bool(jnp.any(env["humans_target"].active))
    np.testing.assert_array_equal(env["humans"].velocities, 0.0)
    np.testing.assert_array_equal(w.target_index(env), [2, 1])
    d = jnp.linalg.norm(env["humans"].positions - jnp.array([[10.0, 7.0], [10.0, 29.0]]), axis=1)
    assert bool(jnp.all(d < 0.5))
    with pytest.raises(ValueError, match="repeats a waypoint"):
        Walkers(walls, jnp.array([[[1.0, 1.0], [2.0, 2.0], [1.0, 1.0]]]))


# ---------------------------------------------------------------- yielding humans


def _corridor(robot=None, speed: float = 0.5) -> tuple[Walkers, object]:
    """One human walking north along x = 10 m of the floor plan, the scenario's wall field."""
    m = floor_plan()
    walls = wall_field(m, 5.0, 0.1)
    w = Walkers(walls, jnp.array([[[10.0, 4.0], [10.0, 8.0]]]), desired_speed=speed, robot=robot)
    return w, w.initial_env()


@pytest.mark.slow  # the floor plan's eight walkers (~6 s); the balance test below stays
def test_yielding_humans_feel_the_robot_as_the_crowd_does() -> None:
    """With `robot`, the humans' force is the crowd's (`fscbf.Crowd`, the robot one more
    agent heading along its velocity) plus the walls; without it the robot is not read."""
    dyn = DynamicUnicycle()
    walkers, env = _walkers(0)
    yielding = Walkers(
        walkers.walls, walkers.routes, walkers.lengths, walkers.desired_speed, walkers.model,
        walkers.reach, robot=dyn,
    )  # fmt: skip
    h = env["humans"]
    x = jnp.concatenate([h.positions[0] + jnp.array([0.4, 0.3]), jnp.array([0.7, 0.2])])
    u = jnp.array([1.5, -0.5])
    p, v = x[:2], x[3] * jnp.array([jnp.cos(x[2]), jnp.sin(x[2])])  # drift: the velocity
    crowd = Crowd(
        env["humans_target"].positions, dyn, p + v / jnp.linalg.norm(v),
        walkers.desired_speed, walkers.model,
    )  # fmt: skip
    walls = walkers.walls.repulsion(h.positions)
    want = crowd.accelerations(env, x) + walls
    np.testing.assert_allclose(yielding.accelerations(env, x), want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(yielding.rate(env.time, env, x)["humans"].velocities, want)
    # a step reads u: the crowd's force at (x, u) (the unicycle's position rate is the
    # drift's, so the same heading)
    dt = 0.01
    nxt = yielding.step(env.time, env, x, u, dt)
    want_v = h.velocities + dt * (crowd.accelerations(env, x, u) + walls)
    cap = walkers.model.max_speed_factor * walkers.desired_speed[:, None]
    s = jnp.linalg.norm(want_v, axis=1, keepdims=True)
    want_v = want_v * jnp.minimum(1.0, cap / s)
    np.testing.assert_allclose(nxt["humans"].velocities, want_v, rtol=1e-12, atol=1e-12)
    agnostic = walkers.step(env.time, env, x, u, dt)["humans"].velocities
    assert not np.allclose(nxt["humans"].velocities[0], agnostic[0])  # human 0 is near
    with pytest.raises(TypeError, match="robot"):
        Walkers(walkers.walls, walkers.routes, robot="unicycle")


def test_a_yielding_human_stops_short_of_a_standing_robot() -> None:
    """Head on at a robot standing in its way, an agnostic human walks through it; a
    yielding one comes to rest where the drive balances the pedestrian potential,
    `(V0 / sigma) exp(-r / sigma) = v0 / tau` (circular at speed 0): r = sigma ln(V0 tau /
    (sigma v0)) = 0.584 m at v0 = 0.5 m/s, beyond the robot + human discs (0.43 m)."""
    x = jnp.array([10.0, 6.0, -np.pi / 2, 0.0])  # standing, facing the human
    reach = 0.18 + 0.25
    for robot in (None, DynamicUnicycle()):
        w, env = _corridor(robot)
        step = jax.jit(lambda e, w=w: w.step(e.time, e, x, jnp.zeros(2), 0.02))
        dist = []
        for _ in range(1500):
            env = step(env)
            dist.append(float(jnp.linalg.norm(env["humans"].positions[0] - x[:2])))
        if robot is None:
            assert min(dist) < 0.05  # straight through the robot
            continue
        sf = w.model
        r_star = sf.sigma * np.log(sf.v0 * sf.tau / (sf.sigma * 0.5))
        assert min(dist) > reach
        np.testing.assert_allclose(dist[-1], r_star, atol=5e-3)
        assert float(jnp.linalg.norm(env["humans"].velocities)) < 1e-3
        wall = w.walls.repulsion(env["humans"].positions)
        assert float(jnp.linalg.norm(wall)) < 1e-3  # the walls play no part
