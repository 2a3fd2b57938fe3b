"""A soak of the ROS 2 filter node: hours-long behaviour in minutes, under injected faults.

`fscbf ros2 filter` (its own process, at `--rate` Hz, `report_inputs: true`) runs beside
`fscbf ros2 sim` (the hospital floor, at the same rate) for `--duration` s. The sim's
outputs reach the filter through this process, which relays them and injects faults on a
seeded schedule (`--seed`; `--per-kind` faults of each kind, default one per 15 s):

- `odom_silence`: no odometry for 0.1-2 s (beyond `source_timeout` the node must stop);
- `scan_nan`, `scan_empty`, `scan_frame`: 1-5 scans all NaN, without ranges, or in
  another frame (rejected);
- `late`: one input's messages held for 0.05-0.3 s, then delivered in order;
- `out_of_order`: one message delivered after 1-3 newer ones, or an older one replayed
  (rejected by stamp);
- `humans_burst`: 200 humans (poses and velocities) for 0.2-1 s;
- `velocity_length`: 1-5 velocity messages of the wrong count (the humans' velocities
  then count as missing);
- `nominal_flood`: extra nominal commands at 1 kHz for 0.5-2 s;
- `mutate`: the next message of every subscribed type (odometry, scan, poses,
  velocities, the nominal command) with 1-3 random fields set to NaN, inf, huge,
  negative or empty values, random frames, stamps and lengths.

Reported: the commands answered and their latency (the nominal command's publication here
to the filtered command's arrival here, matched by the stamp it carries), every watchdog
stop and its delay after the last clean message of the stale input, every rejection by
reason (the node's `rejections`), the node's RSS and memory maps over time, deaths (the
node exiting; it is restarted), and **wrong commands**: every command out is paired with
its state message (by order and stamp) and must be either the library's step recomputed
here on the inputs the node reports it used (the state `x`, `dt`, `warm_start` and the
messages named by `input_stamps`, which this process sent: the scene rebuilt with
:func:`fscbf.ros2.scan_sectors` and the nearest humans, the filter from the node's
:class:`fscbf.navigation.SafetyFilterSpec`, stepped with :func:`fscbf.compile_step`;
its `brake` on an infeasible step), within `TOL`, or a zero with a reason. A non-finite
command is wrong. The JSON result (`--json`, written whole: a temporary file renamed) holds
the seed, the schedule and every figure; a markdown table is printed.

    python benchmarks/soak_ros2.py [--duration 600] [--seed 0] [--rate 100]
        [--controller fs-cbf-qp] [--per-kind N] [--json PATH] [--logs DIR] [--states PATH]

The 10-minute run takes about 14 minutes on 2 cores (the nodes' start, the soak, and the
check: ~3 ms a command).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

#: commands that differ from the recomputed step by more than this (m/s, rad/s) are wrong
TOL = 1e-9
#: fault kinds, in the order the report lists them
KINDS = (
    "odom_silence", "scan_nan", "scan_empty", "scan_frame", "late", "out_of_order",
    "humans_burst", "velocity_length", "nominal_flood", "mutate",
)  # fmt: skip
#: the filter's inputs, as the report and `input_stamps` name them
INPUTS = ("odom", "scan", "humans", "velocities", "nominal")
#: the sim's topics (remapped under sim/) and the filter's, by input
SIM_TOPICS = {
    "odom": "sim/odom", "scan": "sim/scan", "humans": "sim/humans",
    "velocities": "sim/humans/velocities", "nominal": "sim/cmd_vel_smoothed",
}  # fmt: skip
NODE_TOPICS = {
    "odom": "odom", "scan": "scan", "humans": "humans",
    "velocities": "humans/velocities", "nominal": "cmd_vel_smoothed",
}  # fmt: skip
#: the inputs a stop's reason names
REASON_INPUT = {
    "odometry": "odom", "scan": "scan", "humans": "humans", "nominal command": "nominal",
}  # fmt: skip
START, GOAL = (5.0, 3.2), (5.0, 36.9)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("ROS_DOMAIN_ID", str(151 + os.getpid() % 50))
    return env


# ---------------------------------------------------------------- the schedule


def schedule(duration: float, seed: int, per_kind: int, warmup: float = 2.0) -> list[dict]:
    """`per_kind` faults of each kind at seeded random times in `[warmup, duration - 2.5]`,
    sorted; each a dict of `t` (s after the start), `kind` and its parameters."""
    rng = np.random.default_rng(seed)
    hi = max(duration - 2.5, warmup + 0.1)
    out = []
    for kind in KINDS:
        for _ in range(per_kind):
            ev: dict[str, Any] = {"t": float(rng.uniform(warmup, hi)), "kind": kind}
            if kind == "odom_silence":
                ev["s"] = float(rng.uniform(0.1, 2.0))
            elif kind.startswith("scan_") or kind == "velocity_length":
                ev["n"] = int(rng.integers(1, 6))
            elif kind == "late":
                ev["input"] = INPUTS[int(rng.integers(len(INPUTS)))]
                ev["s"] = float(rng.uniform(0.05, 0.3))
            elif kind == "out_of_order":
                ev["input"] = INPUTS[int(rng.integers(len(INPUTS)))]
                ev["replay"] = bool(rng.random() < 0.5)
                ev["after"] = int(rng.integers(1, 4))
            elif kind == "humans_burst":
                ev["s"] = float(rng.uniform(0.2, 1.0))
            elif kind == "nominal_flood":
                ev["s"] = float(rng.uniform(0.5, 2.0))
            out.append(ev)
    out.sort(key=lambda e: e["t"])
    return out


# ---------------------------------------------------------------- mutations

_WEIRD = (math.nan, math.inf, -math.inf, 1e300, -1e300, 3e38, -1.0, 0.0, 5e-324)
_WEIRD32 = (math.nan, math.inf, -math.inf, 3e38, -3e38, -1.0, 0.0, 1e-45)


def _frame(rng: np.random.Generator) -> str:
    return str(rng.choice(["", "odom", "base_link", "map", "laser", "ödom", "x" * 300, " "]))


def _stamp(msg_header: Any, rng: np.random.Generator) -> str:
    choice = int(rng.integers(4))
    s = msg_header.stamp
    if choice == 0:
        s.sec, s.nanosec = 0, 0
    elif choice == 1:
        s.sec = min(int(s.sec) + int(rng.integers(1, 10**6)), 2**31 - 1)
    elif choice == 2:
        s.sec = max(int(s.sec) - int(rng.integers(1, 100)), 0)
    else:
        s.nanosec = int(rng.integers(0, 2**32))
    return f"stamp {s.sec}.{s.nanosec}"


def mutate(kind: str, msg: Any, rng: np.random.Generator) -> list[str]:
    """Set 1-3 random fields of `msg` (an input of `kind`) to odd values; what was done."""
    done: list[str] = []
    for _ in range(int(rng.integers(1, 4))):
        try:
            _mutate_one(kind, msg, rng, done)
        except (AssertionError, ValueError, TypeError, OverflowError) as e:  # not settable
            done.append(f"refused: {type(e).__name__}")
    return done


def _mutate_one(kind: str, msg: Any, rng: np.random.Generator, done: list[str]) -> None:
    """One random field of `msg` set to an odd value (said in `done`)."""
    from geometry_msgs.msg import Pose, Twist

    w = float(rng.choice(_WEIRD))
    w32 = float(rng.choice(_WEIRD32))
    c = int(rng.integers(8))
    if c == 0:
        done.append(_stamp(msg.header, rng))
    elif c == 1:
        msg.header.frame_id = _frame(rng)
        done.append("frame")
    elif kind == "odom":
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        fields = [(p, "x"), (p, "y"), (q, "z"), (q, "w"), (msg.twist.twist.linear, "x")]
        if c == 2:
            msg.child_frame_id = _frame(rng)
            done.append("child_frame")
        elif c == 3:
            q.x = q.y = q.z = q.w = 0.0
            done.append("zero quaternion")
        else:
            obj, f = fields[int(rng.integers(len(fields)))]
            setattr(obj, f, w)
            done.append(f"{f}={w}")
    elif kind == "scan":
        if c in (2, 3):
            n = int(rng.choice([0, 1, 7, 360, 5000]))
            msg.ranges = rng.choice(np.array((*_WEIRD32, 0.5, 2.0)), n).astype(np.float32)
            done.append(f"ranges[{n}]")
        else:
            f = ("angle_min", "angle_increment", "range_min", "range_max", "angle_max")[c - 3]
            setattr(msg, f, w32)
            done.append(f"{f}={w32}")
    elif kind == "humans":
        if c in (2, 3):
            n = int(rng.choice([0, 1, 50, 300]))
            poses = []
            for _ in range(n):
                q = Pose()
                q.position.x, q.position.y = rng.uniform(-50, 50, 2).tolist()
                poses.append(q)
            msg.poses = poses
            done.append(f"poses[{n}]")
        elif msg.poses:
            q = msg.poses[int(rng.integers(len(msg.poses)))]
            setattr(q.position, "xy"[c % 2], w)
            done.append(f"pose={w}")
    elif kind == "velocities":
        if c == 2:
            msg.joint_names = [f"j{i}" for i in range(int(rng.integers(0, 12)))]
            done.append(f"joint_names[{len(msg.joint_names)}]")
        elif c == 3:
            msg.twist = [Twist() for _ in range(int(rng.choice([0, 1, 40])))]
            msg.joint_names = []
            done.append(f"twist[{len(msg.twist)}]")
        elif msg.twist:
            tw = msg.twist[int(rng.integers(len(msg.twist)))]
            setattr(tw.linear, "xy"[c % 2], w)
            done.append(f"twist={w}")
    elif kind == "nominal":
        obj, f = ((msg.twist.linear, "x"), (msg.twist.angular, "z"))[c % 2]
        setattr(obj, f, w)
        done.append(f"{f}={w}")


# ---------------------------------------------------------------- what was sent


def stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


def stamp_text(ns: int) -> str:
    sec, nsec = divmod(int(ns), 10**9)
    return f"{sec}.{nsec:09d}"


def payload(kind: str, msg: Any) -> Any:
    """What the filter takes of a message of input `kind` (as it will receive it)."""
    if kind == "odom":
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        return (float(p.x), float(p.y), float(q.x), float(q.y), float(q.z), float(q.w))
    if kind == "scan":
        r = np.asarray(msg.ranges, np.float32).tobytes()
        head = (msg.angle_min, msg.angle_increment, msg.range_min, msg.range_max)
        return (msg.header.frame_id, r, *(float(np.float32(v)) for v in head))
    if kind == "humans":
        return np.array([[q.position.x, q.position.y] for q in msg.poses], float).reshape(-1, 2)
    if kind == "velocities":
        return np.array([[t.linear.x, t.linear.y] for t in msg.twist], float).reshape(-1, 2)
    return (float(msg.twist.linear.x), float(msg.twist.angular.z))


class Relay:
    """The sim's outputs to the filter, with the faults of the schedule; records what it
    sent (by input and stamp), the nominal commands' publication times, the commands out
    and the state messages."""

    def __init__(self, node: Any, events: list[dict], seed: int):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, TwistStamped
        from nav_msgs.msg import Odometry
        from rclpy.qos import QoSProfile, qos_profile_sensor_data
        from sensor_msgs.msg import LaserScan, MultiDOFJointState

        self.node = node
        self.types = {
            "odom": Odometry, "scan": LaserScan, "humans": PoseArray,
            "velocities": MultiDOFJointState, "nominal": TwistStamped,
        }  # fmt: skip
        qos = {
            "odom": 10, "scan": qos_profile_sensor_data, "humans": qos_profile_sensor_data,
            "velocities": qos_profile_sensor_data, "nominal": 10,
        }  # fmt: skip
        self.pub = {
            k: node.create_publisher(t, NODE_TOPICS[k], qos[k]) for k, t in self.types.items()
        }
        self.flood_pub = node.create_publisher(TwistStamped, NODE_TOPICS["nominal"], 10)
        # (the velocities' subscription before the poses': this executor takes ready
        # messages in that order, and the sim publishes the velocities first)
        for k in ("velocities", "odom", "scan", "humans", "nominal"):
            t = self.types[k]
            node.create_subscription(t, SIM_TOPICS[k], lambda m, k=k: self.on_sim(k, m), qos[k])
        deep = QoSProfile(depth=5000)
        node.create_subscription(TwistStamped, "cmd_vel", self.on_cmd, deep)
        node.create_subscription(DiagnosticArray, "fscbf/state", self.on_state, deep)
        self.rng = np.random.default_rng(seed + 1)
        self.events = collections.deque(events)
        self.t0 = math.inf  # faults start when the soak does
        #: (input, stamp) -> what was sent under it (several where a stamp repeats)
        self.sent: dict[tuple[str, int], list[Any]] = collections.defaultdict(list)
        self.sent_at: dict[int, float] = {}  # nominal stamp -> publication time
        self.flood_stamps: set[int] = set()  # the flood's nominal commands
        self.last_clean: dict[str, float] = {}  # input -> last unaltered message sent
        self.clean_times: dict[str, list[float]] = {k: [] for k in INPUTS}
        self.cmds: list[tuple[float, str, float, float]] = []
        self.states: list[tuple[float, dict[str, str]]] = []
        self.injected: collections.Counter[str] = collections.Counter()
        self.bad: collections.Counter[str] = collections.Counter()  # bad messages by kind
        self.mutations: collections.Counter[str] = collections.Counter()
        self.applied: list[dict] = []
        # the faults in progress
        self.silent_until = -math.inf
        self.scan_faults: collections.deque[str] = collections.deque()
        self.vel_faults = 0
        self.hold: dict[str, tuple[float, list[Any]]] = {}
        self.ooo: dict[str, dict] = {}
        self.recent: dict[str, collections.deque] = {
            k: collections.deque(maxlen=30) for k in INPUTS
        }
        self.burst: tuple[float, np.ndarray, np.ndarray] | None = None
        self.mutate_next: collections.Counter[str] = collections.Counter()
        self.flood_until = -math.inf
        self.flood_thread: threading.Thread | None = None
        self.latest_nominal = (0.0, 0.0)
        self.robot = (0.0, 0.0)
        #: the node's rejections: (total, by reason) of its lives before, and of this one
        self.rejections_before: tuple[int, collections.Counter[str]] = (0, collections.Counter())
        self.rejections_now: tuple[int, dict[str, int]] = (0, {})
        self.delayed: list[tuple[float, str, Any, bool]] = []

    # -------------------------------------------------- faults starting

    def start(self, t0: float) -> None:
        self.t0 = t0

    def tick(self, now: float) -> None:
        """Start the faults that are due; deliver held messages that are."""
        while self.events and now - self.t0 >= self.events[0]["t"]:
            ev = self.events.popleft()
            self._begin(ev, now)
        for k, (until, msgs) in list(self.hold.items()):
            if now >= until:
                del self.hold[k]
                for m, clean in msgs:
                    self._publish(k, m, clean)
        if self.burst is not None and now >= self.burst[0]:
            self.burst = None

    def _begin(self, ev: dict, now: float) -> None:
        kind = ev["kind"]
        self.injected[kind] += 1
        self.applied.append({**ev, "at": now - self.t0})
        if kind == "odom_silence":
            self.silent_until = max(self.silent_until, now + ev["s"])
        elif kind.startswith("scan_"):
            self.scan_faults.extend([kind] * ev["n"])
        elif kind == "velocity_length":
            self.vel_faults += ev["n"]
        elif kind == "late":
            if ev["input"] not in self.hold:
                self.hold[ev["input"]] = (now + ev["s"], [])
        elif kind == "out_of_order":
            self.ooo[ev["input"]] = dict(ev)
        elif kind == "humans_burst":
            n = 200
            ang = self.rng.uniform(-math.pi, math.pi, n)
            rad = self.rng.uniform(1.5, 15.0, n)
            centre = np.asarray(self.robot, float)
            pos = centre + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
            vel = self.rng.uniform(-0.3, 0.3, (n, 2))
            self.burst = (now + ev["s"], pos, vel)
        elif kind == "nominal_flood":
            self.flood_until = now + ev["s"]
            if self.flood_thread is None or not self.flood_thread.is_alive():
                self.flood_thread = threading.Thread(target=self._flood, daemon=True)
                self.flood_thread.start()
        elif kind == "mutate":  # the next message of every input
            self.mutate_next.update(INPUTS)

    def _flood(self) -> None:
        from geometry_msgs.msg import TwistStamped

        nxt = time.monotonic()
        while time.monotonic() < self.flood_until:
            msg = TwistStamped()
            msg.header.frame_id = "base_link"
            ns = time.time_ns()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)
            msg.twist.linear.x, msg.twist.angular.z = self.latest_nominal
            self.sent[("nominal", ns)].append(payload("nominal", msg))
            self.sent_at[ns] = time.monotonic()
            self.flood_stamps.add(ns)
            self.flood_pub.publish(msg)
            self.bad["nominal flood"] += 1
            nxt += 0.001
            time.sleep(max(0.0, nxt - time.monotonic()))

    # -------------------------------------------------- the relay

    def on_sim(self, kind: str, msg: Any) -> None:
        now = time.monotonic()
        if kind == "odom":
            self.robot = (msg.pose.pose.position.x, msg.pose.pose.position.y)
        if kind == "nominal":
            self.latest_nominal = (msg.twist.linear.x, msg.twist.angular.z)
        if now < self.t0:  # before the soak: relay only
            self._publish(kind, msg, True)
            return
        clean = True
        if kind == "odom" and now < self.silent_until:
            self.bad["odometry dropped"] += 1
            return
        if kind == "scan" and self.scan_faults:
            fault = self.scan_faults.popleft()
            if fault == "scan_nan":
                msg.ranges = np.full(len(msg.ranges), np.nan, np.float32)
            elif fault == "scan_empty":
                msg.ranges = np.zeros(0, np.float32)
            else:
                msg.header.frame_id = "laser"
            self.bad[fault.replace("_", " ")] += 1
            clean = False
        if kind in ("humans", "velocities") and self.burst is not None:
            _, pos, vel = self.burst
            self._add_humans(kind, msg, pos, vel)
            clean = False
        if kind == "velocities" and self.vel_faults:
            self.vel_faults -= 1
            self._wrong_length(msg)
            self.bad["velocities of the wrong length"] += 1
            clean = False
        if self.mutate_next[kind] > 0:
            self.mutate_next[kind] -= 1
            for what in mutate(kind, msg, self.rng):
                self.mutations[f"{kind}: {what.split('=')[0].split('[')[0]}"] += 1
            self.bad[f"mutated {kind}"] += 1
            msg = _round_trip(msg)
            clean = False
        if kind in self.ooo:
            spec = self.ooo[kind]
            if spec["replay"]:
                del self.ooo[kind]
                if self.recent[kind]:
                    old = self.recent[kind][max(0, len(self.recent[kind]) - 1 - spec["after"] * 3)]
                    self._publish(kind, old, False, record=False)
                    self.bad[f"replayed {kind}"] += 1
            elif "held" not in spec:
                spec["held"], spec["left"] = msg, spec["after"]
                return
            else:
                spec["left"] -= 1
                self._publish(kind, msg, clean)
                if spec["left"] <= 0:
                    del self.ooo[kind]
                    self._publish(kind, spec["held"], False)
                    self.bad[f"out-of-order {kind}"] += 1
                return
        if kind in self.hold:
            self.hold[kind][1].append((msg, False))
            self.bad[f"late {kind}"] += 1
            return
        self._publish(kind, msg, clean)

    def _add_humans(self, kind: str, msg: Any, pos: np.ndarray, vel: np.ndarray) -> None:
        from geometry_msgs.msg import Pose, Twist

        if kind == "humans":
            for x, y in pos[: max(0, 200 - len(msg.poses))]:
                q = Pose()
                q.position.x, q.position.y, q.orientation.w = float(x), float(y), 1.0
                msg.poses.append(q)
            self.bad["burst of 200 humans"] += 1
        else:
            for vx, vy in vel[: max(0, 200 - len(msg.twist))]:
                t = Twist()
                t.linear.x, t.linear.y = float(vx), float(vy)
                msg.twist.append(t)
            msg.joint_names = [f"human_{i}" for i in range(len(msg.twist))]

    def _wrong_length(self, msg: Any) -> None:
        from geometry_msgs.msg import Twist

        d = int(self.rng.choice([-2, -1, 1, 3]))
        tw = list(msg.twist)
        tw = tw[: max(0, len(tw) + d)] if d < 0 else tw + [Twist() for _ in range(d)]
        msg.twist = tw
        msg.joint_names = [f"human_{i}" for i in range(len(tw))]

    def _publish(self, kind: str, msg: Any, clean: bool, record: bool = True) -> None:
        ns = stamp_ns(msg.header.stamp)
        if record:  # (a replayed message is recorded once, when it was first sent)
            self.sent[(kind, ns)].append(payload(kind, msg))
        t = time.monotonic()
        if kind == "nominal":
            self.sent_at.setdefault(ns, t)
        if clean:
            self.last_clean[kind] = t
            if t >= self.t0:
                self.clean_times[kind].append(t)
        self.recent[kind].append(msg)
        self.pub[kind].publish(msg)

    # -------------------------------------------------- what comes back

    def on_cmd(self, msg: Any) -> None:
        tw = msg.twist
        self.cmds.append((time.monotonic(), stamp_text(stamp_ns(msg.header.stamp)),
                          tw.linear.x, tw.angular.z))  # fmt: skip

    KEEP = ("applied", "step_status", "reason", "seq", "cmd_stamp", "x", "dt",
            "input_stamps", "warm_start", "warnings")  # fmt: skip

    def on_state(self, msg: Any) -> None:
        vals = {kv.key: kv.value for kv in msg.status[0].values}
        self.states.append((time.monotonic(), {k: vals[k] for k in self.KEEP if k in vals}))
        n = int(vals.get("rejected") or 0)
        if n != self.rejections_now[0]:
            if n < self.rejections_now[0]:  # the node restarted: its counts did
                total, by = self.rejections_before
                by.update(self.rejections_now[1])
                self.rejections_before = (total + self.rejections_now[0], by)
            self.rejections_now = (n, json.loads(vals["rejections"]))

    def rejections(self) -> dict:
        """The node's rejections over all its lives: the total and the counts by reason."""
        total, by = self.rejections_before
        by = collections.Counter(by)
        by.update(self.rejections_now[1])
        return {"total": total + self.rejections_now[0], "by_reason": dict(by.most_common())}


