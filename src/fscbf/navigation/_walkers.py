r"""Humans walking on a map (case study 3): social force among themselves, wall repulsion,
pre-planned routes, agnostic to the robot (or, as a variant, yielding to it).

**Wall repulsion.** Helbing & Molnár (1995) repel a pedestrian from a border (wall) by a
monotonically decreasing potential of the distance $d$ (m) to the nearest border point,

$$U(d) = U_0\, e^{-d / R},\qquad F = -\nabla U = \frac{U_0}{R}\, e^{-d / R}\, \hat n,$$

$\hat n$ the unit vector from that border point to the pedestrian. The defaults
`U0 = 10 m^2/s^2`, `R = 0.2 m` are those of `PedSpacePotential` in the `socialforce`
package (svenkreiss/socialforce, `socialforce/potentials.py`). :func:`wall_field`
precomputes, for every cell of an :class:`~fscbf.navigation.OccupancyMap`, the vector from
the nearest obstacle point to the cell centre (see :class:`WallField`), so that the force is
one table look-up in JAX.

**Walkers.** :class:`Walkers` moves `N` humans along fixed routes of waypoints with the
:class:`~fscbf.humans.SocialForce` model among themselves plus the wall force. Unlike
:class:`~fscbf.humans.Crowd`, the robot is **not** an agent of the crowd: the humans do not
see it (the robot-agnostic case of the paper), unless `Walkers(robot=dynamics)`: then the
robot is one more pedestrian of the humans' social force, as in `Crowd` (humans that yield,
as Gazebo's social force plugins push actors off the robot). It has the scene-dynamics
interface of `Crowd` (`step(t, env, x, u, dt) -> env`, `rate(t, env, x) -> env`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from scipy import ndimage

from .._interrupt import checkpoint
from .._linalg import unit_and_norm
from ..dynamics import AbstractDynamics
from ..humans import SocialForce, desired_speeds
from ..scene import Env, Group
from ._map import OccupancyMap
from ._planner import PlanningError, costmap, plan
from ._route import advance, nearest_index

__all__ = ["Walkers", "WallField", "wall_field"]

#: `PedSpacePotential` defaults of the `socialforce` package: strength (m^2/s^2), range (m).
WALL_U0 = 10.0
WALL_R = 0.2


class WallField(eqx.Module):
    r"""The precomputed wall repulsion of a map (build it with :func:`wall_field`).

    **Fields:**

    - `vector`: `(H, W, 2)` float, world-frame vector (m) from the nearest obstacle point
      to each cell centre. An *obstacle* is every cell that is not known-free (occupied or
      unknown) and everything off the map; the obstacle point is the nearest point of the
      obstacle cells' squares (not their centres), so `|vector|` is the exact Euclidean
      distance (m) from the cell centre to the obstacle region (computed over the 3 x 3
      neighbourhood of the EDT's nearest obstacle cell; zero on obstacle cells).
    - `free`: `(H, W)` bool, the map's known-free cells.
    - `u0`: potential strength $U_0$ (m^2/s^2); `r`: its range $R$ (m).
    - `resolution` (m/cell), `origin` `(x, y, yaw)`: the map's frame (static).
    """

    vector: Array
    free: Array
    u0: float
    r: float
    resolution: float = eqx.field(static=True)
    origin: tuple[float, float, float] = eqx.field(static=True)

    @property
    def shape(self) -> tuple[int, int]:
        """`(H, W)`."""
        return tuple(self.free.shape)  # type: ignore[return-value]

    def _cell(self, pos: Array) -> tuple[Array, Array, Array]:
        """`(row, col, inside)` of the cells containing `pos: (K, 2)` (rows clipped)."""
        c, s = math.cos(self.origin[2]), math.sin(self.origin[2])
        dx, dy = pos[:, 0] - self.origin[0], pos[:, 1] - self.origin[1]
        col = jnp.floor((c * dx + s * dy) / self.resolution).astype(jnp.int32)
        row = jnp.floor((-s * dx + c * dy) / self.resolution).astype(jnp.int32)
        h, w = self.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1), inside

    def _centre(self, row: Array, col: Array) -> Array:
        c, s = math.cos(self.origin[2]), math.sin(self.origin[2])
        lx, ly = (col + 0.5) * self.resolution, (row + 0.5) * self.resolution
        return jnp.stack([self.origin[0] + c * lx - s * ly, self.origin[1] + s * lx + c * ly], -1)

    def offset(self, pos: Array) -> tuple[Array, Array]:
        """`(vector, valid)`: for `pos: (K, 2)` (m) the vector `(K, 2)` (m) from the obstacle
        point nearest to the centre of the cell containing `pos` to `pos` itself, and
        `(K,)` bool whether `pos` lies in a free cell of the map (elsewhere the vector is
        meaningless and the force is zero)."""
        pos = jnp.asarray(pos)
        row, col, inside = self._cell(pos)
        valid = inside & self.free[row, col]
        q = self._centre(row, col) - self.vector[row, col]  # nearest obstacle point (world)
        return pos - q, valid

    def distance(self, pos: Array) -> Array:
        """`(K,)` distance (m) from `pos: (K, 2)` to the obstacle point of its cell (see
        :meth:`repulsion`); 0 outside free cells."""
        v, valid = self.offset(pos)
        return jnp.where(valid, unit_and_norm(v)[1], 0.0)

    def repulsion(self, pos: Array) -> Array:
        r"""The wall force $-\nabla U$ (m/s^2, per unit mass) on points `pos: (K, 2)` (m):
        `(K, 2)`, $(U_0/R)\, e^{-d/R}$ along the unit vector away from the wall.

        Looked up at the cell containing `pos`: $d$ and the direction are measured from
        `pos` to the obstacle point nearest to that cell's centre (exact at the centre,
        within `sqrt(2) * resolution` of the true distance elsewhere in the cell).
        Positions off the map or in a non-free cell get **zero** force (a walker is never
        there; see :class:`Walkers`). Pure JAX: jit/vmap/grad-compatible.
        """
        v, valid = self.offset(pos)
        e, d = unit_and_norm(v)
        mag = (self.u0 / self.r) * jnp.exp(-d / self.r)
        return jnp.where((valid & (d > 0))[:, None], mag[:, None] * e, 0.0)


def wall_field(map: OccupancyMap, u0: float = WALL_U0, r: float = WALL_R) -> WallField:
    """Precompute the :class:`WallField` of `map` (numpy/scipy, once per map).

    `scipy.ndimage.distance_transform_edt(~free, return_indices=True)` on the map padded
    with one ring of obstacle cells (off-map space is an obstacle, as for the planner)
    finds each cell's nearest obstacle cell by centre distance; the nearest point of the
    squares of that cell and its 8 neighbours that are obstacles then gives the vector.

    **Arguments:** `map`; `u0` (m^2/s^2) and `r` (m), the potential (defaults: the
    `socialforce` package's `PedSpacePotential`, 10 and 0.2).
    """
    if not (u0 >= 0 and r > 0):
        raise ValueError(f"wall_field needs u0 >= 0 and r > 0; got u0={u0}, r={r}")
    free = np.pad(np.asarray(map.free, dtype=bool), 1, constant_values=False)
    hp, wp = free.shape
    _, idx = ndimage.distance_transform_edt(free, return_indices=True)
    rows, cols = np.mgrid[0:hp, 0:wp]
    cy, cx = rows + 0.5, cols + 0.5  # padded-grid cell centres (cells)
    best = np.full((hp, wp), np.inf)
    vec = np.zeros((hp, wp, 2))  # local (x, y) in cells
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            orow = np.clip(idx[0] + dr, 0, hp - 1)
            ocol = np.clip(idx[1] + dc, 0, wp - 1)
            obst = ~free[orow, ocol]
            qx = np.clip(cx, ocol, ocol + 1.0)
            qy = np.clip(cy, orow, orow + 1.0)
            vx, vy = cx - qx, cy - qy
            d2 = np.where(obst, vx * vx + vy * vy, np.inf)
            better = d2 < best
            best = np.where(better, d2, best)
            vec[..., 0] = np.where(better, vx, vec[..., 0])
            vec[..., 1] = np.where(better, vy, vec[..., 1])
    vec = vec[1:-1, 1:-1] * map.resolution
    vec[~np.asarray(map.free)] = 0.0
    c, s = math.cos(map.origin[2]), math.sin(map.origin[2])
    world = np.stack([c * vec[..., 0] - s * vec[..., 1], s * vec[..., 0] + c * vec[..., 1]], -1)
    return WallField(
        vector=jnp.asarray(world, dtype=jnp.result_type(float)),
        free=jnp.asarray(map.free, dtype=bool),
        u0=float(u0),
        r=float(r),
        resolution=map.resolution,
        origin=map.origin,
    )


class Walkers(eqx.Module):
    r"""`N` humans walking pre-planned routes on a map, as the scene dynamics of a rollout.

    Each human `i` follows `routes[i]`, a padded `(L, 2)` list of waypoints (m): its real
    waypoints, then copies of its last one. It is driven towards its current *target*
    waypoint by the :class:`~fscbf.humans.SocialForce` model among the `N` humans only
    (the robot is ignored: `x` and `u` are not read), plus :class:`WallField` repulsion.

    **Yielding humans** (`robot`, a dynamics with a `position`): the robot at `x` joins
    the social force as one more agent, as in :class:`~fscbf.humans.Crowd`: the humans are
    repelled by its position with its velocity (`u`'s in :meth:`step`, the drift's in
    :meth:`rate`, as `Crowd`) and heading along that velocity; the robot itself is moved
    by its controller, not by the force. `robot=None` (the default): robot-agnostic.

    **Route progress (the design).** The scene (:class:`~fscbf.Env`) carries the
    progress, so that `step` stays a pure function of `(env, x, u, dt)` like
    :class:`~fscbf.humans.Crowd`: next to the humans' group `group` the Env holds a group
    `f"{group}_target"` (:attr:`target_group`) whose `positions` are the humans' current
    target waypoints (m), `velocities` zero, and `active` whether each human is still
    walking (False once it has stopped at the end of its route). The target index is not
    stored but recovered as the first route waypoint nearest to the stored target (exact:
    the target is a copy of a waypoint, and the real waypoints of a route are pairwise
    distinct, which the constructor checks and :meth:`random` guarantees). The target group
    is geometry (where each human heads), so it may be plotted or read by a barrier family
    like any group; barriers that only read `group` ignore it.

    **A step** (`dt`, s): (1) advance each target past every consecutive waypoint within
    `reach` (m) of the human; a human within `reach` of its *final* waypoint stops for
    good, unless `loop` (static: closed routes, the target wraps to the first waypoint
    and the humans walk on for ever); (2) semi-implicit Euler as in :meth:`SocialForce.step`:
    $v^+ = \mathrm{cap}(v + \Delta t\,(F_\text{social} + F_\text{wall}))$, the speed capped
    at `model.max_speed_factor * desired_speed`, $v^+ = 0$ for stopped humans,
    $r^+ = r + \Delta t\, v^+$. (`model.goal_radius` is not used: the route logic decides
    when a human stops.) Every other group moves on at its constant velocity, as in
    `Crowd`.

    **Fields:** `model`; `walls` (:class:`WallField`); `routes: (N, L, 2)` (m);
    `lengths: (N,)` int, the number of real waypoints; `desired_speed: (N,)` (m/s);
    `reach` (m); `group` (static); `seed` (the seed of :meth:`random`, else `None`);
    `loop` (static); `robot` (the robot's dynamics when the humans yield to it, else
    `None`).
    """

    model: SocialForce
    walls: WallField
    routes: Array
    lengths: Array
    desired_speed: Array
    reach: float
    group: str = eqx.field(static=True)
    seed: int | None = eqx.field(static=True)
    loop: bool = eqx.field(static=True)
    robot: AbstractDynamics | None

    def __init__(
        self,
        walls: WallField,
        routes: Array,
        lengths: Array | None = None,
        desired_speed: float | Array = 1.0,
        model: SocialForce | None = None,
        reach: float = 0.5,
        group: str = "humans",
        seed: int | None = None,
        loop: bool = False,
        robot: AbstractDynamics | None = None,
    ):
        if robot is not None and not isinstance(robot, AbstractDynamics):
            raise TypeError(
                f"`robot` must be the robot's dynamics (an AbstractDynamics) or None; got "
                f"{type(robot).__name__}."
            )
        routes = jnp.asarray(routes, dtype=jnp.result_type(float))
        if routes.ndim != 3 or routes.shape[2] != 2 or routes.shape[1] < 1:
            raise ValueError(f"`routes` must have shape (N, L, 2), L >= 1; got {routes.shape}.")
        n, big_l = routes.shape[:2]
        if lengths is None:
            lengths = jnp.full((n,), big_l, dtype=jnp.int32)
        lengths = jnp.asarray(lengths, dtype=jnp.int32)
        if lengths.shape != (n,):
            raise ValueError(f"`lengths` must have shape ({n},); got {lengths.shape}.")
        if not isinstance(routes, jax.core.Tracer) and not isinstance(lengths, jax.core.Tracer):
            rn, ln = np.asarray(routes), np.asarray(lengths)
            if not np.all((ln >= 1) & (ln <= big_l)):
                raise ValueError(f"`lengths` must lie in [1, {big_l}]; got {ln}.")
            for i in range(n):
                real = rn[i, : ln[i]]
                if len(np.unique(real, axis=0)) != len(real):
                    raise ValueError(
                        f"route {i} repeats a waypoint; the real waypoints of a route must "
                        "be pairwise distinct (route progress is recovered from the target "
                        "point)."
                    )
            # pad with the last real waypoint (the progress rule relies on it)
            last = rn[np.arange(n), ln - 1]
            pad = np.arange(big_l)[None, :] >= ln[:, None]
            routes = jnp.asarray(np.where(pad[..., None], last[:, None, :], rn))
        speed = desired_speeds(desired_speed, n, routes.dtype)
        if not reach > 0:
            raise ValueError(f"`reach` must be > 0 (m); got {reach}.")
        self.model = SocialForce() if model is None else model
        self.walls = walls
        self.routes = routes
        self.lengths = lengths
        self.desired_speed = speed
        self.reach = float(reach)
        self.group = group
        self.seed = seed
        self.loop = bool(loop)
        self.robot = robot

    @property
    def size(self) -> int:
        """`N`, the number of humans."""
        return self.routes.shape[0]

    @property
    def target_group(self) -> str:
        """The name of the Env group that carries the route progress: `f"{group}_target"`."""
        return f"{self.group}_target"

    # ------------------------------------------------------------------ route progress

    def target_index(self, env: Env) -> Array:
        """`(N,)` int: the index of each human's current target waypoint in its route."""
        return nearest_index(self.routes, env[self.target_group].positions)

    def _advance(self, pos: Array, index: Array) -> tuple[Array, Array]:
        """`(index+, walking)` (:func:`~fscbf.navigation.advance`)."""
        return advance(self.routes, self.lengths, pos, index, self.reach, self.loop)

    def _targets(self, index: Array) -> Array:
        return jnp.take_along_axis(self.routes, index[:, None, None], axis=1)[:, 0]

    def initial_env(
        self, positions: Array | None = None, t0: float = 0.0, speed: float | None = None
    ) -> Env:
        """A scene of the humans at `positions: (N, 2)` (m; default the routes' first
        waypoints) walking towards their first target at `speed` (m/s; default their
        desired speed; 0: at rest), and its target group."""
        pos = self.routes[:, 0] if positions is None else jnp.asarray(positions)
        pos = pos.astype(self.routes.dtype)
        if pos.shape != (self.size, 2):
            raise ValueError(f"`positions` must have shape ({self.size}, 2); got {pos.shape}.")
        index, walking = self._advance(pos, jnp.zeros(self.size, dtype=jnp.int32))
        target = self._targets(index)
        e, _ = unit_and_norm(target - pos)
        s = self.desired_speed if speed is None else jnp.full_like(self.desired_speed, speed)
        v = jnp.where(walking[:, None], s[:, None] * e, 0.0)
        return Env(
            t0,
            **{
                self.group: Group(pos, v),
                self.target_group: Group(target, jnp.zeros_like(target), walking),
            },
        )

    # ------------------------------------------------------------------ dynamics

    def _social(
        self, pos: Array, vel: Array, target: Array, x: Array | None, u: Array | None
    ) -> Array:
        """The social force on each human `(N, 2)`: among the humans, and from the robot at
        `x` (velocity of `u`, or of the drift when `u` is None) when they yield to it."""
        if self.robot is None or x is None:
            return self.model.forces(pos, vel, target, self.desired_speed)
        dyn = self.robot
        xdot = dyn.f(x) if u is None else dyn(x, u)
        p, v = jax.jvp(dyn.position, (x,), (xdot,))
        e, _ = unit_and_norm(v)
        # the robot heads along its velocity; its own force (the last row) is dropped
        f = self.model.forces(
            jnp.concatenate([pos, p[None]]),
            jnp.concatenate([vel, v[None]]),
            jnp.concatenate([target, (p + e)[None]]),
            jnp.concatenate([self.desired_speed, jnp.ones((1,), dtype=pos.dtype)]),
        )
        return f[:-1]

    def accelerations(self, env: Env, x: Array | None = None) -> Array:
        """The force on each human, social (among the humans, and from the robot at `x`
        moving with its drift when they yield to it) plus walls: `(N, 2)` (m/s^2), towards
        the current targets (no advance; see :meth:`step`)."""
        humans = env[self.group]
        target = env[self.target_group].positions
        f = self._social(humans.positions, humans.velocities, target, x, None)
        return f + self.walls.repulsion(humans.positions)

    def step(self, t: Array, env: Env, x: Array, u: Array, dt: Array) -> Env:
        """One step of length `dt` (s) (see the class doc); the robot `x`, `u` are read
        only when the humans yield to it."""
        del t
        humans = env[self.group]
        pos, vel = humans.positions, humans.velocities
        index, walking = self._advance(pos, self.target_index(env))
        target = self._targets(index)
        force = self._social(pos, vel, target, x, u)
        w = vel + dt * (force + self.walls.repulsion(pos))
        cap = self.model.max_speed_factor * self.desired_speed
        _, speed = unit_and_norm(w)
        w = w * jnp.minimum(1.0, cap / jnp.maximum(speed, 1e-300))[:, None]
        v = jnp.where(walking[:, None], w, 0.0)
        new = {
            self.group: Group(pos + dt * v, v, humans.active),
            self.target_group: Group(target, jnp.zeros_like(target), walking),
        }
        others = {
            name: Group(g.positions + dt * g.velocities, g.velocities, g.active)
            for name, g in env.groups.items()
            if name not in new
        }
        return env.replace(time=env.time + dt, **others, **new)

    def rate(self, t: Array, env: Env, x: Array) -> Env:
        """`d env / dt`: `time: 1`; the humans' `positions: velocities`, `velocities:
        social + wall force` (stopped humans: 0); the target group is constant (0);
        every other group at constant velocity (`positions: velocities`, `velocities: 0`).
        The speed cap and the waypoint advances are events of the discrete step, not part
        of this rate. `x` (the robot) is read only when the humans yield to it (its
        drift's velocity, as :class:`~fscbf.humans.Crowd`)."""
        del t
        humans = env[self.group]
        tg = env[self.target_group]
        walking = tg.active[:, None]
        acc = jnp.where(walking, self.accelerations(env, x), 0.0)
        vel = jnp.where(walking, humans.velocities, 0.0)
        new = {
            self.group: Group(vel, acc, humans.active),
            self.target_group: Group(jnp.zeros_like(tg.positions), None, tg.active),
        }
        others = {
            name: Group(g.velocities, jnp.zeros_like(g.velocities), g.active)
            for name, g in env.groups.items()
            if name not in new
        }
        return Env(jnp.ones_like(env.time), **others, **new)

    # ------------------------------------------------------------------ random scenes

    @classmethod
    def random(
        cls,
        map: OccupancyMap,
        n: int,
        seed: int,
        *,
        legs: int = 4,
        speed: float = 1.0,
        clearance: float = 0.5,
        max_tries: int = 50,
        model: SocialForce | None = None,
        walls: WallField | None = None,
        reach: float = 0.5,
        group: str = "humans",
        avoid: tuple[tuple[tuple[float, float], float], ...] = (),
        loop: bool = False,
        robot: AbstractDynamics | None = None,
    ) -> tuple[Walkers, Env]:
        """`n` humans with random routes on `map`, and their initial scene.

        Per human (`numpy.random.default_rng(seed)`): a start and `legs` goals drawn
        uniformly among the centres of the free cells at least `clearance` (m) from every
        obstacle; each leg is planned with `plan(map, a, b, robot_radius=0.25,
        margin=0.05, spacing=1.0)` (one shared costmap) and a goal is redrawn on
        :class:`PlanningError` (at most `max_tries` draws per leg, then `RuntimeError`).
        The route is the legs' waypoints concatenated (shared leg ends once; a point that
        would repeat an earlier waypoint exactly is nudged by 1e-6 m so the route
        waypoints stay distinct). The humans start at their starts walking at `speed`
        (m/s) towards their first target. `avoid`: `((point, radius), ...)` (m), discs no
        human starts in (e.g. the robot's start). With `loop`, a last leg is planned back
        to the start (its final point dropped: it is waypoint 0) and the humans walk their
        closed routes for ever. `robot`: the robot's dynamics when the humans yield to it
        (see the class doc; it draws nothing).

        **Returns:** `(walkers, env)`; `walkers.seed == seed`.
        """
        if n < 1 or legs < 1:
            raise ValueError(f"need n >= 1 and legs >= 1; got n={n}, legs={legs}")
        rng = np.random.default_rng(seed)
        walls = wall_field(map) if walls is None else walls
        dist = np.linalg.norm(np.asarray(walls.vector), axis=-1)
        cells = np.argwhere(np.asarray(map.free) & (dist >= clearance))
        if len(cells) == 0:
            raise ValueError(f"no free cell is {clearance} m from the walls")
        cm = costmap(map, robot_radius=0.25, margin=0.05)

        cos, sin = math.cos(map.origin[2]), math.sin(map.origin[2])

        def draw() -> np.ndarray:  # the centre of a random candidate cell (world, m)
            row, col = cells[rng.integers(len(cells))] + 0.5
            lx, ly = col * map.resolution, row * map.resolution
            return np.array(
                [map.origin[0] + cos * lx - sin * ly, map.origin[1] + sin * lx + cos * ly]
            )

        def start() -> np.ndarray:
            for _ in range(max_tries):
                p = draw()
                if all(np.hypot(*(p - np.asarray(c))) >= r for c, r in avoid):
                    return p
            raise RuntimeError(
                f"Walkers.random: no start clear of {avoid} in {max_tries} draws (seed {seed})"
            )

        routes = []
        for i in range(n):
            checkpoint()  # a Ctrl-C under the CLI stops between humans (planning is numpy)
            point = start()
            route = [point[None]]
            for leg in range(legs):
                for _ in range(max_tries):
                    goal = draw()
                    if np.linalg.norm(goal - point) < 2 * reach:
                        continue
                    try:
                        path = plan(cm, point, goal, spacing=1.0)
                    except PlanningError:
                        continue
                    break
                else:
                    raise RuntimeError(
                        f"Walkers.random: no reachable goal for human {i}, leg {leg} in "
                        f"{max_tries} draws (seed {seed})"
                    )
                route.append(path.waypoints[1:])
                point = goal
            if loop:  # the way back exists: the grid's moves are symmetric
                back = plan(cm, point, route[0][0], spacing=1.0)
                route.append(back.waypoints[1:-1])
            pts = np.concatenate(route)
            for k in range(1, len(pts)):  # keep the waypoints pairwise distinct
                while np.any(np.all(pts[:k] == pts[k], axis=-1)):
                    pts[k] = pts[k] + 1e-6
            routes.append(pts)
        lengths = np.array([len(r) for r in routes])
        padded = np.stack(
            [np.concatenate([r, np.repeat(r[-1:], lengths.max() - len(r), 0)]) for r in routes]
        )
        walkers = cls(
            walls,
            jnp.asarray(padded),
            jnp.asarray(lengths),
            desired_speed=speed,
            model=model,
            reach=reach,
            group=group,
            seed=seed,
            loop=loop,
            robot=robot,
        )
        return walkers, walkers.initial_env()
