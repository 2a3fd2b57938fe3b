"""`fscbf demo` and `fscbf crowd ...`: paper case study 2 (the crowd scene, Table 1)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.table import Table

from ..controllers import CONTROLLERS, PAPER_FILTERS, controller_names
from ..studies import CrowdRun, CrowdScenario, RowChoices, crowd, table1
from ._common import USAGE, console, error, fail, guarded, scenario, x64
from ._options import (
    Address,
    Backend,
    Chunk,
    ControllerList,
    Controllers,
    Method,
    Out,
    Resume,
    kinds,
)

app = typer.Typer(
    help="Paper case study 2: dynamic unicycle among social-force humans.", no_args_is_help=True
)

#: the scenario keys the options set, for naming the option of a bad value
OPTIONS = {
    "dt": "--dt",
    "nominal.k_v": "--k-v",
    "nominal.k_x": "--k-x",
    "fs.alpha_v": "--alpha-v",
    "fs.method": "--method",
    "snapshot_times": "--time",
    "kv_sweep.k_v": "--k-v",
}

Dt = Annotated[float | None, typer.Option(help="Time step (s).", show_default="the scenario's")]


def _rows(value: str) -> str:
    try:
        RowChoices.named(value)
    except ValueError as err:
        raise fail("--rows", str(err)) from None
    return value


Rows = Annotated[
    str,
    typer.Option(
        callback=_rows,
        metavar="ROWS",
        help="Barrier rows: `exact` (the library's; default), or the authors' prototype's"
        " approximations (reproduces it; not safe): `prototype` (all of them; with --dt 0.03"
        " the prototype's setting), one switch (human_motion, half_term, frozen_zones,"
        " humans_first) or `prototype-<switch>` (all but that one).",
    ),
]
ScenarioFile = Annotated[
    Path | None,
    typer.Option(
        "--scenario",
        help="Scenario TOML file, or a built-in variant by name: `crowd` (the authors' scene,"
        " the default) or `crowd_walking` (humans already walking); `fscbf scenarios crowd`"
        " prints the built-in one.",
    ),
]


def print_run(title: str, res: CrowdRun) -> None:
    table = Table(title=title)
    cols = ("run_time_s", "end", "final_distance_to_goal", "min_barrier_value")
    table.add_column("controller")
    for col in cols:
        table.add_column(col, justify="right")
    for name, d in res.controllers.items():
        cells = (getattr(d, c) for c in cols)
        table.add_row(
            CONTROLLERS[name].label,
            *(f"{v:.4g}" if isinstance(v, float) else str(v) for v in cells),
        )
    console.print(table)
    for k, v in res.figures.items():
        console.print(f"{k}: {v}")


@guarded
def demo(
    out: Out = Path("results/demo"),
    animate: Annotated[bool, typer.Option(help="Also write GIF animations.")] = True,
) -> None:
    """The crowd scene (paper Fig. 5) for k_v = 2.5 under the CBF-QP and the FS-CBF-QP:
    figures, animations and a summary."""
    sc = scenario(CrowdScenario, None, OPTIONS, nominal={"k_v": 2.5})
    x64(True)
    print_run("fscbf demo: crowd scene, k_v = 2.5", crowd.run(sc, out, animate=animate))


@app.command("run")
@guarded
def crowd_run(
    out: Out = Path("results/crowd"),
    controller: Controllers = "both",
    k_v: Annotated[
        float | None,
        typer.Option(help="Nominal speed gain k_v (1/s).", show_default="the scenario's"),
    ] = None,
    k_x: Annotated[
        float | None,
        typer.Option(help="Nominal position gain k_x (1/s).", show_default="the scenario's"),
    ] = None,
    alpha_v: Annotated[
        float | None,
        typer.Option(help="FS barrier gain alpha_V (1/s).", show_default="the scenario's"),
    ] = None,
    method: Method = None,
    dt: Dt = None,
    table_scene: Annotated[
        int | None,
        typer.Option(
            help="Draw start and gains from this Table 1 scene (1-3).",
            show_default="the scenario's start and gains",
        ),
    ] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the --table-scene draw.")] = 0,
    animate: Annotated[bool, typer.Option(help="Also write GIF animations.")] = True,
    time: Annotated[
        list[float] | None,
        typer.Option(
            metavar="SECONDS",
            help="Times of the polygon panels (s; repeatable).",
            show_default="the scenario's snapshot_times",
        ),
    ] = None,
    rows: Rows = "exact",
    scenario_file: ScenarioFile = None,
) -> None:
    """One rollout per controller: paths, feasible polygons, volume, animation, and the
    safety by true geometry (smallest distances, intrusions)."""
    sc = scenario(
        CrowdScenario,
        scenario_file,
        OPTIONS,
        dt=dt,
        nominal={"k_v": k_v, "k_x": k_x},
        fs={"method": method, "alpha_v": alpha_v},
        snapshot_times=time or None,
    )
    x64(True)
    res = crowd.run(
        sc,
        out,
        controllers=kinds(controller),
        table_scene=table_scene,
        seed=seed,
        animate=animate,
        rows=rows,
    )
    print_run("crowd run", res)


@app.command("table1")
@guarded
def crowd_table1(
    out: Out = Path("results/table1"),
    samples: Annotated[int, typer.Option(min=1, help="Samples per scene.")] = 100,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the samples.")] = 0,
    method: Method = None,
    dt: Dt = None,
    chunk: Chunk = 32,
    rows: Rows = "exact",
    scenario_file: ScenarioFile = None,
    backend: Backend = "local",
    address: Address = None,
    resume: Resume = False,
    controllers: ControllerList = "cbf-qp,fs-cbf-qp",
) -> None:
    """Table 1: run times of the CBF-QP and the FS-CBF-QP (or --controllers) over sampled
    starts and gains, with intrusion rates and smallest distances, for the scenario's
    \\[table1] alpha_V set (built-in: 0.8, 1 and 2, the paper's) and scenes (1-3); writes
    table1.json, table1.md and samples.csv to --out (default results/table1). Finished
    batches wait in OUT/.chunks/ until then (--resume continues an interrupted run)."""
    from rich.progress import Progress

    from ..sim import check_backend

    check_backend(backend, address)
    sc = scenario(CrowdScenario, scenario_file, OPTIONS, dt=dt, fs={"method": method})
    x64(True)
    with Progress(console=console) as bar:
        task = bar.add_task("Table 1", total=len(sc.table1.scenes))

        def tick(msg: str) -> None:
            bar.update(task, description=f"Table 1: {msg}", advance=1)

        res = table1.table1(
            sc,
            out,
            samples=samples,
            seed=seed,
            chunk=chunk,
            rows=rows,
            progress=tick,
            backend=backend,
            address=address,
            resume=resume,
            controllers=controller_names(controllers),
        )
        bar.update(task, completed=len(sc.table1.scenes))
    console.print(res.to_markdown())
    console.print(
        f"wrote {out / res.JSON}, {out / res.MARKDOWN}, {out / res.CSV} in {res.wall_s:.1f} s"
    )


@app.command("ablation")
@guarded
def crowd_ablation(
    out: Out = Path("results/ablation"),
    samples: Annotated[int, typer.Option(min=1, help="Samples per scene.")] = 30,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the samples.")] = 0,
    method: Method = None,
    dt: Dt = None,
    chunk: Chunk = 32,
    variant: Annotated[
        list[str] | None,
        typer.Option(
            metavar="VARIANT",
            help="Only these variants (repeatable; default all): exact, human_motion,"
            " half_term, frozen_zones, humans_first, prototype, prototype-<switch>.",
        ),
    ] = None,
    scenario_file: ScenarioFile = None,
) -> None:
    """Table 1 explained: from the exact rows to the authors' prototype one choice at a
    time, and each choice removed from it; T1, T2 and intrusion rates per variant and
    scene; writes ablation.json, ablation.md."""
    for v in variant or ():
        try:
            RowChoices.named(v)
        except ValueError as err:
            raise fail("--variant", str(err)) from None
    sc = scenario(CrowdScenario, scenario_file, OPTIONS, dt=dt, fs={"method": method})
    x64(True)
    variants = tuple(variant) if variant else table1.ablation_variants()
    with console.status("ablation") as status:
        res = table1.ablation(
            sc,
            out,
            samples=samples,
            seed=seed,
            chunk=chunk,
            variants=variants,
            progress=lambda msg: status.update(f"ablation: {msg}"),
        )
    console.print(res.to_markdown())
    console.print(f"wrote {out / res.JSON}, {out / res.MARKDOWN} in {res.wall_s:.1f} s")


@app.command("kv-sweep")
@guarded
def crowd_kv_sweep(
    out: Out = Path("results/kv_sweep"),
    k_v: Annotated[
        list[float] | None,
        typer.Option(
            metavar="K_V",
            help="Gains k_v (1/s; repeatable).",
            show_default="the scenario's \\[kv_sweep] k_v, built-in 1, 1.5, 2.5",
        ),
    ] = None,
    method: Method = None,
    dt: Dt = None,
    scenario_file: ScenarioFile = None,
) -> None:
    """Fig. 5 a-b: both controllers for the scenario's gains k_v (built-in 1, 1.5, 2.5) or
    the given ones."""
    sc = scenario(
        CrowdScenario,
        scenario_file,
        OPTIONS,
        dt=dt,
        fs={"method": method},
        kv_sweep={"k_v": k_v or None},
    )
    x64(True)
    res = crowd.kv_sweep(sc, out)
    table = Table(title="k_v sweep")
    for col in ("controller", "k_v", "run_time_s", "end"):
        table.add_column(col)
    for r in res.runs:
        table.add_row(CONTROLLERS[r.controller].label, f"{r.k_v:g}", f"{r.run_time_s:.2f}", r.end)
    console.print(table)
    console.print(f"figure: {res.figure}")


@app.command("tune")
@guarded
def crowd_tune(
    out: Out = Path("results/tune"),
    controller: Annotated[
        Literal[PAPER_FILTERS],  # type: ignore[valid-type]
        typer.Option(help="The filter whose gains are tuned."),
    ] = "fs-cbf-qp",
    method: Annotated[
        list[str] | None,
        typer.Option(
            metavar="grad|cmaes|random",
            help="grad (Adam through the rollout), cmaes or random; repeat for several.",
            show_default="grad",
        ),
    ] = None,
    budget: Annotated[
        float, typer.Option(min=1, help="Rollout-equivalents per method (a value rollout: 1).")
    ] = 400.0,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the draws and the optimiser.")] = 0,
    train: Annotated[int, typer.Option(min=1, help="Training draws.")] = 8,
    heldout: Annotated[int, typer.Option(min=2, help="Held-out draws.")] = 32,
    table_scene: Annotated[int, typer.Option(help="The Table 1 scene the draws come from.")] = 3,
    progress_weight: Annotated[
        float, typer.Option(min=0, help="s/m: the final distance's weight in the objective.")
    ] = 1.0,
    safety_weight: Annotated[
        float,
        typer.Option(
            min=0, help="s per intrusion: the intrusion rate's weight (0: survival and progress)."
        ),
    ] = 0.0,
    cvar: Annotated[
        float,
        typer.Option(min=0, max=1, help="T as the mean of the worst fraction (1: the mean)."),
    ] = 1.0,
    compare: Annotated[
        bool,
        typer.Option(
            "--compare", help="Every method for both controllers over --seeds optimiser seeds."
        ),
    ] = False,
    seeds: Annotated[int, typer.Option(min=1, help="Optimiser seeds of --compare.")] = 5,
    dt: Dt = None,
    scenario_file: ScenarioFile = None,
) -> None:
    """Tune the class-K gains (and the FS-CBF-QP's alpha_V) against CMA-ES and random
    search on one budget: tune.json, tune.md and tune.png (--compare: compare.json,
    compare.md, tune.png) in --out, with the held-out time to infeasibility, intrusions
    and time to goal of the paper's gains and every method's."""
    import importlib.util

    from rich.progress import Progress

    from ..studies import crowd_tune

    methods = method or ["grad"]
    used = set(crowd_tune.METHODS) if compare else set(methods)
    missing = [
        p
        for m, p in (("grad", "optax"), ("cmaes", "cmaes"))
        if m in used and importlib.util.find_spec(p) is None
    ]
    if missing:
        raise error(f"needs {', '.join(missing)}: pip install 'fscbf[tune]'", USAGE)
    for m in methods:
        if m not in crowd_tune.METHODS:
            raise fail("--method", f"one of {', '.join(crowd_tune.METHODS)}; got {m!r}")
    if compare and method:
        raise fail("--method", "--compare runs every method; leave --method out")
    if len(set(methods)) != len(methods):
        raise fail("--method", f"each method once; got {', '.join(methods)}")
    if budget < train:
        raise fail("--budget", f"at least the training draws ({train}); got {budget:g}")
    sc = scenario(CrowdScenario, scenario_file, OPTIONS, dt=dt)
    if table_scene not in {s.scene for s in sc.table1.scenes}:
        scenes = ", ".join(str(s.scene) for s in sc.table1.scenes)
        raise fail("--table-scene", f"one of {scenes}; got {table_scene}")
    x64(True)
    with Progress(console=console) as bar:
        tasks: dict[str, int] = {}

        def tick(what: str, spent: float, total: float) -> None:
            if what not in tasks:
                tasks[what] = bar.add_task(what, total=total)
            bar.update(tasks[what], completed=spent)

        common = dict(
            train=train,
            heldout=heldout,
            scene=table_scene,
            progress_weight=progress_weight,
            safety_weight=safety_weight,
            cvar=cvar,
            budget=budget,
            progress=tick,
        )
        if compare:
            res = crowd_tune.compare(sc, out, seeds=seeds, seed=seed, **common)
        else:
            res = crowd_tune.tune(
                sc, out, controller=controller, methods=methods, seed=seed, **common
            )
    console.print(res.to_markdown())
    console.print(f"wrote {out / res.JSON}, {out / res.MARKDOWN}, {out / 'tune.png'}")
