"""`fscbf ros2 filter`: the FS-CBF safety filter as a managed (lifecycle) ROS 2 node.

The node sits where nav2's `collision_monitor` sits, last in the velocity pipeline: the
nominal command in on `cmd_vel_in_topic`, the filtered one out on `cmd_vel_out_topic`.
Its logic is :class:`fscbf.ros2.CommandFilter` (see there for the model, the sources and
the faults); this module turns messages into its inputs and its commands into messages.

- **configure**: the parameters are read and validated (a bad one fails the transition
  with its name), the filter is built and its step compiled, topics are created;
- **activate**: commands flow; a watchdog timer at `rate` Hz publishes zero velocity
  while an input is stale or missing;
- **deactivate**: one zero command, then silence; **cleanup** frees everything.

Every nominal command is filtered at once (as collision_monitor does), so the latency
from it to the command out is one filter step. After the command, the node publishes
`state_topic` (`diagnostic_msgs/DiagnosticArray`, one status `fscbf_filter`; its values
are listed in :data:`STATE_KEYS`) and `markers_topic` (`visualization_msgs/MarkerArray`:
the feasible polygon of `(a, omega)` drawn around the robot, `marker_scale` metres per
unit, the chosen and the nominal input, and the live obstacle and human centres).

The state counts what the node published (`seq`, every command out, stops included;
`cmd_stamp`, the stamp of a stamped one) and rejected (`rejected`, and `rejections`, a JSON
object of counts by input and reason, numbers and quoted names left out: `{"scan: empty
scan (no ranges)": 3}`). With `report_inputs` it also carries :data:`INPUT_KEYS`, what the
step used, in JSON: `x` (the state), `dt`, `input_stamps` (the header stamps, ns, of the
messages used, by input; null where missing) and `warm_start` (the
:class:`~fscbf.FilterState` the step started from, by field): with the messages named,
the command can be recomputed with the library's filter alone
(`benchmarks/soak_ros2.py` does, for every command).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import time
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseArray, Twist, TwistStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import LaserScan, MultiDOFJointState
from std_msgs.msg import ColorRGBA, Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from ._core import Command, CommandFilter, polygon_vertices, yaw_of_quaternion
from ._params import FilterParams
from ._sources import rejection_kind, stamp_text

__all__ = ["INPUT_KEYS", "STATE_KEYS", "FilterNode", "rejection_kind", "stamp_ns"]

#: the `KeyValue` keys of the state message, in order
STATE_KEYS = (
    "applied", "step_status", "reason", "v", "omega", "a", "a_ref", "omega_ref",
    "volume", "volume_status", "chebyshev_margin", "margin_status", "fs_slack",
    "fs_volume", "fs_row", "conflicts", "warnings", "step_time_us", "rejected",
    "last_rejection", "rejections", "seq", "cmd_stamp",
)  # fmt: skip
#: the keys `report_inputs` adds after :data:`STATE_KEYS` (JSON values; empty for a stop)
INPUT_KEYS = ("x", "dt", "input_stamps", "warm_start")
#: distinct rejection kinds counted by name; more are counted as "other"
MAX_KINDS = 64

_LEVEL = {0: DiagnosticStatus.OK, 1: DiagnosticStatus.WARN, 2: DiagnosticStatus.ERROR}


def stamp_ns(stamp: Any) -> int:
    """A `builtin_interfaces/Time` as integer nanoseconds."""
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.9g}"
    if isinstance(v, list):
        return ", ".join(map(str, v))
    return str(v)


class FilterNode(LifecycleNode):
    """The lifecycle node `fscbf_filter` (see the module docstring). Every
    :class:`FilterParams` field is a read-only parameter of the same name."""

    def __init__(self, name: str = FilterParams.NODE, **kwargs: Any):
        super().__init__(name, **kwargs)
        for f in FilterParams.fields():
            default = f.default
            self.declare_parameter(
                f.name,
                list(default) if isinstance(default, tuple) else default,
                ParameterDescriptor(
                    description=FilterParams.describe(f.name),
                    read_only=True,
                    dynamic_typing=True,  # [2, 6] in a file is an integer array
                ),
            )
        self.core: CommandFilter | None = None
        self.params: FilterParams | None = None
        self.rejected = 0
        self.last_rejection = ""
        #: rejections by `"<input>: <kind>"` (:func:`rejection_kind`)
        self.rejections: collections.Counter[str] = collections.Counter()
        #: commands published (stops included)
        self.seq = 0
        self._cmd_stamp = ""
        self.last_command: Command | None = None
        self._entities: list[Any] = []
        self._timer: Any = None
        self._pub_cmd: Any = None
        self._pub_state: Any = None
        self._pub_markers: Any = None
        self._active = False
        self._stopped_reason = ""

    # ------------------------------------------------------------------ lifecycle

    def read_params(self) -> FilterParams:
        """The node's parameters, validated (raises :class:`ParameterError`)."""
        values = {f.name: self.get_parameter(f.name).value for f in FilterParams.fields()}
        return FilterParams.from_mapping(values, source=f"node {self.get_name()!r}")

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            p = self.params = self.read_params()
            t0 = time.perf_counter()
            self.core = CommandFilter(p)
        except ValueError as e:  # a ParameterError, or a filter's own check
            self.get_logger().error(str(e))
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(
            f"{p.controller} on the dynamic unicycle, compiled in "
            f"{time.perf_counter() - t0:.1f} s; {p.cmd_vel_in_topic} -> {p.cmd_vel_out_topic}"
        )
        twist = TwistStamped if p.enable_stamped_cmd_vel else Twist
        self._pub_cmd = self.create_lifecycle_publisher(twist, p.cmd_vel_out_topic, 10)
        self._pub_state = self.create_lifecycle_publisher(DiagnosticArray, p.state_topic, 10)
        self._pub_markers = self.create_lifecycle_publisher(MarkerArray, p.markers_topic, 10)
        # the latest message only (keep last 1): after a busy moment the node must not
        # work through a backlog of old messages as if they were fresh; best effort
        # matches reliable and best-effort publishers alike
        latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        subs = [
            (Odometry, p.odom_topic, self._on_odom, latest),
            (twist, p.cmd_vel_in_topic, self._on_cmd, QoSProfile(depth=1)),
            (PoseArray, p.humans_topic, self._on_humans, latest),
        ]
        # velocities are kept for pairing by stamp: several, so that a late PoseArray
        # still finds its own (the source keeps them up to source_timeout)
        if p.humans_velocity_format == "stamped":
            vel = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
            subs.append((MultiDOFJointState, p.humans_velocity_topic, self._on_human_vel, vel))
        else:
            subs.append((Float64MultiArray, p.humans_velocity_topic, self._on_human_vel, latest))
        if p.obstacle_source == "scan":
            subs.append((LaserScan, p.scan_topic, self._on_scan, latest))
        elif p.obstacle_source == "map":
            latched = QoSProfile(
                depth=1,
                durability=DurabilityPolicy.TRANSIENT_LOCAL,
                reliability=ReliabilityPolicy.RELIABLE,
            )
            subs.append((OccupancyGrid, p.map_topic, self._on_map, latched))
        self._entities = [self.create_subscription(*s) for s in subs]
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        assert self.params is not None
        self._active = True
        self._timer = self.create_timer(1.0 / self.params.rate, self._on_watchdog)
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._pub_cmd is not None:
            self._publish_command(0.0, 0.0)  # the last word: stand still
        if self.core is not None:
            self.core.reset()
        self._active = False
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        for s in self._entities:
            self.destroy_subscription(s)
        self._entities = []
        for pub in (self._pub_cmd, self._pub_state, self._pub_markers):
            if pub is not None:
                self.destroy_lifecycle_publisher(pub)
        self._pub_cmd = self._pub_state = self._pub_markers = None
        self.core = None
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._active:
            self.on_deactivate(state)
        return TransitionCallbackReturn.SUCCESS

    # ------------------------------------------------------------------ inputs

    def _reject(self, why: str | None, source: str) -> None:
        if why:
            self.rejected += 1
            self.last_rejection = why
            kind = f"{source}: {rejection_kind(why)}"
            if kind not in self.rejections and len(self.rejections) >= MAX_KINDS:
                kind = f"{source}: other"
            self.rejections[kind] += 1
            self.get_logger().warning(f"rejected: {why}", throttle_duration_sec=1.0)

    def _yaw(self, q: Any, what: str, source: str) -> float | None:
        """The yaw of orientation `q`, or None (and the message rejected) when `q` is not
        a unit quaternion."""
        yaw = yaw_of_quaternion(q.x, q.y, q.z, q.w)
        if yaw is None:
            self._reject(f"{what} orientation is not a unit quaternion: {q}", source)
        return yaw

    def _on_odom(self, msg: Odometry) -> None:
        if self.core is None:
            return
        pos = msg.pose.pose.position
        yaw = self._yaw(msg.pose.pose.orientation, "odometry", "odometry")
        if yaw is None:
            return
        why = self.core.odometry(
            time.monotonic(),
            msg.header.frame_id,
            msg.child_frame_id,
            pos.x,
            pos.y,
            yaw,
            msg.twist.twist.linear.x,
            stamp_ns(msg.header.stamp),
        )
        self._reject(why, "odometry")

    def _on_scan(self, msg: LaserScan) -> None:
        if self.core is None:
            return
        why = self.core.scan(
            time.monotonic(),
            msg.header.frame_id,
            np.asarray(msg.ranges, dtype=float),
            msg.angle_min,
            msg.angle_increment,
            msg.range_min,
            msg.range_max,
            stamp=stamp_ns(msg.header.stamp),
        )
        self._reject(why, "scan")

    def _on_map(self, msg: OccupancyGrid) -> None:
        if self.core is None:
            return
        info, o = msg.info, msg.info.origin
        yaw = self._yaw(o.orientation, "map origin", "map")
        if yaw is None:
            return
        why = self.core.occupancy(
            time.monotonic(),
            msg.header.frame_id,
            np.asarray(msg.data, dtype=np.int16),
            info.width,
            info.height,
            info.resolution,
            (o.position.x, o.position.y, yaw),
            stamp=stamp_ns(msg.header.stamp),
        )
        self._reject(why, "map")

    def _on_humans(self, msg: PoseArray) -> None:
        if self.core is None:
            return
        pos = np.array([[q.position.x, q.position.y] for q in msg.poses], float).reshape(-1, 2)
        h = msg.header
        self._reject(
            self.core.humans(time.monotonic(), h.frame_id, pos, stamp_ns(h.stamp)), "humans"
        )

    def _on_human_vel(self, msg: MultiDOFJointState | Float64MultiArray) -> None:
        if self.core is None:
            return
        now = time.monotonic()
        if isinstance(msg, Float64MultiArray):
            why = self.core.human_velocities(now, np.asarray(msg.data, float))
        elif msg.joint_names and len(msg.joint_names) != len(msg.twist):
            why = (
                f"humans' velocities: {len(msg.twist)} twists for {len(msg.joint_names)} "
                "joint_names (one twist per name, or no names)"
            )
        else:
            v = np.array([[t.linear.x, t.linear.y] for t in msg.twist], float).reshape(-1, 2)
            h = msg.header
            why = self.core.human_velocities(now, v, stamp_ns(h.stamp), h.frame_id)
        self._reject(why, "velocities")

    def _on_cmd(self, msg: Twist | TwistStamped) -> None:
        if self.core is None or not self._active:
            return
        stamped = isinstance(msg, TwistStamped)
        tw = msg.twist if stamped else msg
        stamp = stamp_ns(msg.header.stamp) if stamped else 0
        why = self.core.nominal(time.monotonic(), tw.linear.x, tw.angular.z, stamp)
        if why:
            self._reject(why, "nominal")
            return
        cmd = self.core.command(time.monotonic())
        stamp = msg.header.stamp if isinstance(msg, TwistStamped) else None
        self._publish_command(cmd.v, cmd.omega, stamp)
        self._report(cmd)

    def _on_watchdog(self) -> None:
        if self.core is None or not self._active:
            return
        cmd = self.core.watchdog(time.monotonic())
        if cmd is None:
            self._stopped_reason = ""
            return
        self._publish_command(0.0, 0.0)
        # once per reason, not per age (`odometry is 0.52 s old`, then 0.53 s, ...)
        kind = rejection_kind(cmd.reason)
        if kind != self._stopped_reason:
            self.get_logger().warning(f"stopping: {cmd.reason}")
            self._stopped_reason = kind
        self._report(cmd)

    # ------------------------------------------------------------------ outputs

    def _publish_command(self, v: float, omega: float, stamp: Any = None) -> None:
        """The command out; a stamped one carries the stamp of the nominal command it
        answers (so latency can be traced end to end), a watchdog stop the time now."""
        assert self.params is not None
        tw = Twist()
        tw.linear.x, tw.angular.z = float(v), float(omega)
        self.seq += 1
        if self.params.enable_stamped_cmd_vel:
            msg = TwistStamped()
            msg.header.stamp = stamp if stamp is not None else self.get_clock().now().to_msg()
            msg.header.frame_id = self.params.base_frame
            msg.twist = tw
            self._cmd_stamp = stamp_text(stamp_ns(msg.header.stamp))
            self._pub_cmd.publish(msg)
        else:
            self._pub_cmd.publish(tw)

    def _report(self, cmd: Command) -> None:
        assert self.core is not None and self.params is not None
        cmd = self.core.measure(cmd)
        self.last_command = cmd
        stamp = self.get_clock().now().to_msg()
        u_ref = cmd.u_ref if cmd.u_ref is not None else (math.nan, math.nan)
        values = {
            "applied": cmd.applied,
            "step_status": cmd.status,
            "reason": cmd.reason,
            "v": cmd.v,
            "omega": cmd.omega,
            "a": cmd.a,
            "a_ref": float(u_ref[0]),
            "omega_ref": float(u_ref[1]),
            "volume": cmd.volume,
            "volume_status": cmd.volume_status,
            "chebyshev_margin": cmd.margin,
            "margin_status": cmd.margin_status,
            "fs_slack": cmd.fs_slack,
            "fs_volume": cmd.fs_volume,
            "fs_row": cmd.fs_row,
            "conflicts": cmd.conflicts,
            "warnings": cmd.warnings,
            "step_time_us": cmd.step_s * 1e6,
            "rejected": self.rejected,
            "last_rejection": self.last_rejection,
            "rejections": json.dumps(dict(self.rejections), ensure_ascii=False),
            "seq": self.seq,
            "cmd_stamp": self._cmd_stamp,
        }
        keys = STATE_KEYS
        if self.params.report_inputs:
            keys += INPUT_KEYS
            values.update(_inputs(cmd))
        status = DiagnosticStatus(
            level=_LEVEL[int(cmd.level)],
            name=self.get_name(),
            message=cmd.reason or f"{cmd.status}: {cmd.applied}",
            hardware_id=self.params.controller,
            values=[KeyValue(key=k, value=_fmt(values[k])) for k in keys],
        )
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = stamp
        self._pub_state.publish(arr)
        self._pub_markers.publish(self._markers(cmd, stamp))

    def _markers(self, cmd: Command, stamp: Any) -> MarkerArray:
        p = self.params
        assert p is not None
        s = p.marker_scale
        ok = cmd.applied == "filter"
        out = MarkerArray()

        def marker(mid: int, ns: str, kind: int, frame: str) -> Marker:
            m = Marker()
            m.header.stamp, m.header.frame_id = stamp, frame
            m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
            m.pose.orientation.w = 1.0
            return m

        poly = marker(0, "feasible_polygon", Marker.LINE_STRIP, p.base_frame)
        poly.scale.x = 0.01
        poly.color = ColorRGBA(r=0.1, g=0.8, b=0.2, a=1.0) if ok else ColorRGBA(r=0.9, a=1.0)
        if cmd.A is not None:
            V = polygon_vertices(cmd.A, cmd.b, cmd.mask)
            pts = [Point(x=float(a * s), y=float(w * s)) for a, w in V]
            poly.points = [*pts, pts[0]] if pts else []
        if not poly.points:
            poly.action = Marker.DELETE
        out.markers.append(poly)
        uu = marker(1, "inputs", Marker.SPHERE_LIST, p.base_frame)
        uu.scale.x = uu.scale.y = uu.scale.z = 0.03
        if cmd.u_ref is not None:
            uu.points = [
                Point(x=float(cmd.a * s), y=float(cmd.omega * s)),
                Point(x=float(cmd.u_ref[0] * s), y=float(cmd.u_ref[1] * s)),
            ]
            uu.colors = [ColorRGBA(b=1.0, a=1.0), ColorRGBA(r=0.6, g=0.6, b=0.6, a=1.0)]
        else:
            uu.action = Marker.DELETE
        out.markers.append(uu)
        obs = marker(2, "constraint_points", Marker.SPHERE_LIST, p.world_frame)
        obs.scale.x = obs.scale.y = obs.scale.z = 0.08
        obs.color = ColorRGBA(r=1.0, g=0.5, a=1.0)
        if cmd.points is not None and len(cmd.points):
            obs.points = [Point(x=float(x), y=float(y)) for x, y in cmd.points]
        else:
            obs.action = Marker.DELETE
        out.markers.append(obs)
        return out


