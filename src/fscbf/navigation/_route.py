r"""Progress along routes of waypoints, carried in the scene.

A route is a list of waypoints `(L, 2)` (m). Who follows it (a robot's nominal controller,
a walking human) heads for its current *target* waypoint; :func:`advance` moves the target
past every consecutive waypoint within `reach` (m) of the follower, never past the last.
The target is stored in the :class:`~fscbf.Env` as a point (a :class:`~fscbf.Group`), so a
step stays a pure function of the scene; its index is recovered as the first route
waypoint nearest to it (exact when the route's real waypoints are pairwise distinct).

:class:`Route` is one follower's route (the robot's: the global planner's waypoints,
paper V-C, skipping those nearer than 0.8 m); :class:`~fscbf.navigation.Walkers` keeps
`N` routes with the same rule.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..scene import Env, Group

__all__ = ["Route", "advance"]


def advance(
    routes: Array,
    lengths: Array,
    pos: Array,
    index: Array,
    reach: float | Array,
    loop: bool = False,
) -> tuple[Array, Array]:
    """Skip, from each follower's `index`, the consecutive waypoints within `reach` (m).

    **Arguments:** `routes: (N, L, 2)` (m; padded past `lengths` with the last real
    waypoint), `lengths: (N,)` int, the real waypoints, `pos: (N, 2)` (m), `index: (N,)`
    int, the current targets; `loop` (static): the routes are closed, the last real
    waypoint leads back to the first.

    **Returns:** `(index+, going)`: `index+: (N,)` the first waypoint from `index` not
    within `reach`; past the last real one, the last (open routes, `going` False: the route
    is done) or, with `loop`, the first from waypoint 0 on (`going` stays True unless every
    waypoint is within `reach`).
    """
    big_l = routes.shape[1]
    last = lengths - 1
    near = jnp.sum((routes - pos[:, None, :]) ** 2, axis=-1) < reach**2
    ls = jnp.arange(big_l)[None, :]
    real = ls <= last[:, None]
    blocked = (ls >= index[:, None]) & real & ~near
    going = jnp.any(blocked, axis=1)
    first = jnp.argmax(blocked, axis=1)
    if not loop:
        return jnp.where(going, first, last), going
    again = real & ~near  # wrapped around: the first waypoint from 0 not within reach
    wrapped = jnp.any(again, axis=1)
    new = jnp.where(going, first, jnp.where(wrapped, jnp.argmax(again, axis=1), last))
    return new, going | wrapped


def nearest_index(routes: Array, target: Array) -> Array:
    """`(N,)` int: the first waypoint of each route `(N, L, 2)` nearest to `target: (N, 2)`."""
    return jnp.argmin(jnp.sum((routes - target[:, None, :]) ** 2, axis=-1), axis=1)


class Route(eqx.Module):
    """One follower's route, its progress in the scene group `group` (one member: the
    current target waypoint, `active` while the route is not done).

    **Fields:** `waypoints: (L, 2)` (m, pairwise distinct); `reach` (m; a waypoint nearer
    than this is skipped; paper V-C: 0.8); `group` (static).
    """

    waypoints: Array
    reach: float
    group: str = eqx.field(static=True)

    def __init__(self, waypoints: Array, reach: float = 0.8, group: str = "route"):
        w = jnp.asarray(waypoints, dtype=jnp.result_type(float))
        if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 1:
            raise ValueError(f"`waypoints` must have shape (L, 2), L >= 1; got {w.shape}.")
        if not isinstance(w, jax.core.Tracer):
            wn = np.asarray(w)
            if not np.all(np.isfinite(wn)):
                raise ValueError("`waypoints` must be finite.")
            if len(np.unique(wn, axis=0)) != len(wn):
                raise ValueError("`waypoints` must be pairwise distinct (progress is a point).")
        if not reach > 0:
            raise ValueError(f"`reach` must be > 0 (m); got {reach}.")
        self.waypoints = w
        self.reach = float(reach)
        self.group = group

    @property
    def goal(self) -> Array:
        """The last waypoint: `(2,)` (m)."""
        return self.waypoints[-1]

    def progress(self, position: Array, index: Array | int = 0) -> Group:
        """The progress group of a follower at `position: (2,)` whose target was `index`."""
        routes, lengths = self.waypoints[None], jnp.array([self.waypoints.shape[0]])
        idx, going = advance(routes, lengths, position[None], jnp.asarray(index)[None], self.reach)
        target = self.waypoints[idx]
        return Group(target, jnp.zeros_like(target), going)

    def target(self, env: Env) -> Array:
        """The current target waypoint: `(2,)` (m)."""
        return env[self.group].positions[0]

    def observe(self, env: Env, position: Array) -> Env:
        """`env` with the progress advanced for a follower at `position: (2,)` (the group is
        added, starting at the first waypoint, if `env` lacks it)."""
        if self.group in env:
            index = nearest_index(self.waypoints[None], env[self.group].positions)[0]
            return env.replace(**{self.group: self.progress(position, index)})
        return Env(env.time, **env.groups, **{self.group: self.progress(position)})
