"""The `fscbf` command line: one module per study (:mod:`.crowd`, :mod:`.hospital`,
:mod:`.reach`), the benchmarks (:mod:`.bench`), the ROS 2 nodes (:mod:`.ros2`) and the
compilation cache (:mod:`.cache`); what they share (the exit codes, options as scenario
overrides) is :mod:`._common`.

Every option a scenario holds is an override of it: the command loads the scenario once,
``Scenario.load(path).replace(**overrides)``, and a bad value is a usage error naming the
option (exit code 2) before any computing."""

from __future__ import annotations

from typing import Annotated

import typer

from .. import __version__
from ..studies import CrowdScenario, DubinsScenario, HospitalScenario, ThreeCirclesScenario
from . import bench, crowd, hospital, reach, ros2
from . import cache as cache_cli
from ._common import cache_dir as cache_dir
from ._common import compilation_cache, console, set_debug

__all__ = ["app", "cache_dir"]

app = typer.Typer(
    help="fscbf: feasible-space control barrier functions. Case studies, demo and benchmarks.",
    no_args_is_help=True,
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        console.print(f"fscbf {__version__}")
        raise typer.Exit()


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
            " ~/.cache/fscbf/jax; capped at $FSCBF_CACHE_MAX_SIZE, default 1G, the least"
            " recently read evicted) so the next run skips their compilation; also off with"
            " FSCBF_NO_CACHE=1. See `fscbf cache info`.",
        ),
    ] = True,
) -> None:
    """fscbf command line."""
    set_debug(debug)
    compilation_cache(cache)


#: the built-in scenarios by study, as `fscbf scenarios` names them
SCENARIOS = {
    "crowd": CrowdScenario,
    "hospital": HospitalScenario,
    "dubins": DubinsScenario,
    "three_circles": ThreeCirclesScenario,
}


@app.command("scenarios")
def scenarios(
    name: Annotated[
        str | None,
        typer.Argument(
            help="A built-in scenario (e.g. crowd, crowd_walking, hospital); none: list them.",
            show_default="list the built-in scenarios",
        ),
    ] = None,
) -> None:
    """List the built-in scenarios, or print one (the defaults every option overrides;
    copy it, edit it and pass it as --scenario)."""
    found = {v: schema for schema in SCENARIOS.values() for v in schema.variants()}
    if name is None:
        for v, schema in found.items():
            console.print(f"{v}: {schema.resolve(v)}", highlight=False)
        return
    if name not in found:
        raise typer.BadParameter(f"must be one of {', '.join(found)}; got {name!r}")
    typer.echo(found[name].resolve(name).read_text(), nl=False)


@app.command("maps")
def maps(
    name: Annotated[
        str | None,
        typer.Argument(
            help="A built-in map (floor-plan, aws-hospital); none: list them.",
            show_default="list the built-in maps",
        ),
    ] = None,
) -> None:
    """List the built-in maps (`--map NAME` of `fscbf hospital`, `load_map(NAME)`), or print
    one's map_server YAML path (nav2's map_server reads it as it is)."""
    from ..navigation import MAPS, MapError

    if name is None:
        for m in MAPS.values():
            file = m.path() if m.yaml is not None else "drawn by code, no file"
            typer.echo(f"{m.name}: {m.description}")
            typer.echo(f"  default route {m.start} -> {m.goal} (m); {file}")
            typer.echo(f"  source: {m.source}")
        return
    if name not in MAPS:
        raise typer.BadParameter(f"must be one of {', '.join(MAPS)}; got {name!r}")
    try:
        typer.echo(str(MAPS[name].path()))
    except MapError as err:
        raise typer.BadParameter(str(err)) from None


app.command("demo")(crowd.demo)
app.add_typer(crowd.app, name="crowd")
app.command("three-circles")(reach.three_circles)
app.add_typer(reach.app, name="reach")
app.add_typer(hospital.app, name="hospital")
app.command("bench")(bench.bench_cmd)
app.add_typer(ros2.app, name="ros2")
app.add_typer(cache_cli.app, name="cache")


def _compilation_cache(enable: bool) -> None:
    """The CLI's compilation cache setting (see :func:`._common.compilation_cache`)."""
    compilation_cache(enable)
