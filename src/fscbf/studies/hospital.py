"""Paper case study 3 (section V-C, Fig. 2): a turtlebot-size robot crosses a hospital floor
on a global planner's route among walking humans, under the CBF-QP and the FS-CBF-QP.

The scene is data (`scenarios/hospital.toml`, a typed :class:`HospitalScenario`); this
module wires the library together:

- :func:`build` loads the floor (any map_server map, or the built-in floor plan), plans the
  route, draws the humans' routes (`seed`) and makes the robot, the barrier families and
  the :class:`Scene` (the humans walk, the range sensor re-casts the 12 rays, the route
  advances, humans within sensing range switch their rows on);
- :func:`measure` scores a trajectory by true geometry (robot disc vs occupied cells and
  human discs, not barrier values), each human contact classified by fault
  (:func:`human_contacts`: `active` when the robot moved in, `passive` when the human
  walked into it);
- :func:`with_human_speed` is a scene with the humans at another desired speed (the same
  routes and starts), for the speed sweep of :mod:`fscbf.studies.hospital_compare`;
- :func:`batch` and :func:`one_run` are one rollout (of one scene, or of run `i` of
  stacked scenes: the :class:`~fscbf.studies.Study` pieces that
  :mod:`fscbf.studies.hospital_compare` sweeps over seeds);
- :func:`run` drives one scene per controller and writes a Fig. 2b-like figure, the volume
  over time, animations and `metrics.json` (:class:`HospitalRun`).

The barrier rows per step: 12 wall rows (`GroupCircle("hits", r + margin)`, rows without a
hit in range masked), one per human (`GroupCircle("humans", ...)`, masked beyond the
sensing range), two speed-limit rows (`StateBounds` on `v`), plus the input box: the
shapes never change, whatever the number of hits and humans in range.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .. import FSCBFQP, HOCBF, StepStatus, rollout
from .._interrupt import checkpoint
from ..controllers import CONTROLLERS, AbstractFilter, controller_class
from ..dynamics import DynamicUnicycle
from ..humans import SocialForce
from ..navigation import (
    OccupancyMap,
    RangeSensor,
    Route,
    Walkers,
    clearance,
    load_map,
    plan,
    wall_field,
)
from ..navigation import Path as PlannedPath
from ..nominal import WaypointFollower
from ..scene import Env, Group
from ..sim import Applied, Trajectory
from ._filters import hospital_spec
from ._results import check_out
from ._scenario import HospitalScenario
from ._study import (
    Result,
    animate_each,
    animation_files,
    cell,
    count,
    draw_volumes,
    exact_areas,
    fs_settings,
    scalars,
    to_numpy,
)

__all__ = [
    "ACTIVE_SPEED",
    "WARN_TIME",
    "Batch",
    "Contacts",
    "HospitalRun",
    "Scene",
    "SceneResult",
    "Setup",
    "batch",
    "build",
    "contacts",
    "controller",
    "foreseen",
    "header",
    "human_contacts",
    "load_floor",
    "measure",
    "one_run",
    "robot_velocity",
    "run",
    "simulate",
    "with_human_speed",
]

#: true-geometry clearances are exact up to this distance (m) and capped there
CLEARANCE_CAP = 1.0
HUMANS, HITS = "humans", "hits"
#: (m/s) a human contact is `active` when the robot approached the human faster than this
#: at the contact's first state, or its own last step closed the gap at this mean rate
#: (:func:`human_contacts`); below it the robot counts as standing (a braking robot's
#: residual creep, round-off)
ACTIVE_SPEED = 0.02
#: (s) a passive contact was foreseen when a filter step within this time before its first
#: state was infeasible: the feasible set was empty, the filter knew (:func:`foreseen`)
WARN_TIME = 1.0
#: :attr:`Contacts.kind` values: no contact, a passive one, an active one
NO_CONTACT, PASSIVE, ACTIVE = 0, 1, 2


class Scene(eqx.Module):
    """The hospital scene's dynamics: the scene-step and rate interface of a rollout
    (`step(t, env, x, u, dt) -> env`, `rate(t, env, x) -> d env / dt`).

    A step (1) moves the humans (:meth:`Walkers.step`), then, at the robot's next position
    `x + dt (f(x) + g(x) u)` (the rollout's Euler step), (2) re-casts the rays
    (:class:`RangeSensor`, group `"hits"`), (3) advances the robot's route
    (:class:`Route`) and (4) marks the humans within `sensing_range` (m) active. Within a
    filter step the hits and the route target are static and the humans move by the
    social force (:meth:`Walkers.rate`, the FS-CBF-QP's `env_rate`).
    """

    dynamics: DynamicUnicycle
    walkers: Walkers
    sensor: RangeSensor
    route: Route
    sensing_range: float | Array

    def observe(self, env: Env, x: Array) -> Env:
        """`env` as seen from state `x`: fresh hits, the route advanced, humans in range."""
        env = self.sensor.observe(env, x)
        p = self.dynamics.position(x)
        env = self.route.observe(env, p)
        h = env[HUMANS]
        near = jnp.sum((h.positions - p[None]) ** 2, axis=-1) <= self.sensing_range**2
        return env.replace(**{HUMANS: Group(h.positions, h.velocities, near)})

    def step(self, t: Array, env: Env, x: Array, u: Array, dt: Array) -> Env:
        env = self.walkers.step(t, env, x, u, dt)
        return self.observe(env, x + dt * self.dynamics(x, u))

    def rate(self, t: Array, env: Env, x: Array) -> Env:
        return self.walkers.rate(t, env, x)


class Setup(NamedTuple):
    """The library objects of one hospital scene (one `seed` of the humans)."""

    sc: HospitalScenario
    map: OccupancyMap
    path: PlannedPath
    dynamics: DynamicUnicycle
    cbfs: tuple[HOCBF, ...]
    scene: Scene
    env: Env
    x0: Array
    nominal: WaypointFollower
    goal: np.ndarray
    horizon: float
    steps: int
    seed: int


def load_floor(sc: HospitalScenario) -> OccupancyMap:
    """The scenario's floor: `map.source` (a built-in map or a map_server YAML) with the
    scenario's threshold overrides."""
    m = sc.map
    return load_map(m.source, occupied_thresh=m.occupied_thresh, free_thresh=m.free_thresh)


def _route(sc: HospitalScenario, grid: OccupancyMap, start: Any, goal: Any) -> PlannedPath:
    return plan(
        grid,
        start,
        goal,
        robot_radius=sc.robot.radius,
        margin=sc.planner.margin,
        spacing=sc.planner.spacing,
    )


def _walkers(
    sc: HospitalScenario,
    grid: OccupancyMap,
    n: int,
    seed: int,
    start: np.ndarray,
    robot: DynamicUnicycle,
) -> tuple[Walkers, Env]:
    h = sc.humans
    return Walkers.random(
        grid,
        n,
        seed,
        legs=h.legs,
        speed=h.desired_speed,
        clearance=h.clearance,
        model=SocialForce(**sc.social_force.model_kwargs(sc.dt)),
        avoid=(((float(start[0]), float(start[1])), h.start_clearance),),
        walls=wall_field(grid, h.wall_u0, h.wall_range),
        loop=True,  # the humans walk for the whole run, as the paper's Gazebo actors
        robot=robot if h.yield_to_robot else None,
    )


def build(
    sc: HospitalScenario | None = None,
    *,
    seed: int = 0,
    grid: OccupancyMap | None = None,
    route: PlannedPath | None = None,
) -> Setup:
    """The scene of scenario `sc` (default the built-in one) on its floor, from its
    `map.start` to its `map.goal` (m; default the built-in map's route), with
    `humans.count` walkers drawn from `seed`. The robot starts at rest facing its first
    waypoint beyond `nominal.reach`. The horizon (s) is the scenario's, else
    `time_factor` times the planned length over the speed limit. The floor already
    loaded (`grid`) and its planned `route` may be passed to skip loading and planning
    (the scenes of several seeds).

    Raises :class:`fscbf.navigation.PlanningError` naming the start or goal when it is
    off the map, in an obstacle, in unknown space or unreachable."""
    sc = HospitalScenario.load() if sc is None else sc
    seed = count("seed", seed, 0)
    n = sc.humans.count
    start_p, goal_p = (np.asarray(p, float) for p in sc.map.route())
    grid = load_floor(sc) if grid is None else grid
    path = _route(sc, grid, start_p, goal_p) if route is None else route
    r = sc.robot
    spec = hospital_spec(sc)  # the robot's filter, as the ROS node builds it
    dyn = spec.dynamics()
    wps = np.asarray(path.waypoints)
    ahead = np.linalg.norm(wps - start_p, axis=1) >= sc.nominal.reach
    aim = wps[np.argmax(ahead)] if ahead.any() else goal_p
    heading = math.atan2(aim[1] - start_p[1], aim[0] - start_p[0]) if ahead.any() else 0.0
    x0 = jnp.asarray([start_p[0], start_p[1], heading, 0.0], dtype=float)
    walkers, env = _walkers(sc, grid, n, seed, start_p, dyn)
    sensor = RangeSensor.on(
        grid, dyn, num_rays=sc.walls.num_rays, max_range=sc.walls.max_range, group=HITS
    )
    scene = Scene(dyn, walkers, sensor, Route(wps, sc.nominal.reach), sc.humans.sensing_range)
    env = scene.observe(env, x0)
    cbfs = spec.barriers()
    g = sc.nominal
    nominal = WaypointFollower(g.k_omega, g.k_x, g.k_v, r.max_speed, group=scene.route.group)
    horizon = sc.horizon or sc.time_factor * float(path.length) / r.max_speed
    steps = max(1, math.ceil(horizon / sc.dt - 1e-9))
    return Setup(sc, grid, path, dyn, cbfs, scene, env, x0, nominal, goal_p, horizon, steps, seed)


def with_human_speed(setup: Setup, speed: float) -> Setup:
    """The scene of `setup` with the humans' desired speed (the social force's `v^0`, m/s;
    their speed cap `max_speed_factor * speed` with it) set to `speed`: the same routes,
    starts and everything else, the humans starting at `speed` towards their first
    target as :func:`build` starts them (`build(sc.replace(humans={"desired_speed":
    speed}), seed=...)` without planning the routes again: the seed's draws do not
    depend on the speed). The scenario in the result says the new speed."""
    speed = float(speed)
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"`speed` must be a finite number > 0 (m/s); got {speed!r}.")
    w = setup.scene.walkers
    w = eqx.tree_at(lambda a: a.desired_speed, w, jnp.full_like(w.desired_speed, speed))
    scene = eqx.tree_at(lambda a: a.walkers, setup.scene, w)
    env = scene.observe(w.initial_env(), setup.x0)
    sc = setup.sc.replace(humans={"desired_speed": speed})
    return setup._replace(sc=sc, scene=scene, env=env)


def controller(
    setup: Setup, name: str, *, method: str | None = None, alpha_v: float | None = None
) -> AbstractFilter:
    """The filter registered as `name` over the scene; the FS filters with the scenario's
    `[fs]` settings (`method`, `alpha_v` override them) and the humans' motion as its
    `env_rate` (:meth:`fscbf.navigation.SafetyFilterSpec.filter`, the ROS node's spec);
    the MPC filters with its `[mpc]` settings, the waypoint follower as their knots'
    reference, and the scene held over the horizon but for the humans' constant-velocity
    extrapolation (the scene's step ray-casts the map: no derivative for the plan)."""
    spec = hospital_spec(setup.sc, name, method=method, alpha_v=alpha_v)
    p = setup.sc.mpc
    return spec.filter(
        setup.dynamics,
        setup.cbfs,
        env_rate=setup.scene.rate,
        compute_radius=False,
        traced_gains=True,
        mpc={
            "horizon": p.horizon,
            "dt_mpc": jnp.asarray(p.dt_mpc, dtype=float),
            "cbf_rows": p.cbf_rows,
            "gamma": jnp.asarray(p.gamma, dtype=float),
            "iterations": p.iterations,
            "slack_weight": jnp.asarray(p.slack_weight, dtype=float),
            "slack_penalty": jnp.asarray(p.slack_penalty, dtype=float),
            "nominal": setup.nominal,
        },
    )


class Batch(eqx.Module):
    """What a run needs, as one pytree: the filter and the scene (the humans' routes and
    initial scenes stacked over runs in a comparison), the robot and the map for
    :func:`measure`."""

    ctrl: AbstractFilter
    scene: Scene
    env: Env
    x0: Array
    nominal: WaypointFollower
    dt: Array
    goal: Array
    goal_tolerance: float
    robot_radius: float
    human_radius: float
    occupied: Array
    resolution: float = eqx.field(static=True)
    origin: tuple[float, float, float] = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    on_infeasible: str = eqx.field(static=True)
    record: bool = eqx.field(static=True)
    active_speed: float = ACTIVE_SPEED


def batch(setup: Setup, ctrl: AbstractFilter, record: bool = False) -> Batch:
    """The pytree :func:`one_run` and :func:`measure` take: filter `ctrl` over the scene
    of `setup`, recording the polytopes when `record`."""
    sc = setup.sc
    return Batch(
        ctrl,
        setup.scene,
        setup.env,
        setup.x0,
        setup.nominal,
        jnp.asarray(sc.dt, dtype=float),
        jnp.asarray(setup.goal, dtype=float),
        sc.goal_tolerance,
        sc.robot.radius,
        sc.humans.radius,
        jnp.asarray(setup.map.occupied),
        float(setup.map.resolution),
        tuple(float(o) for o in setup.map.origin),
        setup.steps,
        sc.on_infeasible,
        record,
    )


def _simulate(m: Batch) -> Trajectory:
    return rollout(
        m.ctrl,
        m.nominal,
        m.x0,
        dt=m.dt,
        steps=m.steps,
        env=m.env,
        env_step=m.scene.step,
        on_infeasible=m.on_infeasible,
        record_polytope=m.record,
        record_env=True,
    )


def one_run(m: Batch, p: Mapping[str, Array]) -> Trajectory:
    """One rollout of the scene, recording the scene (for :func:`measure`); in a batch of
    stacked scenes (:func:`fscbf.studies.hospital_compare.stack_scenes`) the run
    `p["run"]`: its humans' routes and initial scene out of the stacked ones."""
    if "run" in p:
        i = p["run"].astype(jnp.int32)
        walkers = jax.tree_util.tree_map(lambda a: a[i], m.scene.walkers)
        env = jax.tree_util.tree_map(lambda a: a[i], m.env)
        m = eqx.tree_at(lambda b: (b.scene.walkers, b.env), m, (walkers, env))
        if isinstance(m.ctrl, FSCBFQP):  # the FS row's scene rate: this run's humans
            m = eqx.tree_at(lambda b: b.ctrl.env_rate, m, m.scene.rate)
    return _simulate(m)


def simulate(setup: Setup, ctrl: AbstractFilter) -> Trajectory:
    """One recorded rollout of the scene (polytopes and scene at every step)."""
    return eqx.filter_jit(_simulate)(batch(setup, ctrl, record=True))


def _starts(hit: Array) -> Array:
    """The first states of the contacts along axis 0 (`hit: (T+1, ...)` bool, same shape)."""
    return jnp.concatenate([hit[:1], hit[1:] & ~hit[:-1]], axis=0)


def _events(hit: Array) -> Array:
    """Number of entries into contact along axis 0 (`hit: (T+1, ...)` bool)."""
    return jnp.sum(_starts(hit))


class Contacts(NamedTuple):
    """The robot's contacts with the humans over one run (:func:`human_contacts`), per
    state `k` (`T+1`) and human `j` (`N`):

    - `gap: (T+1, N)` (m), disc to disc;
    - `hit: (T+1, N)` bool, in contact (and counted);
    - `start: (T+1, N)` bool, the first state of a contact;
    - `approach: (T+1, N)` (m/s), the robot's velocity along the line to the human;
    - `closing: (T+1, N)` (m/s), the gap the robot's own last step closed, per second;
    - `active: (T+1, N)` bool, a contact's first state classified active (`start` and not
      `active`: passive);
    - `kind: (T+1, N)` int, every state in contact labelled with its contact's kind
      (:data:`PASSIVE` or :data:`ACTIVE`; :data:`NO_CONTACT` out of contact).
    """

    gap: Array
    hit: Array
    start: Array
    approach: Array
    closing: Array
    active: Array
    kind: Array


def human_contacts(
    p: Array,
    v: Array,
    hp: Array,
    reach: float | Array,
    dt: float | Array,
    counted: Array | None = None,
    *,
    threshold: float | Array = ACTIVE_SPEED,
) -> Contacts:
    r"""Each contact between the robot and a human, and whose motion made it.

    **Inputs:** the robot's positions `p: (T+1, 2)` (m) and velocities `v: (T+1, 2)`
    (m/s) at the states `k = 0..T` (:func:`robot_velocity`), the humans' positions
    `hp: (T+1, N, 2)` (m) at the same states, `reach` = robot radius + human radius (m),
    the step `dt` (s), `counted: (T+1,)` bool, the states that count (default all;
    :func:`measure`: up to the state that reaches the goal) and the speed `threshold`
    (m/s, default :data:`ACTIVE_SPEED`).

    **Contact** (as :func:`measure` counts `collisions_humans`): the discs overlap,
    $g_{kj} = \lVert p_k - h_{kj} \rVert - \text{reach} < 0$, at a counted state `k`;
    one contact is a maximal run of consecutive states in contact with the same human.
    Its **first step** is the state `k` that enters it: in contact at `k` and not at
    `k - 1` (or `k = 0`).

    **Fault**, decided at the first step `k` of each contact with human `j`, from the
    unit vector $e_{kj} = (h_{kj} - p_k) / \lVert h_{kj} - p_k \rVert$ (0 where the
    centres coincide):

    - the robot's approach speed $a_{kj} = v_k \cdot e_{kj}$ (m/s);
    - the gap its own last step closed, the human held where it was,
      $c_{kj} = (\lVert p_{k-1} - h_{k-1,j} \rVert - \lVert p_k - h_{k-1,j} \rVert) /
      \Delta t$ (m/s; $c_{0j} = 0$: no step before the first state; by the triangle
      inequality $|c_{kj}| \le \lVert p_k - p_{k-1} \rVert / \Delta t$, the robot's own
      mean speed over the step);
    - **active** when $a_{kj} >$ `threshold` or $c_{kj} >$ `threshold` (the robot moves
      towards the human, or its motion closed the gap), **passive** otherwise (the robot
      stood, crept below the threshold or moved away, and the human walked in).

    The contacts' first steps are split, `start = active | passive`, so the numbers of
    active and passive contacts add up to :func:`measure`'s `collisions_humans`.
    Elementwise array code: jit- and vmap-friendly.

    **Returns:** :class:`Contacts`.
    """
    steps = p.shape[0]
    counted = jnp.ones(steps, dtype=bool) if counted is None else counted
    d = hp - p[:, None, :]  # (T+1, N, 2), robot to human
    dist = jnp.sqrt(jnp.sum(d**2, axis=-1))
    gap = dist - reach
    hit = (gap < 0) & counted[:, None]
    start = _starts(hit)
    safe = jnp.where(dist > 0, dist, 1.0)
    e = jnp.where((dist > 0)[..., None], d / safe[..., None], 0.0)
    approach = jnp.sum(v[:, None, :] * e, axis=-1)
    before = jnp.sqrt(jnp.sum((hp[:-1] - p[:-1, None, :]) ** 2, axis=-1))
    after = jnp.sqrt(jnp.sum((hp[:-1] - p[1:, None, :]) ** 2, axis=-1))
    closing = jnp.concatenate([jnp.zeros_like(gap[:1]), (before - after) / dt], axis=0)
    active = start & ((approach > threshold) | (closing > threshold))
    # every state in contact takes the kind of its contact's first state (the latest start)
    k = jnp.arange(steps)[:, None]
    first = jax.lax.cummax(jnp.where(start, k, 0), axis=0)
    was_active = jnp.take_along_axis(active, first, axis=0)
    kind = jnp.where(hit, jnp.where(was_active, ACTIVE, PASSIVE), NO_CONTACT)
    return Contacts(gap, hit, start, approach, closing, active, kind)


def foreseen(status: Array, dt: float | Array, warn_time: float | Array = WARN_TIME) -> Array:
    r"""`(T+1,)` bool: whether a filter step within `warn_time` (s) before each state was
    infeasible. `status: (T,)` are the steps' :class:`~fscbf.StepStatus` (step `i` moves
    state `i` to `i + 1`); state `k` is *foreseen* when a step `i` in
    $[k - w, k)$, $w = \lceil$ `warn_time` / `dt` $\rceil$, did not solve: the feasible
    set $U_c$ was empty (or the QP failed) shortly before, so the filter knew. State 0
    has no step before it. Elementwise array code (jit, vmap)."""
    bad = (status != StepStatus.SOLVED).astype(jnp.int32)
    done = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(bad)])  # bad steps < k
    w = jnp.ceil(warn_time / dt - 1e-9).astype(jnp.int32)
    k = jnp.arange(done.shape[0])
    return (done - done[jnp.maximum(k - w, 0)]) > 0


