"""Tests of the global planner (`fscbf.navigation._planner`): costmap inflation, A* paths
that stay off the inflated lethal zone, near-geodesic length against scikit-image, and
the error messages."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fscbf.navigation import (
    FLOOR_PLAN_POINTS,
    MAPS,
    Costmap,
    OccupancyMap,
    PlanningError,
    costmap,
    floor_plan,
    load_map,
    plan,
)


@pytest.fixture(scope="module")
def plan_map() -> OccupancyMap:
    return floor_plan()


@pytest.fixture(scope="module")
def plan_costmap(plan_map: OccupancyMap) -> Costmap:
    return costmap(plan_map)


def _mcp_length(cm: Costmap, start_rc: tuple[int, int], goal_rc: tuple[int, int]) -> float:
    """Length (m) of scikit-image's `MCP_Geometric` minimum-cost path on `cm.cost`."""
    from skimage.graph import MCP_Geometric

    mcp = MCP_Geometric(cm.cost.astype(np.float64), fully_connected=True)
    mcp.find_costs([start_rc], [goal_rc])
    route = np.asarray(mcp.traceback(goal_rc))
    assert tuple(route[0]) == tuple(start_rc) and tuple(route[-1]) == tuple(goal_rc)
    return float(np.hypot(*np.diff(route, axis=0).T).sum()) * cm.map.resolution


def _assert_collision_free(path, start_xy, goal_xy) -> None:
    cm, m = path.costmap, path.costmap.map
    cells = path.cells
    assert cells.ndim == 2 and cells.shape[1] == 2
    assert not cm.lethal[cells[:, 0], cells[:, 1]].any()
    assert np.isfinite(cm.cost[cells[:, 0], cells[:, 1]]).all()
    steps = np.abs(np.diff(cells, axis=0))
    assert (steps.max(axis=1) == 1).all()  # 8-connected, no repeated cell
    # endpoints are the start / goal cells
    assert tuple(cells[0]) == tuple(np.asarray(m.world_to_cell(np.asarray(start_xy))))
    assert tuple(cells[-1]) == tuple(np.asarray(m.world_to_cell(np.asarray(goal_xy))))
    np.testing.assert_allclose(path.points, np.asarray(m.cell_to_world(cells)), atol=1e-9)
    np.testing.assert_allclose(path.waypoints[0], start_xy)
    np.testing.assert_allclose(path.waypoints[-1], goal_xy)
    # every waypoint segment stays off lethal cells (dense sampling, 5 mm)
    wp = path.waypoints
    for a, b in itertools.pairwise(wp):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.005)) + 1)
        pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        rc = np.asarray(m.world_to_cell(pts))
        assert not cm.lethal[rc[:, 0], rc[:, 1]].any(), (a, b)
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    assert seg.max() <= 0.5 + 1e-9  # default spacing
    assert path.waypoint_length <= path.length + 1e-9
    assert len(wp) < len(cells)


def _check_against_mcp(path) -> float:
    """Ratio of the planned cell path's Euclidean length to the `MCP_Geometric` geodesic
    length on the same cost grid.

    Fairness: MCP_Geometric minimises `sum(step length * mean(cost of the two cells))` over
    8-connected moves (diagonal steps of length sqrt(2)), the grid version of a
    cost-weighted geodesic; `pyastar2d` alone charges `cost[next]` per move whatever its
    direction, so its raw staircase paths are ~25 % longer. Both planners return
    8-connected cell paths between the same two cells on the same (inflated) cost grid, so
    the Euclidean lengths of the two cell polylines are directly comparable. We require
    the planned length within 5 % of MCP's (it may be a little shorter, since the
    refinement only guarantees a cost no higher than A*'s, while MCP trades length against
    inflation cost).
    """
    s, g = tuple(path.cells[0]), tuple(path.cells[-1])
    ref = _mcp_length(path.costmap, s, g)
    ratio = path.length / ref
    assert abs(ratio - 1.0) <= 0.05, (path.length, ref)
    return ratio


def test_costmap_inflation_values() -> None:
    res = 0.05
    occ = np.zeros((81, 81), dtype=bool)
    occ[40, 40] = True
    m = OccupancyMap(occ, ~occ, res)
    cm = costmap(m, robot_radius=0.18, margin=0.1, inflation_radius=0.6, cost_scaling=5.0)
    assert cm.cost.dtype == np.float32 and cm.cost.shape == (81, 81)
    assert cm.inscribed == pytest.approx(0.28)
    rr, cc = np.mgrid[0:81, 0:81]
    d_obs = np.hypot(rr - 40, cc - 40) * res
    d_edge = (np.minimum.reduce([rr + 1, cc + 1, 81 - rr, 81 - cc])) * res  # off-map ring
    d = np.minimum(d_obs, d_edge)
    np.testing.assert_allclose(cm.distance, d, atol=1e-12)
    # lethal exactly within the inscribed radius, inf cost there, finite >= 1 elsewhere
    np.testing.assert_array_equal(cm.lethal, d <= 0.28)
    assert np.isinf(cm.cost[cm.lethal]).all()
    assert np.isfinite(cm.cost[~cm.lethal]).all() and cm.cost[~cm.lethal].min() >= 1.0
    # nav2 formula in the inflated band, 1 beyond the inflation radius
    band = (d > 0.28) & (d <= 0.6)
    want = 1.0 + cm.cell_cost * np.exp(-5.0 * (d[band] - 0.28))
    np.testing.assert_allclose(cm.cost[band], want, rtol=1e-6)
    np.testing.assert_array_equal(cm.cost[d > 0.6], 1.0)
    # monotonically non-increasing with distance along a ray from the obstacle
    assert np.isinf(cm.cost[40, 41:46]).all()
    ray = cm.cost[40, 46:62]  # 0.30 .. 1.05 m from the obstacle, >= 1 m from the edge
    assert np.all(np.diff(ray) <= 0.0) and ray[0] > ray[-1] == 1.0
    # and over the whole grid: sorted by distance, the finite cost never increases
    order = np.argsort(d[~cm.lethal], kind="stable")
    assert np.all(np.diff(cm.cost[~cm.lethal][order].astype(np.float64)) <= 1e-6)


