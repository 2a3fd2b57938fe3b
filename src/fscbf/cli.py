"""The `fscbf` command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from .studies import CrowdScenario, ThreeCirclesScenario

app = typer.Typer(
    help="fscbf: feasible-space control barrier functions. Case studies, demo and benchmarks.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()


def _version(value: bool) -> None:
    if value:
        from . import __version__

        console.print(f"fscbf {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show version.")
    ] = False,
) -> None:
    """fscbf command line."""


def _x64(enable: bool) -> None:
    # the CLI is an application and may choose the precision (the library never does):
    # the studies run in float64 like the tests
    import jax

    jax.config.update("jax_enable_x64", enable)


def _scenario(schema: type, path: Path | None) -> Any:
    """The scenario, or a usage error naming the file, key and problem."""
    from .studies import ScenarioError

    try:
        return schema.load(path)
    except ScenarioError as err:
        raise typer.BadParameter(str(err), param_hint="--scenario") from None


def _print_summary(title: str, summary: dict) -> None:
    table = Table(title=title)
    table.add_column("controller")
    for col in ("run_time_s", "end", "final_distance_to_goal", "min_barrier_value"):
        table.add_column(col, justify="right")
    from .controllers import CONTROLLERS

    for name, d in summary["controllers"].items():
        table.add_row(
            CONTROLLERS[name].label,
            *(
                f"{d[c]:.4g}" if isinstance(d[c], float) else str(d[c])
                for c in ("run_time_s", "end", "final_distance_to_goal", "min_barrier_value")
            ),
        )
    console.print(table)
    for k, v in summary["figures"].items():
        console.print(f"{k}: {v}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("results/demo"),
    animate: Annotated[bool, typer.Option(help="Also write GIF animations.")] = True,
) -> None:
    """The crowd scene (paper Fig. 5) for k_v = 2.5 under the CBF-QP and the FS-CBF-QP:
    figures, animations and a summary."""
    from .studies import crowd as study

    _x64(True)
    summary = study.run(out, k_v=2.5, animate=animate)
    _print_summary("fscbf demo: crowd scene, k_v = 2.5", summary)


crowd_app = typer.Typer(
    help="Paper case study 2: dynamic unicycle among social-force humans.", no_args_is_help=True
)
app.add_typer(crowd_app, name="crowd")

Controllers = Annotated[str, typer.Option(help="'cbf-qp', 'fs-cbf-qp' or 'both'.")]
Method = Annotated[
    str | None, typer.Option(help="FS volume estimator: ellipsoid, chebyshev, exact, smooth.")
]


def _positive(value: float | None) -> float | None:
    if value is not None and not (value > 0 and value < float("inf")):
        raise typer.BadParameter(f"must be a positive finite time step (s); got {value}")
    return value


Dt = Annotated[
    float | None,
    typer.Option(callback=_positive, help="Time step (s); default the scenario's 0.01."),
]
Scenario = Annotated[Path | None, typer.Option(help="Scenario TOML (default: built-in).")]


@crowd_app.command("run")
def crowd_run(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("results/crowd"),
    controller: Controllers = "both",
    k_v: Annotated[float | None, typer.Option(help="Nominal speed gain k_v.")] = None,
    k_x: Annotated[float | None, typer.Option(help="Nominal position gain k_x.")] = None,
    alpha_v: Annotated[float | None, typer.Option(help="FS barrier gain alpha_V.")] = None,
    method: Method = None,
    dt: Dt = None,
    table_scene: Annotated[
        int | None, typer.Option(help="Draw start and gains from this Table 1 scene (1-3).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the --table-scene draw.")] = 0,
    animate: Annotated[bool, typer.Option(help="Also write GIF animations.")] = True,
    time: Annotated[
        list[float] | None, typer.Option(help="Times of the polygon panels (repeatable).")
    ] = None,
    scenario: Scenario = None,
) -> None:
    """One rollout per controller: paths, feasible polygons, volume, animation."""
    from .controllers import CONTROLLERS
    from .studies import crowd as study

    kinds = {"both": tuple(CONTROLLERS), **{name: (name,) for name in CONTROLLERS}}
    if controller not in kinds:
        raise typer.BadParameter(
            f"must be one of {sorted(kinds)}; got {controller!r}", param_hint="--controller"
        )
    _scenario(CrowdScenario, scenario)
    _x64(True)
    summary = study.run(
        out,
        controllers=kinds[controller],
        k_v=k_v,
        k_x=k_x,
        method=method,
        alpha_v=alpha_v,
        dt=dt,
        table_scene=table_scene,
        seed=seed,
        animate=animate,
        times=time,
        scenario=scenario,
    )
    _print_summary("crowd run", summary)


@crowd_app.command("table1")
def crowd_table1(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("results/table1"),
    samples: Annotated[int, typer.Option(min=1, help="Samples per scene.")] = 100,
    seed: Annotated[int, typer.Option(help="Seed of the samples.")] = 0,
    method: Method = None,
    dt: Dt = None,
    scenario: Scenario = None,
) -> None:
    """Table 1: run times of the CBF-QP and the FS-CBF-QP (alpha_V 0.8, 1, 2) over
    sampled starts and gains; writes table1.json, table1.md, samples.csv."""
    from rich.progress import Progress

    from .studies import crowd as study

    _x64(True)
    with Progress(console=console) as bar:
        sc = _scenario(CrowdScenario, scenario)
        task = bar.add_task("Table 1", total=len(sc.table1.scenes))

        def tick(msg: str) -> None:
            bar.update(task, description=f"Table 1: {msg}", advance=1)

        res = study.table1(
            out,
            samples=samples,
            seed=seed,
            dt=dt,
            method=method,
            scenario=scenario,
            progress=tick,
        )
        bar.update(task, completed=len(sc.table1.scenes))
    console.print((out / "table1.md").read_text())
    console.print(
        f"wrote {out / 'table1.json'}, {out / 'table1.md'}, {out / 'samples.csv'} "
        f"in {res['wall_s']:.1f} s"
    )


@crowd_app.command("kv-sweep")
def crowd_kv_sweep(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("results/kv_sweep"),
    k_v: Annotated[list[float] | None, typer.Option(help="Gains (repeatable).")] = None,
    method: Method = None,
    dt: Dt = None,
    scenario: Scenario = None,
) -> None:
    """Fig. 5 a-b: both controllers for k_v in {1, 1.5, 2.5} (or the given ones)."""
    from .studies import crowd as study

    _scenario(CrowdScenario, scenario)
    _x64(True)
    res = study.kv_sweep(
        out,
        k_vs=tuple(k_v or (1.0, 1.5, 2.5)),
        method=method,
        dt=dt,
        scenario=scenario,
    )
    table = Table(title="k_v sweep")
    for col in ("controller", "k_v", "run_time_s", "end"):
        table.add_column(col)
    from .controllers import CONTROLLERS

    for r in res["runs"]:
        table.add_row(
            CONTROLLERS[r["controller"]].label, f"{r['k_v']:g}", f"{r['run_time_s']:.2f}", r["end"]
        )
    console.print(table)
    console.print(f"figure: {res['figure']}")


@app.command("three-circles")
def three_circles_cmd(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("results/three_circles"),
    scenario: Annotated[
        Path | None, typer.Option(help="Scenario TOML (default: built-in three circles).")
    ] = None,
) -> None:
    """Single integrator crossing three circles under the CBF-QP (paper Fig. 3); writes a
    figure and a summary."""
    from .studies import three_circles

    _scenario(ThreeCirclesScenario, scenario)
    summary = three_circles.run(out, scenario)
    table = Table(title="three circles: CBF-QP, single integrator")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for k, v in summary.items():
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    console.print(table)
