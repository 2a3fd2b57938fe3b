r"""Global path planning on an :class:`~fscbf.navigation.OccupancyMap`: an inflated costmap
and grid A* (`pyastar2d`), with a line-of-sight simplified waypoint list.

Planning runs once per run, so this module is plain numpy/scipy (not jitted).

**Costmap (nav2 inflation layer).** :func:`costmap` follows `nav2_costmap_2d`'s
`InflationLayer::computeCost` (`inflation_layer.hpp`, ros-navigation/navigation2): with
`d` the Euclidean distance (m) from a cell centre to the nearest obstacle cell centre,
nav2 assigns `LETHAL_OBSTACLE` at `d = 0`, `INSCRIBED_INFLATED_OBSTACLE` (253) for
`d <= inscribed_radius`, and otherwise
`(INSCRIBED_INFLATED_OBSTACLE - 1) * exp(-1.0 * cost_scaling_factor * (d - inscribed_radius))`,
zero beyond `inflation_radius`. Here, for A* weights that must be `>= 1`:

    cost(d) = inf                                             if d <= inscribed
    cost(d) = 1 + cell_cost * exp(-cost_scaling * (d - inscribed))
                                                              if inscribed < d <= inflation_radius
    cost(d) = 1                                               if d > inflation_radius

with `inscribed = robot_radius + margin` (m); `cell_cost` plays the role of nav2's
`INSCRIBED_INFLATED_OBSTACLE - 1` on a scale where a free cell costs 1. Every cell that is
not known-free (occupied **or unknown**, and everything outside the map) is an obstacle
for planning, unlike nav2's default `track_unknown_space: false`.

**A* cost model.** `pyastar2d.astar_path(weights, start, goal, allow_diagonal=True)`
charges `weights[next]` for every move into a cell, orthogonal or diagonal alike (its
heuristic is the L-infinity distance). The returned cell path is therefore optimal for that
cost, not for Euclidean length: every monotone staircase costs the same, and on the
hospital maps its raw paths are about 25 % longer than the Euclidean geodesic.
:func:`plan` therefore shortcuts the A* path by line of sight on the lethal grid, accepting
a shortcut only when its re-rasterised cells cost no more than the stretch it replaces in
`skimage.graph.MCP_Geometric`'s model (step length times the mean of the two cells'
costs); the result (:attr:`Path.cells`) is a collision-free 8-connected cell path close to
the cost-weighted geodesic (within a few percent of `MCP_Geometric` in the tests).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from ._map import OccupancyMap

__all__ = ["Costmap", "Path", "PlanningError", "costmap", "plan"]

_LOS_STEP = 0.2  # line-of-sight sample spacing (cells)
_LOS_PAD = 0.1  # half-width (cells) of the box checked around each sample (>= step / 2, < 1 / 2)
_REFINE_PASSES = 8  # at most this many shortcutting passes over the cell path


class PlanningError(ValueError):
    """A start or goal the planner cannot use, or a goal it cannot reach; the message names
    which point, where it is (world point and cell) and why."""


@dataclass(frozen=True, eq=False)
class Costmap:
    """An inflated planning costmap of an :class:`OccupancyMap` (see the module doc).

    **Fields:**

    - `cost`: `(H, W)` float32 A* weights: `>= 1` where traversable, `np.inf` where lethal.
    - `lethal`: `(H, W)` bool, cells within `inscribed` (m) of a non-free cell (occupied,
      unknown or off-map), non-free cells included.
    - `distance`: `(H, W)` float64, distance (m) from each cell centre to the nearest
      non-free cell centre (0 on non-free cells).
    - `map`: the :class:`OccupancyMap` it came from.
    - `robot_radius`, `margin` (m); `inscribed = robot_radius + margin` (m), the lethal
      radius; `inflation_radius` (m); `cost_scaling` (1/m); `cell_cost` (dimensionless).
    """

    cost: np.ndarray
    lethal: np.ndarray
    distance: np.ndarray
    map: OccupancyMap
    robot_radius: float
    margin: float
    inflation_radius: float
    cost_scaling: float
    cell_cost: float

    @property
    def inscribed(self) -> float:
        """Lethal radius `robot_radius + margin` (m)."""
        return self.robot_radius + self.margin

    @property
    def shape(self) -> tuple[int, int]:
        """`(H, W)`."""
        return self.map.shape


@dataclass(frozen=True, eq=False)
class Path:
    """A planned path.

    **Fields:**

    - `cells`: `(P, 2)` int `(row, col)` cell path, `cells[0]` the start cell and
      `cells[-1]` the goal cell; consecutive cells are 8-neighbours; none is lethal. It is
      the A* path (`astar_cells`) after cost-aware line-of-sight shortcutting, re-rasterised
      (see :func:`plan`): never costlier than the A* path in the `MCP_Geometric` model.
    - `points`: `(P, 2)` float world coordinates (m) of the centres of `cells`.
    - `waypoints`: `(W, 2)` float world coordinates (m), `W >= 2`: the exact `start_xy`,
      the corners of the shortcut path (cell centres), and the exact `goal_xy`, each
      straight stretch resampled so no segment exceeds `spacing` (m). Every segment stays
      off lethal cells.
    - `length`: Euclidean length (m) of the cell path (`points` polyline).
    - `astar_cells`: `(P0, 2)` int, the raw `pyastar2d` cell path (start and goal cells
      at its ends), kept for inspection.
    - `costmap`: the :class:`Costmap` planned on.
    """

    cells: np.ndarray
    points: np.ndarray
    waypoints: np.ndarray
    length: float
    astar_cells: np.ndarray
    costmap: Costmap

    @property
    def waypoint_length(self) -> float:
        """Length (m) of the `waypoints` polyline (at most about :attr:`length`)."""
        return float(np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1).sum())


def costmap(
    map: OccupancyMap,
    robot_radius: float = 0.18,
    margin: float = 0.1,
    inflation_radius: float = 0.6,
    cost_scaling: float = 5.0,
    cell_cost: float = 10.0,
) -> Costmap:
    """The inflated planning :class:`Costmap` of `map` (formula in the module doc).

    **Arguments:**

    - `map`: the occupancy map; only its known-free cells are free.
    - `robot_radius`, `margin`: (m); cells within `robot_radius + margin` of a non-free
      cell centre are lethal.
    - `inflation_radius`: (m) beyond which the cost is 1.
    - `cost_scaling`: exponential decay rate (1/m), nav2's `cost_scaling_factor`.
    - `cell_cost`: extra cost just outside the inscribed radius (a free cell costs 1).

    **Returns:** a :class:`Costmap`.
    """
    robot_radius, margin = float(robot_radius), float(margin)
    inflation_radius, cost_scaling = float(inflation_radius), float(cost_scaling)
    cell_cost = float(cell_cost)
    if robot_radius < 0.0 or margin < 0.0:
        raise ValueError(f"robot_radius and margin must be >= 0, got {robot_radius}, {margin}")
    if cost_scaling < 0.0 or cell_cost < 0.0:
        raise ValueError(
            f"cost_scaling and cell_cost must be >= 0, got {cost_scaling}, {cell_cost}"
        )
    inscribed = robot_radius + margin
    free = np.asarray(map.free, dtype=bool)
    # Off-map space is unknown, hence an obstacle: pad with one ring of non-free cells.
    padded = np.pad(free, 1, constant_values=False)
    dist = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * map.resolution
    lethal = dist <= inscribed
    extra = cell_cost * np.exp(-cost_scaling * (dist - inscribed))
    cost = np.where(dist <= inflation_radius, 1.0 + extra, 1.0)
    cost = np.where(lethal, np.inf, cost).astype(np.float32)
    # the fields in their order (Costmap's docstring)
    return Costmap(
        cost, lethal, dist, map, robot_radius, margin, inflation_radius, cost_scaling, cell_cost
    )


def _local_cells(m: OccupancyMap, xy: np.ndarray) -> np.ndarray:
    """World points `(..., 2)` (m) to continuous `(row, col)` grid coordinates `(..., 2)`
    (cell `(r, c)` covers `[r, r + 1) x [c, c + 1)`), float64."""
    c, s = math.cos(m.origin[2]), math.sin(m.origin[2])
    dx, dy = xy[..., 0] - m.origin[0], xy[..., 1] - m.origin[1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return np.stack([ly, lx], axis=-1) / m.resolution


def _cells_to_world(m: OccupancyMap, rc: np.ndarray) -> np.ndarray:
    """Continuous grid coordinates `(..., 2)` (see :func:`_local_cells`) to world (m)."""
    c, s = math.cos(m.origin[2]), math.sin(m.origin[2])
    ly, lx = rc[..., 0] * m.resolution, rc[..., 1] * m.resolution
    return np.stack([m.origin[0] + c * lx - s * ly, m.origin[1] + s * lx + c * ly], axis=-1)


def _clear(lethal: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the segment between continuous grid points `a`, `b` `(2,)` touches no lethal
    (or off-grid) cell: samples every `_LOS_STEP` cells, each checked with a box of
    half-width `_LOS_PAD` cells, so every cell the segment crosses is checked."""
    n = max(2, math.ceil(float(np.hypot(*(b - a))) / _LOS_STEP) + 1)
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    lo = np.floor(pts - _LOS_PAD).astype(np.int64)
    hi = np.floor(pts + _LOS_PAD).astype(np.int64)
    h, w = lethal.shape
    # floor is monotone: the box corners' extremes bound every corner
    if lo.min() < 0 or hi[:, 0].max() >= h or hi[:, 1].max() >= w:
        return False
    r = np.concatenate([lo[:, 0], lo[:, 0], hi[:, 0], hi[:, 0]])
    c = np.concatenate([lo[:, 1], hi[:, 1], lo[:, 1], hi[:, 1]])
    return not lethal[r, c].any()


