"""Paper case study 3 over seeds: both filters on `R` scenes of the hospital (the humans of
seeds `seed .. seed + R - 1`), each filter one :func:`fscbf.sim.sweep` of the hospital
study's :func:`~fscbf.studies.hospital.one_run` and :func:`~fscbf.studies.hospital.measure`
over the stacked scenes; the metrics table as :class:`HospitalComparison` (`compare.json`,
`compare.md`)."""

from __future__ import annotations

import dataclasses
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
from ..controllers import CONTROLLERS, controller_class
from ..navigation import Walkers
from ..scene import Env
from ..sim import ParameterTable, SweepResult, check_backend, sweep
from ._results import check_out
from ._scenario import HospitalScenario
from ._study import CHUNKS, count, fs_settings, scalars
from .hospital import SceneResult, Setup, batch, build, controller, header, measure, one_run

__all__ = ["HospitalComparison", "compare", "stack_scenes"]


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
    for metric, _ in COMPARE_ROWS:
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


@dataclasses.dataclass(frozen=True, kw_only=True)
class HospitalComparison(SceneResult):
    """`fscbf hospital compare`: the scene (:class:`~fscbf.studies.hospital.SceneResult`), the
    `runs` and their `seeds`, the step `dt` (s), `horizon` (s) and policy, and per filter
    the `table` (per metric of :data:`COMPARE_ROWS` a count or mean, std, min, max and n),
    every run's metrics (`{"seed": s, "failed": true}` for a run of a batch that failed
    twice), the wall time (s, batched, compilation included), per simulated second per
    run, and the FS settings."""

    JSON = "compare.json"
    MARKDOWN = "compare.md"

    runs: int
    seeds: tuple[int, ...]
    dt: float
    horizon: float
    on_infeasible: str
    controllers: dict[str, dict[str, Any]]

    def to_markdown(self) -> str:
        return _compare_markdown(self.to_json())


def compare(
    sc: HospitalScenario,
    out: str | os.PathLike,
    *,
    runs: int = 20,
    seed: int = 0,
    controllers: Sequence[str] = ("cbf-qp", "fs-cbf-qp"),
    chunk: int = 4,
    progress: Callable[[str, int, int], None] | None = None,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
) -> HospitalComparison:
    """Both filters over `runs` scenes of scenario `sc` (the humans of seeds
    `seed .. seed + runs - 1`), each filter one :func:`fscbf.sim.sweep` (chunks of `chunk`
    runs, on `backend`: `"local"` or `"ray"` at `address`); writes `compare.json`
    (per-run metrics and the table) and `compare.md` under `out`, all or none. Finished
    chunks are kept in `out/.chunks/<controller>/` until the files are written;
    `resume=True` runs only the chunks missing there (see :func:`fscbf.sim.sweep`). Runs
    of a batch that failed twice read `{"seed": s, "failed": true}` and stay out of the
    table."""
    count("runs", runs, 1)
    count("seed", seed, 0)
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
    walkers, env = stack_scenes(setups)
    table = ParameterTable.grid(run=np.arange(runs))
    seeds = list(range(seed, seed + runs))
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
            else {"seed": s, **scalars({k: v[i] for k, v in r.metrics.items() if k != "min_h"})}
            for i, s in enumerate(seeds)
        ]
        entries[name] = {
            "table": _summarise(r),
            "runs": per_run,
            "wall_s": r.wall_s,
            "wall_s_per_sim_s": r.wall_s / (runs * first.steps * sc.dt),
            **fs_settings(ctrl),
        }
    result = HospitalComparison(
        **header(first),
        runs=runs,
        seeds=tuple(seeds),
        dt=sc.dt,
        horizon=first.horizon,
        on_infeasible=sc.on_infeasible,
        controllers=entries,
    )
    result.write(out)
    shutil.rmtree(chunks, ignore_errors=True)  # the result set is whole: no more resuming
    return result