def test_costmap_unknown_is_obstacle() -> None:
    occ = np.zeros((81, 81), dtype=bool)
    free = np.ones((81, 81), dtype=bool)
    free[40, 40] = False  # unknown (neither occupied nor free)
    cm_unknown = costmap(OccupancyMap(occ, free, 0.05))
    occ2 = ~free
    cm_occ = costmap(OccupancyMap(occ2, free, 0.05))
    np.testing.assert_array_equal(cm_unknown.lethal, cm_occ.lethal)
    np.testing.assert_array_equal(cm_unknown.cost, cm_occ.cost)
    assert cm_unknown.lethal[40, 45] and not cm_unknown.lethal[40, 46]  # 0.25, 0.30 m


@pytest.mark.slow
def test_floor_plan_path_between_wards(plan_map: OccupancyMap, plan_costmap: Costmap) -> None:
    start, goal = FLOOR_PLAN_POINTS["ward_sw"], FLOOR_PLAN_POINTS["ward_ne_mid"]
    path = plan(plan_costmap, start, goal)
    _assert_collision_free(path, start, goal)
    ratio = _check_against_mcp(path)
    assert 0.95 <= ratio <= 1.05
    # built from the map directly gives the same path
    again = plan(plan_map, start, goal)
    np.testing.assert_array_equal(again.cells, path.cells)
    # the refined path is never costlier than the raw A* path (MCP_Geometric model)
    c = plan_costmap.cost.astype(np.float64)

    def cost(cells: np.ndarray) -> float:
        v = c[cells[:, 0], cells[:, 1]]
        return float((np.hypot(*np.diff(cells, axis=0).T) * 0.5 * (v[:-1] + v[1:])).sum())

    assert cost(path.cells) <= cost(path.astar_cells) + 1e-6
    assert tuple(path.astar_cells[0]) == tuple(path.cells[0])
    assert tuple(path.astar_cells[-1]) == tuple(path.cells[-1])


@pytest.mark.slow
def test_hospital_map_path() -> None:
    m = load_map("aws-hospital")
    start, goal = MAPS["aws-hospital"].start, MAPS["aws-hospital"].goal  # (0, -33), (-10, 18)
    path = plan(m, start, goal)
    _assert_collision_free(path, start, goal)
    _check_against_mcp(path)


def test_spacing_none_keeps_corners(plan_costmap: Costmap) -> None:
    start, goal = FLOOR_PLAN_POINTS["corridor_south"], FLOOR_PLAN_POINTS["corridor_north"]
    path = plan(plan_costmap, start, goal, spacing=None)
    # a straight corridor: one clear segment
    assert path.waypoints.shape == (2, 2)
    assert path.length == pytest.approx(37.0, abs=0.06)
    with pytest.raises(ValueError, match="spacing"):
        plan(plan_costmap, start, goal, spacing=0.0)


def test_error_start_outside(plan_costmap: Costmap) -> None:
    with pytest.raises(PlanningError, match=r"start \(-5\.000, 5\.000\) m.*outside the map"):
        plan(plan_costmap, (-5.0, 5.0), FLOOR_PLAN_POINTS["crossing"])


def test_error_goal_in_wall(plan_costmap: Costmap) -> None:
    with pytest.raises(PlanningError, match=r"goal \(0\.100, 10\.000\) m, cell .*obstacle"):
        plan(plan_costmap, FLOOR_PLAN_POINTS["crossing"], (0.1, 10.0))


def test_error_unknown(plan_costmap: Costmap) -> None:
    room = FLOOR_PLAN_POINTS["unmapped_room"]
    with pytest.raises(PlanningError, match=r"start .*unknown"):
        plan(plan_costmap, room, FLOOR_PLAN_POINTS["crossing"])
    with pytest.raises(PlanningError, match=r"goal .*unknown"):
        plan(plan_costmap, FLOOR_PLAN_POINTS["crossing"], room)


def test_error_lethal_zone(plan_costmap: Costmap) -> None:
    # 0.15 m from the west wall's inner face (x = 0.2): inside the 0.28 m inscribed radius
    with pytest.raises(PlanningError, match=r"start .*lethal zone: 0\.1\d\d m .*0\.280 m"):
        plan(plan_costmap, (0.35, 10.0), FLOOR_PLAN_POINTS["crossing"])


def test_error_unreachable_closed_box(plan_map: OccupancyMap) -> None:
    occ = np.array(plan_map.occupied)
    free = np.array(plan_map.free)
    res = plan_map.resolution
    x0, x1, y0, y1 = 4.0, 6.0, 2.2, 4.2  # a closed 2 m box around ward_sw, 0.1 m walls
    ring = np.zeros_like(occ)
    r0, r1, c0, c1 = (round(v / res) for v in (y0, y1, x0, x1))
    ring[r0:r1, c0:c1] = True
    ring[r0 + 2 : r1 - 2, c0 + 2 : c1 - 2] = False
    boxed = OccupancyMap(occ | ring, free & ~ring, res, plan_map.origin)
    goal = FLOOR_PLAN_POINTS["ward_sw"]
    with pytest.raises(PlanningError, match=r"no path: goal \(5\.000, 3\.200\).*unreachable") as e:
        plan(boxed, FLOOR_PLAN_POINTS["crossing"], goal)
    assert "start (10.000, 20.000) m" in str(e.value)
