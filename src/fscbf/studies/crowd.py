"""Paper case study 2 (section V-B, Fig. 5): a dynamic unicycle among prohibited zones and
social-force humans, under the CBF-QP and the FS-CBF-QP.

The scene is data (`scenarios/crowd.toml`, read as a typed :class:`CrowdScenario`); this
module wires the library together as a :class:`~fscbf.studies.Study`: :func:`build` makes
the robot, barrier families, crowd and nominal controller, :func:`controller` a filter
over them, :func:`batch` and :func:`one_run` one rollout (a sweep row's start and gains),
:func:`measure` its safety by true geometry. :func:`run` is one scene with figures and
animations (:class:`CrowdRun`), :func:`kv_sweep` the k_v comparison of Fig. 5 a-b
(:class:`KvSweep`); Table 1 and its ablation are :mod:`fscbf.studies.table1`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import FSCBFQP, HOCBF, Box, StepStatus, rollout
from .._interrupt import checkpoint
from ..barriers import Circle, GroupCircle
from ..controllers import CONTROLLERS, PAPER_FILTERS, AbstractFilter, controller_class
from ..dynamics import DynamicUnicycle
from ..humans import Crowd, SocialForce
from ..mpc import AbstractMPC
from ..nominal import UnicycleToGoal
from ..scene import Env
from ..sim import ParameterTable, Trajectory, sweep
from ._filters import make_filter
from ._prototype import RowChoices, humans_first_scene, prototype_cbfs
from ._results import check_out
from ._scenario import CrowdScenario, Table1Scene
from ._study import (
    Result,
    animate_each,
    animation_files,
    cell,
    draw_volumes,
    exact_areas,
    fs_settings,
    json_value,
    optional,
    to_numpy,
)

__all__ = [
    "GOAL_TOLERANCE",
    "SAFETY",
    "Batch",
    "ControllerRun",
    "CrowdRun",
    "KvSweep",
    "KvSweepRun",
    "Setup",
    "batch",
    "build",
    "controller",
    "distances",
    "kv_sweep",
    "measure",
    "one_run",
    "run",
    "simulate",
    "table1_draws",
]


class Setup(NamedTuple):
    """The library objects of a crowd scenario."""

    dynamics: DynamicUnicycle
    cbfs: tuple[HOCBF, ...]
    crowd: Crowd
    env: Env
    x0: jax.Array
    nominal: UnicycleToGoal
    sc: CrowdScenario


def build(sc: CrowdScenario | None = None) -> Setup:
    """Robot, HOCBF families (the zones, then the humans of the scene's group `"humans"`),
    crowd, initial scene and nominal controller of scenario `sc` (default the built-in
    one). The social force steps by the scenario's `step_width`, or by its `dt` where the
    scenario leaves it out (as the authors' prototype does)."""
    sc = CrowdScenario.load() if sc is None else sc
    force = sc.social_force.model_kwargs(sc.dt)
    dyn = DynamicUnicycle(input_set=Box(jnp.asarray(sc.input_lo), jnp.asarray(sc.input_hi)))
    cbfs = (
        HOCBF(Circle(jnp.asarray(sc.obstacles.centers), sc.obstacles.safe_distance), sc.alphas),
        HOCBF(GroupCircle("humans", sc.humans.safe_distance), sc.alphas),
    )
    goal = jnp.asarray(sc.goal, dtype=float)
    crowd = Crowd(
        jnp.asarray(sc.humans.goals),
        dyn,
        goal,
        desired_speed=sc.humans.desired_speed,
        model=SocialForce(**force),
    )
    env = crowd.initial_env(jnp.asarray(sc.humans.start), speed=sc.humans.initial_speed)
    n = sc.nominal
    nominal = UnicycleToGoal(
        goal, n.k_omega, n.k_x, n.k_v, min_distance=n.min_distance, taper=n.taper
    )
    return Setup(dyn, cbfs, crowd, env, jnp.asarray(sc.start, dtype=float), nominal, sc)


def controller(
    setup: Setup,
    name: str,
    *,
    alpha_v: float | None = None,
    method: str | None = None,
    compute_radius: bool = True,
    rows: str = "exact",
    warm_start: bool = True,
) -> AbstractFilter:
    """The filter registered as `name` (`"cbf-qp"`, `"fs-cbf-qp"`, `"cbf-mpc"`,
    `"fs-cbf-mpc"`) over the scene; the FS filters with the scenario's `[fs]` settings
    (`alpha_v`, `method` override them), the MPC filters with its `[mpc]` settings, the
    crowd's social-force step as their prediction and the nominal controller as their
    knots' reference.
    `alpha_v` is stored as an array so that one compiled rollout serves every value.
    `rows`: `"exact"` (the library's rows), or the authors' prototype's approximations
    (`"prototype"`, a switch's name, `"prototype-<switch>"`; see
    :class:`~fscbf.studies.RowChoices`): reproduces the prototype; not safe.
    `warm_start`: as for the filters (`False`: the cold pipeline, the baseline)."""
    return make_filter(
        name,
        setup.sc.fs,
        setup.dynamics,
        prototype_cbfs(setup.cbfs, RowChoices.named(rows)),
        env_rate=setup.crowd.rate,
        method=method,
        alpha_v=alpha_v,
        compute_radius=compute_radius,
        warm_start=warm_start,
        mpc=setup.sc.mpc,
        env_step=setup.crowd.step,
        nominal=setup.nominal,
    )


def _with_nominal(ctrl: AbstractFilter, nominal: UnicycleToGoal) -> AbstractFilter:
    """`ctrl` whose knots' references (an MPC filter's `nominal`) follow `nominal`, the
    run's own gains; any other filter unchanged."""
    if isinstance(ctrl, AbstractMPC) and ctrl.nominal is not None:
        return eqx.tree_at(lambda c: c.nominal, ctrl, nominal)
    return ctrl


def steps(sc: CrowdScenario) -> int:
    """Steps of `sc.dt` that cover the horizon (the run time is then clipped to it)."""
    return max(1, math.ceil(sc.horizon / sc.dt - 1e-9))


class Batch(eqx.Module):
    """What a sweep row runs: one filter over the scene (a pytree, so one compilation
    serves every filter of the same structure, e.g. every `alpha_V`)."""

    ctrl: AbstractFilter
    x0: jax.Array
    nominal: UnicycleToGoal
    crowd: Crowd
    env: Env
    dt: jax.Array
    steps: int = eqx.field(static=True)
    zones: jax.Array | None = None  # (Z, 2) prohibited zones' centres, for `measure`
    zone_radius: float = eqx.field(static=True, default=0.5)
    human_radius: float = eqx.field(static=True, default=0.5)
    humans_first: bool = eqx.field(static=True, default=False)  # the prototype's loop


def batch(setup: Setup, ctrl: AbstractFilter, rows: str = "exact") -> Batch:
    """The pytree :func:`one_run` and :func:`measure` take: filter `ctrl` (built with the
    same `rows`) over the scene, at the scenario's `dt`."""
    sc = setup.sc
    return Batch(
        ctrl,
        setup.x0,
        setup.nominal,
        setup.crowd,
        setup.env,
        jnp.asarray(sc.dt, dtype=float),
        steps(sc),
        jnp.asarray(sc.obstacles.centers, dtype=float),
        sc.obstacles.safe_distance,
        sc.humans.safe_distance,
        RowChoices.named(rows).humans_first,
    )


def simulate(
    setup: Setup,
    ctrl: AbstractFilter,
    *,
    x0: Any = None,
    k_x: float | None = None,
    k_v: float | None = None,
    record: bool = True,
    rows: str = "exact",
) -> Trajectory:
    """One rollout of the scene (optionally another start and gains), recording the
    polytopes and the scene when `record`; `rows` as for :func:`controller` (its
    `humans_first` switch changes the loop; the filter must be built with the same
    `rows`)."""
    nominal = setup.nominal
    if k_x is not None:
        nominal = eqx.tree_at(lambda n: n.k_x, nominal, jnp.asarray(k_x, dtype=float))
    if k_v is not None:
        nominal = eqx.tree_at(lambda n: n.k_v, nominal, jnp.asarray(k_v, dtype=float))
    x0 = setup.x0 if x0 is None else jnp.asarray(x0, dtype=float)
    m = batch(setup, ctrl, rows)
    env0, env_step = _scene_loop(m, x0, m.humans_first)
    return rollout(
        _with_nominal(ctrl, nominal),
        nominal,
        x0,
        dt=m.dt,
        steps=m.steps,
        env=env0,
        env_step=env_step,
        record_polytope=record,
        record_env=record,
    )


class _HumansFirst(eqx.Module):
    """The prototype's loop as a scene step: the scene the filter sees at step `k` holds
    the humans already stepped to `k + 1` (labelled with time `t_k`), so the next one steps
    them again with the robot where it arrives."""

    crowd: Crowd
    dynamics: DynamicUnicycle

    def __call__(self, t: jax.Array, env: Env, x: jax.Array, u: jax.Array, dt: jax.Array) -> Env:
        x_next = x + dt * self.dynamics(x, u)
        return self.crowd.step(t + dt, env.replace(time=t + dt), x_next, u, dt).replace(time=t + dt)

    def first(self, env: Env, x: jax.Array, dt: jax.Array) -> Env:
        """The scene of step 0: the humans stepped once with the robot at `x`."""
        u0 = jnp.zeros(self.dynamics.m, x.dtype)
        return humans_first_scene(env, self.crowd.step(env.time, env, x, u0, dt))


def _scene_loop(m: Any, x0: jax.Array, humans_first: bool) -> tuple[Env, Any]:
    """`(env_0, env_step)` of a rollout: the crowd's own step, or the prototype's loop."""
    if not humans_first:
        return m.env, m.crowd.step
    loop = _HumansFirst(m.crowd, m.ctrl.dynamics)
    return loop.first(m.env, x0, m.dt), loop


#: (m) the goal counts as reached this close (the time to goal)
GOAL_TOLERANCE = 0.3

#: the per-run safety metrics of :func:`measure`, in `samples.csv` order
SAFETY = (
    "min_distance_humans",
    "min_distance_zones",
    "intrusion",
    "intrusion_time",
)


def distances(m: Batch, tr: Trajectory) -> tuple[jax.Array, jax.Array]:
    """`(d_h: (T+1, K), d_z: (T+1, Z))`: the distances (m) from the robot at every state of
    a recorded rollout (`record_env`) to each human, where it was at that state, and to
    each zone's centre."""
    p = tr.x[:, :2]  # (T + 1, 2): every state, with the humans of that instant
    humans = tr.env["humans"].positions  # (T + 1, K, 2)
    if m.humans_first:  # the recorded scene is one step ahead of the robot
        humans = jnp.concatenate([m.env["humans"].positions[None], humans[:-1]])
    d_h = jnp.sqrt(jnp.sum((p[:, None, :] - humans) ** 2, axis=-1))
    d_z = jnp.sqrt(jnp.sum((p[:, None, :] - m.zones[None]) ** 2, axis=-1))
    return d_h, d_z


def measure(m: Batch, tr: Trajectory) -> dict[str, jax.Array]:
    """Safety by true geometry along a recorded rollout (`record_env`), over the states it
    reached (`x_0 .. x_k`, `k = steps_run`, each with the humans where they were then):

    - `min_distance_humans`, `min_distance_zones`: the smallest distance (m) from the
      robot's position to a human's or a zone's centre;
    - `intrusion`: 1.0 if the robot entered a safe disc (closer than the human's or the
      zone's `safe_distance`), else 0.0; `intrusion_time` the first such time (s), NaN if
      none.
    - `relaxation`: an MPC filter's largest knot relaxation over those steps
      (:attr:`fscbf.MPCInfo.relaxation`; NaN for the QP filters), `relaxed_steps` how many
      of them had one (> 1e-9; the first step's cold plan often does).

    The barrier rows never enter: this is the geometry the rows are meant to protect."""
    p = tr.x[:, :2]
    reached = jnp.arange(p.shape[0]) <= tr.steps_run
    d_h, d_z = distances(m, tr)
    inside = (jnp.min(d_h, axis=1) < m.human_radius) | (jnp.min(d_z, axis=1) < m.zone_radius)
    inside = inside & reached
    first = jnp.argmax(inside)
    relax = jnp.where(jnp.arange(tr.status.shape[-1]) < tr.steps_run, tr.mpc.relaxation, jnp.nan)
    return {
        "min_distance_humans": jnp.min(jnp.where(reached[:, None], d_h, jnp.inf)),
        "min_distance_zones": jnp.min(jnp.where(reached[:, None], d_z, jnp.inf)),
        "intrusion": jnp.any(inside).astype(p.dtype),
        "intrusion_time": jnp.where(jnp.any(inside), first * m.dt, jnp.nan),
        "relaxation": jnp.nanmax(relax),
        "relaxed_steps": jnp.sum(relax > 1e-9).astype(p.dtype),
    }


_STATE_INDEX = {"px": 0, "py": 1, "v": 3}


def one_run(m: Batch, p: dict[str, jax.Array]) -> Trajectory:
    """A rollout with the row's start (`px`, `py`, `v`) and gains (`k_x`, `k_v`) where
    given, recording the scene (for :func:`measure`)."""
    x0 = m.x0
    for name, i in _STATE_INDEX.items():
        if name in p:
            x0 = x0.at[i].set(p[name])
    nom = m.nominal
    for g in ("k_x", "k_v"):
        if g in p:
            nom = eqx.tree_at(lambda n, g=g: getattr(n, g), nom, p[g])
    env0, env_step = _scene_loop(m, x0, m.humans_first)
    return rollout(
        _with_nominal(m.ctrl, nom),
        nom,
        x0,
        dt=m.dt,
        steps=m.steps,
        env=env0,
        env_step=env_step,
        record_env=True,
    )


def table1_draws(spec: Table1Scene, samples: int, seed: int) -> ParameterTable:
    """The draws of one Table 1 scene: `samples` uniform rows of its `PARAMS` from the
    stream `(seed, scene)`, the same for every controller."""
    return ParameterTable.uniform(
        {p: spec.ranges[p] for p in spec.PARAMS}, samples, seed, stream=(spec.scene,)
    )


# ---------------------------------------------------------------- one scene (Fig. 5 c-f)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ControllerRun:
    """One filter's rollout in a :class:`CrowdRun`: the run time `run_time_s` (s, clipped
    to the horizon), how it `end` ed (`"horizon"` or the failed step's status), the final
    distance to the goal (m), the smallest barrier value, the smallest FS volume estimate
    (FS filters only), the time to the goal (s, within :data:`GOAL_TOLERANCE`; None if
    not reached), the wall time with compilation (s) and per control step of a compiled
    run (ms), the largest knot relaxation of an MPC filter
    (:attr:`fscbf.MPCInfo.relaxation`), the safety of :func:`measure` and the FS filters'
    `method` and `alpha_v`."""

    run_time_s: float
    end: str
    final_distance_to_goal: float
    min_barrier_value: float
    min_volume: float | None = optional()
    time_to_goal: float | None = optional()
    relaxation_max: float | None = optional()
    wall_s_incl_compile: float
    ms_per_step: float | None = optional()
    min_distance_humans: float | None
    min_distance_zones: float | None
    intrusion: float | None
    intrusion_time: float | None
    method: str | None = optional()
    alpha_v: float | None = optional()


@dataclasses.dataclass(frozen=True, kw_only=True)
class CrowdRun(Result):
    """`fscbf crowd run` (and `fscbf demo`): one rollout per filter from `start`
    ``(p_x, p_y, psi, v)`` with gains `k_x`, `k_v`, `k_omega` (drawn from Table 1 scene
    `table_scene` with `seed`, or the scenario's), per filter a :class:`ControllerRun`,
    and the figures' paths."""

    JSON = "summary.json"

    scenario: str
    rows: str
    dt: float
    horizon: float
    start: tuple[float, ...]
    k_x: float
    k_v: float
    k_omega: float
    table_scene: int | None
    seed: int | None
    controllers: dict[str, ControllerRun]
    figures: dict[str, str]

    def to_markdown(self) -> str:
        cols = ("run_time_s", "end", "final_distance_to_goal", "min_barrier_value")
        lines = [
            f"# Crowd run (fscbf): scenario `{self.scenario}`, rows `{self.rows}`, "
            f"dt = {self.dt} s, k_x = {self.k_x:g}, k_v = {self.k_v:g}",
            "",
            "| controller | " + " | ".join(cols) + " |",
            "|---|" + "---|" * len(cols),
        ]
        for name, c in self.controllers.items():
            cells = (cell(getattr(c, k)) for k in cols)
            lines.append(f"| {CONTROLLERS[name].label} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"


def _describe(tr: Trajectory, goal: np.ndarray, horizon: float) -> dict[str, Any]:
    status = np.asarray(tr.status)
    k = int(tr.steps_run)
    out = {
        "run_time_s": min(float(tr.run_time), horizon),
        "end": "horizon" if k == len(status) else StepStatus(int(status[k])).name,
        "final_distance_to_goal": float(np.linalg.norm(np.asarray(tr.x)[k, :2] - goal)),
        "min_barrier_value": float(np.min(np.where(tr.h_mask, tr.h, np.inf)[: k + 1])),
    }
    vol = np.asarray(tr.fs.volume)[:k]
    if k and np.any(np.isfinite(vol)):  # a filter with an FS row
        out["min_volume"] = float(np.nanmin(vol))
    d = np.linalg.norm(np.asarray(tr.x)[: k + 1, :2] - goal, axis=1)
    at = np.flatnonzero(d <= GOAL_TOLERANCE)
    out["time_to_goal"] = float(at[0] * float(tr.dt)) if at.size else None
    relax = np.asarray(tr.mpc.relaxation)[:k]
    if k and np.any(np.isfinite(relax)):  # a filter with a horizon
        out["relaxation_max"] = float(np.nanmax(relax))
    return out


def run(
    sc: CrowdScenario,
    out: str | Path,
    *,
    controllers: Sequence[str] = ("cbf-qp", "fs-cbf-qp"),
    table_scene: int | None = None,
    seed: int = 0,
    animate: bool = True,
    rows: str = "exact",
) -> CrowdRun:
    """One rollout per filter (registry names; `rows` as for :func:`controller`) of
    scenario `sc`; writes `paths.png`, `polygons.png` (Fig. 5 c-f, at the scenario's
    `snapshot_times`), `volume.png`, `summary.json` and (with `animate`)
    `crowd_<name>.gif` under `out`, all or none.

    With `table_scene`, the start and gains are one draw (`seed`) from that Table 1 scene's
    ranges; else the scenario's start and `nominal` gains."""
    from .. import viz

    for name in controllers:
        controller_class(name)  # unknown names fail before any computing
    RowChoices.named(rows)
    setup = build(sc)
    x0 = np.asarray(setup.x0)
    kx, kv = sc.nominal.k_x, sc.nominal.k_v
    if table_scene is not None:
        specs = {s.scene: s for s in sc.table1.scenes}
        if table_scene not in specs:
            raise ValueError(f"`table_scene` must be one of {sorted(specs)}; got {table_scene}.")
        drawn = table1_draws(specs[table_scene], 1, seed).values[0]
        x0 = x0.copy()
        x0[[0, 1, 3]] = drawn[:3]
        kx, kv = drawn[3], drawn[4]
    out = check_out(out)
    goal = np.asarray(sc.goal, float)
    trajs: dict[str, Any] = {}
    runs: dict[str, ControllerRun] = {}
    for name in controllers:
        checkpoint(setup)  # a Ctrl-C under the CLI stops between rollouts
        ctrl = controller(setup, name, rows=rows)
        t0 = time.perf_counter()
        tr = simulate(setup, ctrl, x0=x0, k_x=kx, k_v=kv, rows=rows)
        tr.x.block_until_ready()
        d = _describe(tr, goal, sc.horizon)
        d["wall_s_incl_compile"] = time.perf_counter() - t0
        t0 = time.perf_counter()  # again, compiled: what a control step costs
        simulate(setup, ctrl, x0=x0, k_x=kx, k_v=kv, rows=rows).x.block_until_ready()
        d["ms_per_step"] = 1e3 * (time.perf_counter() - t0) / steps(sc)
        safety = measure(batch(setup, ctrl, rows), tr)
        d.update({q: json_value(safety[q]) for q in SAFETY})
        runs[name] = ControllerRun(**d, **fs_settings(ctrl))
        trajs[name] = to_numpy(tr)
    zones = [(c, sc.obstacles.safe_distance) for c in sc.obstacles.centers]
    names = {"paths": "paths.png", "polygons": "polygons.png", "volume": "volume.png"}
    if animate:
        names.update(animation_files("crowd", trajs))
    result = CrowdRun(
        scenario=sc.name,
        rows=rows,
        dt=sc.dt,
        horizon=sc.horizon,
        start=tuple(x0.tolist()),
        k_x=float(kx),
        k_v=float(kv),
        k_omega=sc.nominal.k_omega,
        table_scene=table_scene,
        seed=seed if table_scene is not None else None,
        controllers=runs,
        figures={k: str(out / v) for k, v in names.items()},
    )

    def figures(stage: Path) -> None:
        viz.plot_crowd_paths(
            str(stage / names["paths"]),
            trajs,
            zones,
            goal,
            title=f"k_v = {float(kv):.2f}, k_x = {float(kx):.2f}",
        )
        viz.plot_polygon_grid(str(stage / names["polygons"]), trajs, sc.snapshot_times)
        series = []
        for name, tr in trajs.items():
            k = int(tr.steps_run)
            t = np.asarray(tr.t)[:k]
            series.append((name, "exact", t, exact_areas(tr)[:k]))
            if CONTROLLERS[name] is FSCBFQP:
                series.append((name, f"{sc.fs.method} estimate", t, np.asarray(tr.fs.volume)[:k]))
        failures = {
            n: int(tr.steps_run) * float(tr.dt)
            for n, tr in trajs.items()
            if int(tr.steps_run) < len(tr.status)
        }
        draw_volumes(stage / names["volume"], series, sc.fs, trajs, failures)
        if animate:
            animate_each(
                stage,
                names,
                trajs,
                lambda path, name, tr: viz.animate_crowd(
                    path, tr, zones, goal, controller=name, safe_distance=sc.humans.safe_distance
                ),
            )

    result.write(out, figures)
    return result


# ---------------------------------------------------------------- the k_v sweep (Fig. 5 a-b)


@dataclasses.dataclass(frozen=True, kw_only=True)
class KvSweepRun:
    """One filter and gain of a :class:`KvSweep`."""

    controller: str
    k_v: float
    run_time_s: float
    end: str
    final_distance_to_goal: float
    min_barrier_value: float


@dataclasses.dataclass(frozen=True, kw_only=True)
class KvSweep(Result):
    """`fscbf crowd kv-sweep`: both filters for each gain `k_v` (1/s) at step `dt` (s),
    one :class:`KvSweepRun` each, and the figure's path."""

    JSON = "kv_sweep.json"

    dt: float
    k_v: tuple[float, ...]
    runs: tuple[KvSweepRun, ...]
    figure: str

    def to_markdown(self) -> str:
        lines = [
            f"# k_v sweep (fscbf): dt = {self.dt} s",
            "",
            "| controller | k_v | run_time_s | end |",
            "|---|---|---|---|",
        ]
        for r in self.runs:
            label = CONTROLLERS[r.controller].label
            lines.append(f"| {label} | {r.k_v:g} | {r.run_time_s:.2f} | {r.end} |")
        return "\n".join(lines) + "\n"


def _path(tr: Trajectory) -> jax.Array:
    return tr.x


def kv_sweep(sc: CrowdScenario, out: str | Path) -> KvSweep:
    """Fig. 5 a-b: both filters for each of the scenario's `kv_sweep.k_v`, each filter one
    :func:`fscbf.sim.sweep` over the gains; writes `kv_sweep.png` and `kv_sweep.json`
    under `out`."""
    from .. import viz

    k_vs = sc.kv_sweep.k_v
    grid = ParameterTable.grid(k_v=k_vs)
    check_out(out)
    setup = build(sc)
    goal = np.asarray(sc.goal, float)
    runs: list[KvSweepRun] = []
    paths: dict[str, dict[str, Any]] = {}
    for name in PAPER_FILTERS:
        ctrl = controller(setup, name, compute_radius=False)
        r = sweep(one_run, batch(setup, ctrl), grid, horizon=sc.horizon, metrics={"x": _path})
        paths[name] = {}
        for i, kv in enumerate(grid.column("k_v")):
            k = int(r.steps_run[i])
            x = r.metrics["x"][i]
            paths[name][f"k_v = {kv:g}"] = (x[: k + 1], float(r.T[i]), r.end_names()[i])
            runs.append(
                KvSweepRun(
                    controller=name,
                    k_v=float(kv),
                    run_time_s=float(r.T[i]),
                    end=r.end_names()[i],
                    final_distance_to_goal=float(np.linalg.norm(x[k, :2] - goal)),
                    min_barrier_value=float(r.metrics["min_h"][i]),
                )
            )
    zones = [(c, sc.obstacles.safe_distance) for c in sc.obstacles.centers]
    result = KvSweep(
        dt=sc.dt, k_v=tuple(k_vs), runs=tuple(runs), figure=str(Path(out) / "kv_sweep.png")
    )
    result.write(
        out, lambda stage: viz.plot_kv_sweep(str(stage / "kv_sweep.png"), paths, zones, goal)
    )
    return result
