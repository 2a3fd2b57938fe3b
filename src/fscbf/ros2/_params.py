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

import dataclasses
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, ClassVar, Self

import yaml

from .. import schema
from ..controllers import PAPER_FILTERS
from ..geometry import METHODS, estimator
from ..schema import Problem, finite, in_range, one_of, positive, problem

#: the filters the node runs: the QP filters (an MPC filter's state, its plan, is not in the
#: node's state messages; the MPC filters run in the simulations, `fscbf hospital run`)
NODE_CONTROLLERS = PAPER_FILTERS

__all__ = ["FilterParams", "ParameterError", "SimParams"]


class ParameterError(schema.SchemaError):
    """A node parameter (or parameter file) is unusable: `source` (the file, or
    ``node '<name>'``), `key` (the parameter; empty for a problem of the whole file) and
    `problem` as :class:`fscbf.schema.SchemaError`'s."""

    def __str__(self) -> str:
        where = f"{self.source}: parameter '{self.key}'" if self.key else self.source
        return f"{where}: {self.problem}"


def _field(default: Any, doc: str, unit: str = "") -> Any:
    return dataclasses.field(default=default, metadata={"doc": doc, "unit": unit})


#: parameters every ROS 2 node has (nav2's parameter files set them in each section):
#: accepted in a file and left to ROS
_ROS_OWN = ("use_sim_time", "qos_overrides", "start_type_description_service")


def _names(section: Any, *names: str) -> Iterator[Problem]:
    """Each named field a non-empty ROS name (topic or frame) without spaces."""
    for n in names:
        v = getattr(section, n)
        if not v or any(c.isspace() for c in v):
            yield problem(n, "a non-empty name without spaces", v)


def _listed(value: Any) -> Any:
    """ROS arrays (lists, `array.array`, ...) as lists, which the schema takes for tuples."""
    if isinstance(value, str | bytes | Mapping) or not hasattr(value, "__iter__"):
        return value
    return list(value)


