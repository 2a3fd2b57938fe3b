"""The range sensor: walls as a scene group of ray hits, one masked HOCBF row per ray, and a
closed loop that keeps the robot's disc off the walls by true geometry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from fscbf import CBFQP, HOCBF, Box, Env, rollout
from fscbf.barriers import GroupCircle
from fscbf.dynamics import DynamicUnicycle
from fscbf.navigation import FLOOR_PLAN_POINTS, OccupancyMap, RangeSensor, cast_rays, floor_plan

PLAN = floor_plan()
ROBOT = DynamicUnicycle(input_set=Box(jnp.array([-3.0, -3.0]), jnp.array([3.0, 3.0])))


def test_hits_are_the_ray_casts_from_the_robot_and_the_next_position():
    sensor = RangeSensor.on(PLAN, ROBOT, num_rays=12, max_range=3.0)
    x = jnp.array([*FLOOR_PLAN_POINTS["corridor_south"], 0.4, 0.8])
    g = sensor.hits(x)
    ref = cast_rays(PLAN.occupied, PLAN.resolution, jnp.array(PLAN.origin[:2]), x[:2],
                    jnp.deg2rad(30.0 * jnp.arange(12)), 3.0)  # fmt: skip
    np.testing.assert_allclose(g.positions, ref.points, atol=1e-12)
    np.testing.assert_array_equal(g.active, ref.hit)
    assert 0 < int(g.active.sum()) < 12  # walls within 3 m in some directions, not all
    assert float(jnp.abs(g.velocities).max()) == 0.0
    u, dt = jnp.array([1.0, 0.5]), 0.1
    env = sensor.step(0.0, sensor.observe(Env(0.0), x), x, u, dt)
    nxt = sensor.hits(x + dt * ROBOT(x, u))
    np.testing.assert_allclose(env["hits"].positions, nxt.positions, atol=1e-12)
    # body-frame rays turn with the heading
    body = RangeSensor.on(PLAN, ROBOT, heading_frame=True).hits(x)
    turned = cast_rays(PLAN.occupied, PLAN.resolution, jnp.array(PLAN.origin[:2]), x[:2],
                       jnp.deg2rad(30.0 * jnp.arange(12)) + 0.4, 3.0)  # fmt: skip
    np.testing.assert_allclose(body.positions, turned.points, atol=1e-12)


def test_rays_that_hit_nothing_are_masked_rows():
    empty = OccupancyMap(np.zeros((40, 40), bool), np.ones((40, 40), bool), 0.1)
    sensor = RangeSensor.on(empty, ROBOT, max_range=1.0)
    x = jnp.array([2.0, 2.0, 0.0, 0.0])
    env = sensor.observe(None, x)
    ctrl = CBFQP(ROBOT, [HOCBF(GroupCircle("hits", 0.3), (2.0, 6.0))])
    P = ctrl.constraints(0.0, x, env)
    assert P.A.shape == (12 + 4, 2) and not bool(P.mask[:12].any())


def _wall_clearance(grid: OccupancyMap) -> np.ndarray:
    """Distance (m) from each cell centre to the nearest occupied cell centre."""
    return ndimage.distance_transform_edt(~np.asarray(grid.occupied)) * grid.resolution


@pytest.mark.slow  # a closed loop along the walls, ~15 s
def test_ray_barriers_keep_the_robot_off_the_walls():
    """Driving flat out at the corridor's walls under the CBF-QP with 12 ray barriers: the
    robot's 0.18 m disc never touches an occupied cell (true geometry, not barrier values)."""
    sensor = RangeSensor.on(PLAN, ROBOT, num_rays=12, max_range=3.0)
    ctrl = CBFQP(ROBOT, [HOCBF(GroupCircle("hits", 0.18 + 0.12), (2.0, 6.0))])
    clearance = _wall_clearance(PLAN)
    start = np.asarray(FLOOR_PLAN_POINTS["corridor_south"])

    def nominal(t, x, env):  # full throttle, turning slowly: hits walls without a filter
        return jnp.array([3.0, 0.3])

    for heading in (0.0, 1.0, 2.5, -2.0):
        x0 = jnp.array([*start, heading, 0.5])
        tr = rollout(ctrl, nominal, x0, dt=0.02, steps=250, env=sensor.observe(Env(0.0), x0),
                     env_step=sensor.step, on_infeasible="brake")  # fmt: skip
        rc = np.asarray(PLAN.world_to_cell(tr.x[:, :2]))
        d = clearance[rc[:, 0], rc[:, 1]]
        # the cell centre is within half a diagonal of the robot's position
        assert d.min() - PLAN.resolution * np.sqrt(0.5) > 0.18, (heading, d.min())
        assert float(jnp.abs(tr.x[-1, :2] - x0[:2]).max()) > 0.5  # it did move
        # without the ray barriers the same command drives into a wall
        blind = rollout(CBFQP(ROBOT, []), nominal, x0, dt=0.02, steps=250)
        xy = np.asarray(blind.x)[:, :2]
        inside = np.all((xy > 0.2) & (xy < [19.8, 39.8]), axis=1)
        rc = np.asarray(PLAN.world_to_cell(jnp.asarray(xy[inside])))
        assert clearance[rc[:, 0], rc[:, 1]].min() < 0.18, heading


def test_nice_errors():
    with pytest.raises(TypeError, match="OccupancyMap"):
        RangeSensor.on(np.zeros((3, 3)), ROBOT)
    with pytest.raises(ValueError, match="`max_range`"):
        RangeSensor.on(PLAN, ROBOT, max_range=0.0)
    with pytest.raises(ValueError, match="`num_rays`"):
        RangeSensor.on(PLAN, ROBOT, num_rays=0)
    yawed = OccupancyMap(PLAN.occupied, PLAN.free, PLAN.resolution, (0.0, 0.0, 0.3))
    with pytest.raises(ValueError, match="yaw"):
        RangeSensor.on(yawed, ROBOT)
    jax.block_until_ready(RangeSensor.on(PLAN, ROBOT).hits(jnp.array([10.0, 1.5, 0.0, 0.0])))
