r"""Exact clearance from points to the occupied cells of a grid: true geometry for metrics.

The distance from a point $p$ to the nearest occupied cell is measured to the cell's
square (not its centre): for the square $[x_0, x_1] \times [y_0, y_1]$,
$d = \|(\max(x_0 - p_x, 0, p_x - x_1),\ \max(y_0 - p_y, 0, p_y - y_1))\|$. A robot disc
of radius `r` at `p` overlaps a wall exactly when `clearance(p) < r`. Only cells within
`max_distance` can be nearer than it, so each point looks at a window of
`(2w + 1)^2` cells around its own (`w = ceil(max_distance / resolution) + 1`); the result
is capped at `max_distance`. Off the map nothing is occupied.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import Array

__all__ = ["clearance"]


def clearance(
    occupied: Array,
    resolution: float,
    origin: tuple[float, float, float] | Array,
    points: Array,
    max_distance: float = 1.0,
    batch_size: int = 256,
) -> Array:
    """Distance (m) from each of `points: (P, 2)` (world, m) to the nearest occupied cell
    of `occupied: (H, W)` bool (row 0 at the bottom, ROS convention), capped at
    `max_distance` (m); `origin = (x, y, yaw)` of cell `(0, 0)`'s lower-left corner.

    **Returns:** `(P,)` in `[0, max_distance]`; 0 inside an occupied cell. Points run
    `batch_size` at a time (`jax.lax.map`), so memory stays bounded for long trajectories.
    Jit- and vmap-able; not differentiable (a metric, not a barrier).
    """
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"`resolution` must be > 0 (m/cell); got {resolution}.")
    if not (math.isfinite(max_distance) and max_distance > 0):
        raise ValueError(f"`max_distance` must be > 0 (m); got {max_distance}.")
    occupied = jnp.asarray(occupied, dtype=bool)
    if occupied.ndim != 2:
        raise ValueError(f"`occupied` must be (H, W); got shape {occupied.shape}.")
    points = jnp.asarray(points)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"`points` must have shape (P, 2); got {points.shape}.")
    dtype = jnp.result_type(points.dtype, float)
    w = math.ceil(max_distance / resolution) + 1
    padded = jnp.pad(occupied, 2 * w)  # unpadded cell (r, c) is padded (r + 2w, c + 2w)
    h, wd = occupied.shape
    ox, oy, yaw = (jnp.asarray(o, dtype) for o in origin)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    offs = jnp.arange(-w, w + 1)

    def one(p: Array) -> Array:
        dx, dy = p[0] - ox, p[1] - oy
        lx, ly = (c * dx + s * dy) / resolution, (-s * dx + c * dy) / resolution  # cells
        row, col = jnp.floor(ly).astype(jnp.int32), jnp.floor(lx).astype(jnp.int32)
        inside = (row >= -w) & (row < h + w) & (col >= -w) & (col < wd + w)
        r0 = jnp.clip(row, -w, h + w - 1)
        c0 = jnp.clip(col, -w, wd + w - 1)
        # the window's first cell (r0 - w, c0 - w), in range, so dynamic_slice never clamps
        win = jax.lax.dynamic_slice(padded, (r0 + w, c0 + w), (2 * w + 1,) * 2)
        rows, cols = r0 + offs, c0 + offs  # unpadded cell indices of the window
        ex = jnp.maximum(jnp.maximum(cols - lx, 0.0), lx - (cols + 1))  # (2w+1,)
        ey = jnp.maximum(jnp.maximum(rows - ly, 0.0), ly - (rows + 1))
        d = resolution * jnp.sqrt(ey[:, None] ** 2 + ex[None, :] ** 2)
        best = jnp.min(jnp.where(win, d, jnp.inf))
        return jnp.where(inside, jnp.minimum(best, max_distance), max_distance).astype(dtype)

    return jax.lax.map(one, points.astype(dtype), batch_size=batch_size)