def _dda(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The 8-connected cells `(n + 1, 2)` int from cell `a` to cell `b` `(2,)` int nearest
    the straight line between their centres, `n = max(|dr|, |dc|)` steps (each cell contains
    the line point on its major-axis centre line, so it is a cell the segment crosses)."""
    n = int(np.abs(b - a).max())
    if n == 0:
        return a[None].copy()
    t = np.arange(n + 1)[:, None] / n
    return np.floor(a + t * (b - a) + 0.5).astype(np.int64)


def _step_costs(cost: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """MCP_Geometric-model cost `(P - 1,)` of each step of a cell path `(P, 2)`:
    `step length (cells) * (cost[a] + cost[b]) / 2`."""
    c = cost[cells[:, 0], cells[:, 1]].astype(np.float64)
    steps = np.hypot(*np.diff(cells, axis=0).T.astype(np.float64))
    return steps * 0.5 * (c[:-1] + c[1:])


def _refine(cm: Costmap, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cost-aware line-of-sight shortcutting of an 8-connected cell path `(P, 2)`.

    One pass: greedily from each kept corner `i`, the next corner is the farthest `j` (scanning
    forward until the first failure) such that the straight segment between the cell
    centres is clear of lethal cells (:func:`_clear`) **and** its rasterisation
    (:func:`_dda`) costs no more, in the `MCP_Geometric` model (length times mean cell
    cost), than the sub-path it replaces. Returns `(corners (K, 2), cells (Q, 2))`, the kept
    corner cells and the re-rasterised 8-connected cell path through them; its cost never
    exceeds that of the input path."""
    prefix = np.concatenate([[0.0], np.cumsum(_step_costs(cm.cost, cells))])
    centres = cells.astype(np.float64) + 0.5
    keep = [0]
    i, last = 0, len(cells) - 1
    while i < last:
        j = i + 1
        while j < last:
            k = j + 1
            seg = _dda(cells[i], cells[k])
            seg_cost = _step_costs(cm.cost, seg).sum()
            if not (seg_cost <= prefix[k] - prefix[i] + 1e-6) or not _clear(
                cm.lethal, centres[i], centres[k]
            ):
                break
            j = k
        keep.append(j)
        i = j
    corners = cells[keep]
    parts = [corners[:1]] + [_dda(a, b)[1:] for a, b in itertools.pairwise(corners)]
    return corners, np.concatenate(parts, axis=0)


def _resample(pts: np.ndarray, spacing: float | None) -> np.ndarray:
    """Insert evenly spaced points so no segment of the polyline `(K, 2)` is longer than
    `spacing` (same units); `None` leaves it unchanged."""
    if spacing is None or len(pts) < 2:
        return pts
    out = [pts[:1]]
    for a, b in itertools.pairwise(pts):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / spacing - 1e-9))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.concatenate(out, axis=0)


