"""Paper case study 2 (section V-B): a dynamic unicycle among prohibited zones and
social-force humans, under the CBF-QP and the FS-CBF-QP; Fig. 5 and Table 1.

The scene is data (`scenarios/crowd.toml`, read as a typed :class:`CrowdScenario`); this
module only wires the library together: :func:`build` makes the robot, barrier families,
crowd and nominal controller, :func:`table1` runs the Monte Carlo of Table 1 and
:func:`kv_sweep` the k_v comparison of Fig. 5 a-b (both through :func:`fscbf.sim.sweep`),
:func:`run` one scene with figures and animations.
"""

from __future__ import annotations

import csv
import dataclasses
import io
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

from .. import CBFQP, FSCBFQP, HOCBF, Box, Polytope, StepStatus, rollout, volume
from .._interrupt import checkpoint
from ..barriers import Circle, GroupCircle
from ..controllers import CONTROLLERS, AbstractFilter, controller_class
from ..dynamics import DynamicUnicycle
from ..humans import Crowd, SocialForce
from ..nominal import UnicycleToGoal
from ..scene import Env
from ..sim import ParameterTable, SweepResult, Trajectory, check_backend, sweep
from ._filters import make_filter
from ._prototype import SWITCHES, RowChoices, humans_first_scene, prototype_cbfs
from ._results import check_out, result_set, write_text
from ._scenario import CrowdScenario, PaperTimes, Table1Scene

#: the sampled quantities of Table 1, in column order
PARAMS = Table1Scene.PARAMS