def robot_velocity(x: Array) -> Array:
    r"""`(..., 2)` (m/s): the dynamic unicycle's velocity $v (\cos\psi, \sin\psi)$ at
    the states `x: (..., 4)` = `(p_x, p_y, psi, v)`."""
    return x[..., 3:4] * jnp.stack([jnp.cos(x[..., 2]), jnp.sin(x[..., 2])], axis=-1)


def _goal_index(m: Batch, p: Array) -> tuple[Array, Array, Array]:
    """`(distance to the goal (T+1,), reached, k_goal)`: the first state within
    `goal_tolerance`, else `T`."""
    steps = p.shape[0] - 1
    dgoal = jnp.sqrt(jnp.sum((p - m.goal[None]) ** 2, axis=-1))
    at_goal = dgoal <= m.goal_tolerance
    reached = jnp.any(at_goal)
    return dgoal, reached, jnp.where(reached, jnp.argmax(at_goal), steps)


def contacts(m: Batch, tr: Trajectory) -> Contacts:
    """The run's human contacts (:func:`human_contacts`) as :func:`measure` counts them: up
    to the state that reaches the goal, the threshold `m.active_speed`."""
    p = tr.x[:, :2]
    _, _, k_goal = _goal_index(m, p)
    upto = jnp.arange(p.shape[0]) <= k_goal
    return human_contacts(
        p,
        robot_velocity(tr.x),
        tr.env[HUMANS].positions,
        m.robot_radius + m.human_radius,
        m.dt,
        upto,
        threshold=m.active_speed,
    )


