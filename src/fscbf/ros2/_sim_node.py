"""`fscbf ros2 sim`: a node that plays the robot, the humans and the map (no Gazebo).

Every `1 / rate` s the node advances its :class:`fscbf.ros2.World` under the latest
command on `cmd_vel_topic` (zero before the first), then publishes what a robot stack
would see:

- `odom_topic` (`nav_msgs/Odometry`, `world_frame` -> `base_frame`, pose and twist);
- `scan_topic` (`sensor_msgs/LaserScan` in `base_frame`, `beams` beams over 360 deg from
  angle 0, inf for no return);
- `humans_topic` (`geometry_msgs/PoseArray`, world frame) and `humans_velocity_topic`:
  the velocities in the poses' order, a `sensor_msgs/MultiDOFJointState` with the poses'
  header (stamp and frame; `joint_names` `human_0`, ..., `twist[i].linear` the velocity of
  pose `i`; `humans_velocity_format: stamped`, the default; published just before the
  poses and best effort as they are, so that the filter holds them when the poses arrive) or a
  `std_msgs/Float64MultiArray` `[vx0, vy0, vx1, ...]` (`unstamped`);
- `cmd_vel_nominal_topic` (`Twist`): the study's waypoint follower along the planned
  route, in the place of nav2's controller, so `fscbf ros2 filter` runs end to end;
- `map_topic` (`nav_msgs/OccupancyGrid`, transient local, once).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import Pose, PoseArray, Twist, TwistStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import LaserScan, MultiDOFJointState
from std_msgs.msg import Float64MultiArray

from ._filter_node import _stop_on_sigterm
from ._params import SimParams
from ._world import World

__all__ = ["SimNode"]


class SimNode(Node):
    """The node `fscbf_sim` (see the module docstring). Every :class:`SimParams` field is
    a read-only parameter; `start`/`goal` (m) override the scene's."""

    def __init__(
        self,
        name: str = SimParams.NODE,
        *,
        start: Sequence[float] | None = None,
        goal: Sequence[float] | None = None,
        **kwargs: Any,
    ):
        super().__init__(name, **kwargs)
        for f in SimParams.fields():
            self.declare_parameter(
                f.name,
                f.default,
                ParameterDescriptor(
                    description=SimParams.describe(f.name), read_only=True, dynamic_typing=True
                ),
            )
        values = {f.name: self.get_parameter(f.name).value for f in SimParams.fields()}
        self.params = p = SimParams.from_mapping(values, source=f"node {name!r}")
        self.world = World(p, start=start, goal=goal)
        self.command = (0.0, 0.0)
        self.commands = 0
        twist = TwistStamped if p.enable_stamped_cmd_vel else Twist
        self._twist = twist
        self.create_subscription(twist, p.cmd_vel_topic, self._on_cmd, 10)
        self._odom = self.create_publisher(Odometry, p.odom_topic, 10)
        self._scan = self.create_publisher(LaserScan, p.scan_topic, qos_profile_sensor_data)
        self._humans = self.create_publisher(PoseArray, p.humans_topic, qos_profile_sensor_data)
        hvel = MultiDOFJointState if p.humans_velocity_format == "stamped" else Float64MultiArray
        self._hvel = self.create_publisher(hvel, p.humans_velocity_topic, qos_profile_sensor_data)
        self._nominal = self.create_publisher(twist, p.cmd_vel_nominal_topic, 10)
        latched = QoSProfile(
            depth=1,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
            reliability=ReliabilityPolicy.RELIABLE,
        )
        self._map = self.create_publisher(OccupancyGrid, p.map_topic, latched)
        self._map.publish(self._grid_msg())
        self._timer = self.create_timer(1.0 / p.rate, self._on_tick)

    def _on_cmd(self, msg: Twist | TwistStamped) -> None:
        tw = msg.twist if isinstance(msg, TwistStamped) else msg
        if math.isfinite(tw.linear.x) and math.isfinite(tw.angular.z):
            self.command = (tw.linear.x, tw.angular.z)
            self.commands += 1

    def _on_tick(self) -> None:
        self.world.step(*self.command)
        self.publish()

    def publish(self) -> None:
        """Publish the world as it is now (odometry, scan, humans, nominal command)."""
        p, w = self.params, self.world
        stamp = self.get_clock().now().to_msg()
        odom = Odometry()
        odom.header.stamp, odom.header.frame_id = stamp, p.world_frame
        odom.child_frame_id = p.base_frame
        odom.pose.pose.position.x, odom.pose.pose.position.y = float(w.x[0]), float(w.x[1])
        odom.pose.pose.orientation.z = math.sin(w.x[2] / 2)
        odom.pose.pose.orientation.w = math.cos(w.x[2] / 2)
        odom.twist.twist.linear.x = float(w.x[3])
        odom.twist.twist.angular.z = float(self.command[1])
        self._odom.publish(odom)
        scan = LaserScan()
        scan.header.stamp, scan.header.frame_id = stamp, p.base_frame
        scan.angle_min, scan.angle_increment = 0.0, 2 * math.pi / p.beams
        scan.angle_max = scan.angle_min + (p.beams - 1) * scan.angle_increment
        scan.range_min, scan.range_max = 0.05, float(p.scan_range)
        scan.scan_time = 1.0 / p.rate
        scan.ranges = w.ranges.astype(np.float32).tolist()
        self._scan.publish(scan)
        pos, vel = w.humans
        arr = PoseArray()
        arr.header.stamp, arr.header.frame_id = stamp, p.world_frame
        for x, y in pos:
            q = Pose()
            q.position.x, q.position.y, q.orientation.w = float(x), float(y), 1.0
            arr.poses.append(q)
        # the velocities first, with the poses' QoS (best effort): the filter keeps
        # velocity messages for their poses, so a step between the two messages still finds
        # the poses' own (poses first, or reliable velocities, which arrived ~20 ms after
        # best-effort poses here, and a step in between sees poses without velocities)
        self._hvel.publish(self.velocities_msg(arr.header, vel))
        self._humans.publish(arr)
        tw = Twist()
        tw.linear.x, tw.angular.z = w.nominal_cmd
        if p.enable_stamped_cmd_vel:
            msg = TwistStamped()
            msg.header.stamp, msg.header.frame_id, msg.twist = stamp, p.base_frame, tw
            self._nominal.publish(msg)
        else:
            self._nominal.publish(tw)

    def velocities_msg(self, header: Any, vel: np.ndarray) -> Any:
        """The humans' velocities `(M, 2)` as the `humans_velocity_format` message: a
        `MultiDOFJointState` with the poses' `header`, or a `Float64MultiArray`."""
        if self.params.humans_velocity_format != "stamped":
            return Float64MultiArray(data=np.asarray(vel, float).reshape(-1).tolist())
        msg = MultiDOFJointState()
        msg.header = header
        msg.joint_names = [f"human_{i}" for i in range(len(vel))]
        for vx, vy in vel:
            tw = Twist()
            tw.linear.x, tw.linear.y = float(vx), float(vy)
            msg.twist.append(tw)
        return msg

    def _grid_msg(self) -> OccupancyGrid:
        p, m = self.params, self.world.map
        g = OccupancyGrid()
        g.header.stamp, g.header.frame_id = self.get_clock().now().to_msg(), p.world_frame
        H, W = m.shape
        g.info.resolution = float(m.resolution)
        g.info.width, g.info.height = W, H
        g.info.origin.position.x, g.info.origin.position.y = m.origin[0], m.origin[1]
        g.info.origin.orientation.z = math.sin(m.origin[2] / 2)
        g.info.origin.orientation.w = math.cos(m.origin[2] / 2)
        g.data = self.world.occupancy_grid().reshape(-1).tolist()
        return g


def main(
    args: list[str] | None = None,
    start: Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
) -> None:
    """Run the sim node until Ctrl-C or SIGTERM (ROS arguments in `args`)."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    _stop_on_sigterm()
    node = SimNode(start=start, goal=goal)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