__all__ = [
    "PARAMS",
    "SAFETY",
    "Setup",
    "ablation",
    "ablation_variants",
    "build",
    "controller",
    "kv_sweep",
    "measure",
    "run",
    "simulate",
    "table1",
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


def build(sc: CrowdScenario | None = None, dt: float | None = None) -> Setup:
    """Robot, HOCBF families (the zones, then the humans of the scene's group `"humans"`),
    crowd, initial scene and nominal controller; default the built-in scenario. `dt` (s,
    default the scenario's) is the social force's step width where the scenario leaves it
    out (as the authors' prototype does)."""
    sc = CrowdScenario.load() if sc is None else sc
    force = sc.social_force.model_kwargs(sc.dt if dt is None else dt)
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
) -> CBFQP | FSCBFQP:
    """The filter registered as `name` (`"cbf-qp"`, `"fs-cbf-qp"`) over the scene; the
    FS-CBF-QP with the scenario's `[fs]` settings (`alpha_v`, `method` override them).
    `alpha_v` is stored as an array so that one compiled rollout serves every value.
    `rows`: `"exact"` (the library's rows), or the authors' prototype's approximations
    (`"prototype"`, a switch's name, `"prototype-<switch>"`; see
    :class:`~fscbf.studies._prototype.RowChoices`): reproduces the prototype; not safe.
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
    )


def _steps(sc: CrowdScenario, dt: float) -> int:
    """Steps that cover the horizon (the run time is then clipped to it); `dt` is checked
    here, eagerly, since the sweeps trace it."""
    if not (isinstance(dt, int | float) and math.isfinite(dt) and 0 < dt <= sc.horizon):
        raise ValueError(
            f"`dt` must be a time step in (0, horizon = {sc.horizon:g}] s; got {dt!r}."
        )
    return max(1, math.ceil(sc.horizon / dt - 1e-9))


def simulate(
    setup: Setup,
    ctrl: AbstractFilter,
    *,
    dt: float | None = None,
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
    dt = setup.sc.dt if dt is None else dt
    nominal = setup.nominal
    if k_x is not None:
        nominal = eqx.tree_at(lambda n: n.k_x, nominal, jnp.asarray(k_x, dtype=float))
    if k_v is not None:
        nominal = eqx.tree_at(lambda n: n.k_v, nominal, jnp.asarray(k_v, dtype=float))
    x0 = setup.x0 if x0 is None else jnp.asarray(x0, dtype=float)
    batch = _batch(setup, ctrl, dt, rows)
    env0, env_step = _scene_loop(batch, x0, batch.humans_first)
    return rollout(
        ctrl,
        nominal,
        x0,
        dt=dt,
        steps=_steps(setup.sc, dt),
        env=env0,
        env_step=env_step,
        record_polytope=record,
        record_env=record,
    )


class _Batch(eqx.Module):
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


def _batch(setup: Setup, ctrl: AbstractFilter, dt: float, rows: str = "exact") -> _Batch:
    return _Batch(
        ctrl,
        setup.x0,
        setup.nominal,
        setup.crowd,
        setup.env,
        jnp.asarray(dt, dtype=float),
        _steps(setup.sc, dt),
        jnp.asarray(setup.sc.obstacles.centers, dtype=float),
        setup.sc.obstacles.safe_distance,
        setup.sc.humans.safe_distance,
        RowChoices.named(rows).humans_first,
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


#: the per-run safety metrics of :func:`measure`, in `samples.csv` order
SAFETY = (
    "min_distance_humans",
    "min_distance_zones",
    "intrusion",
    "intrusion_time",
)


def measure(m: _Batch, tr: Trajectory) -> dict[str, jax.Array]:
    """Safety by true geometry along a recorded rollout (`record_env`), over the states it
    reached (`x_0 .. x_k`, `k = steps_run`, each with the humans where they were then):

    - `min_distance_humans`, `min_distance_zones`: the smallest distance (m) from the
      robot's position to a human's or a zone's centre;
    - `intrusion`: 1.0 if the robot entered a safe disc (closer than the human's or the
      zone's `safe_distance`), else 0.0; `intrusion_time` the first such time (s), NaN if
      none.

    The barrier rows never enter: this is the geometry the rows are meant to protect."""
    p = tr.x[:, :2]  # (T + 1, 2): every state, with the humans of that instant
    humans = tr.env["humans"].positions  # (T + 1, K, 2)
    if m.humans_first:  # the recorded scene is one step ahead of the robot
        humans = jnp.concatenate([m.env["humans"].positions[None], humans[:-1]])
    reached = jnp.arange(p.shape[0]) <= tr.steps_run
    d_h = jnp.sqrt(jnp.sum((p[:, None, :] - humans) ** 2, axis=-1))  # (T + 1, K)
    d_z = jnp.sqrt(jnp.sum((p[:, None, :] - m.zones[None]) ** 2, axis=-1))  # (T + 1, Z)
    inside = (jnp.min(d_h, axis=1) < m.human_radius) | (jnp.min(d_z, axis=1) < m.zone_radius)
    inside = inside & reached
    first = jnp.argmax(inside)
    return {
        "min_distance_humans": jnp.min(jnp.where(reached[:, None], d_h, jnp.inf)),
        "min_distance_zones": jnp.min(jnp.where(reached[:, None], d_z, jnp.inf)),
        "intrusion": jnp.any(inside).astype(p.dtype),
        "intrusion_time": jnp.where(jnp.any(inside), first * m.dt, jnp.nan),
    }


_STATE_INDEX = {"px": 0, "py": 1, "v": 3}


def _one_run(m: _Batch, p: dict[str, jax.Array]) -> Trajectory:
    """A rollout with the row's start (`px`, `py`, `v`) and gains (`k_x`, `k_v`) where given."""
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
        m.ctrl, nom, x0, dt=m.dt, steps=m.steps, env=env0, env_step=env_step, record_env=True
    )


def _path(tr: Trajectory) -> jax.Array:
    return tr.x


#: samples per vmapped batch of :func:`table1`: about half a second of the FS-CBF-QP at
#: dt = 0.01 on two CPU cores, so a Ctrl-C stops soon. XLA may round another batch shape
#: differently (see :mod:`fscbf.sim`), so `table1.json` records it.
TABLE1_CHUNK = 32

#: the folder inside `out` that keeps the finished batches of an unfinished result set
CHUNKS = ".chunks"


def table1_draws(spec: Table1Scene, samples: int, seed: int) -> ParameterTable:
    """The draws of one Table 1 scene: `samples` uniform rows of `PARAMS` from the stream
    `(seed, scene)`, the same for every controller."""
    return ParameterTable.uniform(
        {p: spec.ranges[p] for p in PARAMS}, samples, seed, stream=(spec.scene,)
    )