def _round_trip(msg: Any) -> Any:
    """`msg` as a subscriber receives it (float32 fields rounded), via serialisation."""
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


# ---------------------------------------------------------------- processes


class Proc:
    """A node in a subprocess, its output in a file; restarted when it dies."""

    def __init__(self, name: str, cmd: list[str], log_dir: Path):
        self.name, self.cmd, self.log_dir = name, cmd, log_dir
        self.deaths: list[dict] = []
        self.lives = 0
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        self.lives += 1
        log = self.log_dir / f"{self.name}-{self.lives}.log"
        self._log = log.open("wb")
        self.proc = subprocess.Popen(
            self.cmd, env=_env(), stdout=self._log, stderr=subprocess.STDOUT
        )

    def alive(self, t: float) -> bool:
        """Whether it runs; a dead one is recorded and restarted."""
        assert self.proc is not None
        rc = self.proc.poll()
        if rc is None:
            return True
        self._log.close()
        text = (self.log_dir / f"{self.name}-{self.lives}.log").read_text(errors="replace")
        self.deaths.append({"t": t, "returncode": rc, "log_tail": text[-3000:]})
        self.start()
        return False

    def memory(self) -> tuple[float, int] | None:
        """RSS (MB) and memory maps of the process, or None."""
        assert self.proc is not None
        try:
            status = Path(f"/proc/{self.proc.pid}/status").read_text()
            rss = next(int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("VmRSS"))
            with open(f"/proc/{self.proc.pid}/maps", "rb") as f:
                maps = sum(1 for _ in f)
        except (OSError, StopIteration):
            return None
        return rss / 1024, maps

    def stop(self) -> None:
        assert self.proc is not None
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