def _inputs(cmd: Command) -> dict[str, str]:
    """The :data:`INPUT_KEYS` of `cmd` as JSON (floats exactly, as Python's repr); empty
    strings for a command no step ran for."""
    if cmd.x is None or cmd.warm is None:
        return dict.fromkeys(INPUT_KEYS, "")
    warm = {
        f.name: np.asarray(getattr(cmd.warm, f.name)).tolist() for f in dataclasses.fields(cmd.warm)
    }
    return {
        "x": json.dumps(np.asarray(cmd.x, float).tolist()),
        "dt": json.dumps(cmd.dt),
        "input_stamps": json.dumps(cmd.stamps),
        "warm_start": json.dumps(warm),
    }


def _stop_on_sigterm() -> None:
    import signal

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def main(args: list[str] | None = None, autostart: bool = True) -> None:
    """Run the node until Ctrl-C or SIGTERM (ROS arguments in `args`, e.g. `--ros-args
    --params-file F`); `autostart` configures and activates it (nav2's lifecycle manager
    would otherwise). On the way out it publishes one zero command (rclpy's own signal
    handler is off, so the context is still up for it)."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    _stop_on_sigterm()
    node = FilterNode()
    try:
        if autostart:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise SystemExit("fscbf_filter: configure failed (see the error above)")
            node.trigger_activate()
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        if node._active:
            node.trigger_deactivate()  # publishes the zero command
        node.destroy_node()
        rclpy.try_shutdown()