def _describe(which: str, xy: np.ndarray, rc: tuple[int, int]) -> str:
    return f"{which} ({xy[0]:.3f}, {xy[1]:.3f}) m, cell (row {rc[0]}, col {rc[1]})"


def _check_endpoint(cm: Costmap, which: str, xy: np.ndarray) -> tuple[int, int]:
    m = cm.map
    rc_arr = np.floor(_local_cells(m, xy)).astype(np.int64)
    rc = (int(rc_arr[0]), int(rc_arr[1]))
    where = _describe(which, xy, rc)
    h, w = m.shape
    if not (0 <= rc[0] < h and 0 <= rc[1] < w):
        raise PlanningError(f"{where} is outside the map ({h} x {w} cells)")
    if bool(m.occupied[rc]):
        raise PlanningError(f"{where} is inside an obstacle (occupied cell)")
    if not bool(m.free[rc]):
        raise PlanningError(f"{where} is in an unknown (unmapped) cell")
    if cm.lethal[rc]:
        raise PlanningError(
            f"{where} is in the inflated lethal zone: {cm.distance[rc]:.3f} m from the "
            f"nearest obstacle, closer than the inscribed radius {cm.inscribed:.3f} m "
            f"(robot_radius {cm.robot_radius} + margin {cm.margin})"
        )
    return rc