# ---------------------------------------------------------------- the check


def _scene(p: Any, x: np.ndarray, scan: Any, humans: Any, vel: Any) -> Any:
    """The scene the filter documents, rebuilt from the messages (world frame)."""
    import fscbf
    from fscbf.ros2 import scan_sectors

    S, K = p.sectors, p.max_humans
    hits, seen = np.zeros((S, 2)), np.zeros(S, bool)
    if scan is not None:
        _, raw, amin, inc, rmin, rmax = scan
        ranges = np.frombuffer(raw, np.float32).astype(float)
        body, seen = scan_sectors(ranges, amin, inc, rmin, min(rmax, p.max_range), S,
                                  tuple(p.scan_offset))  # fmt: skip
        c, s = math.cos(x[2]), math.sin(x[2])
        hits = x[None, :2] + body @ np.array([[c, s], [-s, c]])
    pos, hv, act = np.zeros((K, 2)), np.zeros((K, 2)), np.zeros(K, bool)
    if humans is not None and len(humans):
        v = np.zeros_like(humans) if vel is None else vel
        d = np.linalg.norm(humans - x[None, :2], axis=1)
        order = [i for i in np.argsort(d, kind="stable") if d[i] <= p.sensing_range][:K]
        n = len(order)
        pos[:n], hv[:n], act[:n] = humans[order], v[order], True
    return fscbf.Env(0.0, hits=fscbf.Group(hits, None, seen), humans=fscbf.Group(pos, hv, act))