def measure(m: Batch, tr: Trajectory) -> dict[str, Array]:
    """True-geometry metrics of one run, counted up to the state that reaches the goal
    (within `goal_tolerance`), else over the whole run:

    - `reached_goal` (bool), `time_to_goal` (s; NaN if not reached), `path_length` (m),
      `final_distance_to_goal` (m);
    - `infeasible_steps` (steps whose filter did not solve), `first_infeasible_time` (s;
      NaN if none), `fallback_steps` (steps that applied the policy's command);
    - `collisions_walls`, `collisions_humans`: entries of the robot disc into an occupied
      cell's square, or into a human's disc (robot radius + human radius), each counted
      once per contact; `collisions_humans_active`, `collisions_humans_passive`: the
      human contacts by fault at their first state (:func:`human_contacts`, threshold
      `m.active_speed`; they add up to `collisions_humans`); `collision_steps_walls`,
      `collision_steps_humans`: states in contact;
    - what came before the passive contacts, each counted at its first state `k`:
      `passive_foreseen` (a step in the :data:`WARN_TIME` before `k` was infeasible:
      the filter knew, :func:`foreseen`), `passive_in_fallback` (the step into `k`
      applied the fallback policy's command: braking or holding, not the filter's),
      `passive_at_rest` (the robot's speed at `k` at most `m.active_speed`: it had
      stopped);
    - `min_wall_clearance` (m, robot edge to the nearest occupied cell, exact up to
      `CLEARANCE_CAP` - radius and capped there; negative in contact),
      `min_human_gap` (m, disc to disc);
    - `min_volume`: the smallest FS volume estimate over the steps (NaN for the CBF-QP).
    """
    p = tr.x[:, :2]
    steps = tr.status.shape[0]
    dgoal, reached, k_goal = _goal_index(m, p)
    upto = jnp.arange(steps + 1) <= k_goal
    counted = jnp.arange(steps) < k_goal
    clear = clearance(m.occupied, m.resolution, m.origin, p, max_distance=CLEARANCE_CAP)
    wall_hit = (clear < m.robot_radius) & upto
    touch = contacts(m, tr)
    gap, human_hit = touch.gap, touch.hit
    n_active = jnp.sum(touch.active)
    passive = touch.start & ~touch.active  # (T+1, N)
    knew = foreseen(tr.status, m.dt)
    fallback = jnp.concatenate([jnp.zeros((1,), bool), tr.applied != Applied.FILTER])
    rest = jnp.abs(tr.x[:, 3]) <= m.active_speed
    bad = (tr.status != StepStatus.SOLVED) & counted
    first_bad = jnp.argmax(bad)
    vol = jnp.where(counted & jnp.isfinite(tr.fs.volume), tr.fs.volume, jnp.inf)
    min_vol = jnp.min(vol)
    seg = jnp.sqrt(jnp.sum(jnp.diff(p, axis=0) ** 2, axis=-1))
    nan = jnp.asarray(jnp.nan, dtype=p.dtype)
    return {
        "reached_goal": reached,
        "time_to_goal": jnp.where(reached, k_goal * m.dt, nan),
        "path_length": jnp.sum(jnp.where(upto[1:], seg, 0.0)),
        "final_distance_to_goal": dgoal[jnp.minimum(k_goal, steps)],
        "infeasible_steps": jnp.sum(bad),
        "first_infeasible_time": jnp.where(jnp.any(bad), first_bad * m.dt, nan),
        "fallback_steps": jnp.sum((tr.applied != Applied.FILTER) & counted),
        "collisions_walls": _events(wall_hit),
        "collisions_humans": _events(human_hit),
        "collisions_humans_active": n_active,
        "collisions_humans_passive": jnp.sum(touch.start) - n_active,
        "passive_foreseen": jnp.sum(passive & knew[:, None]),
        "passive_in_fallback": jnp.sum(passive & fallback[:, None]),
        "passive_at_rest": jnp.sum(passive & rest[:, None]),
        "collision_steps_walls": jnp.sum(wall_hit),
        "collision_steps_humans": jnp.sum(jnp.any(human_hit, axis=1)),
        "min_wall_clearance": jnp.min(jnp.where(upto, clear, jnp.inf)) - m.robot_radius,
        "min_human_gap": jnp.min(jnp.where(upto[:, None], gap, jnp.inf)),
        "min_volume": jnp.where(jnp.isfinite(min_vol), min_vol, nan),
    }


