"""Paper case study 3 (section V-C, Fig. 2): a turtlebot-size robot crosses a hospital floor
on a global planner's route among walking humans, under the CBF-QP and the FS-CBF-QP.

The scene is data (`scenarios/hospital.toml`, a typed :class:`HospitalScenario`); this
module wires the library together:

- :func:`build` loads the floor (any map_server map, or the built-in floor plan), plans the
  route, draws the humans' routes (`seed`) and makes the robot, the barrier families and
  the :class:`Scene` (the humans walk, the range sensor re-casts the 12 rays, the route
  advances, humans within sensing range switch their rows on);
- :func:`measure` scores a trajectory by true geometry (robot disc vs occupied cells and
  human discs, not barrier values);
- :func:`run` drives one scene per controller and writes a Fig. 2b-like figure, the volume
  over time, animations and `metrics.json`; :func:`compare` runs both controllers over `R`
  seeds through :func:`fscbf.sim.sweep` and writes the metrics table as JSON and Markdown.

The barrier rows per step: 12 wall rows (`GroupCircle("hits", r + margin)`, rows without a
hit in range masked), one per human (`GroupCircle("humans", ...)`, masked beyond the
sensing range), two speed-limit rows (`StateBounds` on `v`), plus the input box: the
shapes never change, whatever the number of hits and humans in range.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .. import CBFQP, FSCBFQP, HOCBF, Box, Polytope, StepStatus, rollout, volume
from .._interrupt import checkpoint
from ..barriers import GroupCircle, StateBounds
from ..controllers import CONTROLLERS, AbstractFilter, controller_class
from ..dynamics import DynamicUnicycle
from ..humans import SocialForce
from ..navigation import (
    OccupancyMap,
    RangeSensor,
    Route,
    Walkers,
    clearance,
    floor_plan,
    load_map,
    plan,
    wall_field,
)
from ..navigation import Path as PlannedPath
from ..nominal import WaypointFollower
from ..scene import Env, Group
from ..sim import Applied, ParameterTable, SweepResult, Trajectory, check_backend, sweep
from ._filters import make_filter
from ._results import check_out, result_set, write_text
from ._scenario import HospitalScenario

__all__ = ["Scene", "Setup", "build", "compare", "controller", "measure", "run", "simulate"]

#: true-geometry clearances are exact up to this distance (m) and capped there
CLEARANCE_CAP = 1.0
HUMANS, HITS = "humans", "hits"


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


def load_floor(sc: HospitalScenario, map_path: str | os.PathLike | None = None) -> OccupancyMap:
    """The scenario's floor: `map_path` (else `sc.map.path`) with the scenario's threshold
    overrides, or the built-in floor plan when both are empty."""
    path = sc.map.path if map_path is None else os.fspath(map_path)
    if not path:
        return floor_plan()
    return load_map(path, occupied_thresh=sc.map.occupied_thresh, free_thresh=sc.map.free_thresh)


def _check_count(humans: Any) -> int:
    if not (isinstance(humans, int) and not isinstance(humans, bool) and humans >= 1):
        raise ValueError(f"`humans` must be an int >= 1; got {humans!r}.")
    return humans


def _check_seed(seed: Any) -> int:
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"`seed` must be an int >= 0; got {seed!r}.")
    return seed


def _point(name: str, v: Any) -> np.ndarray:
    p = np.asarray(v, dtype=float)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"`{name}` must be two finite coordinates (m); got {v!r}.")
    return p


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
    sc: HospitalScenario, grid: OccupancyMap, n: int, seed: int, start: np.ndarray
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
    )


def build(
    sc: HospitalScenario | None = None,
    *,
    map_path: str | os.PathLike | None = None,
    grid: OccupancyMap | None = None,
    start: Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
    humans: int | None = None,
    seed: int = 0,
    horizon: float | None = None,
    route: PlannedPath | None = None,
) -> Setup:
    """The scene of scenario `sc` (default the built-in one) on its floor (or `map_path`,
    or an already loaded `grid`), from `start` to `goal` (m; default the scenario's), with
    `humans` walkers (default the scenario's count) drawn from `seed`. The robot starts at
    rest facing its first waypoint beyond `nominal.reach`. `horizon` (s) defaults to the
    scenario's, else `time_factor` times the planned length over the speed limit. A
    planned `route` from the same start and goal may be passed to skip planning.

    Raises :class:`fscbf.navigation.PlanningError` naming the start or goal when it is
    off the map, in an obstacle, in unknown space or unreachable."""
    sc = HospitalScenario.load() if sc is None else sc
    seed = _check_seed(seed)
    n = _check_count(sc.humans.count if humans is None else humans)
    start_p = _point("start", sc.map.start if start is None else start)
    goal_p = _point("goal", sc.map.goal if goal is None else goal)
    if horizon is not None and not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"`horizon` must be a positive number of seconds; got {horizon!r}.")
    grid = load_floor(sc, map_path) if grid is None else grid
    path = _route(sc, grid, start_p, goal_p) if route is None else route
    r = sc.robot
    dyn = DynamicUnicycle(input_set=Box(jnp.asarray(r.input_lo), jnp.asarray(r.input_hi)))
    wps = np.asarray(path.waypoints)
    ahead = np.linalg.norm(wps - start_p, axis=1) >= sc.nominal.reach
    aim = wps[np.argmax(ahead)] if ahead.any() else goal_p
    heading = math.atan2(aim[1] - start_p[1], aim[0] - start_p[0]) if ahead.any() else 0.0
    x0 = jnp.asarray([start_p[0], start_p[1], heading, 0.0], dtype=float)
    walkers, env = _walkers(sc, grid, n, seed, start_p)
    sensor = RangeSensor.on(
        grid, dyn, num_rays=sc.walls.num_rays, max_range=sc.walls.max_range, group=HITS
    )
    scene = Scene(dyn, walkers, sensor, Route(wps, sc.nominal.reach), sc.humans.sensing_range)
    env = scene.observe(env, x0)
    h = sc.humans
    cbfs = (
        HOCBF(GroupCircle(HITS, r.radius + sc.walls.margin), sc.walls.alphas),
        HOCBF(GroupCircle(HUMANS, r.radius + h.radius + h.margin), h.alphas),
        HOCBF(StateBounds(3, -r.max_speed, r.max_speed), (r.speed_alpha,)),
    )
    g = sc.nominal
    nominal = WaypointFollower(g.k_omega, g.k_x, g.k_v, r.max_speed, group=scene.route.group)
    if horizon is None:
        horizon = sc.horizon or sc.time_factor * float(path.length) / r.max_speed
    steps = max(1, math.ceil(horizon / sc.dt - 1e-9))
    return Setup(sc, grid, path, dyn, cbfs, scene, env, x0, nominal, goal_p, horizon, steps, seed)


def controller(
    setup: Setup, name: str, *, method: str | None = None, alpha_v: float | None = None
) -> CBFQP | FSCBFQP:
    """The filter registered as `name` over the scene; the FS-CBF-QP with the scenario's
    `[fs]` settings (`method`, `alpha_v` override them) and the humans' motion as its
    `env_rate`."""
    return make_filter(
        name,
        setup.sc.fs,
        setup.dynamics,
        setup.cbfs,
        env_rate=setup.scene.rate,
        method=method,
        alpha_v=alpha_v,
        compute_radius=False,
    )


class _Batch(eqx.Module):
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


def _batch(setup: Setup, ctrl: AbstractFilter, record: bool) -> _Batch:
    sc = setup.sc
    return _Batch(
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


def _simulate(m: _Batch) -> Trajectory:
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


def simulate(setup: Setup, ctrl: AbstractFilter) -> Trajectory:
    """One recorded rollout of the scene (polytopes and scene at every step)."""
    return eqx.filter_jit(_simulate)(_batch(setup, ctrl, record=True))


def _events(hit: Array) -> Array:
    """Number of entries into contact along axis 0 (`hit: (T+1, ...)` bool)."""
    starts = jnp.concatenate([hit[:1], hit[1:] & ~hit[:-1]], axis=0)
    return jnp.sum(starts)


def measure(m: _Batch, tr: Trajectory) -> dict[str, Array]:
    """True-geometry metrics of one run, counted up to the state that reaches the goal
    (within `goal_tolerance`), else over the whole run:

    - `reached_goal` (bool), `time_to_goal` (s; NaN if not reached), `path_length` (m),
      `final_distance_to_goal` (m);
    - `infeasible_steps` (steps whose filter did not solve), `first_infeasible_time` (s;
      NaN if none), `fallback_steps` (steps that applied the policy's command);
    - `collisions_walls`, `collisions_humans`: entries of the robot disc into an occupied
      cell's square, or into a human's disc (robot radius + human radius), each counted
      once per contact; `collision_steps_walls`, `collision_steps_humans`: states in contact;
    - `min_wall_clearance` (m, robot edge to the nearest occupied cell, exact up to
      `CLEARANCE_CAP` - radius and capped there; negative in contact),
      `min_human_gap` (m, disc to disc);
    - `min_volume`: the smallest FS volume estimate over the steps (NaN for the CBF-QP).
    """
    p = tr.x[:, :2]
    steps = tr.status.shape[0]
    dgoal = jnp.sqrt(jnp.sum((p - m.goal[None]) ** 2, axis=-1))
    at_goal = dgoal <= m.goal_tolerance
    reached = jnp.any(at_goal)
    k_goal = jnp.where(reached, jnp.argmax(at_goal), steps)
    upto = jnp.arange(steps + 1) <= k_goal
    counted = jnp.arange(steps) < k_goal
    clear = clearance(m.occupied, m.resolution, m.origin, p, max_distance=CLEARANCE_CAP)
    wall_hit = (clear < m.robot_radius) & upto
    hp = tr.env[HUMANS].positions
    gap = jnp.sqrt(jnp.sum((p[:, None, :] - hp) ** 2, axis=-1)) - (m.robot_radius + m.human_radius)
    human_hit = (gap < 0) & upto[:, None]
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
        "collision_steps_walls": jnp.sum(wall_hit),
        "collision_steps_humans": jnp.sum(jnp.any(human_hit, axis=1)),
        "min_wall_clearance": jnp.min(jnp.where(upto, clear, jnp.inf)) - m.robot_radius,
        "min_human_gap": jnp.min(jnp.where(upto[:, None], gap, jnp.inf)),
        "min_volume": jnp.where(jnp.isfinite(min_vol), min_vol, nan),
    }


_measure = eqx.filter_jit(measure)


def _scalars(d: dict[str, Any]) -> dict[str, Any]:
    """JSON-ready metrics: bools, ints, floats (NaN as None)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        a = np.asarray(v)
        if a.dtype == bool:
            out[k] = bool(a)
        elif np.issubdtype(a.dtype, np.integer):
            out[k] = int(a)
        else:
            f = float(a)
            out[k] = None if math.isnan(f) else f
    return out


@jax.jit
@jax.vmap
def _areas(A: Array, b: Array, mask: Array) -> Array:
    return volume(Polytope(A, b, mask), "exact")


def _np(tree: Any) -> Any:
    return jax.tree_util.tree_map(np.asarray, tree)


def _every(values: np.ndarray, t: np.ndarray, n: int = 400) -> dict[str, list]:
    """A series thinned to at most `n` points, JSON-ready (NaN as None)."""
    k = max(1, math.ceil(len(t) / n))
    return {
        "t": [round(float(v), 6) for v in t[::k]],
        "value": [None if not np.isfinite(v) else float(v) for v in values[::k]],
    }


def _header(setup: Setup, map_path: str | os.PathLike | None) -> dict[str, Any]:
    """What every result file says of the scene."""
    sc = setup.sc
    return {
        "scenario": sc.name,
        "map": os.fspath(map_path) if map_path else (sc.map.path or "built-in floor plan"),
        "start": [float(v) for v in np.asarray(setup.x0)[:2]],
        "goal": setup.goal.tolist(),
        "planned_length_m": float(setup.path.length),
        "humans": setup.scene.walkers.size,
    }


def _setup_for(
    scenario: str | os.PathLike | None,
    map_path: str | os.PathLike | None,
    start: Sequence[float] | None,
    goal: Sequence[float] | None,
    humans: int | None,
    seed: int,
    dt: float | None,
    horizon: float | None,
) -> Setup:
    sc = HospitalScenario.load(scenario)
    if dt is not None:
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"`dt` must be a positive time step (s); got {dt!r}.")
        sc = dataclasses.replace(sc, dt=float(dt))
    return build(
        sc, map_path=map_path, start=start, goal=goal, humans=humans, seed=seed, horizon=horizon
    )


def run(
    out: str | os.PathLike,
    *,
    controllers: Sequence[str] = ("cbf-qp", "fs-cbf-qp"),
    map_path: str | os.PathLike | None = None,
    start: Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
    humans: int | None = None,
    seed: int = 0,
    method: str | None = None,
    dt: float | None = None,
    horizon: float | None = None,
    animate: bool = True,
    scenario: str | os.PathLike | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """One scene (humans from `seed`) per controller; writes `hospital.png` (Fig. 2b-like),
    `volume.png`, `metrics.json` and (with `animate`) `hospital_<name>.gif` under `out`,
    all or none. Returns the content of `metrics.json`: per controller the metrics of
    :func:`measure`, the wall time per simulated second (compilation excluded) and the
    feasible volume over time (exact area, and the FS estimate)."""
    from .. import viz

    for name in controllers:
        controller_class(name)  # unknown names fail before any computing
    if method is not None:
        # an unknown estimator fails here, before planning
        from ..geometry import estimator

        estimator(method)
    check_out(out)
    setup = _setup_for(scenario, map_path, start, goal, humans, seed, dt, horizon)
    sc = setup.sc
    say = progress or (lambda s: None)
    say(f"planned {float(setup.path.length):.1f} m, horizon {setup.horizon:.1f} s")
    res: dict[str, Any] = {
        **_header(setup, map_path),
        "seed": setup.seed,
        "dt": sc.dt,
        "horizon": setup.horizon,
        "steps": setup.steps,
        "on_infeasible": sc.on_infeasible,
        "controllers": {},
    }
    trajs: dict[str, Any] = {}
    for name in controllers:
        checkpoint(setup)  # a Ctrl-C under the CLI stops between rollouts
        ctrl = controller(setup, name, method=method)
        m = _batch(setup, ctrl, record=True)
        t0 = time.perf_counter()
        compiled = eqx.filter_jit(_simulate).lower(m).compile()
        t1 = time.perf_counter()
        tr = compiled(m)
        jax.block_until_ready(tr.x)
        t2 = time.perf_counter()
        d = _scalars(_measure(m, tr))
        d["end"] = (
            "horizon"
            if int(tr.steps_run) == setup.steps
            else StepStatus(int(tr.status[tr.steps_run])).name
        )
        d["compile_s"] = t1 - t0
        d["wall_s"] = t2 - t1
        d["wall_s_per_sim_s"] = (t2 - t1) / (setup.steps * sc.dt)
        if isinstance(ctrl, FSCBFQP):
            d.update(method=ctrl.method, alpha_v=float(ctrl.alpha_v))
        trn = _np(tr)
        k = setup.steps
        t = np.asarray(trn.t)[:k]
        d["volume_exact"] = _every(np.asarray(_areas(tr.A, tr.b, tr.mask)), t)
        if isinstance(ctrl, FSCBFQP):
            d["volume_estimate"] = _every(np.asarray(trn.fs.volume), t)
        res["controllers"][name] = d
        trajs[name] = trn
        say(
            f"{name}: reached_goal={d['reached_goal']} infeasible_steps={d['infeasible_steps']}"
            f" collisions humans/walls={d['collisions_humans']}/{d['collisions_walls']}"
            f" ({d['wall_s_per_sim_s']:.3f} s wall per s simulated)"
        )
    planned = np.asarray(setup.path.points)
    snaps = {}
    for name, d in res["controllers"].items():  # fractions of the way to the goal
        end = setup.steps if d["time_to_goal"] is None else round(d["time_to_goal"] / sc.dt)
        snaps[name] = [min(setup.steps, round(f * end)) for f in sc.snapshot_times]
    names = {"map": "hospital.png", "volume": "volume.png"}
    if animate:
        names.update({f"animation {n}": f"hospital_{n}.gif" for n in trajs})
    series = []
    for name, d in res["controllers"].items():
        v = d["volume_exact"]
        series.append((name, "exact", np.asarray(v["t"]), np.asarray(v["value"], dtype=float)))
        if "volume_estimate" in d:
            e = d["volume_estimate"]
            est = np.asarray(e["value"], dtype=float)
            series.append((name, f"{d['method']} estimate", np.asarray(e["t"]), est))
    with result_set(out) as stage:
        viz.plot_hospital(
            str(stage / names["map"]),
            setup.map,
            planned,
            trajs,
            snaps,
            setup.goal,
            robot_radius=sc.robot.radius,
        )
        failures = {
            n: float(d["first_infeasible_time"])
            for n, d in res["controllers"].items()
            if d.get("first_infeasible_time") is not None
            and math.isfinite(d["first_infeasible_time"])
        }
        epsilon = float(sc.fs.epsilon) if "fs-cbf-qp" in trajs else None
        viz.plot_volume_series(
            str(stage / names["volume"]), series, epsilon=epsilon, failures=failures
        )
        if animate:
            for name, tr in trajs.items():
                checkpoint()
                viz.animate_hospital(
                    str(stage / names[f"animation {name}"]),
                    setup.map,
                    planned,
                    tr,
                    setup.goal,
                    title=CONTROLLERS[name].label,
                    controller=name,
                    robot_radius=sc.robot.radius,
                    human_radius=sc.humans.radius,
                )
        res["figures"] = {k: str(Path(out) / v) for k, v in names.items()}
        write_text(stage / "metrics.json", json.dumps(res, indent=2))
    return res


# ---------------------------------------------------------------- comparison over seeds


def _one_run(m: _Batch, p: dict[str, Array]) -> Trajectory:
    """The run `p["run"]`: its humans' routes and initial scene out of the stacked ones."""
    i = p["run"].astype(jnp.int32)
    walkers = jax.tree_util.tree_map(lambda a: a[i], m.scene.walkers)
    env = jax.tree_util.tree_map(lambda a: a[i], m.env)
    m = eqx.tree_at(lambda b: (b.scene.walkers, b.env), m, (walkers, env))
    if isinstance(m.ctrl, FSCBFQP):  # the FS row's scene rate: this run's humans
        m = eqx.tree_at(lambda b: b.ctrl.env_rate, m, m.scene.rate)
    return _simulate(m)


def _stack_scenes(setups: Sequence[Setup]) -> tuple[Walkers, Env]:
    """The humans of several seeds as one Walkers with a leading run axis (routes padded
    to one length with their last waypoints), and their initial scenes stacked."""
    big_l = max(s.scene.walkers.routes.shape[1] for s in setups)
    ws = []
    for s in setups:
        w = s.scene.walkers
        routes = np.asarray(w.routes)
        routes = np.concatenate([routes, np.repeat(routes[:, -1:], big_l - routes.shape[1], 1)], 1)
        # every field but the seed (static, and different per run: it would split the tree)
        ws.append(
            Walkers(
                w.walls,
                routes,
                w.lengths,
                desired_speed=w.desired_speed,
                model=w.model,
                reach=w.reach,
                group=w.group,
                loop=w.loop,
            )
        )
    stack = lambda *a: jnp.stack([jnp.asarray(v) for v in a])  # noqa: E731
    return jax.tree_util.tree_map(stack, *ws), jax.tree_util.tree_map(
        stack, *[s.env for s in setups]
    )


#: the metrics of the comparison table, in row order, with how each is summarised
_COMPARE_ROWS = (
    ("reached_goal", "count"),
    ("time_to_goal", "mean"),
    ("path_length", "mean"),
    ("infeasible_steps", "mean"),
    ("runs_with_infeasible", "count"),
    ("first_infeasible_time", "mean"),
    ("collisions_humans", "mean"),
    ("runs_with_human_collision", "count"),
    ("collisions_walls", "mean"),
    ("runs_with_wall_collision", "count"),
    ("min_human_gap", "mean"),
    ("min_wall_clearance", "mean"),
    ("min_volume", "mean"),
)


def _summarise(r: SweepResult) -> dict[str, Any]:
    """The compare table over the runs with a result (not those of a failed batch)."""
    mets = {k: np.asarray(v)[~r.failed] for k, v in r.metrics.items()}
    mets["runs_with_infeasible"] = mets["infeasible_steps"] > 0
    mets["runs_with_human_collision"] = mets["collisions_humans"] > 0
    mets["runs_with_wall_collision"] = mets["collisions_walls"] > 0
    out: dict[str, Any] = {}
    for name, how in _COMPARE_ROWS:
        v = mets[name]
        if how == "count":
            out[name] = {"count": int(np.sum(v)), "n": len(v)}
            continue
        f = v.astype(float)
        ok = f[np.isfinite(f)]
        out[name] = {
            "mean": float(np.mean(ok)) if len(ok) else None,
            "std": float(np.std(ok, ddof=1)) if len(ok) > 1 else None,
            "min": float(np.min(ok)) if len(ok) else None,
            "max": float(np.max(ok)) if len(ok) else None,
            "n": len(ok),
        }
    return out


def _fmt(cell: dict[str, Any]) -> str:
    if "count" in cell:
        return f"{cell['count']} / {cell['n']}"
    if cell["mean"] is None:
        return "-"
    std = f" ± {cell['std']:.3g}" if cell["std"] is not None else ""
    part = f" (n = {cell['n']})" if cell["n"] != cell.get("runs", cell["n"]) else ""
    return f"{cell['mean']:.3g}{std} [{cell['min']:.3g}, {cell['max']:.3g}]{part}"


def _compare_markdown(res: dict[str, Any]) -> str:
    names = list(res["controllers"])
    lines = [
        f"# Hospital comparison (fscbf): {res['runs']} runs, seeds {res['seeds'][0]}.."
        f"{res['seeds'][-1]}, {res['humans']} humans, dt = {res['dt']} s, horizon "
        f"{res['horizon']:.1f} s, policy `{res['on_infeasible']}`",
        "",
        f"Map: {res['map']}; start {res['start']}, goal {res['goal']} "
        f"(planned {res['planned_length_m']:.1f} m).",
        "Counts are runs out of all; other cells: mean ± std [min, max] over the runs where the "
        "metric is defined (n given when fewer).",
        "",
        "| metric | " + " | ".join(CONTROLLERS[n].label for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for metric, _ in _COMPARE_ROWS:
        cells = []
        for n in names:
            c = dict(res["controllers"][n]["table"][metric], runs=res["runs"])
            cells.append(_fmt(c))
        lines.append(f"| {metric} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Wall time (batched runs, compilation included): "
        + ", ".join(
            f"{CONTROLLERS[n].label} {res['controllers'][n]['wall_s']:.1f} s "
            f"({res['controllers'][n]['wall_s_per_sim_s']:.4f} s per simulated s per run)"
            for n in names
        )
        + ".",
    ]
    return "\n".join(lines) + "\n"


def compare(
    out: str | os.PathLike,
    *,
    runs: int = 20,
    seed: int = 0,
    controllers: Sequence[str] = ("cbf-qp", "fs-cbf-qp"),
    map_path: str | os.PathLike | None = None,
    start: Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
    humans: int | None = None,
    method: str | None = None,
    dt: float | None = None,
    horizon: float | None = None,
    chunk: int = 4,
    scenario: str | os.PathLike | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Both controllers over `runs` scenes (the humans of seeds `seed .. seed + runs - 1`),
    each controller one :func:`fscbf.sim.sweep` (chunks of `chunk` runs, on `backend`:
    `"local"` or `"ray"` at `address`); writes `compare.json` (per-run metrics and the
    table) and `compare.md` under `out`, all or none. Finished chunks are kept in
    `out/.chunks/<controller>/` until the files are written; `resume=True` runs only
    the chunks missing there (see :func:`fscbf.sim.sweep`). Runs of a batch that failed
    twice read `{"seed": s, "failed": true}` and stay out of the table."""
    if not (isinstance(runs, int) and not isinstance(runs, bool) and runs >= 1):
        raise ValueError(f"`runs` must be an int >= 1; got {runs!r}.")
    _check_seed(seed)
    check_backend(backend, address)
    for name in controllers:
        controller_class(name)
    if method is not None:
        from ..geometry import estimator

        estimator(method)
    say = progress or (lambda s, i, n: None)
    check_out(out)
    first = _setup_for(scenario, map_path, start, goal, humans, seed, dt, horizon)
    setups = [first]
    for s in range(seed + 1, seed + runs):
        checkpoint(setups[-1])  # a Ctrl-C under the CLI stops between scenes
        setups.append(
            build(
                first.sc,
                grid=first.map,
                start=np.asarray(first.x0)[:2],
                goal=first.goal,
                humans=humans,
                seed=s,
                horizon=first.horizon,
                route=first.path,
            )
        )
        say("humans", len(setups), runs)
    walkers, env = _stack_scenes(setups)
    sc = first.sc
    table = ParameterTable.grid(run=np.arange(runs))
    res: dict[str, Any] = {
        **_header(first, map_path),
        "runs": runs,
        "seeds": list(range(seed, seed + runs)),
        "dt": sc.dt,
        "horizon": first.horizon,
        "on_infeasible": sc.on_infeasible,
        "controllers": {},
    }
    chunks = Path(out) / ".chunks"
    for name in controllers:
        ctrl = controller(first, name, method=method)
        m = _batch(first, ctrl, record=False)
        m = eqx.tree_at(lambda b: (b.scene.walkers, b.env), m, (walkers, env))
        r = sweep(
            _one_run,
            m,
            table,
            horizon=first.horizon,
            measure=measure,
            chunk=min(chunk, runs),
            progress=lambda i, n, name=name: say(name, i, n),
            backend=backend,
            address=address,
            checkpoint_dir=chunks / name,
            resume=resume,
        )
        per_run = [
            {"seed": s, "failed": True}
            if r.failed[i]
            else {"seed": s, **_scalars({k: v[i] for k, v in r.metrics.items() if k != "min_h"})}
            for i, s in enumerate(res["seeds"])
        ]
        entry: dict[str, Any] = {
            "table": _summarise(r),
            "runs": per_run,
            "wall_s": r.wall_s,
            "wall_s_per_sim_s": r.wall_s / (runs * first.steps * sc.dt),
        }
        if isinstance(ctrl, FSCBFQP):
            entry.update(method=ctrl.method, alpha_v=float(ctrl.alpha_v))
        res["controllers"][name] = entry
    with result_set(out) as stage:
        write_text(stage / "compare.json", json.dumps(res, indent=2))
        write_text(stage / "compare.md", _compare_markdown(res))
    shutil.rmtree(chunks, ignore_errors=True)  # the result set is whole: no more resuming
    return res