class Checker:
    """Recomputes each command with the library's filter on the inputs its state names."""

    def __init__(self, params: Any):
        import jax.numpy as jnp

        import fscbf
        from fscbf.controllers import StepStatus
        from fscbf.ros2._core import filter_spec  # the parameters onto the library's spec

        self.p = p = params
        spec = filter_spec(p)
        filt = spec.filter(spec.dynamics(jnp.float64), spec.barriers())
        x0 = np.zeros(4)
        env0 = _scene(p, x0, None, None, None)
        self.step = fscbf.compile_step(filt, 0.0, jnp.asarray(x0), env0, jnp.zeros(2))
        self.template = self.step.init
        self.solved = StepStatus.SOLVED.name
        self.StepStatus = StepStatus

    def warm(self, text: str) -> Any:
        """The :class:`~fscbf.FilterState` of a state's `warm_start`."""
        import dataclasses

        import jax.numpy as jnp

        d, t = json.loads(text), self.template
        fields = {f.name: jnp.asarray(d[f.name], getattr(t, f.name).dtype)
                  for f in dataclasses.fields(t)}  # fmt: skip
        return type(t)(**fields)

    def expected(self, st: dict[str, str], sent: dict) -> tuple[list[tuple[float, float]], str]:
        """The commands the library gives on the state's inputs (one per combination of
        messages sharing a stamp), or `([], why)` when the inputs are not all known."""
        import jax.numpy as jnp

        p = self.p
        x = np.array(json.loads(st["x"]), float)
        dt = float(json.loads(st["dt"]))
        stamps = json.loads(st["input_stamps"])
        cands = {}
        for k in INPUTS:
            s = stamps.get(k, "absent")
            if s == "absent" or s is None:
                cands[k] = [None]
            else:
                got = sent.get((k, int(s)))
                if not got:
                    return [], f"no {k} message stamped {s} was sent"
                cands[k] = got
        if cands["odom"][0] is None or cands["nominal"][0] is None:
            return [], "no odometry or nominal stamp"
        # the pose is the odometry message's
        if not any(o[0] == x[0] and o[1] == x[1] for o in cands["odom"]):
            return [], "the pose is not the odometry message's"
        warm = self.warm(st["warm_start"])
        out = []
        combos = itertools.product(cands["scan"], cands["humans"], cands["velocities"],
                                   cands["nominal"])  # fmt: skip
        for scan, hum, vel, nom in itertools.islice(combos, 32):
            if vel is not None and (hum is None or len(vel) != len(hum)):
                continue
            env = _scene(p, x, scan, hum, vel)
            u_ref = np.array([p.nominal_gain * (nom[0] - x[3]), nom[1]])
            res, _ = self.step(warm, jnp.asarray(0.0), jnp.asarray(x), env, jnp.asarray(u_ref))
            status = self.StepStatus(int(res.status)).name
            if status != st["step_status"]:
                continue
            u = np.asarray(res.u, float)
            if status == self.solved:
                v = float(np.clip(x[3] + u[0] * dt, p.min_speed, p.max_speed))
                out.append((v, float(u[1])))
            else:  # brake: a = -v / dt within the input bounds, no turning
                a = float(np.clip(-x[3] / dt, p.input_lo[0], p.input_hi[0]))
                out.append((float(x[3] + a * dt), 0.0))
        return out, "" if out else "no combination of the messages gives the step's status"


