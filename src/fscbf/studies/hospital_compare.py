"""Paper case study 3 over seeds and human speeds: both filters on `R` scenes of the hospital
(the humans of seeds `seed .. seed + R - 1`) at each of `S` human speeds (the same routes,
:func:`~fscbf.studies.hospital.with_human_speed`), each filter one :func:`fscbf.sim.sweep`
of the hospital study's :func:`~fscbf.studies.hospital.one_run` and
:func:`~fscbf.studies.hospital.measure` over the `S R` stacked scenes; the metrics tables
per speed as :class:`HospitalComparison` (`compare.json`, `compare.md`)."""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._interrupt import checkpoint
from ..controllers import CONTROLLERS, PAPER_FILTERS, controller_class
from ..navigation import Walkers
from ..scene import Env
from ..sim import ParameterTable, SweepResult, check_backend, sweep
from ._results import check_out
from ._scenario import HospitalScenario
from ._study import CHUNKS, count, fs_settings, scalars
from .hospital import (
    SceneResult,
    Setup,
    batch,
    build,
    controller,
    header,
    measure,
    one_run,
    with_human_speed,
)

__all__ = [
    "COMPARE_ROWS",
    "SPEED_COLUMNS",
    "HospitalComparison",
    "compare",
    "speeds",
    "stack_scenes",
    "summary_rows",
]


def stack_scenes(setups: Sequence[Setup]) -> tuple[Walkers, Env]:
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
                robot=w.robot,
            )
        )
    stack = lambda *a: jnp.stack([jnp.asarray(v) for v in a])  # noqa: E731
    return jax.tree_util.tree_map(stack, *ws), jax.tree_util.tree_map(
        stack, *[s.env for s in setups]
    )


#: the metrics of the comparison table, in row order, with how each is summarised
COMPARE_ROWS = (
    ("reached_goal", "count"),
    ("time_to_goal", "mean"),
    ("path_length", "mean"),
    ("infeasible_steps", "mean"),
    ("runs_with_infeasible", "count"),
    ("first_infeasible_time", "mean"),
    ("collisions_humans", "mean"),
    ("runs_with_human_collision", "count"),
    ("collisions_humans_active", "mean"),
    ("runs_with_active_human_collision", "count"),
    ("collisions_humans_passive", "mean"),
    ("passive_foreseen", "mean"),
    ("passive_in_fallback", "mean"),
    ("passive_at_rest", "mean"),
    ("collisions_walls", "mean"),
    ("runs_with_wall_collision", "count"),
    ("min_human_gap", "mean"),
    ("min_wall_clearance", "mean"),
    ("min_volume", "mean"),
)


#: the summary's columns, one row per human speed and controller: (metric, heading, cell);
#: cells: `"count"` (runs out of all), `"mean"` (mean ± std), `"min"` (the smallest over
#: the runs)
SPEED_COLUMNS = (
    ("reached_goal", "reached", "count"),
    ("time_to_goal", "time to goal (s)", "mean"),
    ("infeasible_steps", "infeasible steps", "mean"),
    ("collisions_humans_active", "human contacts, active", "mean"),
    ("collisions_humans_passive", "human contacts, passive", "mean"),
    ("passive_foreseen", "passive, foreseen", "mean"),
    ("passive_at_rest", "passive, at rest", "mean"),
    ("min_human_gap", "smallest human gap (m)", "min"),
    ("min_wall_clearance", "smallest wall clearance (m)", "min"),
)


def speeds(values: Sequence[float], name: str = "human_speeds") -> tuple[float, ...]:
    """`values` as a tuple of distinct finite speeds > 0 (m/s); a `ValueError` naming
    `name` for anything else (none, a non-number, a repeat)."""
    out: list[float] = []
    for v in values:
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"`{name}`: {v!r} is not a number (m/s)") from None
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"`{name}`: every speed must be a finite number > 0 (m/s); got {v!r}")
        if f in out:
            raise ValueError(f"`{name}`: {f:g} m/s is given twice")
        out.append(f)
    if not out:
        raise ValueError(f"`{name}`: give at least one speed (m/s)")
    return tuple(out)


def _summarise(r: SweepResult, rows: slice = slice(None)) -> dict[str, Any]:
    """The compare table over the sweep's `rows` with a result (not those of a failed
    batch)."""
    ok = ~np.asarray(r.failed)[rows]
    mets = {k: np.asarray(v)[rows][ok] for k, v in r.metrics.items()}
    mets["runs_with_infeasible"] = mets["infeasible_steps"] > 0
    mets["runs_with_human_collision"] = mets["collisions_humans"] > 0
    mets["runs_with_active_human_collision"] = mets["collisions_humans_active"] > 0
    mets["runs_with_wall_collision"] = mets["collisions_walls"] > 0
    out: dict[str, Any] = {}
    for name, how in COMPARE_ROWS:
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


