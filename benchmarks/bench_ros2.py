"""The ROS 2 filter node's latency: from the last input message to the filtered command.

A driver (this process) publishes, at `--rate` Hz for `--duration` s, what a robot stack
would: odometry (the robot on a circle), a 360-beam scan of a corridor, 5 humans (a
`PoseArray` and their velocities, a `MultiDOFJointState` of the same stamp), then the
nominal Twist. `fscbf ros2 filter` runs in a subprocess (the
command as a user starts it, `--params` with `rate` and the controller) and answers each
nominal Twist with the filtered one. The commands are `TwistStamped`, and the node's
answer carries the stamp of the nominal command it answers: the latency of a command is
its arrival at the driver minus the publication of that nominal command (the last input);
both clocks are this machine's CLOCK_MONOTONIC. Reported: median, p99 and max (ms), the
node's own step time (`step_time_us` of its state topic), and, as a same-run reference,
the latency of a relay node that republishes the Twist with no computing (`--relay`):
what ROS 2's transport alone costs on this machine.

    python benchmarks/bench_ros2.py [--duration 60] [--rate 50] [--controller fs-cbf-qp]
        [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_compile import machine


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("ROS_DOMAIN_ID", str(101 - os.getpid() % 50))
    return env


def relay() -> None:
    """The reference node: `cmd_vel_smoothed` -> `cmd_vel`, no computing."""
    import rclpy
    from geometry_msgs.msg import TwistStamped

    rclpy.init()
    node = rclpy.create_node("relay")
    pub = node.create_publisher(TwistStamped, "cmd_vel", 10)
    node.create_subscription(TwistStamped, "cmd_vel_smoothed", pub.publish, 10)
    from rclpy.executors import ExternalShutdownException

    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def drive(duration: float, rate: float, wait_s: float) -> dict:
    """Publish the inputs at `rate` for `duration` s; latencies and the node's step times."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Pose, PoseArray, Twist, TwistStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import LaserScan, MultiDOFJointState

    rclpy.init()
    n = rclpy.create_node("bench_driver")
    p_odom = n.create_publisher(Odometry, "odom", 10)
    p_scan = n.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
    p_hum = n.create_publisher(PoseArray, "humans", qos_profile_sensor_data)
    p_vel = n.create_publisher(MultiDOFJointState, "humans/velocities", 10)
    p_cmd = n.create_publisher(TwistStamped, "cmd_vel_smoothed", 10)
    sent: dict[tuple[int, int], float] = {}  # stamp -> publication time
    got: list[tuple[float, tuple[int, int]]] = []
    steps: list[float] = []

    def on_cmd(msg: TwistStamped) -> None:
        got.append((time.monotonic(), (msg.header.stamp.sec, msg.header.stamp.nanosec)))

    def on_state(msg: DiagnosticArray) -> None:
        vals = {kv.key: kv.value for kv in msg.status[0].values}
        if vals.get("applied") == "filter":
            steps.append(float(vals["step_time_us"]))

    n.create_subscription(TwistStamped, "cmd_vel", on_cmd, 10)
    n.create_subscription(DiagnosticArray, "fscbf/state", on_state, 10)
    beams = 2 * np.pi * np.arange(360) / 360
    rng = np.random.default_rng(0)
    hum0 = rng.uniform(-2.5, 2.5, (5, 2))
    hvel = rng.uniform(-0.3, 0.3, (5, 2))
    state = {"k": 0, "measuring": False}

    def tick() -> None:
        k = state["k"]
        state["k"] += 1
        t = k / rate
        # the robot on a 2 m circle at 0.2 m/s, in a corridor |y| <= 3 of the world
        th = 0.1 * t
        x, y, psi = 2 * math.cos(th), 2 * math.sin(th), th + math.pi / 2
        o = Odometry()
        o.header.frame_id, o.child_frame_id = "odom", "base_link"
        o.pose.pose.position.x, o.pose.pose.position.y = x, y
        o.pose.pose.orientation.z, o.pose.pose.orientation.w = math.sin(psi / 2), math.cos(psi / 2)
        o.twist.twist.linear.x = 0.2
        p_odom.publish(o)
        s = LaserScan()
        s.header.frame_id = "base_link"
        s.angle_increment, s.range_min, s.range_max = 2 * math.pi / 360, 0.12, 3.5
        d = np.sin(beams + psi)  # walls at world y = +-3
        with np.errstate(divide="ignore"):
            r = np.where(d > 0, (3 - y) / d, (-3 - y) / d)
        s.ranges = np.where((r > 0) & (r < 3.5), r, np.inf).astype(np.float32).tolist()
        p_scan.publish(s)
        a = PoseArray()
        a.header.frame_id = "odom"
        a.header.stamp = n.get_clock().now().to_msg()  # the velocities' stamp too
        for hx, hy in hum0 + hvel * (t % 10):
            q = Pose()
            q.position.x, q.position.y, q.orientation.w = float(hx), float(hy), 1.0
            a.poses.append(q)
        p_hum.publish(a)
        m = MultiDOFJointState()
        m.header = a.header
        for vx, vy in hvel:
            tv = Twist()
            tv.linear.x, tv.linear.y = float(vx), float(vy)
            m.twist.append(tv)
        p_vel.publish(m)
        tw = TwistStamped()
        tw.header.frame_id = "base_link"
        tw.header.stamp.sec, tw.header.stamp.nanosec = k // 1000, k % 1000  # its number
        tw.twist.linear.x, tw.twist.angular.z = 0.22, 0.1
        t_pub = time.monotonic()
        p_cmd.publish(tw)
        if state["measuring"]:
            sent[(k // 1000, k % 1000)] = t_pub

    n.create_timer(1.0 / rate, tick)
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor()
    ex.add_node(n)
    t_end = time.monotonic() + wait_s
    while time.monotonic() < t_end and not got:  # until the node answers
        ex.spin_once(timeout_sec=0.01)
    if not got:
        raise SystemExit(f"no answer from the node within {wait_s:.0f} s")
    for _ in range(int(rate)):  # one second to settle
        ex.spin_once(timeout_sec=0.1)
    got.clear()
    steps.clear()
    state["measuring"] = True
    t_end = time.monotonic() + duration
    while time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.01)
    state["measuring"] = False
    t_stop = time.monotonic()
    while time.monotonic() < t_stop + 0.2:
        ex.spin_once(timeout_sec=0.01)
    n.destroy_node()
    rclpy.shutdown()
    # each answer carries the stamp of the nominal command it answers
    lat = [t_recv - sent[key] for t_recv, key in got if key in sent]
    lat_ms = np.asarray(lat) * 1e3
    return {
        "sent": len(sent),
        "answered": len(lat),
        "other": len(got) - len(lat),  # commands answering no measured input (stops)
        "latency_ms": _stats(lat_ms),
        "step_us": _stats(np.asarray(steps)) if steps else None,
    }


def _stats(v: np.ndarray) -> dict:
    return {
        "median": float(np.median(v)),
        "p99": float(np.percentile(v, 99)),
        "max": float(np.max(v)),
    }


def _run(cmd: list[str], duration: float, rate: float, wait_s: float) -> dict:
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        return drive(duration, rate, wait_s)
    finally:
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        if proc.returncode not in (0, -15, 143):
            print(out.decode(errors="replace")[-3000:], file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="measured seconds")
    ap.add_argument("--rate", type=float, default=50.0, help="input rate (Hz)")
    ap.add_argument("--controller", default="fs-cbf-qp", choices=["cbf-qp", "fs-cbf-qp"])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--relay", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.relay:
        relay()
        return
    os.environ.update(_env())
    fscbf = str(Path(sys.executable).with_name("fscbf"))
    with tempfile.TemporaryDirectory() as tmp:
        params = Path(tmp) / "filter.yaml"
        params.write_text(
            "fscbf_filter:\n  ros__parameters:\n"
            f"    rate: {args.rate}\n    controller: {args.controller}\n"
            "    enable_stamped_cmd_vel: true\n"
        )
        ref = _run([sys.executable, __file__, "--relay"], min(args.duration, 10), args.rate, 30)
        res = _run([fscbf, "--no-cache", "ros2", "filter", "--params", str(params)],
                   args.duration, args.rate, 120)  # fmt: skip
    out = {
        "machine": machine(),
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "controller": args.controller,
        "filter": res,
        "relay": ref,
        "latency_over_relay": res["latency_ms"]["median"] / ref["latency_ms"]["median"],
    }
    lat, st, rl = res["latency_ms"], res["step_us"], ref["latency_ms"]
    print(
        f"{args.controller} at {args.rate:g} Hz for {args.duration:g} s: "
        f"{res['answered']}/{res['sent']} answered; latency median {lat['median']:.2f} ms, "
        f"p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms; the node's step median "
        f"{st['median']:.0f} us, p99 {st['p99']:.0f} us; relay (no computing) median "
        f"{rl['median']:.2f} ms, p99 {rl['p99']:.2f} ms"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