def pair(cmds: list, states: list) -> tuple[list[tuple[Any, Any]], int, int]:
    """Commands out and their state messages, matched in order by the command's stamp;
    also the commands and states left unmatched."""
    out, i, lost_states = [], 0, 0
    for st in states:
        want = st[1].get("cmd_stamp")
        j = next((j for j in range(i, min(i + 200, len(cmds))) if cmds[j][1] == want), None)
        if j is None:
            lost_states += 1
            continue
        out.append((cmds[j], st))
        i = j + 1
    return out, len(cmds) - len(out), lost_states


def check(params: Any, pairs: list, sent: dict) -> dict:
    """Every paired command against the library's step (or a zero with a reason)."""
    checker = Checker(params)
    wrong, max_dev, exact, recomputed, stops = [], 0.0, 0, 0, 0
    for (t, stamp, v, w), (_, st) in pairs:
        applied, reason = st.get("applied"), st.get("reason", "")
        problem = ""
        if not (math.isfinite(v) and math.isfinite(w)):
            problem = "not finite"
        elif applied == "stop":
            stops += 1
            if (v, w) != (0.0, 0.0) or not reason:
                problem = "a stop that is not a zero with a reason"
        elif applied == "filter" or applied == "brake":
            exp, why = checker.expected(st, sent)
            if not exp:
                problem = why
            else:
                recomputed += 1
                dev = min(max(abs(v - a), abs(w - b)) for a, b in exp)
                max_dev = max(max_dev, dev)
                exact += int(dev == 0.0)
                if dev > TOL:
                    problem = f"differs from the library's step by {dev:.3g}"
        else:
            problem = f"applied {applied!r} is not checked"
        if problem:
            wrong.append({"t": t, "stamp": stamp, "v": v, "omega": w, "applied": applied,
                          "reason": reason, "problem": problem})  # fmt: skip
    return {
        "checked": len(pairs),
        "recomputed": recomputed,
        "bit_identical": exact,
        "zero_with_reason": stops,
        "max_deviation": max_dev,
        "wrong": len(wrong),
        "wrong_examples": wrong[:20],
    }