def _table1_markdown(res: dict[str, Any], papers: list[PaperTimes | None]) -> str:
    lines = [
        f"# Table 1 (fscbf): {res['samples']} samples per scene, seed {res['seed']}, "
        f"dt = {res['dt']} s, horizon {res['horizon']} s, volume `{res['volume_method']}`, "
        f"scenario `{res['scenario']}`, rows `{res['rows']}`",
        "",
        "Mean (std) run time in s; the paper's value in brackets. Intrusions: the share of"
        " runs in which the robot entered a human's or a zone's safe disc (CBF-QP / FS-CBF-QP),"
        " by true geometry.",
        "",
        "| scene | T1 (CBF-QP) | T2 (FS-CBF-QP) | alpha_V | intrusions | p_x | p_y | v | k_x"
        " | k_v |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s, p in zip(res["scenes"], papers, strict=True):
        r = s["ranges"]
        rng = " | ".join(f"[{r[q][0]}, {r[q][1]}]" for q in PARAMS)
        c = s["cbf-qp"]
        for i, f in enumerate(s["fs-cbf-qp"]):
            t1 = _time_cell(c) if i == 0 else ""
            t2 = _time_cell(f)
            if p is not None:
                t1 = f"{t1} [{p.T1}]" if i == 0 else ""
                t2 = f"{t2} [{p.T2[i]}]"
            head = f"{s['scene']}" if i == 0 else ""
            cells = rng if i == 0 else " | ".join([""] * len(PARAMS))
            intr = f"{_rate_cell(c)} / {_rate_cell(f)}"
            lines.append(f"| {head} | {t1} | {t2} | {f['alpha_v']} | {intr} | {cells} |")
    lines += ["", f"Wall time of the batch runs: {res['wall_s']:.1f} s (incl. compilation)."]
    return "\n".join(lines) + "\n"


def _time_cell(e: dict[str, Any]) -> str:
    """`mean (std)`, and how many runs have no result (a failed batch), if any."""
    cell = "-" if e["mean"] is None else f"{e['mean']:.2f} ({e['std']:.2f})"
    return f"{cell}, {e['failed']} failed" if e.get("failed") else cell


def _rate_cell(e: dict[str, Any]) -> str:
    return "-" if e["intrusion_rate"] is None else f"{e['intrusion_rate']:.0%}"


def _table1_stats(r: SweepResult) -> dict[str, Any]:
    """`T`'s mean, std and n, with the safety beside it: the fraction of runs with an
    intrusion and the smallest distances to humans and zones (mean and min over runs);
    over the runs with a result (`failed`: how many chunk failures left none, if any)."""
    out: dict[str, Any] = dict(r.stats())
    ok = ~r.failed
    out["intrusion_rate"] = _json_value(np.mean(r.metrics["intrusion"][ok])) if ok.any() else None
    for q in ("min_distance_humans", "min_distance_zones"):
        v = np.asarray(r.metrics[q])[ok]
        out[q] = (
            {"mean": _json_value(np.mean(v)), "min": _json_value(np.min(v))} if ok.any() else None
        )
    out["mean"] = _json_value(out["mean"])
    return out


def _json_value(v: Any) -> float | None:
    """A float, or `None` (JSON null) for NaN (e.g. no intrusion, no time)."""
    v = float(v)
    return v if math.isfinite(v) else None


def _csv_value(v: Any) -> str:
    return "" if not np.isfinite(v) else f"{float(v):.6g}"


def _controllers(
    setup: Setup, sc: CrowdScenario, method: str, rows: str
) -> dict[str, AbstractFilter]:
    """Table 1's filters by key: `"cbf-qp"` and `"fs-cbf-qp/<alpha_V>"` for each alpha_V."""
    runs: dict[str, AbstractFilter] = {"cbf-qp": controller(setup, "cbf-qp", rows=rows)}
    for a in sc.table1.alpha_v:
        runs[f"fs-cbf-qp/{a}"] = controller(
            setup, "fs-cbf-qp", alpha_v=a, method=method, compute_radius=False, rows=rows
        )
    return runs


def _sweeps(
    setup: Setup,
    runs: dict[str, AbstractFilter],
    draws: ParameterTable,
    dt: float,
    chunk: int,
    rows: str,
    *,
    chunks_dir: Path | None = None,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
) -> dict[str, SweepResult]:
    """Every filter of `runs` over the same draws, with the safety metrics; with
    `chunks_dir`, each sweep's chunks are checkpointed in its own subfolder (the key, `/`
    as `-`)."""
    return {
        key: sweep(
            _one_run,
            _batch(setup, ctrl, dt, rows),
            draws,
            horizon=setup.sc.horizon,
            chunk=chunk,
            measure=measure,
            backend=backend,
            address=address,
            checkpoint_dir=None if chunks_dir is None else chunks_dir / key.replace("/", "-"),
            resume=resume,
        )
        for key, ctrl in runs.items()
    }


def _check_chunk(chunk: int) -> None:
    if not (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1):
        raise ValueError(f"`chunk` must be an int >= 1; got {chunk!r}.")


def table1(
    out: str | os.PathLike,
    *,
    samples: int = 100,
    seed: int = 0,
    dt: float | None = None,
    method: str | None = None,
    scenario: str | os.PathLike | None = None,
    chunk: int = TABLE1_CHUNK,
    rows: str = "exact",
    progress: Callable[[str], None] | None = None,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Table 1: for each scene, the same `samples` draws under the CBF-QP and the FS-CBF-QP
    for each `alpha_V`, each a :func:`fscbf.sim.sweep` in batches of `chunk` samples (a
    Ctrl-C under the CLI stops between batches), with the safety of every run (intrusions,
    smallest distances); `rows` as for :func:`controller` (`"prototype"` reproduces the
    authors' prototype, not safe). Writes `table1.json`, `table1.md` and `samples.csv`
    under `out` (all or none) and returns the JSON's content.

    The batches run on `backend` (`"local"` or `"ray"` at `address`; see
    :func:`fscbf.sim.sweep`), and every finished batch is kept in `out/.chunks/`
    (`scene-<n>/<controller>/`) until the files are written, then the folder is removed;
    an interrupted or failed run leaves it, and `resume=True` runs only the batches
    missing there (a folder of other settings is a `ValueError`)."""
    _check_chunk(chunk)
    RowChoices.named(rows)
    check_backend(backend, address)
    sc = CrowdScenario.load(scenario)
    dt = sc.dt if dt is None else float(dt)
    _steps(sc, dt)
    check_out(out)
    setup = build(sc, dt)
    method = method or sc.fs.method
    runs = _controllers(setup, sc, method, rows)
    res: dict[str, Any] = {
        "scenario": sc.name,
        "rows": rows,
        "seed": seed,
        "samples": samples,
        "dt": dt,
        "horizon": sc.horizon,
        "volume_method": method,
        "chunk": chunk,
        "scenes": [],
    }
    lines = []
    # every draw first: a bad `samples` or `seed` fails before any computing
    tables = [table1_draws(spec, samples, seed) for spec in sc.table1.scenes]
    start = time.perf_counter()
    chunks = Path(out) / CHUNKS
    for spec, draws in zip(sc.table1.scenes, tables, strict=True):
        results = _sweeps(
            setup,
            runs,
            draws,
            dt,
            chunk,
            rows,
            chunks_dir=chunks / f"scene-{spec.scene}",
            backend=backend,
            address=address,
            resume=resume,
        )
        res["scenes"].append(
            {
                "scene": spec.scene,
                "stream": [seed, *draws.stream],
                "ranges": {q: list(spec.ranges[q]) for q in PARAMS},
                "cbf-qp": _table1_stats(results["cbf-qp"]),
                "fs-cbf-qp": [
                    {"alpha_v": a, **_table1_stats(results[f"fs-cbf-qp/{a}"])}
                    for a in sc.table1.alpha_v
                ],
            }
        )
        for key, r in results.items():
            name, _, a = key.partition("/")
            ends = r.end_names()
            for i in range(samples):
                lines.append(
                    [
                        spec.scene,
                        i,
                        *(f"{v:.6g}" for v in draws.values[i]),
                        name,
                        a,
                        f"{r.T[i]:.6g}",
                        ends[i],
                        f"{r.metrics['min_h'][i]:.6g}",
                        *(_csv_value(r.metrics[q][i]) for q in SAFETY),
                    ]
                )
        if progress is not None:
            progress(f"scene {spec.scene} done")
    res["wall_s"] = time.perf_counter() - start
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["scene", "sample", *PARAMS, "controller", "alpha_v", "T", "end", "min_h", *SAFETY])
    w.writerows(lines)
    with result_set(out) as stage:
        write_text(stage / "table1.json", json.dumps(res, indent=2))
        write_text(stage / "table1.md", _table1_markdown(res, [s.paper for s in sc.table1.scenes]))
        write_text(stage / "samples.csv", buf.getvalue())
    shutil.rmtree(chunks, ignore_errors=True)  # the result set is whole: no more resuming
    return res


def ablation_variants() -> tuple[str, ...]:
    """The ablation's variants in order: `exact`, each switch alone (from the default one
    choice at a time), `prototype` (all), and `prototype-<switch>` (each removed from it)."""
    return ("exact", *SWITCHES, "prototype", *(f"prototype-{s}" for s in SWITCHES))


def ablation(
    out: str | os.PathLike,
    *,
    samples: int = 30,
    seed: int = 0,
    dt: float | None = None,
    method: str | None = None,
    scenario: str | os.PathLike | None = None,
    chunk: int = TABLE1_CHUNK,
    variants: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The paper's Table 1 explained: every variant of :func:`ablation_variants` (default
    all) on the same draws per scene, with per scene `"cbf-qp"` (T1) and `"fs-cbf-qp"` (T2,
    at the scenario's `[fs] alpha_v`) as in `table1.json`: `T`'s mean, std and n, the
    intrusion rate and the smallest distances. Writes
    `ablation.json` and `ablation.md` under `out` (both or neither)."""
    _check_chunk(chunk)
    variants = tuple(ablation_variants() if variants is None else variants)
    for v in variants:
        RowChoices.named(v)
    sc = CrowdScenario.load(scenario)
    dt = sc.dt if dt is None else float(dt)
    _steps(sc, dt)
    check_out(out)
    setup = build(sc, dt)
    method = method or sc.fs.method
    tables = [table1_draws(spec, samples, seed) for spec in sc.table1.scenes]
    res: dict[str, Any] = {
        "scenario": sc.name,
        "seed": seed,
        "samples": samples,
        "dt": dt,
        "horizon": sc.horizon,
        "volume_method": method,
        "alpha_v": sc.fs.alpha_v,
        "chunk": chunk,
        "variants": {},
    }
    start = time.perf_counter()
    for v in variants:
        runs = {
            "cbf-qp": controller(setup, "cbf-qp", rows=v),
            "fs-cbf-qp": controller(
                setup, "fs-cbf-qp", method=method, compute_radius=False, rows=v
            ),
        }
        scenes = []
        for spec, draws in zip(sc.table1.scenes, tables, strict=True):
            r = _sweeps(setup, runs, draws, dt, chunk, v)
            scenes.append({"scene": spec.scene, **{k: _table1_stats(x) for k, x in r.items()}})
        res["variants"][v] = {"choices": dataclasses.asdict(RowChoices.named(v)), "scenes": scenes}
        if progress is not None:
            progress(f"variant {v} done")
    res["wall_s"] = time.perf_counter() - start
    with result_set(out) as stage:
        write_text(stage / "ablation.json", json.dumps(res, indent=2))
        write_text(stage / "ablation.md", _ablation_markdown(res, sc))
    return res


def _ablation_markdown(res: dict[str, Any], sc: CrowdScenario) -> str:
    papers = {s.scene: s.paper for s in sc.table1.scenes}
    a_index = (
        list(sc.table1.alpha_v).index(res["alpha_v"])
        if res["alpha_v"] in sc.table1.alpha_v
        else None
    )
    lines = [
        f"# Table 1 ablation (fscbf): {res['samples']} samples per scene, seed {res['seed']}, "
        f"dt = {res['dt']} s, volume `{res['volume_method']}`, alpha_V = {res['alpha_v']}",
        "",
        "Mean (std) run time in s (paper in brackets); intrusions: the share of runs that "
        "entered a human's or a zone's safe disc (CBF-QP / FS-CBF-QP). `prototype` "
        "reproduces the authors' published prototype; it is not safe.",
        "",
        "| variant | scene | T1 (CBF-QP) | T2 (FS-CBF-QP) | intrusions |",
        "|---|---|---|---|---|",
    ]
    for v, entry in res["variants"].items():
        for i, s in enumerate(entry["scenes"]):
            p = papers.get(s["scene"])
            c, f = s["cbf-qp"], s["fs-cbf-qp"]
            t1, t2 = _time_cell(c), _time_cell(f)
            if p is not None:
                t1 += f" [{p.T1}]"
                if a_index is not None:
                    t2 += f" [{p.T2[a_index]}]"
            intr = f"{_rate_cell(c)} / {_rate_cell(f)}"
            lines.append(f"| {v if i == 0 else ''} | {s['scene']} | {t1} | {t2} | {intr} |")
    lines += ["", f"Wall time: {res['wall_s']:.1f} s (incl. compilation)."]
    return "\n".join(lines) + "\n"


@jax.jit
@jax.vmap
def _areas(A: jax.Array, b: jax.Array, mask: jax.Array) -> jax.Array:
    return volume(Polytope(A, b, mask), "exact")


def _exact_area(tr: Trajectory) -> np.ndarray:
    """The exact area of each recorded `U_c`: `(T,)`."""
    return np.asarray(_areas(tr.A, tr.b, tr.mask))


def _np(tree: Any) -> Any:
    return jax.tree_util.tree_map(np.asarray, tree)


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
    return out


def run(
    out: str | os.PathLike,
    *,
    controllers: Sequence[str] = ("cbf-qp", "fs-cbf-qp"),
    k_v: float | None = None,
    k_x: float | None = None,
    method: str | None = None,
    alpha_v: float | None = None,
    dt: float | None = None,
    table_scene: int | None = None,
    seed: int = 0,
    animate: bool = True,
    times: Sequence[float] | None = None,
    scenario: str | os.PathLike | None = None,
    rows: str = "exact",
) -> dict[str, Any]:
    """One rollout per controller (registry names; `rows` as for :func:`controller`);
    writes `paths.png`, `polygons.png`
    (Fig. 5 c-f), `volume.png`, `summary.json` and (with `animate`) `crowd_<name>.gif`
    under `out`.

    With `table_scene`, the start and gains are one draw (`seed`) from that Table 1 scene's
    ranges; else the scenario's start with `k_x`, `k_v` overrides. `times` are the polygon
    panels' times (default the scenario's `snapshot_times`)."""
    from .. import viz

    sc = CrowdScenario.load(scenario)
    dt = sc.dt if dt is None else float(dt)
    _steps(sc, dt)
    for name in controllers:
        controller_class(name)  # unknown names fail before any computing
    RowChoices.named(rows)
    setup = build(sc, dt)
    x0 = np.asarray(setup.x0)
    kx = sc.nominal.k_x if k_x is None else k_x
    kv = sc.nominal.k_v if k_v is None else k_v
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
    summary: dict[str, Any] = {
        "scenario": sc.name,
        "rows": rows,
        "dt": dt,
        "horizon": sc.horizon,
        "start": x0.tolist(),
        "k_x": float(kx),
        "k_v": float(kv),
        "k_omega": sc.nominal.k_omega,
        "table_scene": table_scene,
        "seed": seed if table_scene is not None else None,
        "controllers": {},
    }
    for name in controllers:
        checkpoint(setup)  # a Ctrl-C under the CLI stops between rollouts
        ctrl = controller(setup, name, alpha_v=alpha_v, method=method, rows=rows)
        t0 = time.perf_counter()
        tr = simulate(setup, ctrl, dt=dt, x0=x0, k_x=kx, k_v=kv, rows=rows)
        tr.x.block_until_ready()
        d = _describe(tr, goal, sc.horizon)
        d["wall_s_incl_compile"] = time.perf_counter() - t0
        safety = measure(_batch(setup, ctrl, dt, rows), tr)
        d.update({q: _json_value(safety[q]) for q in SAFETY})
        if isinstance(ctrl, FSCBFQP):
            d.update(method=ctrl.method, alpha_v=float(ctrl.alpha_v))
        summary["controllers"][name] = d
        trajs[name] = _np(tr)
    zones = [(c, sc.obstacles.safe_distance) for c in sc.obstacles.centers]
    names = {"paths": "paths.png", "polygons": "polygons.png", "volume": "volume.png"}
    if animate:
        names.update({f"animation {n}": f"crowd_{n}.gif" for n in trajs})
    with result_set(out) as stage:
        viz.plot_crowd_paths(
            str(stage / names["paths"]),
            trajs,
            zones,
            goal,
            title=f"k_v = {float(kv):.2f}, k_x = {float(kx):.2f}",
        )
        viz.plot_polygon_grid(str(stage / names["polygons"]), trajs, times or sc.snapshot_times)
        series = []
        for name, tr in trajs.items():
            k = int(tr.steps_run)
            t = np.asarray(tr.t)[:k]
            series.append((name, "exact", t, _exact_area(tr)[:k]))
            if CONTROLLERS[name] is FSCBFQP:
                est = f"{method or sc.fs.method} estimate"
                series.append((name, est, t, np.asarray(tr.fs.volume)[:k]))
        epsilon = float(sc.fs.epsilon) if "fs-cbf-qp" in trajs else None
        failures = {
            n: int(tr.steps_run) * float(tr.dt)
            for n, tr in trajs.items()
            if int(tr.steps_run) < len(tr.status)
        }
        viz.plot_volume_series(
            str(stage / names["volume"]), series, epsilon=epsilon, failures=failures
        )
        if animate:
            for name, tr in trajs.items():
                checkpoint()
                viz.animate_crowd(
                    str(stage / names[f"animation {name}"]),
                    tr,
                    zones,
                    goal,
                    controller=name,
                    safe_distance=sc.humans.safe_distance,
                )
        summary["figures"] = {k: str(out / v) for k, v in names.items()}
        write_text(stage / "summary.json", json.dumps(summary, indent=2))
    return summary


def kv_sweep(
    out: str | os.PathLike,
    *,
    k_vs: Sequence[float] = (1.0, 1.5, 2.5),
    method: str | None = None,
    dt: float | None = None,
    scenario: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Fig. 5 a-b: both controllers for each `k_v`, each a :func:`fscbf.sim.sweep` over the
    grid of gains; writes `kv_sweep.png` and `kv_sweep.json` under `out`."""
    from .. import viz

    sc = CrowdScenario.load(scenario)
    dt = sc.dt if dt is None else float(dt)
    _steps(sc, dt)
    grid = ParameterTable.grid(k_v=k_vs)
    check_out(out)
    setup = build(sc, dt)
    goal = np.asarray(sc.goal, float)
    res: dict[str, Any] = {"dt": dt, "k_v": list(k_vs), "runs": []}
    paths: dict[str, dict[str, Any]] = {}
    for name in CONTROLLERS:
        ctrl = controller(setup, name, method=method, compute_radius=False)
        r = sweep(_one_run, _batch(setup, ctrl, dt), grid, horizon=sc.horizon, metrics={"x": _path})
        paths[name] = {}
        for i, kv in enumerate(grid.column("k_v")):
            k = int(r.steps_run[i])
            x = r.metrics["x"][i]
            paths[name][f"k_v = {kv:g}"] = (x[: k + 1], float(r.T[i]), r.end_names()[i])
            res["runs"].append(
                {
                    "controller": name,
                    "k_v": float(kv),
                    "run_time_s": float(r.T[i]),
                    "end": r.end_names()[i],
                    "final_distance_to_goal": float(np.linalg.norm(x[k, :2] - goal)),
                    "min_barrier_value": float(r.metrics["min_h"][i]),
                }
            )
    zones = [(c, sc.obstacles.safe_distance) for c in sc.obstacles.centers]
    with result_set(out) as stage:
        viz.plot_kv_sweep(str(stage / "kv_sweep.png"), paths, zones, goal)
        res["figure"] = str(Path(out) / "kv_sweep.png")
        write_text(stage / "kv_sweep.json", json.dumps(res, indent=2))
    return res
