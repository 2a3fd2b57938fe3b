"""Paper Table 1 (section V-B) and its ablation: the crowd scene's run times under the
CBF-QP and the FS-CBF-QP over sampled starts and gains, with the safety of every run.

Both are :func:`fscbf.sim.sweep` s of the crowd study (:func:`~fscbf.studies.crowd.one_run`
and :func:`~fscbf.studies.crowd.measure`) over the scenario's `[table1]` scenes:
:func:`table1` for each `alpha_V` of the table (:class:`Table1Result`), :func:`ablation`
from the exact rows to the authors' prototype one choice at a time
(:class:`AblationResult`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..controllers import CONTROLLERS, PAPER_FILTERS, AbstractFilter, controller_names
from ..sim import ParameterTable, SweepResult, check_backend, sweep
from ._prototype import SWITCHES, RowChoices
from ._results import check_out
from ._scenario import CrowdScenario, PaperTimes, Table1Scene
from ._study import CHUNKS, Result, count, json_value, not_in_json
from .crowd import SAFETY, Setup, batch, build, controller, measure, one_run, table1_draws
from .crowd import steps as crowd_steps

__all__ = [
    "FS_CONTROLLERS",
    "PARAMS",
    "TABLE1_CHUNK",
    "AblationResult",
    "Table1Result",
    "ablation",
    "ablation_variants",
    "table1",
]

#: the sampled quantities of Table 1, in column order
PARAMS = Table1Scene.PARAMS

#: samples per vmapped batch of :func:`table1`: about half a second of the FS-CBF-QP at
#: dt = 0.01 on two CPU cores, so a Ctrl-C stops soon. XLA may round another batch shape
#: differently (see :mod:`fscbf.sim`), so `table1.json` records it.
TABLE1_CHUNK = 32

#: the filters with an FS row: one column of Table 1 per `alpha_V`
FS_CONTROLLERS = ("fs-cbf-qp", "fs-cbf-mpc")

#: the columns of `samples.csv`
CSV_COLUMNS = ("scene", "sample", *PARAMS, "controller", "alpha_v", "T", "end", "min_h", *SAFETY)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Table1Result(Result):
    """`fscbf crowd table1`: per scene (`scenes`, in `table1.json`'s layout: the draws'
    `stream` and `ranges`, `"cbf-qp"` and per `alpha_v` `"fs-cbf-qp"` statistics of the
    run time `T` (mean, std, n, failed batches) and the safety (intrusion rate, smallest
    distances)), the settings, the wall time `wall_s` (s), per scene each sweep's
    milliseconds per robot-step `ms_per_step` (batched, compilation included where the
    sweep compiled; keyed as the sweeps: `"cbf-qp"`, `"fs-cbf-qp/<alpha_V>"`, ...) and
    every run as `samples`
    (`samples.csv`, columns :data:`CSV_COLUMNS`); `papers` the paper's times per scene
    for the Markdown (not in the JSON)."""

    JSON = "table1.json"
    MARKDOWN = "table1.md"
    CSV = "samples.csv"

    scenario: str
    rows: str
    seed: int
    samples: int
    dt: float
    horizon: float
    volume_method: str
    chunk: int
    scenes: tuple[dict[str, Any], ...]
    wall_s: float
    ms_per_step: tuple[dict[str, Any], ...] = ()
    sample_rows: tuple[tuple[str, ...], ...] = not_in_json(tuple)
    papers: tuple[PaperTimes | None, ...] = not_in_json(tuple)

    def to_markdown(self) -> str:
        papers = self.papers or (None,) * len(self.scenes)
        return _table1_markdown(self.to_json(), list(papers))

    def files(self) -> dict[str, str]:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(CSV_COLUMNS)
        w.writerows(self.sample_rows)
        return {**super().files(), self.CSV: buf.getvalue()}

    @classmethod
    def load(cls, path: str | Path) -> Table1Result:
        """The result in folder `path` (its JSON and, when there, `samples.csv`); the
        paper's times are the scenario's, not the files': they stay empty."""
        res = super().load(path)
        p = Path(path)
        csv_path = (p if p.is_dir() else p.parent) / cls.CSV
        if csv_path.exists():
            with open(csv_path, newline="") as f:
                rows = tuple(tuple(r) for r in list(csv.reader(f))[1:])
            res = dataclasses.replace(res, sample_rows=rows)
        return res


