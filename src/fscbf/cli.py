"""The `fscbf` command line."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Any, Literal

import typer
from rich.console import Console
from rich.table import Table

from .bench import ENTRIES as BENCH_ENTRIES
from .studies import CrowdScenario, DubinsScenario, HospitalScenario, ThreeCirclesScenario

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


_DEBUG = {"on": False}


def cache_dir() -> Path:
    """Where the CLI keeps JAX's persistent compilation cache: `$FSCBF_CACHE_DIR`, else
    `$XDG_CACHE_HOME/fscbf/jax`, else `~/.cache/fscbf/jax`."""
    import os

    if os.environ.get("FSCBF_CACHE_DIR"):
        return Path(os.environ["FSCBF_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "fscbf" / "jax"


def _compilation_cache(enable: bool) -> None:
    # the CLI is an application and may configure JAX (the library never does): a second
    # run of a command loads its XLA programs from disk instead of compiling them again
    import os

    if not enable or os.environ.get("FSCBF_NO_CACHE", "") not in ("", "0"):
        return
    import jax

    if jax.config.jax_compilation_cache_dir:  # set by the user (JAX_COMPILATION_CACHE_DIR)
        return

    jax.config.update("jax_compilation_cache_dir", str(cache_dir()))
    # JAX's default skips programs that compile in under 1 s; keep them all (a warm
    # `crowd table1 --samples 2` took 6.2 s with every program, 6.7 s with those over 0.1 s)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show version.")
    ] = False,
    debug: Annotated[
        bool, typer.Option("--debug", help="Show the full traceback of an error.")
    ] = False,
    cache: Annotated[
        bool,
        typer.Option(
            "--cache/--no-cache",
            help="Keep compiled XLA programs on disk ($FSCBF_CACHE_DIR, default"
            " ~/.cache/fscbf/jax) so the next run skips their compilation; also off with"
            " FSCBF_NO_CACHE=1.",
        ),
    ] = True,
) -> None:
    """fscbf command line."""
    _DEBUG["on"] = debug
    _compilation_cache(cache)


def _fail(hint: str, message: str) -> typer.BadParameter:
    return typer.BadParameter(message, param_hint=hint)


def _guarded(fn: Any) -> Any:
    """A command whose library errors (bad values the studies refuse before computing)
    end in a one-line message and exit code 2, not a traceback (`--debug` shows it).

    The command runs under :func:`fscbf._interrupt.defer_sigint`: a Ctrl-C stops it at the
    next batch boundary (never inside XLA, whose abandoned work crashed the exit), leaves
    the previous result set as it was and ends in "interrupted; nothing written" on stderr
    and exit code 130; a second Ctrl-C ends the process at once."""
    import functools

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        from ._interrupt import Interrupted, defer_sigint
        from .studies import ScenarioError

        try:
            with defer_sigint():
                return fn(*args, **kwargs)
        except Interrupted:
            typer.echo("interrupted; nothing written", err=True)
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort, typer.BadParameter):
            raise
        except (ValueError, ScenarioError) as err:
            if _DEBUG["on"]:
                raise
            console.print(f"[red]Error:[/red] {err}", highlight=False)
            raise typer.Exit(2) from None

    return run


def _out(value: Path) -> Path:
    """`--out`: a folder that can be created and written, checked before any computing."""
    from .studies._results import check_out

    try:
        return check_out(value, create=False)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None


def _in_horizon(hint: str, values: Any, horizon: float) -> None:
    for v in values or ():
        if not 0 <= v <= horizon:
            raise _fail(hint, f"must be a time in [0, {horizon:g}] s (the horizon); got {v}")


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
@_guarded
def demo(
    out: Out = Path("results/demo"),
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

Controllers = Annotated[
    Literal["cbf-qp", "fs-cbf-qp", "both"],
    typer.Option(help="Which filter: the CBF-QP, the FS-CBF-QP or both."),
]
FS_METHODS = ("ellipsoid", "chebyshev", "exact", "smooth")
# the built-in scenarios' values, shown as the defaults of the options that override them
_CROWD = CrowdScenario.load()
_HOSPITAL = HospitalScenario.load()


def _method(value: str | None) -> str | None:
    if value is not None and value not in FS_METHODS:
        raise typer.BadParameter(f"must be one of {', '.join(FS_METHODS)}; got {value!r}")
    return value


def _method_option(default: str) -> Any:
    return typer.Option(
        callback=_method,
        show_default=f"the scenario's, built-in {default}",
        help="The FS-CBF-QP's volume estimator.",
    )


FSMethod = Literal["ellipsoid", "chebyshev", "exact", "smooth"]
Method = Annotated[FSMethod | None, _method_option(_CROWD.fs.method)]
HospitalMethod = Annotated[FSMethod | None, _method_option(_HOSPITAL.fs.method)]


def _gain(value: float | None) -> float | None:
    if value is not None and not (0 < value < float("inf")):
        raise typer.BadParameter(f"must be a positive finite number; got {value}")
    return value


Gain = Annotated[float | None, typer.Option(callback=_gain)]
Out = Annotated[Path, typer.Option(callback=_out, help="Output folder (created).")]
Seed = Annotated[int, typer.Option(min=0, help="Seed of the random draws (>= 0).")]


def _positive(value: float | None) -> float | None:
    if value is not None and not (value > 0 and value < float("inf")):
        raise typer.BadParameter(f"must be a positive finite time step (s); got {value}")
    return value


Dt = Annotated[
    float | None,
    typer.Option(
        callback=_positive, help="Time step (s).", show_default=f"the scenario's, {_CROWD.dt:g}"
    ),
]


def _rows(value: str) -> str:
    from .studies._prototype import RowChoices

    try:
        RowChoices.named(value)
    except ValueError as err:
        raise _fail("--rows", str(err)) from None
    return value


Chunk = Annotated[
    int, typer.Option(min=1, help="Samples per vmapped batch (Ctrl-C stops between batches).")
]


def _backend(value: str) -> str:
    from .sim import check_backend

    try:
        check_backend(value)
    except (ValueError, ImportError) as err:
        raise _fail("--backend", str(err)) from None
    return value


Backend = Annotated[
    Literal["local", "ray"],
    typer.Option(
        callback=_backend,
        help="Where the batches run: `local` (this process) or `ray` (one Ray task per batch;"
        " pip install 'fscbf\\[ray]').",
    ),
]
Address = Annotated[
    str | None,
    typer.Option(
        help="With --backend ray: the Ray cluster to join (ray.init(address=...)); default a"
        " local Ray instance."
    ),
]
Resume = Annotated[
    bool,
    typer.Option(
        help="Take the batches an interrupted run left in OUT/.chunks/ (same settings) and run"
        " only the missing ones."
    ),
]


def _address(backend: str, address: str | None) -> None:
    if address is not None and backend != "ray":
        raise _fail("--address", f"is for --backend ray; got --backend {backend}")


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
Scenario = Annotated[
    Path | None,
    typer.Option(
        help="Scenario TOML file, or a built-in variant by name: `crowd` (the authors' scene,"
        " the default) or `crowd_walking` (humans already walking)."
    ),
]
HospitalScenarioFile = Annotated[
    Path | None,
    typer.Option(
        "--scenario", help="Scenario TOML file (default: the built-in hospital scenario)."
    ),
]


def _crowd_dt(dt: float | None, horizon: float) -> None:
    if dt is not None and dt > horizon:
        raise _fail("--dt", f"must be at most the horizon, {horizon:g} s; got {dt}")


@crowd_app.command("run")
@_guarded
def crowd_run(
    out: Out = Path("results/crowd"),
    controller: Controllers = "both",
    k_v: Annotated[
        float | None,
        typer.Option(
            callback=_gain,
            help="Nominal speed gain k_v (1/s).",
            show_default=f"the scenario's, {_CROWD.nominal.k_v:g}",
        ),
    ] = None,
    k_x: Annotated[
        float | None,
        typer.Option(
            callback=_gain,
            help="Nominal position gain k_x (1/s).",
            show_default=f"the scenario's, {_CROWD.nominal.k_x:g}",
        ),
    ] = None,
    alpha_v: Annotated[
        float | None,
        typer.Option(
            callback=_gain,
            help="FS barrier gain alpha_V (1/s).",
            show_default=f"the scenario's, {_CROWD.fs.alpha_v:g}",
        ),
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
            show_default=f"the scenario's {', '.join(f'{t:g}' for t in _CROWD.snapshot_times)}",
        ),
    ] = None,
    rows: Rows = "exact",
    scenario: Scenario = None,
) -> None:
    """One rollout per controller: paths, feasible polygons, volume, animation, and the
    safety by true geometry (smallest distances, intrusions)."""
    from .studies import crowd as study

    names = _kinds(controller)
    sc = _scenario(CrowdScenario, scenario)
    _crowd_dt(dt, sc.horizon)
    _in_horizon("--time", time, sc.horizon)
    if table_scene is not None and table_scene not in {t.scene for t in sc.table1.scenes}:
        scenes = sorted(t.scene for t in sc.table1.scenes)
        raise _fail("--table-scene", f"must be one of {scenes}; got {table_scene}")
    _x64(True)
    summary = study.run(
        out,
        controllers=names,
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
        rows=rows,
    )
    _print_summary("crowd run", summary)


@crowd_app.command("table1")
@_guarded
def crowd_table1(
    out: Out = Path("results/table1"),
    samples: Annotated[int, typer.Option(min=1, help="Samples per scene.")] = 100,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the samples.")] = 0,
    method: Method = None,
    dt: Dt = None,
    chunk: Chunk = 32,
    rows: Rows = "exact",
    scenario: Scenario = None,
    backend: Backend = "local",
    address: Address = None,
    resume: Resume = False,
) -> None:
    """Table 1: run times of the CBF-QP and the FS-CBF-QP over sampled starts and gains,
    with intrusion rates and smallest distances, for the scenario's \\[table1] alpha_V set
    (built-in: 0.8, 1 and 2, the paper's) and scenes (1-3); writes table1.json, table1.md
    and samples.csv to --out (default results/table1). Finished batches wait in
    OUT/.chunks/ until then (--resume continues an interrupted run)."""
    from rich.progress import Progress

    from .studies import crowd as study

    _address(backend, address)
    sc = _scenario(CrowdScenario, scenario)
    _crowd_dt(dt, sc.horizon)
    _x64(True)
    with Progress(console=console) as bar:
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
            chunk=chunk,
            rows=rows,
            progress=tick,
            backend=backend,
            address=address,
            resume=resume,
        )
        bar.update(task, completed=len(sc.table1.scenes))
    console.print((out / "table1.md").read_text())
    console.print(
        f"wrote {out / 'table1.json'}, {out / 'table1.md'}, {out / 'samples.csv'} "
        f"in {res['wall_s']:.1f} s"
    )


@crowd_app.command("ablation")
@_guarded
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
    scenario: Scenario = None,
) -> None:
    """Table 1 explained: from the exact rows to the authors' prototype one choice at a
    time, and each choice removed from it; T1, T2 and intrusion rates per variant and
    scene; writes ablation.json, ablation.md."""
    from .studies import crowd as study

    for v in variant or ():
        _rows(v)
    sc = _scenario(CrowdScenario, scenario)
    _crowd_dt(dt, sc.horizon)
    _x64(True)
    variants = tuple(variant) if variant else study.ablation_variants()
    with console.status("ablation") as status:
        res = study.ablation(
            out,
            samples=samples,
            seed=seed,
            dt=dt,
            method=method,
            scenario=scenario,
            chunk=chunk,
            variants=variants,
            progress=lambda msg: status.update(f"ablation: {msg}"),
        )
    console.print((out / "ablation.md").read_text())
    console.print(f"wrote {out / 'ablation.json'}, {out / 'ablation.md'} in {res['wall_s']:.1f} s")


@crowd_app.command("kv-sweep")
@_guarded
def crowd_kv_sweep(
    out: Out = Path("results/kv_sweep"),
    k_v: Annotated[
        list[float] | None,
        typer.Option(
            metavar="K_V", help="Gains k_v (1/s; repeatable).", show_default="1, 1.5, 2.5"
        ),
    ] = None,
    method: Method = None,
    dt: Dt = None,
    scenario: Scenario = None,
) -> None:
    """Fig. 5 a-b: both controllers for k_v in {1, 1.5, 2.5} (or the given ones)."""
    from .studies import crowd as study

    sc = _scenario(CrowdScenario, scenario)
    _crowd_dt(dt, sc.horizon)
    for v in k_v or ():
        if not (0 < v < float("inf")):
            raise _fail("--k-v", f"must be positive finite gains; got {v}")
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
@_guarded
def three_circles_cmd(
    out: Out = Path("results/three_circles"),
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


reach_app = typer.Typer(
    help="Paper case study 1: valid CBFs and FS-CBFs by HJ reachability (needs fscbf\\[hj]).",
    no_args_is_help=True,
)
app.add_typer(reach_app, name="reach")


class ReachCase(enum.StrEnum):
    one = "1"
    two = "2"
    three = "3"
    all = "all"


class _Precision(enum.StrEnum):
    float64 = "float64"
    float32 = "float32"


@reach_app.command("dubins")
@_guarded
def reach_dubins(
    case: Annotated[
        ReachCase,
        typer.Option(
            help="1: refined (valid) CBFs; 2: candidates as HOCBFs, aggressive gains; "
            "3: conservative gains; all: the three and the six-panel Fig. 4."
        ),
    ] = ReachCase.all,
    grid: Annotated[
        tuple[int, int, int] | None,
        typer.Option(
            metavar="NX NY NTHETA",
            help="Grid nodes in x, y, theta; default the scenario's 101 101 64.",
        ),
    ] = None,
    out: Out = Path("results/reach"),
    scenario: Annotated[
        Path | None, typer.Option(help="Scenario TOML (default: built-in dubins).")
    ] = None,
    precision: Annotated[
        _Precision, typer.Option(help="float32 (hj-reachability's usual) or float64.")
    ] = _Precision.float32,
    closed_loop: Annotated[
        bool, typer.Option(help="Also drive the car from the scenario's starts.")
    ] = True,
) -> None:
    """The Dubins car among three discs (paper V-A, Fig. 4): refine CBFs and the FS-CBF by
    HJ reachability; write case<k>.png (panels at the scenario's heading, 45 deg),
    case<k>_tables.npz, case<k>_paths.png, fig4.png (all cases) and summary.json."""
    import importlib.util

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .studies import dubins

    if importlib.util.find_spec("hj_reachability") is None:
        console.print("[red]Error:[/red] needs hj-reachability: pip install 'fscbf\\[hj]'")
        raise typer.Exit(2)
    sc = _scenario(DubinsScenario, scenario)
    if grid is not None:
        for i, (n, least) in enumerate(zip(grid, (2, 2, 3), strict=True)):
            if n < least:
                raise _fail("--grid", f"axis {i} needs at least {least} nodes; got {n}")
    _x64(precision == _Precision.float64)
    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("t = {task.completed:.2f} s  change {task.fields[change]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )
    tasks: dict[str, Any] = {}

    def tick(label: str, t: float, change: float) -> None:
        if label not in tasks:
            tasks[label] = bar.add_task(f"refine {label}", total=sc.refine.max_time, change="")
        bar.update(tasks[label], completed=t, change=f"{change:.2e} / {sc.refine.tolerance:g}")

    with bar:
        summary = dubins.run(
            out,
            case=case.value,
            scenario=scenario,
            shape=grid,
            progress=tick,
            loop=closed_loop,
        )
    table = Table(title=f"Dubins car, grid {' x '.join(map(str, summary['grid']['shape']))}")
    for col in ("case", "compatible", "in FS set", "lost", "converged", "solve s"):
        table.add_column(col, justify="right", no_wrap=True)
    for k, c in summary["cases"].items():
        table.add_row(
            f"{k} {c['cbfs']}",
            f"{100 * c['compatible_fraction']:.1f} %",
            f"{100 * c['fs_safe_fraction']:.1f} %",
            f"{100 * c['compatible_not_invariant_fraction']:.1f} %",
            "yes" if c["converged"] else "NO",
            f"{c['solver_s']:.1f}",
        )
    console.print(table)
    console.print(
        "fractions of the obstacle-free grid states; lost: the share of the compatible "
        "states outside the refined FS-CBF's set (not control invariant)"
    )
    console.print(f"wall time {summary['wall_s']:.1f} s; written to {out}")


hospital_app = typer.Typer(
    help="Paper case study 3: a turtlebot-size robot across a hospital floor among humans.",
    no_args_is_help=True,
)
app.add_typer(hospital_app, name="hospital")

MapPath = Annotated[
    Path | None,
    typer.Option(
        "--map", help="map_server YAML (e.g. the AWS hospital); default: built-in floor plan."
    ),
]
Point = Annotated[
    tuple[float, float] | None,
    typer.Option(
        metavar="X Y",
        help="A point in m (map frame).",
        show_default="the scenario's; built-in: the floor plan's wards",
    ),
]
Humans = Annotated[
    int | None,
    typer.Option(
        min=1,
        help="Number of walking humans.",
        show_default=f"the scenario's, {_HOSPITAL.humans.count}",
    ),
]
HospitalDt = Annotated[
    float | None,
    typer.Option(
        callback=_positive, help="Time step (s).", show_default=f"the scenario's, {_HOSPITAL.dt:g}"
    ),
]
Horizon = Annotated[
    float | None,
    typer.Option(
        callback=_positive, help="Simulated time (s); default 2x the planned length / max speed."
    ),
]


def _kinds(controller: str) -> tuple[str, ...]:
    from .controllers import CONTROLLERS

    kinds = {"both": tuple(CONTROLLERS), **{name: (name,) for name in CONTROLLERS}}
    if controller not in kinds:
        raise typer.BadParameter(
            f"must be one of {sorted(kinds)}; got {controller!r}", param_hint="--controller"
        )
    return kinds[controller]


def _hospital_call(fn: Any, **kwargs: Any) -> Any:
    """Run a hospital study function; a bad map, start, goal or option is a usage error."""
    from .navigation import MapError, PlanningError

    try:
        return fn(**kwargs)
    except MapError as err:
        raise typer.BadParameter(str(err), param_hint="--map") from None
    except PlanningError as err:
        raise typer.BadParameter(str(err), param_hint="--start/--goal") from None


@hospital_app.command("run")
@_guarded
def hospital_run(
    out: Out = Path("results/hospital"),
    map_path: MapPath = None,
    start: Point = None,
    goal: Point = None,
    humans: Humans = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the humans' routes.")] = 0,
    controller: Controllers = "both",
    method: HospitalMethod = None,
    dt: HospitalDt = None,
    horizon: Horizon = None,
    animate: Annotated[bool, typer.Option(help="Also write GIF animations.")] = True,
    scenario: HospitalScenarioFile = None,
) -> None:
    """One scene per controller: Fig. 2b-like figure, volume over time, animations and
    metrics.json (collisions by true geometry, infeasible steps, time to goal)."""
    from .studies import HospitalScenario
    from .studies import hospital as study

    kinds = _kinds(controller)
    _scenario(HospitalScenario, scenario)
    if dt is not None and horizon is not None and dt > horizon:
        raise _fail("--dt", f"must be at most --horizon, {horizon:g} s; got {dt}")
    _x64(True)
    res = _hospital_call(
        study.run,
        out=out,
        controllers=kinds,
        map_path=map_path,
        start=start,
        goal=goal,
        humans=humans,
        seed=seed,
        method=method,
        dt=dt,
        horizon=horizon,
        animate=animate,
        scenario=scenario,
        progress=lambda s: console.print(s),
    )
    from .controllers import CONTROLLERS

    cols = (
        "reached_goal",
        "time_to_goal",
        "infeasible_steps",
        "first_infeasible_time",
        "collisions_humans",
        "collisions_walls",
        "min_human_gap",
        "min_wall_clearance",
        "wall_s_per_sim_s",
    )
    table = Table(title=f"hospital run: {res['map']}, {res['humans']} humans, seed {seed}")
    table.add_column("metric")
    for name in res["controllers"]:
        table.add_column(CONTROLLERS[name].label, justify="right")
    for c in cols:
        vals = [res["controllers"][n][c] for n in res["controllers"]]
        table.add_row(c, *(f"{v:.4g}" if isinstance(v, float) else str(v) for v in vals))
    console.print(table)
    for k, v in res["figures"].items():
        console.print(f"{k}: {v}")
    console.print(f"metrics: {out / 'metrics.json'}")


@hospital_app.command("compare")
@_guarded
def hospital_compare(
    out: Out = Path("results/hospital_compare"),
    runs: Annotated[int, typer.Option(min=1, help="Number of seeds (scenes).")] = 20,
    seed: Annotated[int, typer.Option(min=0, help="First seed; runs use seed .. seed+R-1.")] = 0,
    map_path: MapPath = None,
    start: Point = None,
    goal: Point = None,
    humans: Humans = None,
    method: HospitalMethod = None,
    dt: HospitalDt = None,
    horizon: Horizon = None,
    chunk: Annotated[
        int, typer.Option(min=1, help="Runs per vmapped batch (Ctrl-C stops between batches).")
    ] = 4,
    scenario: HospitalScenarioFile = None,
    backend: Backend = "local",
    address: Address = None,
    resume: Resume = False,
) -> None:
    """Both controllers over R seeds (the sweep module): the metrics table (mean, spread,
    counts) as compare.json and compare.md. Finished batches wait in OUT/.chunks/ until
    then (--resume continues an interrupted run)."""
    from rich.progress import Progress

    from .studies import HospitalScenario
    from .studies import hospital as study

    _address(backend, address)
    _scenario(HospitalScenario, scenario)
    if dt is not None and horizon is not None and dt > horizon:
        raise _fail("--dt", f"must be at most --horizon, {horizon:g} s; got {dt}")
    _x64(True)
    with Progress(console=console) as bar:
        tasks: dict[str, Any] = {}

        def tick(what: str, done: int, total: int) -> None:
            if what not in tasks:
                label = "planning humans" if what == "humans" else what
                tasks[what] = bar.add_task(label, total=total)
            bar.update(tasks[what], completed=done)

        _hospital_call(
            study.compare,
            out=out,
            runs=runs,
            seed=seed,
            map_path=map_path,
            start=start,
            goal=goal,
            humans=humans,
            method=method,
            dt=dt,
            horizon=horizon,
            chunk=chunk,
            scenario=scenario,
            progress=tick,
            backend=backend,
            address=address,
            resume=resume,
        )
    console.print((out / "compare.md").read_text())
    console.print(f"wrote {out / 'compare.json'}, {out / 'compare.md'}")


@app.command("bench")
@_guarded
def bench_cmd(
    quick: Annotated[
        bool,
        typer.Option(
            "--quick", help="Small sizes and few repetitions (under a minute; run by CI)."
        ),
    ] = False,
    json_path: Annotated[
        Path | None,
        typer.Option(
            "--json", help="Also write the report here as JSON (whole or nothing); default: none."
        ),
    ] = None,
    only: Annotated[
        list[str] | None,
        typer.Option(
            "--only",
            metavar="ENTRY",
            help="Run only this entry (repeatable; default: every entry): "
            + ", ".join(BENCH_ENTRIES)
            + ".",
        ),
    ] = None,
    precision: Annotated[
        _Precision, typer.Option("--precision", help="Float precision of every entry.")
    ] = _Precision.float64,
    seed: Annotated[int, typer.Option(help="Seed of the sampled states and polytopes.")] = 0,
) -> None:
    """Benchmarks, each a ratio to a reference measured in the same run (needs the
    references: pip install 'fscbf\\[bench]')."""
    from . import bench

    def tick(name: str) -> None:
        console.print(f"[dim]running {name} ...[/dim]")

    try:
        report = bench.run(
            quick=quick,
            only=tuple(only or ()),
            precision=precision.value,
            seed=seed,
            progress=tick,
        )
    except RuntimeError as err:
        from rich.markup import escape

        console.print(f"[red]Error:[/red] {escape(str(err))}", highlight=False)
        raise typer.Exit(1) from None
    import jax

    report["machine"]["compilation_cache"] = jax.config.jax_compilation_cache_dir or None
    mach = report["machine"]
    table = Table(
        title=f"fscbf bench ({mach['precision']}, {mach['cores']} cores, {mach['cpu']}, "
        f"jax {mach['jax']} on {mach['backend']})"
    )
    for col in ("entry", "ours", "reference", "reference time", "ratio"):
        table.add_column(col, justify="left" if col in ("entry", "reference") else "right")
    for r in report["results"]:
        table.add_row(
            r["name"],
            _us(r["ours_us"]),
            r["reference"],
            _us(r["reference_us"]),
            f"{r['ratio']:.1f}x",
        )
    console.print(table)
    console.print("ratio = reference time / ours (> 1: fscbf is faster)")
    if json_path is not None:
        bench.write_json(report, json_path)
        console.print(f"wrote {json_path}")


def _us(v: float) -> str:
    return f"{v:.1f} us" if v < 1e4 else f"{v / 1e3:.1f} ms"


ros2_app = typer.Typer(
    help="ROS 2: the safety filter as a node beside nav2, and a simulator node to try it"
    " (needs the \\[ros2] extra).",
    no_args_is_help=True,
)
app.add_typer(ros2_app, name="ros2")
_ROS_ARGS = {"allow_extra_args": True, "ignore_unknown_options": True}
ParamsFile = Annotated[
    Path | None,
    typer.Option(
        "--params",
        help="ROS 2 parameter file (YAML); checked before the node starts. Default: every"
        " parameter at its default (`fscbf ros2 params` prints them).",
    ),
]


def _ros_params(schema: Any, path: Path | None) -> Any:
    from .ros2 import ParameterError

    if path is None:
        return schema()
    try:
        return schema.from_yaml(path)
    except ParameterError as err:
        raise typer.BadParameter(str(err), param_hint="--params") from None


def _ros_args(ctx: typer.Context, path: Path | None) -> list[str]:
    from .ros2 import require

    try:
        require()
    except ImportError as err:
        console.print(f"[red]Error:[/red] {err}", highlight=False)
        raise typer.Exit(2) from None
    extra = list(ctx.args)
    if path is not None:
        extra = ["--ros-args", "--params-file", str(path), *extra]
    return ["fscbf", *extra]


@ros2_app.command("filter", context_settings=_ROS_ARGS)
def ros2_filter(
    ctx: typer.Context,
    params: ParamsFile = None,
    autostart: Annotated[
        bool,
        typer.Option(
            "--autostart/--no-autostart",
            help="Configure and activate the lifecycle node at once (off: wait for a"
            " lifecycle manager, as nav2's).",
        ),
    ] = True,
) -> None:
    """Run the safety filter node `fscbf_filter`: nominal Twist in (cmd_vel_in_topic),
    filtered Twist out (cmd_vel_out_topic). Extra arguments go to ROS (e.g. --ros-args -r
    cmd_vel:=cmd_vel_safe)."""
    from .ros2 import FilterParams

    p = _ros_params(FilterParams, params)
    args = _ros_args(ctx, params)
    _x64(p.precision == "float64")
    import jax

    # one small step at a time: handing it to another thread costs more than it saves
    # (fscbf.compiled's docstring); the node is an application and may say so
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from .ros2._filter_node import main as filter_main

    filter_main(args, autostart=autostart)


@ros2_app.command("sim", context_settings=_ROS_ARGS)
def ros2_sim(
    ctx: typer.Context,
    params: ParamsFile = None,
    start: Point = None,
    goal: Point = None,
) -> None:
    """Run the simulator node `fscbf_sim`: the hospital scene's robot, humans and map,
    publishing odometry, scan, humans, the map and a nominal command; it drives by the
    command on cmd_vel_topic."""
    from .ros2 import SimParams

    _ros_params(SimParams, params)
    args = _ros_args(ctx, params)
    _x64(True)
    from .ros2._sim_node import main as sim_main

    sim_main(args, start=start, goal=goal)


class _Node(enum.StrEnum):
    filter = "filter"
    sim = "sim"


@ros2_app.command("params")
def ros2_params(
    node: Annotated[_Node, typer.Argument(help="Which node's parameters.")] = _Node.filter,
) -> None:
    """Print a node's parameter file with every parameter at its default (edit it and
    pass it as --params)."""
    import json

    from .ros2 import FilterParams, SimParams

    schema = FilterParams if node == _Node.filter else SimParams
    lines = []
    for f in schema.fields():
        lines.append(f"    # {schema.describe(f.name)}")
        value = list(f.default) if isinstance(f.default, tuple) else f.default
        lines.append(f"    {f.name}: {json.dumps(value)}")  # JSON values are YAML
    typer.echo(f"{schema.NODE}:\n  ros__parameters:\n" + "\n".join(lines))
