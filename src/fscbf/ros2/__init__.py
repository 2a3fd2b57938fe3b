"""ROS 2: the FS-CBF safety filter as a node beside nav2, and a simulator node to try it.

- `fscbf ros2 filter` (:class:`FilterNode`, a lifecycle node): nominal `Twist` in,
  filtered `Twist` out, like nav2's `collision_monitor`, with the feasible-space state
  (`DiagnosticArray`) and RViz markers; settings in :class:`FilterParams`. Its logic is
  :class:`CommandFilter`, which needs no ROS.
- `fscbf ros2 sim` (:class:`SimNode`): the hospital scene's robot, humans and map as
  odometry, scan, humans, map and a nominal command (:class:`World`, no ROS needed).

The nodes need the `[ros2]` extra (ROS 2's PyPI wheels: `pip install 'fscbf[ros2]'`);
:class:`FilterParams`, :class:`CommandFilter` and :class:`World` do not.
"""

from collections.abc import Sequence
from typing import Any

from ._core import OCCUPIED_THRESHOLD as OCCUPIED_THRESHOLD
from ._core import Command as Command
from ._core import CommandFilter as CommandFilter
from ._core import Level as Level
from ._core import polygon_vertices as polygon_vertices
from ._core import scan_sectors as scan_sectors
from ._params import FilterParams as FilterParams
from ._params import ParameterError as ParameterError
from ._params import SimParams as SimParams
from ._world import World as World

__all__ = [
    "OCCUPIED_THRESHOLD",
    "STATE_KEYS",
    "Command",
    "CommandFilter",
    "FilterNode",
    "FilterParams",
    "Level",
    "ParameterError",
    "SimNode",
    "SimParams",
    "World",
    "polygon_vertices",
    "require",
    "run_filter_node",
    "run_sim_node",
    "scan_sectors",
]

_NODES = {"FilterNode": "._filter_node", "SimNode": "._sim_node", "STATE_KEYS": "._filter_node"}


def require() -> None:
    """Raise `ImportError` saying how to install ROS 2's wheels when rclpy is missing."""
    try:
        import rclpy  # noqa: F401
    except ImportError as e:
        raise ImportError(
            "fscbf.ros2's nodes need ROS 2's Python wheels: pip install 'fscbf[ros2]' "
            f"(no Debian ROS install needed); importing rclpy failed: {e}"
        ) from None


def run_filter_node(args: list[str] | None = None, autostart: bool = True) -> None:
    """Run the filter node until Ctrl-C or SIGTERM (what `fscbf ros2 filter` runs; ROS
    arguments in `args`)."""
    require()
    from ._filter_node import main

    main(args, autostart=autostart)


def run_sim_node(
    args: list[str] | None = None,
    start: Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
) -> None:
    """Run the simulator node until Ctrl-C or SIGTERM (what `fscbf ros2 sim` runs)."""
    require()
    from ._sim_node import main

    main(args, start=start, goal=goal)


def __getattr__(name: str) -> Any:
    if name in _NODES:
        import importlib

        require()
        return getattr(importlib.import_module(_NODES[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