class _Params(schema.Section):
    """Shared machinery: the schema's typed, validated sections; YAML files; ROS
    declaration (:meth:`fields`, :meth:`describe`)."""

    ERROR: ClassVar[type[schema.SchemaError]] = ParameterError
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
    def from_mapping(cls, values: Mapping[str, Any], source: str = "parameters") -> Self:
        """Parameters from `values` (names as the fields; absent ones take the defaults;
        ROS's own, such as `use_sim_time`, are left to ROS). Raises
        :class:`ParameterError` naming `source` and the first unknown, mistyped or invalid
        parameter."""
        data = {k: _listed(v) for k, v in values.items() if k not in _ROS_OWN}
        return schema.parse(data, cls, source)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str], node: str | None = None) -> Self:
        """The parameters of node `node` (default :attr:`NODE`) in the ROS 2 parameter file
        `path` (its `/**:`, `<node>:` and `/<node>:` sections merged, in that order, so
        the node's own win)."""
        source, node = os.fspath(path), node or cls.NODE
        try:
            doc = yaml.safe_load(Path(path).read_text())
        except OSError as e:
            raise ParameterError(source, "", f"cannot read the file: {e.strerror or e}") from None
        except yaml.YAMLError as e:
            raise ParameterError(source, "", f"invalid YAML: {e}") from None
        if not isinstance(doc, dict):
            raise ParameterError(
                source, "", f"expected a mapping of node names to sections, got {doc!r:.60}"
            )
        merged: dict[str, Any] = {}
        for key in ("/**", node, "/" + node):
            section = doc.get(key)
            if section is None:
                continue
            if not isinstance(section, dict) or not isinstance(
                section.get("ros__parameters", {}), dict
            ):
                raise ParameterError(
                    source, "", f"section {key!r} needs a `ros__parameters` mapping"
                )
            merged.update(section.get("ros__parameters") or {})
        return cls.from_mapping(merged, source=source)

    def to_mapping(self) -> dict[str, Any]:
        """The values by name, tuples as lists (as ROS and YAML take them)."""
        return schema.as_data(self)

    def to_yaml(self, node: str | None = None) -> str:
        """The parameters as a ROS 2 parameter file (every value, for editing)."""
        return yaml.safe_dump(
            {node or self.NODE: {"ros__parameters": self.to_mapping()}}, sort_keys=False
        )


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
    BARRIERS: ClassVar[tuple[str, ...]] = ("linear", "log")
    VELOCITY_FORMATS: ClassVar[tuple[str, ...]] = ("stamped", "unstamped")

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
        "odometry, scan or humans older than this stop the robot (humans' velocities "
        "older count as missing; the map is static once received)",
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
    input_lo: tuple[float, float] = _field(
        (-3.0, -3.0), "lower input bounds (a, omega)", "m/s^2, rad/s"
    )
    input_hi: tuple[float, float] = _field(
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
    obstacle_alphas: tuple[float, float] = _field(
        (2.0, 6.0), "the wall HOCBFs' gains (alpha_1, alpha_2)"
    )
    use_humans: bool = _field(
        True, "humans are an input: without fresh humans messages the robot stops"
    )
    max_humans: int = _field(10, "the nearest this many humans get a CBF row each")
    human_radius: float = _field(0.25, "a human's disc", "m")
    human_margin: float = _field(0.1, "safe distance = robot_radius + human_radius + this", "m")
    human_alphas: tuple[float, float] = _field(
        (2.0, 6.0), "the human HOCBFs' gains (alpha_1, alpha_2)"
    )
    sensing_range: float = _field(4.0, "humans nearer than this get a CBF row", "m")
    world_frame: str = _field("odom", "the frame of odometry, humans and the map")
    base_frame: str = _field("base_link", "the robot's frame (odometry's child frame)")
    scan_frame: str = _field("", "the LaserScan's frame; empty: base_frame")
    scan_offset: tuple[float, float, float] = _field(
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
        "the humans' velocities in, (vx, vy) per pose of humans_topic in its order: "
        "sensor_msgs/MultiDOFJointState (its twist array; humans_velocity_format: stamped) or "
        "std_msgs/Float64MultiArray (unstamped)",
    )
    humans_velocity_format: str = _field(
        "stamped",
        "stamped: velocities are a MultiDOFJointState in world_frame, used only with the "
        "poses' header stamp (within humans_stamp_tolerance) and count; unstamped: a "
        "Float64MultiArray [vx0, vy0, vx1, ...] paired with the latest poses by arrival "
        "(a tracker that reorders between the two messages mislabels velocities)",
    )
    humans_stamp_tolerance: float = _field(
        0.001,
        "stamped velocities belong to the poses when their header stamps differ by at most "
        "this (and the counts agree); else the humans count as standing still",
        "s",
    )
    report_inputs: bool = _field(
        False,
        "the state also carries what each command used (the state x, dt, the input "
        "messages' stamps, the warm start): enough to recompute it",
    )
    state_topic: str = _field("fscbf/state", "diagnostic_msgs/DiagnosticArray out")
    markers_topic: str = _field("fscbf/markers", "visualization_msgs/MarkerArray out")
    marker_scale: float = _field(
        0.1, "the feasible polygon's marker: metres per unit of a and of omega", "m"
    )

    def validate(self) -> Iterator[Problem]:
        yield from one_of(self, "controller", NODE_CONTROLLERS)
        if self.controller == "fs-cbf-qp":
            if self.method in METHODS and not estimator(self.method).differentiable:
                yield problem(
                    "method", "an estimator with a gradient (the FS-CBF-QP differentiates V)",
                    self.method,
                )  # fmt: skip
            else:
                smooth = tuple(n for n in METHODS if estimator(n).differentiable)
                yield from one_of(self, "method", smooth)
        yield from one_of(self, "barrier", self.BARRIERS)
        if self.barrier == "log" and not self.epsilon > 0:
            yield problem(
                "epsilon", "a number > 0 with barrier 'log' (log V / epsilon)", self.epsilon
            )
        yield from one_of(self, "precision", self.PRECISIONS)
        yield from in_range(self, "min_speed", hi=0)
        yield from finite(self, "scan_offset")
        yield from positive(
            self, "alpha_v", "penalty", "rate", "source_timeout", "cmd_timeout",
            "nominal_gain", "robot_radius", "max_speed", "speed_alpha", "max_range",
            "human_radius", "sensing_range", "marker_scale",
        )  # fmt: skip
        yield from positive(self, "epsilon", "obstacle_margin", "human_margin", allow_zero=True)
        yield from one_of(self, "on_infeasible", self.POLICIES)
        yield from one_of(self, "velocity_feedback", self.FEEDBACK)
        yield from one_of(self, "humans_velocity_format", self.VELOCITY_FORMATS)
        # within the time velocity messages are kept for pairing
        hi = self.source_timeout if self.source_timeout > 0 else None
        yield from in_range(self, "humans_stamp_tolerance", lo=0, hi=hi)
        yield from one_of(self, "obstacle_source", self.OBSTACLE_SOURCES)
        # lo < 0 < hi in each input (braking needs a < 0)
        yield from in_range(self, "input_lo", hi=0, strict=True)
        yield from positive(self, "input_hi")
        yield from in_range(self, "sectors", lo=1, hi=360)
        yield from in_range(self, "max_humans", lo=1, hi=200)
        # the class-K gains of the second-order (HOCBF) walls and humans
        yield from positive(self, "obstacle_alphas", "human_alphas")
        yield from _names(
            self, "world_frame", "base_frame", "odom_topic", "cmd_vel_in_topic",
            "cmd_vel_out_topic", "scan_topic", "map_topic", "humans_topic",
            "humans_velocity_topic", "state_topic", "markers_topic",
        )  # fmt: skip
        if self.cmd_vel_in_topic == self.cmd_vel_out_topic:
            yield problem(
                "cmd_vel_out_topic",
                f"a topic other than cmd_vel_in_topic {self.cmd_vel_in_topic!r}",
                self.cmd_vel_out_topic,
            )


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimParams(_Params):
    """The settings of `fscbf ros2 sim` (node `fscbf_sim`): the robot (integrating the
    commanded Twist: `v` follows the command, `psi` turns at `omega`), the humans and the
    map of a study scene, and a nominal controller in place of nav2's (its Twist on
    `cmd_vel_nominal_topic`)."""

    NODE: ClassVar[str] = "fscbf_sim"
    SCENES: ClassVar[tuple[str, ...]] = ("hospital",)

    scene: str = _field("hospital", "the study scene (hospital: paper case study 3)")
    map: str = _field(
        "floor-plan", "hospital: a built-in map (floor-plan, aws-hospital) or a map_server YAML"
    )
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
        "humans/velocities",
        "the humans' velocities out, (vx, vy) per pose of humans_topic: "
        "sensor_msgs/MultiDOFJointState with the poses' stamp (stamped) or "
        "std_msgs/Float64MultiArray (unstamped)",
    )
    humans_velocity_format: str = _field(
        "stamped", "stamped (MultiDOFJointState) or unstamped (Float64MultiArray), as the filter"
    )

    def validate(self) -> Iterator[Problem]:
        yield from one_of(self, "scene", self.SCENES)
        yield from one_of(self, "humans_velocity_format", FilterParams.VELOCITY_FORMATS)
        yield from positive(self, "rate", "scan_range")
        yield from in_range(self, "humans", lo=1, hi=200)
        yield from in_range(self, "seed", lo=0)
        yield from in_range(self, "beams", lo=4, hi=4096)
        yield from _names(
            self, "world_frame", "base_frame", "odom_topic", "cmd_vel_topic",
            "cmd_vel_nominal_topic", "scan_topic", "map_topic", "humans_topic",
            "humans_velocity_topic",
        )  # fmt: skip