_measure = eqx.filter_jit(measure)
_contacts = eqx.filter_jit(contacts)


def _every(values: np.ndarray, t: np.ndarray, n: int = 400) -> dict[str, list]:
    """A series thinned to at most `n` points, JSON-ready (NaN as None)."""
    k = max(1, math.ceil(len(t) / n))
    return {
        "t": [round(float(v), 6) for v in t[::k]],
        "value": [None if not np.isfinite(v) else float(v) for v in values[::k]],
    }


def header(setup: Setup) -> dict[str, Any]:
    """What every result file says of the scene: the scenario's name, the map, the start
    and goal (m), the planned length (m), the number of humans, the robot's speed limit
    (m/s), the contacts' active-speed threshold (m/s, :data:`ACTIVE_SPEED`), the warning
    time of the passive contacts (s, :data:`WARN_TIME`) and whether the humans yield to the
    robot (the variant) or ignore it (the paper)."""
    sc = setup.sc
    return {
        "scenario": sc.name,
        "map": sc.map.source,
        "start": tuple(float(v) for v in np.asarray(setup.x0)[:2]),
        "goal": tuple(setup.goal.tolist()),
        "planned_length_m": float(setup.path.length),
        "humans": setup.scene.walkers.size,
        "max_speed": float(sc.robot.max_speed),
        "active_speed": ACTIVE_SPEED,
        "warn_time": WARN_TIME,
        "humans_yield": bool(sc.humans.yield_to_robot),
    }


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneResult(Result):
    """A hospital result's scene, as :func:`header` says it: the scenario's name, the
    map, the `start` and `goal` (m), the planned length (m), the number of humans, the
    robot's speed limit `max_speed` (m/s), the `active_speed` threshold (m/s) that
    splits the human contacts into active and passive (:func:`human_contacts`), the
    `warn_time` (s) of :func:`foreseen` and `humans_yield` (the yielding-humans variant)."""

    scenario: str
    map: str
    start: tuple[float, float]
    goal: tuple[float, float]
    planned_length_m: float
    humans: int
    max_speed: float
    active_speed: float
    warn_time: float = WARN_TIME
    humans_yield: bool = False