def plan(
    map_or_costmap: OccupancyMap | Costmap,
    start_xy: Any,
    goal_xy: Any,
    *,
    robot_radius: float = 0.18,
    margin: float = 0.1,
    spacing: float | None = 0.5,
    **costmap_kwargs: float,
) -> Path:
    """Plan a collision-free path from `start_xy` to `goal_xy` (world, m).

    Runs `pyastar2d.astar_path(cost, start_cell, goal_cell, allow_diagonal=True)` on the
    inflated costmap, refines the cell path by cost-aware line-of-sight shortcutting (see
    the module doc) and simplifies it into waypoints (see :class:`Path`).

    **Arguments:**

    - `map_or_costmap`: an :class:`OccupancyMap` (a :class:`Costmap` is built with
      `robot_radius`, `margin` and `costmap_kwargs`, the other arguments of
      :func:`costmap`) or a ready :class:`Costmap` (then those arguments are ignored).
    - `start_xy`, `goal_xy`: `(2,)` world points (m).
    - `spacing`: longest waypoint segment (m); `None` keeps only the shortcut corners.

    **Returns:** a :class:`Path`.

    **Raises** :class:`PlanningError` (a `ValueError`) naming the start or goal, its world
    point and cell, when it is outside the map, in an occupied cell, in an unknown cell or
    in the inflated lethal zone (with its distance to the nearest obstacle), or when the
    goal cannot be reached from the start.
    """
    import pyastar2d

    if isinstance(map_or_costmap, Costmap):
        cm = map_or_costmap
    else:
        cm = costmap(map_or_costmap, robot_radius, margin, **costmap_kwargs)
    if spacing is not None and not spacing > 0.0:
        raise ValueError(f"spacing must be positive (m) or None, got {spacing}")
    m = cm.map
    start = np.asarray(start_xy, dtype=np.float64).reshape(2)
    goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
    s_rc = _check_endpoint(cm, "start", start)
    g_rc = _check_endpoint(cm, "goal", goal)

    cells = pyastar2d.astar_path(cm.cost, s_rc, g_rc, allow_diagonal=True)
    if cells is None or not np.isfinite(cm.cost[cells[:, 0], cells[:, 1]]).all():
        raise PlanningError(
            f"no path: {_describe('goal', goal, g_rc)} is unreachable from "
            f"{_describe('start', start, s_rc)} (no collision-free route on the costmap "
            f"with inscribed radius {cm.inscribed:.3f} m)"
        )
    astar_cells = np.asarray(cells, dtype=np.int64)
    corners, cells = _refine(cm, astar_cells)
    for _ in range(_REFINE_PASSES - 1):  # repeat while corners disappear
        again, again_cells = _refine(cm, cells)
        if len(again) >= len(corners):
            break
        corners, cells = again, again_cells
    points = _cells_to_world(m, cells.astype(np.float64) + 0.5)
    steps = np.hypot(*np.diff(cells, axis=0).T.astype(np.float64))
    length = float(steps.sum()) * m.resolution

    # Waypoints: exact start, inner corners, exact goal; the end segments fall back to the
    # start / goal cell centre when the exact point has no clear line to the next corner.
    s_loc, g_loc = _local_cells(m, start), _local_cells(m, goal)
    inner = corners[1:-1].astype(np.float64) + 0.5
    s_c, g_c = corners[0] + 0.5, corners[-1] + 0.5
    head = [s_loc] if len(inner) == 0 or _clear(cm.lethal, s_loc, inner[0]) else [s_loc, s_c]
    nxt = inner[-1] if len(inner) else head[-1]
    tail = [g_loc] if _clear(cm.lethal, nxt, g_loc) else [g_c, g_loc]
    poly = np.stack([*head, *inner, *tail])
    dense = _resample(poly, None if spacing is None else spacing / m.resolution)
    waypoints = _cells_to_world(m, dense)
    waypoints[0], waypoints[-1] = start, goal
    return Path(cells, points, waypoints, length, astar_cells, cm)  # in Path's field order
