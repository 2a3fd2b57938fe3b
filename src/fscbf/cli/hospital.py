"""`fscbf hospital ...`: paper case study 3 (a robot across a hospital floor)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from ..controllers import CONTROLLERS, controller_names
from ..navigation import MapError, PlanningError
from ..studies import HospitalScenario, hospital
from ..studies.hospital_compare import compare, speeds
from ._common import console, fail, guarded, scenario, x64
from ._options import Address, Backend, ControllerList, Controllers, Method, Out, Resume, kinds

app = typer.Typer(
    help="Paper case study 3: a turtlebot-size robot across a hospital floor among humans.",
    no_args_is_help=True,
)

#: the scenario keys the options set, for naming the option of a bad value
OPTIONS = {
    "dt": "--dt",
    "horizon": "--horizon",
    "map.source": "--map",
    "map.start": "--start",
    "map.goal": "--goal",
    "humans.count": "--humans",
    "humans.desired_speed": "--human-speed",
    "robot.max_speed": "--max-speed",
    "fs.method": "--method",
    "humans.yield_to_robot": "--humans-yield",
    "on_infeasible": "--on-infeasible",
}

MapSource = Annotated[
    str | None,
    typer.Option(
        "--map",
        metavar="NAME|YAML",
        help="A built-in map (floor-plan, aws-hospital: the paper's; `fscbf maps` lists"
        " them) or a map_server YAML file (then also --start and --goal).",
        show_default="the scenario's; built-in: floor-plan",
    ),
]
Point = Annotated[
    tuple[float, float] | None,
    typer.Option(
        metavar="X Y",
        help="A point in m (map frame).",
        show_default="the scenario's, else the built-in map's route",
    ),
]
Humans = Annotated[
    int | None, typer.Option(help="Number of walking humans.", show_default="the scenario's")
]
Dt = Annotated[float | None, typer.Option(help="Time step (s).", show_default="the scenario's")]
MaxSpeed = Annotated[
    float | None,
    typer.Option(
        metavar="M/S",
        help="The robot's speed limit (m/s; the speed CBFs, the nominal's cap and the default"
        " horizon).",
        show_default="the scenario's: 0.26, turtlebot3 waffle",
    ),
]
HumanSpeed = Annotated[
    float | None,
    typer.Option(
        metavar="M/S",
        help="The humans' desired speed (m/s; the social force's v0, capped at"
        " max_speed_factor times it).",
        show_default="the scenario's",
    ),
]
HumanSpeeds = Annotated[
    str | None,
    typer.Option(
        "--human-speed",
        metavar="V1,V2,...",
        help="The humans' desired speeds (m/s, comma-separated, e.g. 0.3,0.5,0.8,1.0,1.3):"
        " every seed at every speed, the rest of the scene unchanged; a table per speed and"
        " a summary by speed.",
        show_default="the scenario's",
    ),
]
Yielding = Annotated[
    bool | None,
    typer.Option(
        "--humans-yield/--humans-agnostic",
        help="Yielding humans (the variant: the robot is one more pedestrian of their social"
        " force) or robot-agnostic ones (the paper).",
        show_default="the scenario's: agnostic",
    ),
]
Policy = Annotated[
    str | None,
    typer.Option(
        "--on-infeasible",
        metavar="brake|hold",
        help="What an infeasible step applies: brake, or hold the last command (the authors').",
        show_default="the scenario's: brake",
    ),
]
Horizon = Annotated[
    float | None,
    typer.Option(help="Simulated time (s); default 2x the planned length / max speed."),
]
ScenarioFile = Annotated[
    Path | None,
    typer.Option(
        "--scenario",
        help="Scenario TOML file (default: the built-in hospital scenario; `fscbf scenarios"
        " hospital` prints it).",
    ),
]


def _scenario(
    path: Path | None,
    map_source: str | None,
    start: Any,
    goal: Any,
    humans: int | None,
    method: str | None,
    dt: float | None,
    horizon: float | None,
    max_speed: float | None = None,
    human_speed: float | None = None,
    humans_yield: bool | None = None,
    on_infeasible: str | None = None,
) -> HospitalScenario:
    return scenario(
        HospitalScenario,
        path,
        OPTIONS,
        dt=dt,
        horizon=horizon,
        on_infeasible=on_infeasible,
        map={
            "source": map_source,
            "start": None if start is None else list(start),
            "goal": None if goal is None else list(goal),
        },
        humans={"count": humans, "desired_speed": human_speed, "yield_to_robot": humans_yield},
        robot={"max_speed": max_speed},
        fs={"method": method},
    )


def _speeds(value: str | None) -> tuple[float, ...] | None:
    """`--human-speed V1,V2,...` as speeds (m/s), a usage error naming the option."""
    if value is None:
        return None
    try:
        return speeds([v.strip() for v in value.split(",")], "--human-speed")
    except ValueError as err:
        raise fail("--human-speed", str(err).replace("`--human-speed`: ", "")) from None


def _call(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """A hospital study command; a bad map, start or goal is a usage error."""
    try:
        return fn(*args, **kwargs)
    except MapError as err:
        raise fail("--map", str(err)) from None
    except PlanningError as err:
        raise fail("--start/--goal", str(err)) from None


@app.command("run")
@guarded
def hospital_run(
    out: Out = Path("results/hospital"),
    map_source: MapSource = None,
    start: Point = None,
    goal: Point = None,
    humans: Humans = None,
    human_speed: HumanSpeed = None,
    max_speed: MaxSpeed = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the humans' routes.")] = 0,
    controller: Controllers = "both",
    method: Method = None,
    dt: Dt = None,
    horizon: Horizon = None,
    humans_yield: Yielding = None,
    on_infeasible: Policy = None,
    animate: Annotated[bool, typer.Option(help="Also write GIF animations.")] = True,
    scenario_file: ScenarioFile = None,
) -> None:
    """One scene per controller: Fig. 2b-like figure, volume over time, animations and
    metrics.json (collisions by true geometry, active and passive, infeasible steps, time
    to goal)."""
    sc = _scenario(
        scenario_file, map_source, start, goal, humans, method, dt, horizon, max_speed,
        human_speed, humans_yield, on_infeasible,
    )  # fmt: skip
    x64(True)
    res = _call(
        hospital.run, sc, out, controllers=kinds(controller), seed=seed, animate=animate,
        progress=lambda s: console.print(s),
    )  # fmt: skip
    cols = (
        "reached_goal",
        "time_to_goal",
        "infeasible_steps",
        "first_infeasible_time",
        "collisions_humans",
        "collisions_humans_active",
        "collisions_humans_passive",
        "passive_foreseen",
        "passive_in_fallback",
        "passive_at_rest",
        "collisions_walls",
        "min_human_gap",
        "min_wall_clearance",
        "wall_s_per_sim_s",
    )
    table = Table(title=f"hospital run: {res.map}, {res.humans} humans, seed {seed}")
    table.add_column("metric")
    for name in res.controllers:
        table.add_column(CONTROLLERS[name].label, justify="right")
    for c in cols:
        vals = [res.controllers[n][c] for n in res.controllers]
        table.add_row(c, *(f"{v:.4g}" if isinstance(v, float) else str(v) for v in vals))
    console.print(table)
    for k, v in res.figures.items():
        console.print(f"{k}: {v}")
    console.print(f"metrics: {out / res.JSON}")


@app.command("compare")
@guarded
def hospital_compare(
    out: Out = Path("results/hospital_compare"),
    runs: Annotated[int, typer.Option(min=1, help="Number of seeds (scenes).")] = 20,
    seed: Annotated[int, typer.Option(min=0, help="First seed; runs use seed .. seed+R-1.")] = 0,
    map_source: MapSource = None,
    start: Point = None,
    goal: Point = None,
    humans: Humans = None,
    human_speed: HumanSpeeds = None,
    max_speed: MaxSpeed = None,
    method: Method = None,
    dt: Dt = None,
    horizon: Horizon = None,
    humans_yield: Yielding = None,
    on_infeasible: Policy = None,
    chunk: Annotated[
        int, typer.Option(min=1, help="Runs per vmapped batch (Ctrl-C stops between batches).")
    ] = 4,
    scenario_file: ScenarioFile = None,
    backend: Backend = "local",
    address: Address = None,
    resume: Resume = False,
    controllers: ControllerList = "cbf-qp,fs-cbf-qp",
) -> None:
    """Both controllers (or --controllers) over R seeds (the sweep module), at each
    --human-speed: the metrics
    tables (mean, spread, counts; human contacts active and passive) as compare.json and
    compare.md. Finished batches wait in OUT/.chunks/ until then (--resume continues an
    interrupted run)."""
    from rich.progress import Progress

    from ..sim import check_backend

    check_backend(backend, address)
    v_h = _speeds(human_speed)
    sc = _scenario(
        scenario_file, map_source, start, goal, humans, method, dt, horizon, max_speed,
        None, humans_yield, on_infeasible,
    )  # fmt: skip
    x64(True)
    with Progress(console=console) as bar:
        tasks: dict[str, Any] = {}

        def tick(what: str, done: int, total: int) -> None:
            if what not in tasks:
                label = "planning humans" if what == "humans" else what
                tasks[what] = bar.add_task(label, total=total)
            bar.update(tasks[what], completed=done)

        res = _call(
            compare, sc, out, runs=runs, seed=seed, chunk=chunk, progress=tick,
            backend=backend, address=address, resume=resume, human_speeds=v_h,
            controllers=controller_names(controllers),
        )  # fmt: skip
    console.print(res.to_markdown())
    console.print(f"wrote {out / res.JSON}, {out / res.MARKDOWN}")