@dataclasses.dataclass(frozen=True, kw_only=True)
class HospitalRun(SceneResult):
    """`fscbf hospital run`: the scene (:class:`SceneResult`), the humans' `seed` and
    desired speed `human_speed` (m/s), the step `dt` (s), `horizon` (s) and `steps`, the
    infeasible-step policy, and per filter
    its metrics (those of :func:`measure`, `end`, compile and wall times, wall time per
    simulated second, the FS settings, and the feasible volume over time:
    `volume_exact`, `volume_estimate`); the figures' paths."""

    JSON = "metrics.json"

    seed: int
    human_speed: float
    dt: float
    horizon: float
    steps: int
    on_infeasible: str
    controllers: dict[str, dict[str, Any]]
    figures: dict[str, str]

    def to_markdown(self) -> str:
        names = list(self.controllers)
        lines = [
            f"# Hospital run (fscbf): {self.map}, {self.humans} humans, seed {self.seed}",
            "",
            f"Humans at {self.human_speed:g} m/s, robot limit {self.max_speed:g} m/s; a human"
            f" contact is active when the robot approached faster than {self.active_speed:g}"
            " m/s at its first state, or its own last step closed the gap at that rate.",
            "",
            "| metric | " + " | ".join(CONTROLLERS[n].label for n in names) + " |",
            "|---|" + "---|" * len(names),
        ]
        for k, v in self.controllers[names[0]].items() if names else ():
            if isinstance(v, dict):
                continue
            cells = (self.controllers[n].get(k) for n in names)
            lines.append(f"| {k} | " + " | ".join(cell(c) for c in cells) + " |")
        return "\n".join(lines) + "\n"


