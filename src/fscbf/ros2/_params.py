"""The nodes' settings: typed, documented, validated, loadable from a ROS 2 parameter file.

Every setting of :class:`FilterParams` and :class:`SimParams` is a ROS parameter of the
same name (declared read-only, with its description and unit as the descriptor). A
parameter file is the usual ROS 2 YAML (`ros2 run ... --ros-args --params-file F`)::

    fscbf_filter:
      ros__parameters:
        controller: fs-cbf-qp
        robot_radius: 0.18

(or `/**:` for every node). :meth:`FilterParams.from_yaml` reads one and refuses, before
anything starts, an unknown name (a typo would otherwise be ignored by ROS), a value of
the wrong type and a value out of range, naming the parameter, the file and what it
must be.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, ClassVar, get_type_hints

import yaml

from ..controllers import CONTROLLERS
from ..geometry import METHODS, estimator

__all__ = ["FilterParams", "ParameterError", "SimParams"]


class ParameterError(ValueError):
    """A node parameter (or parameter file) is unusable; the message names it."""


def _field(default: Any, doc: str, unit: str = "") -> Any:
    return dataclasses.field(default=default, metadata={"doc": doc, "unit": unit})


#: parameters every ROS 2 node has (nav2's parameter files set them in each section):
#: accepted in a file and left to ROS
ROS_BUILTINS = ("use_sim_time", "qos_overrides", "start_type_description_service")


class _Params:
    """Shared machinery: typed coercion, validation, YAML files, ROS declaration."""

    NODE: ClassVar[str]

    @classmethod
    def fields(cls) -> tuple[dataclasses.Field, ...]:
        return dataclasses.fields(cls)  # type: ignore[arg-type]

    @classmethod
    def describe(cls, name: str) -> str:
        """`"<doc> (<unit>)"` of parameter `name`."""
        f = next(f for f in cls.fields() if f.name == name)
        unit = f.metadata["unit"]
        return f.metadata["doc"] + (f" ({unit})" if unit else "")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "parameters") -> Any:
        """Parameters from `values` (names as the fields; absent ones take the defaults).
        Raises :class:`ParameterError` naming the first unknown, mistyped or invalid one."""
        hints = get_type_hints(cls)
        names = {f.name for f in cls.fields()}
        values = {k: v for k, v in values.items() if k not in ROS_BUILTINS}
        for key in values:
            if key not in names:
                raise ParameterError(
                    f"{source}: unknown parameter {key!r} for {cls.NODE}; the parameters are "
                    f"{sorted(names)}."
                )
        kwargs = {k: _coerce(k, hints[k], v, source) for k, v in values.items()}
        params = cls(**kwargs)
        for name, message in params.problems():  # type: ignore[attr-defined]
            value = getattr(params, name)
            raise ParameterError(f"{source}: parameter {name!r} {message}; got {value!r}.")
        return params

    @classmethod
    def from_yaml(cls, path: str | os.PathLike, node: str | None = None) -> Any:
        """The parameters of node `node` (default :attr:`NODE`) in the ROS 2 parameter file
        `path` (its `<node>:` and `/**:` sections, the node's own winning)."""
        path = Path(path)
        node = node or cls.NODE
        try:
            doc = yaml.safe_load(path.read_text())
        except OSError as e:
            raise ParameterError(f"cannot read the parameter file {path}: {e}") from None
        except yaml.YAMLError as e:
            raise ParameterError(f"{path} is not valid YAML: {e}") from None
        if not isinstance(doc, dict):
            raise ParameterError(f"{path}: want a mapping of node names to sections.")
        merged: dict[str, Any] = {}
        for key in ("/**", node, "/" + node):
            section = doc.get(key)
            if section is None:
                continue
            if not isinstance(section, dict) or not isinstance(
                section.get("ros__parameters", {}), dict
            ):
                raise ParameterError(f"{path}: section {key!r} needs a `ros__parameters` mapping.")
            merged.update(section.get("ros__parameters") or {})
        return cls.from_mapping(merged, source=str(path))

    def to_mapping(self) -> dict[str, Any]:
        """The values by name, tuples as lists (as ROS and YAML take them)."""
        return {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
            for f in self.fields()
        }

    def to_yaml(self, node: str | None = None) -> str:
        """The parameters as a ROS 2 parameter file (every value, for editing)."""
        return yaml.safe_dump(
            {node or self.NODE: {"ros__parameters": self.to_mapping()}}, sort_keys=False
        )


def _coerce(name: str, hint: Any, value: Any, source: str) -> Any:
    def bad(want: str) -> ParameterError:
        return ParameterError(f"{source}: parameter {name!r} must be {want}; got {value!r}.")

    if hint is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad("a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    # tuple[float, ...]
    if isinstance(value, str | bytes) or not hasattr(value, "__iter__"):
        raise bad("a list of numbers")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise bad("a list of numbers")
        out.append(float(v))
    return tuple(out)


def _positive(p: Any, *names: str) -> Iterator[tuple[str, str]]:
    for n in names:
        v = getattr(p, n)
        if not (math.isfinite(v) and v > 0):
            yield n, "must be a positive finite number"


def _one_of(p: Any, name: str, choices: tuple[str, ...]) -> Iterator[tuple[str, str]]:
    if getattr(p, name) not in choices:
        yield name, f"must be one of {list(choices)}"


def _gains(p: Any, name: str, count: int) -> Iterator[tuple[str, str]]:
    v = getattr(p, name)
    if len(v) != count or not all(math.isfinite(a) and a > 0 for a in v):
        yield name, f"must be {count} positive class-K gains (one per HOCBF order)"


def _topic(p: Any, *names: str) -> Iterator[tuple[str, str]]:
    for n in names:
        v = getattr(p, n)
        if not v or any(c.isspace() for c in v):
            yield n, "must be a non-empty topic name without spaces"


@dataclasses.dataclass(frozen=True, kw_only=True)
class FilterParams(_Params):
    """The settings of `fscbf ros2 filter` (node `fscbf_filter`); see the module docstring.

    The filter runs on the dynamic unicycle `x = (p_x, p_y, psi, v)`, `u = (a, omega)`
    (paper V-B/V-C): the nominal `Twist (v_ref, omega_ref)` becomes
    `u_ref = (nominal_gain (v_ref - v), omega_ref)`, and the filtered `(a, omega)` is
    published as `Twist (clip(v + a dt, min_speed, max_speed), omega)`, `dt` the commands'
    period (at most `1 / rate`).
    """

    NODE: ClassVar[str] = "fscbf_filter"
    OBSTACLE_SOURCES: ClassVar[tuple[str, ...]] = ("scan", "map", "none")
    FEEDBACK: ClassVar[tuple[str, ...]] = ("open_loop", "closed_loop")
    POLICIES: ClassVar[tuple[str, ...]] = ("brake", "hold")
    PRECISIONS: ClassVar[tuple[str, ...]] = ("float32", "float64")

    controller: str = _field("fs-cbf-qp", "safety filter: cbf-qp or fs-cbf-qp")
    method: str = _field(
        "chebyshev", "the FS-CBF-QP's volume estimator (ellipsoid, chebyshev, exact, smooth)"
    )
    alpha_v: float = _field(1.0, "FS barrier gain alpha_V", "1/s")
    epsilon: float = _field(0.01, "FS barrier offset epsilon", "m/s^2 * rad/s")
    penalty: float = _field(1000.0, "FS slack penalty M")
    barrier: str = _field("linear", "FS barrier h_V: linear (V - epsilon) or log (log V / epsilon)")
    precision: str = _field("float64", "the filter's floating point: float32 or float64")
    rate: float = _field(
        20.0,
        "the nominal commands' rate (nav2's smoothing_frequency, or controller_frequency "
        "without the smoother): the speed is integrated over their period, at most 1 / rate, "
        "and the watchdog runs at it",
        "Hz",
    )
    source_timeout: float = _field(
        0.5,
        "odometry, scan or humans (and their velocities) older than this stop the robot "
        "(the map is static once received)",
        "s",
    )
    cmd_timeout: float = _field(0.5, "no nominal command for this long stops the robot", "s")
    on_infeasible: str = _field(
        "brake", "an infeasible step publishes: brake (full deceleration) or hold (last command)"
    )
    velocity_feedback: str = _field(
        "open_loop",
        "the speed v the filter starts from: open_loop (the last published speed, as nav2's "
        "velocity_smoother) or closed_loop (odometry's twist)",
    )
    nominal_gain: float = _field(3.0, "k_v of a_ref = k_v (v_ref - v)", "1/s")
    robot_radius: float = _field(0.18, "the robot's disc", "m")
    max_speed: float = _field(0.26, "v <= max_speed, a CBF", "m/s")
    min_speed: float = _field(
        -0.26,
        "v >= min_speed, a CBF (0: never reverse, e.g. with a scanner that does not see behind)",
        "m/s",
    )
    speed_alpha: float = _field(2.0, "the speed CBFs' gain", "1/s")
    input_lo: tuple[float, ...] = _field(
        (-3.0, -3.0), "lower input bounds (a, omega)", "m/s^2, rad/s"
    )
    input_hi: tuple[float, ...] = _field(
        (3.0, 3.0), "upper input bounds (a, omega)", "m/s^2, rad/s"
    )
    obstacle_source: str = _field(
        "scan", "walls from: scan (LaserScan), map (OccupancyGrid, ray cast) or none"
    )
    sectors: int = _field(
        12, "obstacle directions: the nearest return per sector (paper: 12, every 30 deg)"
    )
    max_range: float = _field(3.0, "obstacle points beyond this are ignored", "m")
    obstacle_margin: float = _field(
        0.07, "safe distance to a wall point = robot_radius + this", "m"
    )
    obstacle_alphas: tuple[float, ...] = _field(
        (2.0, 6.0), "the wall HOCBFs' gains (alpha_1, alpha_2)"
    )
    use_humans: bool = _field(
        True, "humans are an input: without fresh humans messages the robot stops"
    )
    max_humans: int = _field(10, "the nearest this many humans get a CBF row each")
    human_radius: float = _field(0.25, "a human's disc", "m")
    human_margin: float = _field(0.1, "safe distance = robot_radius + human_radius + this", "m")
    human_alphas: tuple[float, ...] = _field(
        (2.0, 6.0), "the human HOCBFs' gains (alpha_1, alpha_2)"
    )
    sensing_range: float = _field(4.0, "humans nearer than this get a CBF row", "m")
    world_frame: str = _field("odom", "the frame of odometry, humans and the map")
    base_frame: str = _field("base_link", "the robot's frame (odometry's child frame)")
    scan_frame: str = _field("", "the LaserScan's frame; empty: base_frame")
    scan_offset: tuple[float, ...] = _field(
        (0.0, 0.0, 0.0),
        "the pose (x, y, yaw) of scan_frame in base_frame: the laser's mounting, as a "
        "static tf would give it (no tf is looked up)",
        "m, m, rad",
    )
    odom_topic: str = _field("odom", "nav_msgs/Odometry in")
    cmd_vel_in_topic: str = _field("cmd_vel_smoothed", "the nominal command in (Twist)")
    cmd_vel_out_topic: str = _field("cmd_vel", "the filtered command out (Twist)")
    enable_stamped_cmd_vel: bool = _field(False, "TwistStamped in and out, as newer nav2 publishes")
    scan_topic: str = _field("scan", "sensor_msgs/LaserScan in (obstacle_source: scan)")
    map_topic: str = _field("map", "nav_msgs/OccupancyGrid in (obstacle_source: map)")
    humans_topic: str = _field("humans", "geometry_msgs/PoseArray in: the humans' positions")
    humans_velocity_topic: str = _field(
        "humans/velocities",
        "std_msgs/Float64MultiArray in: (vx, vy) per pose of humans_topic, in its order",
    )
    state_topic: str = _field("fscbf/state", "diagnostic_msgs/DiagnosticArray out")
    markers_topic: str = _field("fscbf/markers", "visualization_msgs/MarkerArray out")
    marker_scale: float = _field(
        0.1, "the feasible polygon's marker: metres per unit of a and of omega", "m"
    )

    def problems(self) -> Iterator[tuple[str, str]]:
        yield from _one_of(self, "controller", tuple(CONTROLLERS))
        if self.controller == "fs-cbf-qp":
            yield from _one_of(self, "method", tuple(n for n in METHODS if n != "monte_carlo"))
            if self.method in METHODS and not estimator(self.method).differentiable:
                yield "method", "must have a gradient (monte_carlo has none)"
        yield from _one_of(self, "barrier", ("linear", "log"))
        if self.barrier == "log" and not self.epsilon > 0:
            yield "epsilon", "must be > 0 for barrier log"
        yield from _one_of(self, "precision", self.PRECISIONS)
        if not (math.isfinite(self.min_speed) and self.min_speed <= 0):
            yield "min_speed", "must be a finite number <= 0 (m/s)"
        if len(self.scan_offset) != 3 or not all(math.isfinite(v) for v in self.scan_offset):
            yield "scan_offset", "must be three finite numbers (x m, y m, yaw rad)"
        yield from _positive(
            self, "alpha_v", "penalty", "rate", "source_timeout", "cmd_timeout",
            "nominal_gain", "robot_radius", "max_speed", "speed_alpha", "max_range",
            "human_radius", "sensing_range", "marker_scale",
        )  # fmt: skip
        for n in ("epsilon", "obstacle_margin", "human_margin"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v >= 0):
                yield n, "must be a finite number >= 0"
        yield from _one_of(self, "on_infeasible", self.POLICIES)
        yield from _one_of(self, "velocity_feedback", self.FEEDBACK)
        yield from _one_of(self, "obstacle_source", self.OBSTACLE_SOURCES)
        for n in ("input_lo", "input_hi"):
            v = getattr(self, n)
            if len(v) != 2 or not all(math.isfinite(a) for a in v):
                yield n, "must be two finite numbers (a in m/s^2, omega in rad/s)"
        if len(self.input_lo) == 2 and len(self.input_hi) == 2:
            if not all(lo < 0 < hi for lo, hi in zip(self.input_lo, self.input_hi, strict=True)):
                yield "input_lo", "must be < 0 < input_hi in each input (braking needs a < 0)"
        if not 1 <= self.sectors <= 360:
            yield "sectors", "must be an integer in [1, 360]"
        if not 1 <= self.max_humans <= 200:
            yield "max_humans", "must be an integer in [1, 200]"
        yield from _gains(self, "obstacle_alphas", 2)
        yield from _gains(self, "human_alphas", 2)
        yield from _topic(
            self, "world_frame", "base_frame", "odom_topic", "cmd_vel_in_topic",
            "cmd_vel_out_topic", "scan_topic", "map_topic", "humans_topic",
            "humans_velocity_topic", "state_topic", "markers_topic",
        )  # fmt: skip
        if self.cmd_vel_in_topic == self.cmd_vel_out_topic:
            yield "cmd_vel_out_topic", "must differ from cmd_vel_in_topic"


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimParams(_Params):
    """The settings of `fscbf ros2 sim` (node `fscbf_sim`): the robot (integrating the
    commanded Twist: `v` follows the command, `psi` turns at `omega`), the humans and the
    map of a study scene, and a nominal controller in place of nav2's (its Twist on
    `cmd_vel_nominal_topic`)."""

    NODE: ClassVar[str] = "fscbf_sim"
    SCENES: ClassVar[tuple[str, ...]] = ("hospital",)

    scene: str = _field("hospital", "the study scene (hospital: paper case study 3)")
    map_path: str = _field("", "hospital: a map_server YAML; empty: the built-in floor plan")
    humans: int = _field(6, "hospital: walking humans")
    seed: int = _field(0, "hospital: the humans' routes are drawn from this seed")
    rate: float = _field(20.0, "the simulation and publishing rate", "Hz")
    beams: int = _field(360, "the simulated LaserScan's beams over 360 deg")
    scan_range: float = _field(3.5, "the LaserScan's range_max (turtlebot3 LDS)", "m")
    world_frame: str = _field("odom", "the frame of odometry, humans and the map")
    base_frame: str = _field("base_link", "the robot's frame")
    odom_topic: str = _field("odom", "nav_msgs/Odometry out")
    cmd_vel_topic: str = _field("cmd_vel", "the command the robot obeys (Twist in)")
    cmd_vel_nominal_topic: str = _field(
        "cmd_vel_smoothed", "the nominal controller's Twist out (for the filter)"
    )
    enable_stamped_cmd_vel: bool = _field(False, "TwistStamped in and out")
    scan_topic: str = _field("scan", "sensor_msgs/LaserScan out")
    map_topic: str = _field("map", "nav_msgs/OccupancyGrid out (transient local)")
    humans_topic: str = _field("humans", "geometry_msgs/PoseArray out")
    humans_velocity_topic: str = _field(
        "humans/velocities", "std_msgs/Float64MultiArray out: (vx, vy) per human"
    )

    def problems(self) -> Iterator[tuple[str, str]]:
        yield from _one_of(self, "scene", self.SCENES)
        yield from _positive(self, "rate", "scan_range")
        if not 1 <= self.humans <= 200:
            yield "humans", "must be an integer in [1, 200]"
        if self.seed < 0:
            yield "seed", "must be an integer >= 0"
        if not 4 <= self.beams <= 4096:
            yield "beams", "must be an integer in [4, 4096]"
        yield from _topic(
            self, "world_frame", "base_frame", "odom_topic", "cmd_vel_topic",
            "cmd_vel_nominal_topic", "scan_topic", "map_topic", "humans_topic",
            "humans_velocity_topic",
        )  # fmt: skip