def _summary_cell(cell: dict[str, Any], how: str) -> str:
    if how == "count":
        return f"{cell['count']} / {cell['n']}"
    value = cell["min"] if how == "min" else cell["mean"]
    if value is None:
        return "-"
    std = f" ± {cell['std']:.3g}" if how == "mean" and cell["std"] is not None else ""
    return f"{value:.3g}{std}"


def summary_rows(res: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per human speed and controller (speed-major, the controllers in run order)
    of a :class:`HospitalComparison`'s JSON: `human_speed` (m/s), `controller` (registry
    name) and per column of :data:`SPEED_COLUMNS` its table cell."""
    rows = []
    for i, v in enumerate(res["human_speeds"]):
        for name, entry in res["controllers"].items():
            table = entry["by_speed"][i]["table"]
            row = {"human_speed": v, "controller": name}
            row.update({metric: table[metric] for metric, _, _ in SPEED_COLUMNS})
            rows.append(row)
    return rows


def _compare_markdown(res: dict[str, Any]) -> str:
    names = list(res["controllers"])
    v_h = ", ".join(f"{v:g}" for v in res["human_speeds"])
    each = " per human speed" if len(res["human_speeds"]) > 1 else ""
    lines = [
        f"# Hospital comparison (fscbf): {res['runs']} runs{each}, seeds {res['seeds'][0]}.."
        f"{res['seeds'][-1]}, {res['humans']} humans, dt = {res['dt']} s, horizon "
        f"{res['horizon']:.1f} s, policy `{res['on_infeasible']}`",
        "",
        f"Map: {res['map']}; start {res['start']}, goal {res['goal']} "
        f"(planned {res['planned_length_m']:.1f} m).",
        f"Humans' desired speed: {v_h} m/s; the robot's speed limit: {res['max_speed']:g} m/s. "
        f"A human contact is active when the robot approached the human faster than "
        f"{res['active_speed']:g} m/s at its first state, or its own last step closed the gap "
        "at that rate; passive otherwise. A passive contact was foreseen when a filter step in "
        f"the {res.get('warn_time', 1.0):g} s before it was infeasible; in fallback when the "
        "step into it applied the policy's command; at rest when the robot had stopped. "
        + (
            "Humans: yielding (the robot is one more pedestrian of their social force)."
            if res.get("humans_yield")
            else "Humans: robot-agnostic (the paper)."
        ),
        "Counts are runs out of all; other cells: mean ± std [min, max] over the runs where the "
        "metric is defined (n given when fewer).",
    ]
    if len(res["human_speeds"]) > 1:
        heads = [h for _, h, _ in SPEED_COLUMNS]
        lines += [
            "",
            "## By human speed",
            "",
            "Smallest gaps: the smallest over the runs; other cells as in the tables below.",
            "",
            "| human speed (m/s) | controller | " + " | ".join(heads) + " |",
            "|---|---|" + "---|" * len(heads),
        ]
        for row in summary_rows(res):
            cells = [_summary_cell(row[m], how) for m, _, how in SPEED_COLUMNS]
            label = CONTROLLERS[row["controller"]].label
            lines.append(f"| {row['human_speed']:g} | {label} | " + " | ".join(cells) + " |")
    for i, v in enumerate(res["human_speeds"]):
        lines += [
            "",
            f"## Humans at {v:g} m/s",
            "",
            "| metric | " + " | ".join(CONTROLLERS[n].label for n in names) + " |",
            "|---|" + "---|" * len(names),
        ]
        for metric, _ in COMPARE_ROWS:
            cells = []
            for n in names:
                c = dict(res["controllers"][n]["by_speed"][i]["table"][metric], runs=res["runs"])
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


@dataclasses.dataclass(frozen=True, kw_only=True)
class HospitalComparison(SceneResult):
    """`fscbf hospital compare`: the scene (:class:`~fscbf.studies.hospital.SceneResult`), the
    `runs` and their `seeds`, the humans' desired speeds `human_speeds` (m/s; the runs are
    every seed at every speed), the step `dt` (s), `horizon` (s) and policy, and per filter
    `by_speed` (per human speed, in `human_speeds` order, `{"human_speed": v, "table":
    ...}`: per metric of :data:`COMPARE_ROWS` a count or mean, std, min, max and n over
    that speed's runs), every run's metrics (`seed`, `human_speed`, then the metrics of
    :func:`~fscbf.studies.hospital.measure`; `{"seed": s, "human_speed": v, "failed":
    true}` for a run of a batch that failed twice; speed-major), the wall time (s,
    batched, compilation included), per simulated second per run, and the FS settings.
    :meth:`rows` is the summary: one row per speed and controller."""

    JSON = "compare.json"
    MARKDOWN = "compare.md"

    runs: int
    seeds: tuple[int, ...]
    human_speeds: tuple[float, ...]
    dt: float
    horizon: float
    on_infeasible: str
    controllers: dict[str, dict[str, Any]]

    def rows(self) -> list[dict[str, Any]]:
        """The summary (:func:`summary_rows`): per human speed and controller, the cells of
        :data:`SPEED_COLUMNS`."""
        return summary_rows(self.to_json())

    def to_markdown(self) -> str:
        return _compare_markdown(self.to_json())


def compare(
    sc: HospitalScenario,
    out: str | os.PathLike,
    *,
    runs: int = 20,
    seed: int = 0,
    controllers: Sequence[str] = PAPER_FILTERS,
    chunk: int = 4,
    progress: Callable[[str, int, int], None] | None = None,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
    human_speeds: Sequence[float] | None = None,
) -> HospitalComparison:
    """Both filters over `runs` scenes of scenario `sc` (the humans of seeds
    `seed .. seed + runs - 1`) at each of the humans' desired speeds `human_speeds` (m/s,
    default the scenario's `humans.desired_speed`; the same routes and starts at every
    speed, :func:`~fscbf.studies.hospital.with_human_speed`), each filter one
    :func:`fscbf.sim.sweep` over all `len(human_speeds) * runs` scenes (chunks of `chunk`
    runs, on `backend`: `"local"` or `"ray"` at `address`); writes `compare.json`
    (per-run metrics and the table) and `compare.md` under `out`, all or none. Finished
    chunks are kept in `out/.chunks/<controller>/` until the files are written;
    `resume=True` runs only the chunks missing there (see :func:`fscbf.sim.sweep`). Runs
    of a batch that failed twice read `{"seed": s, "failed": true}` and stay out of the
    table."""
    count("runs", runs, 1)
    count("seed", seed, 0)
    v_h = speeds((sc.humans.desired_speed,) if human_speeds is None else human_speeds)
    check_backend(backend, address)
    for name in controllers:
        controller_class(name)
    say = progress or (lambda s, i, n: None)
    check_out(out)
    first = build(sc, seed=seed)
    setups = [first]
    for s in range(seed + 1, seed + runs):
        checkpoint(setups[-1])  # a Ctrl-C under the CLI stops between scenes
        setups.append(build(first.sc, seed=s, grid=first.map, route=first.path))
        say("humans", len(setups), runs)
    scenes = [with_human_speed(s, v) for v in v_h for s in setups]  # speed-major
    walkers, env = stack_scenes(scenes)
    total = len(scenes)
    table = ParameterTable.grid(run=np.arange(total))
    seeds = list(range(seed, seed + runs))
    keys = [(s, v) for v in v_h for s in seeds]
    chunks = Path(out) / CHUNKS
    entries: dict[str, dict[str, Any]] = {}
    for name in controllers:
        ctrl = controller(first, name)
        m = batch(first, ctrl, record=False)
        m = eqx.tree_at(lambda b: (b.scene.walkers, b.env), m, (walkers, env))
        r = sweep(
            one_run,
            m,
            table,
            horizon=first.horizon,
            measure=measure,
            chunk=min(chunk, total),
            progress=lambda i, n, name=name: say(name, i, n),
            backend=backend,
            address=address,
            checkpoint_dir=chunks / name,
            resume=resume,
        )
        per_run = [
            {"seed": s, "human_speed": v, "failed": True}
            if r.failed[i]
            else {
                "seed": s,
                "human_speed": v,
                **scalars({k: a[i] for k, a in r.metrics.items() if k != "min_h"}),
            }
            for i, (s, v) in enumerate(keys)
        ]
        by_speed = [
            {"human_speed": v, "table": _summarise(r, slice(i * runs, (i + 1) * runs))}
            for i, v in enumerate(v_h)
        ]
        entries[name] = {
            "by_speed": by_speed,
            "runs": per_run,
            "wall_s": r.wall_s,
            "wall_s_per_sim_s": r.wall_s / (total * first.steps * sc.dt),
            **fs_settings(ctrl),
        }
    result = HospitalComparison(
        **header(first),
        runs=runs,
        seeds=tuple(seeds),
        human_speeds=v_h,
        dt=sc.dt,
        horizon=first.horizon,
        on_infeasible=sc.on_infeasible,
        controllers=entries,
    )
    result.write(out)
    shutil.rmtree(chunks, ignore_errors=True)  # the result set is whole: no more resuming
    return result
