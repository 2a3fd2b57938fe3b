r"""Ray casting on an occupancy grid: the nearest occupied cell along each of a set of
directions, within a sensing range (issue 9: walls as barriers, paper section V-C).

The traversal is exact: each ray visits, in order, every grid cell its segment passes
through, after J. Amanatides and A. Woo, "A fast voxel traversal algorithm for ray
tracing", *Eurographics '87*, pp. 3-10, 1987. No fixed-step sampling: a thin wall or the
corner of a cell cannot be stepped over.

**Grid convention.** `occupied[r, c]` is cell `(r, c)`, the half-open square

$$[x_0 + c\,\rho,\ x_0 + (c+1)\,\rho) \times [y_0 + r\,\rho,\ y_0 + (r+1)\,\rho),$$

with `origin = (x0, y0)` the world position of the outer corner of cell `(0, 0)` and
`rho = resolution` (m per cell). Row 0 is the *bottom* row: world `y` grows with the row
index, world `x` with the column index. No rotation (origin yaw 0). Cells outside the map
are not observed: a ray that leaves the map is a miss.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

__all__ = ["RayHits", "cast_rays"]


class RayHits(eqx.Module):
    """The result of :func:`cast_rays` for `R` rays (world units, metres).

    - `points: (R, 2)`: where each ray enters its hit cell, `p + distance * d` (the
      nearest point of that cell's boundary along the ray; `p` itself when the robot
      stands in an occupied cell).
    - `distance: (R,)`: the ray parameter of that point, `>= 0` (m); `0` when `p` is in an
      occupied cell.
    - `cell: (R, 2)` int32: `(row, col)` of the hit cell.
    - `hit: (R,)` bool: an occupied cell was reached within `max_range` before the ray
      left the map.

    Where `hit` is False the other fields are finite dummies (for finite inputs): the
    ray's end point `p + t_end * d` with `t_end = min(max_range, map exit) >= 0`, its
    distance `t_end`, and the last cell visited, clamped into the map. Mask those rows.

    All fields are wrapped in :func:`jax.lax.stop_gradient`: the hits are treated as
    static obstacles, and gradients through them are zero.
    """

    points: Array
    distance: Array
    cell: Array
    hit: Array


def _slab(p: Array, d: Array, lo: Array, hi: Array, inf: Array) -> tuple[Array, Array]:
    """The interval `[t_lo, t_hi]` of `t` over which `p + t d` lies in `[lo, hi]` (one
    axis); `d == 0` gives `(-inf, inf)` when `lo <= p < hi` and the empty `(inf, -inf)`
    otherwise."""
    axis = d == 0
    safe = jnp.where(axis, 1, d)
    t1 = (lo - p) / safe
    t2 = (hi - p) / safe
    inside = (p >= lo) & (p < hi)
    t_lo = jnp.where(axis, jnp.where(inside, -inf, inf), jnp.minimum(t1, t2))
    t_hi = jnp.where(axis, jnp.where(inside, inf, -inf), jnp.maximum(t1, t2))
    return t_lo, t_hi


def _cast_one(
    occupied: Array, resolution: Array, origin: Array, p: Array, d: Array, max_range: Array
) -> tuple[Array, Array, Array, Array]:
    """One ray, unit direction `d: (2,)`: `(point (2,), distance (), cell (2,), hit ())`."""
    H, W = occupied.shape
    dtype = p.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    x0, y0 = origin[0], origin[1]
    px, py = p[0], p[1]
    dx, dy = d[0], d[1]

    # Clip the ray to the map's box: the robot may stand outside the map.
    lox, hix = _slab(px, dx, x0, x0 + W * resolution, inf)
    loy, hiy = _slab(py, dy, y0, y0 + H * resolution, inf)
    t_in = jnp.maximum(jnp.maximum(lox, loy), 0)
    t_out = jnp.minimum(hix, hiy)
    # strict: a ray that only touches the map's boundary from outside does not enter it
    enters = (t_in < t_out) & (t_in <= max_range)
    t_start = jnp.where(enters, t_in, 0)

    # Starting cell: the cell of p, or where the ray enters the map (clamped, since the
    # entry point lies on the map's boundary).
    qx = px + t_start * dx
    qy = py + t_start * dy
    c0 = jnp.clip(jnp.floor((qx - x0) / resolution), 0, W - 1).astype(jnp.int32)
    r0 = jnp.clip(jnp.floor((qy - y0) / resolution), 0, H - 1).astype(jnp.int32)

    step_c = jnp.where(dx > 0, 1, -1).astype(jnp.int32)
    step_r = jnp.where(dy > 0, 1, -1).astype(jnp.int32)
    safe_dx = jnp.where(dx == 0, 1, dx)
    safe_dy = jnp.where(dy == 0, 1, dy)

    # Amanatides & Woo's tMax: the ray parameter at which it crosses the next column
    # (row) boundary. Recomputed from the cell index rather than accumulated by tDelta,
    # so it does not drift; +inf along an axis-parallel ray.
    def t_next_col(c: Array) -> Array:
        xb = x0 + (c + (dx > 0)).astype(dtype) * resolution
        return jnp.where(dx == 0, inf, (xb - px) / safe_dx)

    def t_next_row(r: Array) -> Array:
        yb = y0 + (r + (dy > 0)).astype(dtype) * resolution
        return jnp.where(dy == 0, inf, (yb - py) / safe_dy)

    # A straight line crosses at most H + W - 1 cells of the grid; one more step leaves.
    cap = H + W + 2

    def cond(state: tuple[Array, ...]) -> Array:
        _, _, _, done, _, k = state
        return ~done & (k < cap)

    def body(state: tuple[Array, ...]) -> tuple[Array, ...]:
        r, c, t, _, _, k = state
        here = occupied[r, c]
        tc, tr = t_next_col(c), t_next_row(r)
        along_c = tc < tr  # ties (the ray through a cell corner) step the row
        r_new = jnp.where(along_c, r, r + step_r)
        c_new = jnp.where(along_c, c + step_c, c)
        t_new = jnp.where(along_c, tc, tr)
        gone = (r_new < 0) | (r_new >= H) | (c_new < 0) | (c_new >= W) | (t_new > max_range)
        return (
            jnp.where(here, r, r_new),
            jnp.where(here, c, c_new),
            jnp.where(here, t, t_new),
            here | gone,
            here,
            k + 1,
        )

    state = (r0, c0, t_start, ~enters, jnp.asarray(False), jnp.asarray(0, jnp.int32))
    r, c, t, _, hit, _ = jax.lax.while_loop(cond, body, state)

    t_end = jnp.maximum(jnp.minimum(max_range, t_out), 0)
    t_end = jnp.where(jnp.isfinite(t_end), t_end, 0)
    distance = jnp.where(hit, t, t_end)
    point = p + distance * d
    cell = jnp.stack([jnp.clip(r, 0, H - 1), jnp.clip(c, 0, W - 1)])
    return point, distance, cell, hit


@jax.jit
def cast_rays(
    occupied: ArrayLike,
    resolution: ArrayLike,
    origin: ArrayLike,
    p: ArrayLike,
    angles: ArrayLike,
    max_range: ArrayLike,
) -> RayHits:
    r"""The first occupied cell along each ray from `p`, by exact grid traversal
    (Amanatides & Woo 1987; see the module docstring for the grid convention).

    Ray `i` is $p + t\,(\cos\theta_i, \sin\theta_i)$, $0 \le t \le$ `max_range`; its hit is
    the first occupied cell it passes through, at the parameter `t` where it enters that
    cell. The rays are `jax.vmap`-ed, each a `lax.while_loop` over the cells it crosses
    (at most `H + W + 2` steps, whatever `max_range`); the function is jitted and can be
    vmapped again (e.g. over poses).

    **Arguments:**

    - `occupied`: `(H, W)` bool occupancy grid, row 0 at the bottom.
    - `resolution`: `()` cell side `rho` (m).
    - `origin`: `(2,)` world `(x0, y0)` of the outer corner of cell `(0, 0)` (m).
    - `p`: `(2,)` world position of the ray origin (m); may lie outside the map.
    - `angles`: `(R,)` ray directions (rad), measured in the world frame. Which frame
      they stand for is the caller's choice: for body-frame rays pass
      `angles + heading`. The navigation study passes world-frame angles
      $\theta_k = 30^\circ k$, $k = 0..11$: with the ray set fixed in the world, which
      wall points the robot sees (and so its barrier rows) depends on its position only,
      not on its heading through the choice of rays, so turning on the spot does not make
      the constraint set jump; body-frame rays would rotate with the robot instead.
    - `max_range`: `()` sensing range (m); `inf` allowed. A cell entered at exactly
      `max_range` counts.

    **Returns:** :class:`RayHits` with `points: (R, 2)`, `distance: (R,)`, `cell: (R, 2)`
    int32 and `hit: (R,)` bool. Computed in the floating dtype of `p`, `origin` and
    `angles` (promoted together; integer inputs get JAX's default float).

    **Gradients:** none. The inputs and the outputs are passed through
    :func:`jax.lax.stop_gradient`, so `jax.grad` with respect to `p` (or anything else)
    gives zeros, never NaN or a while-loop differentiation error: the barriers treat the
    hit points as static obstacles.

    **Corners:** a ray through a cell corner exactly (a tie between the next column and
    the next row crossing) steps the row first, so the cell it then enters is one of the
    two cells touching that corner; the hit point and distance are the corner either way.
    """
    org, pos, th = jnp.asarray(origin), jnp.asarray(p), jnp.asarray(angles)
    dtype = jnp.result_type(pos, org, th, float)
    occ = jnp.asarray(occupied).astype(bool)
    res, rng = jnp.asarray(resolution, dtype), jnp.asarray(max_range, dtype)
    org, pos, th = org.astype(dtype), pos.astype(dtype), th.astype(dtype)
    res, org, pos, th, rng = jax.lax.stop_gradient((res, org, pos, th, rng))
    if occ.ndim != 2 or org.shape != (2,) or pos.shape != (2,) or th.ndim != 1:
        raise ValueError(
            "cast_rays: want occupied (H, W), origin (2,), p (2,), angles (R,); got "
            f"{occ.shape}, {org.shape}, {pos.shape}, {th.shape}."
        )
    dirs = jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)
    points, distance, cell, hit = jax.vmap(_cast_one, in_axes=(None, None, None, None, 0, None))(
        occ, res, org, pos, dirs, rng
    )
    return RayHits(
        points=jax.lax.stop_gradient(points),
        distance=jax.lax.stop_gradient(distance),
        cell=cell,
        hit=hit,
    )