def run(
    sc: HospitalScenario,
    out: str | os.PathLike,
    *,
    controllers: Sequence[str] = ("cbf-qp", "fs-cbf-qp"),
    seed: int = 0,
    animate: bool = True,
    progress: Callable[[str], None] | None = None,
) -> HospitalRun:
    """One scene of scenario `sc` (humans from `seed`) per filter; writes `hospital.png`
    (Fig. 2b-like), `volume.png`, `metrics.json` and (with `animate`)
    `hospital_<name>.gif` under `out`, all or none."""
    from .. import viz

    for name in controllers:
        controller_class(name)  # unknown names fail before any computing
    check_out(out)
    setup = build(sc, seed=seed)
    say = progress or (lambda s: None)
    say(f"planned {float(setup.path.length):.1f} m, horizon {setup.horizon:.1f} s")
    runs: dict[str, dict[str, Any]] = {}
    trajs: dict[str, Any] = {}
    touches: dict[str, Contacts] = {}
    for name in controllers:
        checkpoint(setup)  # a Ctrl-C under the CLI stops between rollouts
        ctrl = controller(setup, name)
        m = batch(setup, ctrl, record=True)
        t0 = time.perf_counter()
        compiled = eqx.filter_jit(_simulate).lower(m).compile()
        t1 = time.perf_counter()
        tr = compiled(m)
        jax.block_until_ready(tr.x)
        t2 = time.perf_counter()
        d = scalars(_measure(m, tr))
        touches[name] = jax.tree_util.tree_map(np.asarray, _contacts(m, tr))
        d["end"] = (
            "horizon"
            if int(tr.steps_run) == setup.steps
            else StepStatus(int(tr.status[tr.steps_run])).name
        )
        d["compile_s"] = t1 - t0
        d["wall_s"] = t2 - t1
        d["wall_s_per_sim_s"] = (t2 - t1) / (setup.steps * sc.dt)
        d.update(fs_settings(ctrl))
        trn = to_numpy(tr)
        k = setup.steps
        t = np.asarray(trn.t)[:k]
        d["volume_exact"] = _every(exact_areas(tr), t)
        if isinstance(ctrl, FSCBFQP):
            d["volume_estimate"] = _every(np.asarray(trn.fs.volume), t)
        runs[name] = d
        trajs[name] = trn
        say(
            f"{name}: reached_goal={d['reached_goal']} infeasible_steps={d['infeasible_steps']}"
            f" collisions humans/walls={d['collisions_humans']}/{d['collisions_walls']}"
            f" (humans active/passive {d['collisions_humans_active']}/"
            f"{d['collisions_humans_passive']})"
            f" ({d['wall_s_per_sim_s']:.3f} s wall per s simulated)"
        )
    planned = np.asarray(setup.path.points)
    snaps = {}
    for name, d in runs.items():  # fractions of the way to the goal
        end = setup.steps if d["time_to_goal"] is None else round(d["time_to_goal"] / sc.dt)
        snaps[name] = [min(setup.steps, round(f * end)) for f in sc.snapshot_times]
    names = {"map": "hospital.png", "volume": "volume.png"}
    if animate:
        names.update(animation_files("hospital", trajs))
    series = []
    for name, d in runs.items():
        v = d["volume_exact"]
        series.append((name, "exact", np.asarray(v["t"]), np.asarray(v["value"], dtype=float)))
        if "volume_estimate" in d:
            e = d["volume_estimate"]
            est = np.asarray(e["value"], dtype=float)
            series.append((name, f"{d['method']} estimate", np.asarray(e["t"]), est))
    result = HospitalRun(
        **header(setup),
        seed=setup.seed,
        human_speed=float(sc.humans.desired_speed),
        dt=sc.dt,
        horizon=setup.horizon,
        steps=setup.steps,
        on_infeasible=sc.on_infeasible,
        controllers=runs,
        figures={k: str(Path(out) / v) for k, v in names.items()},
    )

    def figures(stage: Path) -> None:
        viz.plot_hospital(
            str(stage / names["map"]),
            setup.map,
            planned,
            trajs,
            snaps,
            setup.goal,
            robot_radius=sc.robot.radius,
            contacts={n: c.kind for n, c in touches.items()},
        )
        failures = {
            n: float(d["first_infeasible_time"])
            for n, d in runs.items()
            if d.get("first_infeasible_time") is not None
            and math.isfinite(d["first_infeasible_time"])
        }
        draw_volumes(stage / names["volume"], series, sc.fs, trajs, failures)
        if animate:
            animate_each(stage, names, trajs, animation)

    def animation(path: str, name: str, tr: Trajectory) -> None:
        viz.animate_hospital(
            path, setup.map, planned, tr, setup.goal, title=CONTROLLERS[name].label,
            controller=name, robot_radius=sc.robot.radius, human_radius=sc.humans.radius,
            contacts=touches[name].kind,
        )  # fmt: skip

    result.write(out, figures)
    return result
