r"""A range sensor that turns the map's walls into a scene group of hit points (paper V-C).

Each step the robot casts `R` rays (12 by default, $\theta_k = 30^\circ k$) from its
position; the nearest occupied cell along each ray within `max_range` becomes one member of
the scene group `group` (default `"hits"`): a static point, active when the ray hit
something. A :class:`fscbf.barriers.GroupCircle` over that group gives one distance-squared
HOCBF row per ray, all from one `vmap`, with the rays that hit nothing masked, so the
shapes never change.

The directions are in the **world frame**: the set of rays, and so which wall points
become barriers, does not turn with the heading, so the barrier rows depend on the heading
only through the dynamics (as for any obstacle), and a robot turning on the spot does not
see its walls jump. Pass `heading_frame=True` for body-frame rays (`theta_k + psi`).

Within a filter step the hit points are static obstacles (their rate in `d env / dt` is
zero); between steps they are re-cast at the robot's next position, as a real sensor would.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from ..dynamics import AbstractDynamics
from ..scene import Env, Group
from ._map import OccupancyMap
from ._raycast import cast_rays

__all__ = ["RangeSensor"]


class RangeSensor(eqx.Module):
    """`R` rays on an occupancy map, observed into the scene group `group`.

    **Arguments** (see :meth:`on`): `occupied: (H, W)` bool, `resolution` (m/cell),
    `origin: (2,)` (m), the robot's `dynamics` (its `position(x)` and the Euler step to the
    next position), `angles: (R,)` (rad, world frame unless `heading_frame`), `max_range`
    (m), `group` (name), `heading_frame` (bool; the heading is `x[2]`).
    """

    occupied: Array
    origin: Array
    dynamics: AbstractDynamics
    angles: Array
    max_range: float | Array
    resolution: float = eqx.field(static=True)
    group: str = eqx.field(static=True)
    heading_frame: bool = eqx.field(static=True)

    @classmethod
    def on(
        cls,
        grid: OccupancyMap,
        dynamics: AbstractDynamics,
        *,
        num_rays: int = 12,
        max_range: float = 3.0,
        group: str = "hits",
        heading_frame: bool = False,
    ) -> RangeSensor:
        """`num_rays` evenly spaced rays (`theta_k = 2 pi k / num_rays`) on `grid`. Unknown
        cells are not walls to a range sensor; only occupied cells return a hit. The map's
        origin yaw must be 0 (the ray caster's grid is axis-aligned)."""
        if not isinstance(grid, OccupancyMap):
            raise TypeError(f"`grid` must be an OccupancyMap; got {type(grid).__name__}.")
        if grid.origin[2] != 0:
            raise ValueError(f"the map's origin yaw must be 0 for ray casting; got {grid.origin}.")
        if not (isinstance(num_rays, int) and num_rays >= 1):
            raise ValueError(f"`num_rays` must be an int >= 1; got {num_rays!r}.")
        if not (math.isfinite(max_range) and max_range > 0):
            raise ValueError(
                f"`max_range` must be a positive finite distance (m); got {max_range}."
            )
        angles = 2 * jnp.pi * jnp.arange(num_rays) / num_rays
        return cls(
            occupied=jnp.asarray(grid.occupied, dtype=bool),
            origin=jnp.asarray(grid.origin[:2], dtype=jnp.result_type(float)),
            dynamics=dynamics,
            angles=angles,
            max_range=max_range,
            resolution=float(grid.resolution),
            group=group,
            heading_frame=heading_frame,
        )

    def hits(self, x: Array) -> Group:
        """The hit points seen from state `x: (n,)`: a :class:`~fscbf.Group` of `R` static
        points (`positions: (R, 2)` where each ray enters its hit cell), active where a ray
        hit a wall within `max_range`."""
        p = self.dynamics.position(x)
        angles = self.angles + x[2] if self.heading_frame else self.angles
        r = cast_rays(self.occupied, self.resolution, self.origin, p, angles, self.max_range)
        pts = r.points.astype(x.dtype)
        return Group(pts, jnp.zeros_like(pts), r.hit)

    def observe(self, env: Env | None, x: Array) -> Env:
        """`env` with the group `group` set to the hits seen from `x` (added if absent; a
        new `Env` at time 0 when `env` is `None`)."""
        hits = self.hits(x)
        if env is None:
            return Env(0.0, **{self.group: hits})
        if self.group in env:
            return env.replace(**{self.group: hits})
        return Env(env.time, **env.groups, **{self.group: hits})

    def step(self, t: Array, env: Env, x: Array, u: Array, dt: Array) -> Env:
        """The `env_step` of a rollout: re-cast from the robot's next position
        `x + dt (f(x) + g(x) u)` (the rollout's Euler step), so the next filter step sees
        the walls from where it is taken."""
        return self.observe(env, x + dt * self.dynamics(x, u))