# ---------------------------------------------------------------- the run


def _stats(v: Any) -> dict | None:
    v = np.asarray(v, float)
    if not v.size:
        return None
    return {"p50": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def _input_of(reason: str) -> str | None:
    for what, k in REASON_INPUT.items():
        if reason.startswith(what) or reason.startswith(f"no {what}"):
            return k
    return None


def stops(pairs: list, relay: Relay, timeout: float) -> list[dict]:
    """Each watchdog stop (a run of stop commands): when it began and ended, why, and its
    delay after the last clean message of the input it names (which should be `timeout` +
    at most a period)."""
    out: list[dict] = []
    stopped = False
    for (t, _, _, _), (_, st) in pairs:
        if st.get("applied") != "stop":
            stopped = False
            continue
        if stopped:
            out[-1]["end"] = t - relay.t0
            continue
        stopped = True
        reason = st.get("reason", "")
        k = _input_of(reason.split(";")[0])
        last = None
        if k is not None:
            times = relay.clean_times[k]
            idx = int(np.searchsorted(times, t)) - 1
            last = times[idx] if idx >= 0 else None
        out.append({
            "t": t - relay.t0, "end": t - relay.t0, "reason": reason, "input": k,
            "delay_s": None if last is None else t - last,
        })  # fmt: skip
    return out


def silences(applied: list[dict], stop_list: list[dict], timeout: float) -> dict:
    """Odometry silences: those longer than `timeout` should stop the robot (a stop over
    the silence's end, perhaps begun for an earlier fault), shorter ones not (no stop for
    odometry begins in them)."""
    long_, short = [], []
    for ev in applied:
        if ev["kind"] != "odom_silence":
            continue
        t0, t1 = ev["at"], ev["at"] + ev["s"]
        if ev["s"] > timeout + 0.05:
            long_.append(any(s["t"] <= t1 + 0.3 and s["end"] >= t0 + timeout for s in stop_list))
        elif ev["s"] < timeout - 0.05:  # (in between, a stop may come or not)
            began = (t0 <= s["t"] <= t1 + 0.3 and s["input"] == "odom" for s in stop_list)
            short.append(any(began))
    return {
        "longer_than_timeout": len(long_), "stopped": sum(long_),
        "shorter": len(short), "stopped_when_shorter": sum(short),
    }  # fmt: skip


def soak(duration: float, seed: int, rate: float, controller: str, per_kind: int,
         log_dir: Path, states: Path | None = None) -> dict:  # fmt: skip
    """Run the soak; the result (see the module docstring)."""
    import jax

    jax.config.update("jax_enable_x64", True)  # the check recomputes in float64
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    os.environ.update(_env())
    from fscbf.ros2 import FilterParams

    fparams = {
        "rate": rate, "controller": controller, "precision": "float64",
        "enable_stamped_cmd_vel": True, "report_inputs": True,
    }  # fmt: skip
    sparams = {
        "rate": rate, "seed": seed, "enable_stamped_cmd_vel": True,
        "odom_topic": SIM_TOPICS["odom"], "scan_topic": SIM_TOPICS["scan"],
        "humans_topic": SIM_TOPICS["humans"], "humans_velocity_topic": SIM_TOPICS["velocities"],
        "cmd_vel_nominal_topic": SIM_TOPICS["nominal"], "map_topic": "sim/map",
    }  # fmt: skip
    params = FilterParams.from_mapping(fparams)
    fyaml, syaml = log_dir / "filter.yaml", log_dir / "sim.yaml"
    fyaml.write_text(json.dumps({"fscbf_filter": {"ros__parameters": fparams}}))
    syaml.write_text(json.dumps({"fscbf_sim": {"ros__parameters": sparams}}))
    fscbf_bin = str(Path(sys.executable).with_name("fscbf"))
    events = schedule(duration, seed, per_kind)
    rclpy.init()
    node = rclpy.create_node("soak_driver")
    relay = Relay(node, events, seed)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    where = ["--start", *map(str, START), "--goal", *map(str, GOAL)]
    sim = Proc("sim", [fscbf_bin, "--no-cache", "ros2", "sim", "--params", str(syaml), *where],
               log_dir)  # fmt: skip
    filt = Proc("filter", [fscbf_bin, "--no-cache", "ros2", "filter", "--params", str(fyaml)],
                log_dir)  # fmt: skip
    memory: list[dict] = []
    try:
        t_end = time.monotonic() + 300
        while time.monotonic() < t_end:  # until the filter answers the sim
            ex.spin_once(timeout_sec=0.01)
            if any(st.get("applied") == "filter" for _, st in relay.states[-20:]):
                break
            if not (filt.alive(0.0) and sim.alive(0.0)):
                raise SystemExit("a node died while starting:\n" +
                                 (filt.deaths or sim.deaths)[-1]["log_tail"])  # fmt: skip
        else:
            raise SystemExit("no answer from the filter within 300 s")
        relay.cmds.clear()
        relay.states.clear()
        t0 = time.monotonic()
        relay.start(t0)
        t_mem = t0
        while (now := time.monotonic()) < t0 + duration:
            ex.spin_once(timeout_sec=0.001)
            relay.tick(now)
            if now >= t_mem:
                t_mem += 5.0 if duration > 60 else 1.0
                mem = filt.memory()
                if mem:
                    memory.append({"t": now - t0, "rss_mb": mem[0], "maps": mem[1]})
                filt.alive(now - t0)
                sim.alive(now - t0)
        t_stop = time.monotonic()
        while time.monotonic() < t_stop + 0.5:  # the last answers
            ex.spin_once(timeout_sec=0.01)
        filt.alive(duration)
        sim.alive(duration)
    finally:
        filt.stop()
        sim.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    # ------------------------------------------------ figures
    pairs, lost_cmds, lost_states = pair(relay.cmds, relay.states)
    if states is not None:  # every state message, for a closer look (JSON lines)
        with states.open("w") as f:
            for t, st in relay.states:
                f.write(json.dumps({"t": t - relay.t0, **st}) + "\n")
    from fscbf.ros2._sources import rejection_kind

    # latency: each answer against the publication of the nominal command it answers
    answers = [(t, _ns(s)) for t, s, _, _ in relay.cmds if _ns(s) in relay.sent_at]
    lat = [t - relay.sent_at[ns] for t, ns in answers]
    lat_sim = [t - relay.sent_at[ns] for t, ns in answers if ns not in relay.flood_stamps]
    answered = {ns for _, ns in answers}
    sent = {ns for ns, t in relay.sent_at.items() if t >= relay.t0}
    flood = relay.flood_stamps
    stop_list = stops(pairs, relay, params.source_timeout)
    rej = relay.rejections()
    warnings = collections.Counter(
        rejection_kind(st["warnings"]) for _, st in relay.states if st.get("warnings")
    )
    t_check = time.perf_counter()
    res_check = check(params, pairs, relay.sent)
    res_check["seconds"] = time.perf_counter() - t_check
    applied = collections.Counter(st.get("applied") for _, st in relay.states)
    delays = [s["delay_s"] for s in stop_list if s["delay_s"] is not None]
    return {
        "seed": seed,
        "duration_s": duration,
        "rate_hz": rate,
        "controller": controller,
        "per_kind": per_kind,
        "nominal_sent": len(sent),
        "commands_out": len(relay.cmds),
        "commands_answered": len(answered),
        "sim_nominal": {"sent": len(sent - flood), "answered": len(answered & sent - flood)},
        "flood_nominal": {"sent": len(flood), "answered": len(answered & flood)},
        "applied": dict(applied),
        "latency_ms": _stats(np.asarray(lat) * 1e3),
        "latency_sim_ms": _stats(np.asarray(lat_sim) * 1e3),
        "warnings": dict(warnings.most_common()),
        "warning_examples": [st["warnings"] for _, st in relay.states if st.get("warnings")][:10],
        "watchdog_stops": len(stop_list),
        "stop_delay_s": _stats(delays),
        "stops_by_input": dict(collections.Counter(str(s["input"]) for s in stop_list)),
        "stops": stop_list,
        "odometry_silences": silences(relay.applied, stop_list, params.source_timeout),
        "rejected": rej["total"],
        "rejections": rej["by_reason"],
        "memory": memory,
        "rss_mb": {"start": memory[0]["rss_mb"], "end": memory[-1]["rss_mb"]} if memory else None,
        "maps": {"start": memory[0]["maps"], "end": memory[-1]["maps"]} if memory else None,
        "paired": len(pairs),
        "unpaired_commands": lost_cmds,
        "unpaired_states": lost_states,
        "check": res_check,
        "wrong_commands": res_check["wrong"],
        "deaths": len(filt.deaths),
        "death_log": filt.deaths,
        "sim_deaths": len(sim.deaths),
        "faults_injected": {k: relay.injected[k] for k in KINDS},
        "bad_inputs": dict(relay.bad),
        "mutations": dict(relay.mutations),
        "schedule": relay.applied,
    }


def _ns(text: str) -> int:
    sec, nsec = text.split(".")
    return int(sec) * 10**9 + int(nsec)


def table(r: dict) -> str:
    """The result as a markdown table."""
    lat, sd = r["latency_ms"] or {}, r["stop_delay_s"] or {}
    ls = r["latency_sim_ms"] or {}

    def f(d: dict, k: str, fmt: str = "{:.2f}") -> str:
        return fmt.format(d[k]) if k in d else "-"

    sil = r["odometry_silences"]
    rows = [
        ("duration", f"{r['duration_s']:g} s at {r['rate_hz']:g} Hz, {r['controller']}, "
                     f"seed {r['seed']}"),
        ("commands answered", f"{r['commands_answered']} of {r['nominal_sent']} nominal "
                              f"commands sent (the sim's: {r['sim_nominal']['answered']} of "
                              f"{r['sim_nominal']['sent']}; the 1 kHz floods': "
                              f"{r['flood_nominal']['answered']} of {r['flood_nominal']['sent']}"
                              f"); {r['commands_out']} commands out in all"),
        ("applied", ", ".join(f"{k} {v}" for k, v in sorted(r["applied"].items()))),
        ("latency p50 / p99 / max", f"{f(lat, 'p50')} / {f(lat, 'p99')} / {f(lat, 'max')} ms "
         f"(the sim's commands: {f(ls, 'p50')} / {f(ls, 'p99')} / {f(ls, 'max')} ms)"),
        ("watchdog stops", f"{r['watchdog_stops']} ("
         + ", ".join(f"{k} {v}" for k, v in sorted(r["stops_by_input"].items()))
         + f"); delay after the last clean message p50 {f(sd, 'p50', '{:.3f}')} s, "
         f"max {f(sd, 'max', '{:.3f}')} s"),
        ("odometry silences", f"{sil['longer_than_timeout']} longer than source_timeout, "
         f"{sil['stopped']} stopped; {sil['shorter']} shorter, "
         f"{sil['stopped_when_shorter']} stopped"),
        ("rejections", f"{r['rejected']}: " + "; ".join(
            f"{k} x{v}" for k, v in r["rejections"].items())),
        ("RSS start / end", f"{r['rss_mb']['start']:.0f} / {r['rss_mb']['end']:.0f} MB; maps "
         f"{r['maps']['start']} / {r['maps']['end']}" if r["rss_mb"] else "-"),
        ("commands checked", f"{r['check']['checked']} ({r['check']['recomputed']} recomputed, "
         f"{r['check']['bit_identical']} bit-identical, max deviation "
         f"{r['check']['max_deviation']:.2g}; {r['check']['zero_with_reason']} zeros with a "
         f"reason); unpaired: {r['unpaired_commands']} commands, {r['unpaired_states']} states"),
        ("warnings (commands)", "; ".join(f"{k} x{v}" for k, v in r["warnings"].items())
         or "none"),
        ("wrong commands", str(r["wrong_commands"])),
        ("deaths", f"{r['deaths']} (sim: {r['sim_deaths']})"),
        ("faults injected", ", ".join(f"{k} {v}" for k, v in r["faults_injected"].items())),
        ("bad inputs sent", ", ".join(f"{k} {v}" for k, v in sorted(r["bad_inputs"].items()))),
    ]  # fmt: skip
    out = ["| soak | result |", "|---|---|"]
    out += [f"| {a} | {b.replace('|', '/')} |" for a, b in rows]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="soak seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=100.0, help="the sim's and filter's rate (Hz)")
    ap.add_argument("--controller", default="fs-cbf-qp", choices=["cbf-qp", "fs-cbf-qp"])
    ap.add_argument("--per-kind", type=int, default=None,
                    help="faults of each kind (default: one per 15 s)")  # fmt: skip
    ap.add_argument("--json", type=Path, default=None, help="the result (written whole)")
    ap.add_argument("--logs", type=Path, default=None, help="keep the nodes' logs here")
    ap.add_argument("--states", type=Path, default=None, help="every state message (JSON lines)")
    args = ap.parse_args()
    per_kind = args.per_kind if args.per_kind is not None else max(1, round(args.duration / 15))
    with contextlib.ExitStack() as stack:
        if args.logs is None:
            logs = Path(stack.enter_context(tempfile.TemporaryDirectory()))
        else:
            logs = args.logs
            logs.mkdir(parents=True, exist_ok=True)
        res = soak(args.duration, args.seed, args.rate, args.controller, per_kind, logs,
                   args.states)  # fmt: skip
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_compile import machine

    res = {"machine": machine(), **res}
    print(table(res), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps(res, indent=1, default=_plain))
        os.replace(tmp, args.json)


def _plain(o: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (for JSON)."""
    return o.tolist() if hasattr(o, "tolist") else str(o)


if __name__ == "__main__":
    main()