def _table1_markdown(res: dict[str, Any], papers: list[PaperTimes | None]) -> str:
    lines = [
        f"# Table 1 (fscbf): {res['samples']} samples per scene, seed {res['seed']}, "
        f"dt = {res['dt']} s, horizon {res['horizon']} s, volume `{res['volume_method']}`, "
        f"scenario `{res['scenario']}`, rows `{res['rows']}`",
        "",
    ]
    names = [k for k in res["scenes"][0] if k in CONTROLLERS] if res["scenes"] else []
    if "cbf-qp" in names and "fs-cbf-qp" in names:
        lines += _paper_table(res, papers)
    if set(names) - {"cbf-qp", "fs-cbf-qp"}:
        lines += _every_controller_table(res, names, res.get("ms_per_step") or [])
    lines += ["", f"Wall time of the batch runs: {res['wall_s']:.1f} s (incl. compilation)."]
    return "\n".join(lines) + "\n"


def _paper_table(res: dict[str, Any], papers: list[PaperTimes | None]) -> list[str]:
    lines = [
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
    return lines


def _every_controller_table(
    res: dict[str, Any], names: list[str], timings: list[dict[str, Any]]
) -> list[str]:
    """Every controller's row per scene: T, intrusions, smallest distances, the MPC
    filters' relaxation, milliseconds per robot-step of the batched sweep."""
    lines = [
        "",
        "Every controller: mean (std) run time T (s, to the first step whose U_c(x) is empty),"
        " the share of runs with an intrusion, the smallest distance to a human (mean over"
        " runs, m), the MPC filters' largest knot relaxation (mean / max over runs; 0: every"
        " predicted knot's rows held), and the batched sweep's milliseconds per robot-step"
        " (scene 1 includes compilation).",
        "",
        "| scene | controller | alpha_V | T (s) | intrusions | min d_human (m) | relaxation"
        " | relaxed steps | ms/step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    ms_of = {t["scene"]: t for t in timings}
    for s in res["scenes"]:
        for name in names:
            entries = s[name] if isinstance(s[name], list) else [s[name]]
            for e in entries:
                key = name if "alpha_v" not in e else f"{name}/{e['alpha_v']}"
                rel = e.get("relaxation")
                rel_cell = "-" if rel is None else f"{rel['mean']:.3g} / {rel['max']:.3g}"
                steps_cell = "-" if rel is None else f"{rel['steps']:.1f}"
                dh = e.get("min_distance_humans")
                dh_cell = "-" if dh is None or dh["mean"] is None else f"{dh['mean']:.2f}"
                ms = ms_of.get(s["scene"], {}).get(key)
                lines.append(
                    f"| {s['scene']} | {CONTROLLERS[name].label} | {e.get('alpha_v', '-')} "
                    f"| {_time_cell(e)} | {_rate_cell(e)} | {dh_cell} | {rel_cell} | {steps_cell} "
                    f"| {'-' if ms is None else f'{ms:.3f}'} |"
                )
    return lines


def _time_cell(e: dict[str, Any]) -> str:
    """`mean (std)`, and how many runs have no result (a failed batch), if any."""
    cell = "-" if e["mean"] is None else f"{e['mean']:.2f} ({e['std']:.2f})"
    return f"{cell}, {e['failed']} failed" if e.get("failed") else cell


def _rate_cell(e: dict[str, Any]) -> str:
    return "-" if e["intrusion_rate"] is None else f"{e['intrusion_rate']:.0%}"


def _table1_stats(r: SweepResult) -> dict[str, Any]:
    """`T`'s mean, std and n, with the safety beside it: the fraction of runs with an
    intrusion and the smallest distances to humans and zones (mean and min over runs);
    over the runs with a result (`failed`: how many chunk failures left none, if any);
    for a filter with a horizon the knots' largest relaxation (mean and max over runs, up
    to `T`)."""
    out: dict[str, Any] = dict(r.stats())
    ok = ~r.failed
    out["intrusion_rate"] = json_value(np.mean(r.metrics["intrusion"][ok])) if ok.any() else None
    for q in ("min_distance_humans", "min_distance_zones"):
        v = np.asarray(r.metrics[q])[ok]
        out[q] = (
            {"mean": json_value(np.mean(v)), "min": json_value(np.min(v))} if ok.any() else None
        )
    relax = np.asarray(r.metrics["relaxation"])[ok]
    if ok.any() and np.any(np.isfinite(relax)):  # a filter with a horizon
        out["relaxation"] = {
            "mean": json_value(np.nanmean(relax)),
            "max": json_value(np.nanmax(relax)),
            "steps": json_value(np.mean(np.asarray(r.metrics["relaxed_steps"])[ok])),
        }
    out["mean"] = json_value(out["mean"])
    return out


def _csv_value(v: Any) -> str:
    return "" if not np.isfinite(v) else f"{float(v):.6g}"


def _controllers(
    setup: Setup,
    sc: CrowdScenario,
    method: str,
    rows: str,
    controllers: Sequence[str] = PAPER_FILTERS,
) -> dict[str, AbstractFilter]:
    """Table 1's filters by key, in `controllers`' order: `"<name>"` for a filter without an
    FS row, `"<name>/<alpha_V>"` for each alpha_V of one with (`"fs-cbf-qp"`,
    `"fs-cbf-mpc"`)."""
    runs: dict[str, AbstractFilter] = {}
    for name in controllers:
        if name not in FS_CONTROLLERS:
            runs[name] = controller(setup, name, rows=rows)
            continue
        for a in sc.table1.alpha_v:
            runs[f"{name}/{a}"] = controller(
                setup, name, alpha_v=a, method=method, compute_radius=False, rows=rows
            )
    return runs


def _sweeps(
    setup: Setup,
    runs: dict[str, AbstractFilter],
    draws: ParameterTable,
    chunk: int,
    rows: str,
    *,
    chunks_dir: Path | None = None,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
) -> tuple[dict[str, SweepResult], dict[str, float]]:
    """Every filter of `runs` over the same draws, with the safety metrics, and each
    sweep's wall time (s); with `chunks_dir`, each sweep's chunks are checkpointed in its
    own subfolder (the key, `/` as `-`)."""
    results: dict[str, SweepResult] = {}
    walls: dict[str, float] = {}
    for key, ctrl in runs.items():
        t0 = time.perf_counter()
        results[key] = sweep(
            one_run,
            batch(setup, ctrl, rows),
            draws,
            horizon=setup.sc.horizon,
            chunk=chunk,
            measure=measure,
            backend=backend,
            address=address,
            checkpoint_dir=None if chunks_dir is None else chunks_dir / key.replace("/", "-"),
            resume=resume,
        )
        walls[key] = time.perf_counter() - t0
    return results, walls


def table1(
    sc: CrowdScenario,
    out: str | Path,
    *,
    samples: int = 100,
    seed: int = 0,
    chunk: int = TABLE1_CHUNK,
    rows: str = "exact",
    progress: Callable[[str], None] | None = None,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
    controllers: Sequence[str] = PAPER_FILTERS,
) -> Table1Result:
    """Table 1 of scenario `sc`: for each scene, the same `samples` draws under each of
    `controllers` (default the CBF-QP and the FS-CBF-QP; the MPC filters with the
    scenario's `[mpc]`), those with an FS row (the scenario's `fs.method`) for each
    `table1.alpha_v`, each a
    :func:`fscbf.sim.sweep` in batches of `chunk` samples (a Ctrl-C under the CLI stops
    between batches), with the safety of every run (intrusions, smallest distances);
    `rows` as for :func:`~fscbf.studies.crowd.controller` (`"prototype"` reproduces the
    authors' prototype, not safe). Writes `table1.json`, `table1.md` and `samples.csv`
    under `out` (all or none).

    The batches run on `backend` (`"local"` or `"ray"` at `address`; see
    :func:`fscbf.sim.sweep`), and every finished batch is kept in `out/.chunks/`
    (`scene-<n>/<controller>/`) until the files are written, then the folder is removed;
    an interrupted or failed run leaves it, and `resume=True` runs only the batches
    missing there (a folder of other settings is a `ValueError`)."""
    count("chunk", chunk, 1)
    RowChoices.named(rows)
    check_backend(backend, address)
    controllers = controller_names(controllers)
    check_out(out)
    setup = build(sc)
    method = sc.fs.method
    runs = _controllers(setup, sc, method, rows, controllers)
    scenes = []
    timings: list[dict[str, Any]] = []
    lines = []
    # every draw first: a bad `samples` or `seed` fails before any computing
    tables = [table1_draws(spec, samples, seed) for spec in sc.table1.scenes]
    start = time.perf_counter()
    chunks = Path(out) / CHUNKS
    for spec, draws in zip(sc.table1.scenes, tables, strict=True):
        results, walls = _sweeps(
            setup,
            runs,
            draws,
            chunk,
            rows,
            chunks_dir=chunks / f"scene-{spec.scene}",
            backend=backend,
            address=address,
            resume=resume,
        )
        entry: dict[str, Any] = {
            "scene": spec.scene,
            "stream": [seed, *draws.stream],
            "ranges": {q: list(spec.ranges[q]) for q in PARAMS},
        }
        for name in controllers:
            if name not in FS_CONTROLLERS:
                entry[name] = _table1_stats(results[name])
            else:
                entry[name] = [
                    {"alpha_v": a, **_table1_stats(results[f"{name}/{a}"])}
                    for a in sc.table1.alpha_v
                ]
        scenes.append(entry)
        # timings beside the statistics, which a re-run reproduces exactly
        steps = samples * crowd_steps(sc)
        timings.append({"scene": spec.scene, **{k: 1e3 * w / steps for k, w in walls.items()}})
        for key, r in results.items():
            name, _, a = key.partition("/")
            ends = r.end_names()
            for i in range(samples):
                lines.append(
                    (
                        str(spec.scene),
                        str(i),
                        *(f"{v:.6g}" for v in draws.values[i]),
                        name,
                        a,
                        f"{r.T[i]:.6g}",
                        ends[i],
                        f"{r.metrics['min_h'][i]:.6g}",
                        *(_csv_value(r.metrics[q][i]) for q in SAFETY),
                    )
                )
        if progress is not None:
            progress(f"scene {spec.scene} done")
    result = Table1Result(
        scenario=sc.name,
        rows=rows,
        seed=seed,
        samples=samples,
        dt=sc.dt,
        horizon=sc.horizon,
        volume_method=method,
        chunk=chunk,
        scenes=tuple(scenes),
        wall_s=time.perf_counter() - start,
        ms_per_step=tuple(timings),
        sample_rows=tuple(lines),
        papers=tuple(s.paper for s in sc.table1.scenes),
    )
    result.write(out)
    shutil.rmtree(chunks, ignore_errors=True)  # the result set is whole: no more resuming
    return result


# ---------------------------------------------------------------- the ablation


def ablation_variants() -> tuple[str, ...]:
    """The ablation's variants in order: `exact`, each switch alone (from the default one
    choice at a time), `prototype` (all), and `prototype-<switch>` (each removed from it)."""
    return ("exact", *SWITCHES, "prototype", *(f"prototype-{s}" for s in SWITCHES))


@dataclasses.dataclass(frozen=True, kw_only=True)
class AblationResult(Result):
    """`fscbf crowd ablation`: per variant its row `choices` and per scene `"cbf-qp"` (T1)
    and `"fs-cbf-qp"` (T2 at `alpha_v`) statistics as in :class:`Table1Result`
    (`variants`, in `ablation.json`'s layout), the settings and the wall time (s);
    `papers` (scene -> the paper's times) for the Markdown, not in the JSON."""

    JSON = "ablation.json"
    MARKDOWN = "ablation.md"

    scenario: str
    seed: int
    samples: int
    dt: float
    horizon: float
    volume_method: str
    alpha_v: float
    chunk: int
    variants: dict[str, dict[str, Any]]
    wall_s: float
    table1_alpha_v: tuple[float, ...] = not_in_json(tuple)
    papers: dict[int, PaperTimes | None] = not_in_json(dict)  # noqa: RUF009 (a factory)

    def to_markdown(self) -> str:
        return _ablation_markdown(self.to_json(), self.papers, self.table1_alpha_v)


def ablation(
    sc: CrowdScenario,
    out: str | Path,
    *,
    samples: int = 30,
    seed: int = 0,
    chunk: int = TABLE1_CHUNK,
    variants: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> AblationResult:
    """The paper's Table 1 explained: every variant of :func:`ablation_variants` (default
    all) on the same draws per scene, with per scene `"cbf-qp"` (T1) and `"fs-cbf-qp"` (T2,
    at the scenario's `[fs] alpha_v`) as in `table1.json`: `T`'s mean, std and n, the
    intrusion rate and the smallest distances. Writes `ablation.json` and `ablation.md`
    under `out` (both or neither)."""
    count("chunk", chunk, 1)
    variants = tuple(ablation_variants() if variants is None else variants)
    for v in variants:
        RowChoices.named(v)
    check_out(out)
    setup = build(sc)
    method = sc.fs.method
    tables = [table1_draws(spec, samples, seed) for spec in sc.table1.scenes]
    entries: dict[str, dict[str, Any]] = {}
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
            r, _ = _sweeps(setup, runs, draws, chunk, v)
            scenes.append({"scene": spec.scene, **{k: _table1_stats(x) for k, x in r.items()}})
        entries[v] = {"choices": dataclasses.asdict(RowChoices.named(v)), "scenes": scenes}
        if progress is not None:
            progress(f"variant {v} done")
    result = AblationResult(
        scenario=sc.name,
        seed=seed,
        samples=samples,
        dt=sc.dt,
        horizon=sc.horizon,
        volume_method=method,
        alpha_v=sc.fs.alpha_v,
        chunk=chunk,
        variants=entries,
        wall_s=time.perf_counter() - start,
        table1_alpha_v=sc.table1.alpha_v,
        papers={s.scene: s.paper for s in sc.table1.scenes},
    )
    result.write(out)
    return result


def _ablation_markdown(
    res: dict[str, Any], papers: dict[int, PaperTimes | None], alpha_vs: tuple[float, ...]
) -> str:
    a_index = list(alpha_vs).index(res["alpha_v"]) if res["alpha_v"] in alpha_vs else None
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
