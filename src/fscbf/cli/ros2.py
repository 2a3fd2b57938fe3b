"""`fscbf ros2 ...`: the safety filter node beside nav2 and a simulator node (the ros2
extra)."""

from __future__ import annotations

import enum
import json
from pathlib import Path
from typing import Annotated, Any

import typer

from ._common import USAGE, error, fail, x64
from .hospital import Point

app = typer.Typer(
    help="ROS 2: the safety filter as a node beside nav2, and a simulator node to try it"
    " (needs the \\[ros2] extra).",
    no_args_is_help=True,
)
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
    from ..ros2 import ParameterError

    if path is None:
        return schema()
    try:
        return schema.from_yaml(path)
    except ParameterError as err:
        raise fail("--params", str(err)) from None


def _ros_args(ctx: typer.Context, path: Path | None) -> list[str]:
    from ..ros2 import require

    try:
        require()
    except ImportError as err:
        raise error(str(err), USAGE) from None
    extra = list(ctx.args)
    if path is not None:
        extra = ["--ros-args", "--params-file", str(path), *extra]
    return ["fscbf", *extra]


@app.command("filter", context_settings=_ROS_ARGS)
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
    from ..ros2 import FilterParams

    p = _ros_params(FilterParams, params)
    args = _ros_args(ctx, params)
    x64(p.precision == "float64")
    import jax

    # one small step at a time: handing it to another thread costs more than it saves
    # (fscbf.compiled's docstring); the node is an application and may say so
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from ..ros2 import run_filter_node

    run_filter_node(args, autostart=autostart)


@app.command("sim", context_settings=_ROS_ARGS)
def ros2_sim(
    ctx: typer.Context,
    params: ParamsFile = None,
    start: Point = None,
    goal: Point = None,
) -> None:
    """Run the simulator node `fscbf_sim`: the hospital scene's robot, humans and map,
    publishing odometry, scan, humans, the map and a nominal command; it drives by the
    command on cmd_vel_topic."""
    from ..ros2 import SimParams

    _ros_params(SimParams, params)
    args = _ros_args(ctx, params)
    x64(True)
    from ..ros2 import run_sim_node

    run_sim_node(args, start=start, goal=goal)


class _Node(enum.StrEnum):
    filter = "filter"
    sim = "sim"


@app.command("params")
def ros2_params(
    node: Annotated[_Node, typer.Argument(help="Which node's parameters.")] = _Node.filter,
) -> None:
    """Print a node's parameter file with every parameter at its default (edit it and
    pass it as --params)."""
    from ..ros2 import FilterParams, SimParams

    schema = FilterParams if node == _Node.filter else SimParams
    lines = []
    for f in schema.fields():
        lines.append(f"    # {schema.describe(f.name)}")
        value = list(f.default) if isinstance(f.default, tuple) else f.default
        lines.append(f"    {f.name}: {json.dumps(value)}")  # JSON values are YAML
    typer.echo(f"{schema.NODE}:\n  ros__parameters:\n" + "\n".join(lines))
