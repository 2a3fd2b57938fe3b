r"""The filter node's logic, without ROS: the latest inputs in, a command and a report out.

:class:`CommandFilter` is what `fscbf ros2 filter` runs at every message; the node only
turns messages into the arrays here and the :class:`Command` back into messages, so this
logic is tested without a ROS graph and the node's output is the library's controller
to the last bit.

**The model.** The filter runs on the dynamic unicycle `x = (p_x, p_y, psi, v)`,
`u = (a, omega)` (paper V-B/V-C), not the kinematic one: with velocity inputs a
distance barrier has relative degree 1 in `v` only (its `L_g h` has no `omega` part), so
the CBF-QP could slow down for an obstacle but never steer round it, and the speed limits
and the acceleration bounds (what the motors can do) would be lost. The nominal
`Twist (v_ref, omega_ref)` becomes `u_ref = (k_v (v_ref - v), omega_ref)`; the filtered
`(a, omega)` is published as `Twist (clip(v + a dt, min_speed, max_speed), omega)` with
`dt` the nominal commands' period, at most `1 / rate` (commands arriving faster never make
the acceleration exceed its bounds). `v` is the last published speed
(`velocity_feedback: open_loop`, as nav2's velocity_smoother; the default, since
odometry's speed lags the command) or odometry's (`closed_loop`). The robot, its barrier
families and the filter are those of the hospital study, from one
:class:`~fscbf.navigation.SafetyFilterSpec` (:func:`filter_spec`); every row of `U_c` is
labelled by the family that produced it (`CommandFilter.row_labels`), so a conflict is
named without a hand-kept list.

The scene's inputs are source classes (:mod:`fscbf.ros2._sources`, as nav2's
collision_monitor has its sources), each filling one scene group:

**Obstacles** (group `"hits"`, one HOCBF row per sector, masked where nothing was seen):

- `scan`: the nearest return of a `LaserScan` (in `scan_frame`, mounted at `scan_offset`
  in the robot's frame) in each of `sectors` sectors of the robot's frame (sector `k` is
  centred on `2 pi k / sectors`, the paper's 12 directions every 30 deg), moved into the
  world frame with the latest odometry pose (the robot moves at most `v / scan rate`
  between the two: 2.6 cm at 0.26 m/s and 10 Hz). REP 117: `-inf` is a return at
  `range_min`; NaN, `+inf` and ranges outside `[range_min, min(range_max, max_range)]` are
  no return; a negative range, an empty scan or one that is all NaN rejects the message.
- `map`: rays cast on an `OccupancyGrid` (cells >= 65, map_server's occupied threshold
  0.65) from the robot's position in `sectors` world-frame directions, by
  :func:`fscbf.navigation.cast_rays` (as the hospital study does).

**Humans** (group `"humans"`, one row per member): a `PoseArray` of positions in the world
frame and their `(vx, vy)` per pose, in the same order: a `MultiDOFJointState`
(`twist[i]`) used only when its header stamp is within `humans_stamp_tolerance` of the
poses' and its count is theirs (`humans_velocity_format: stamped`, the default), or a
`Float64MultiArray` `[vx0, vy0, vx1, ...]` paired by arrival (`unstamped`). The nearest
`max_humans` within `sensing_range` get a row; without velocities that belong to the
poses the humans are taken as standing still (said in the report). Humans move at
constant velocity within a step (the FS-CBF-QP's `d env / dt`).

**Faults.** A message that is malformed (NaN, the wrong frame, an empty scan, a negative
range) is rejected (the method returns why) and the previous one stays in use; so is one
stamped at or before the last accepted one of its input while that one is fresh (late,
out of order or replayed: it must not refresh the input's age). When odometry, the scan
or the humans are older than `source_timeout`, or the nominal command older than
`cmd_timeout`, the command is zero velocity with the reason (ages are taken on the
receiving clock, `now`, not from header stamps; stamps, integer nanoseconds, order each
input, pair the humans' velocities and name the messages each command used,
`Command.stamps`). An infeasible step publishes the
`on_infeasible` fallback, the rollout's policies (:class:`fscbf.sim.Fallback` with
`hold_timeout = cmd_timeout`): `brake` (full deceleration, `a = -v / dt` clipped to the
input bounds, no turning: the dynamic unicycle's `brake`) or `hold` (the last solved
command's speed, reached within the input bounds, and turn rate, for at most `cmd_timeout`
after it was solved; then `brake`). A stop forgets the commands so far
(:meth:`CommandFilter.reset`).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..compiled import compile_step
from ..constraints import named_rows
from ..controllers import FilterState, StepStatus
from ..geometry import GeometryStatus, chebyshev_ball, volume_result
from ..navigation import SafetyFilterSpec
from ..polytope import Polytope, RowLabel
from ..scene import Env, Group
from ..sim import Applied
from ._params import FilterParams, ParameterError
from ._sources import (
    OCCUPIED_THRESHOLD,
    HumansSource,
    MapSource,
    NoObstacles,
    Reading,
    ScanSource,
    out_of_order,
    scan_sectors,
)

__all__ = [
    "OCCUPIED_THRESHOLD",
    "Command",
    "CommandFilter",
    "Level",
    "filter_spec",
    "polygon_vertices",
    "scan_sectors",
]


class Level(enum.IntEnum):
    """The report's severity, as `diagnostic_msgs/DiagnosticStatus` levels."""

    OK = 0
    WARN = 1
    ERROR = 2


@dataclasses.dataclass
class Command:
    """What the filter decided at one call.

    - `v` (m/s), `omega` (rad/s): the Twist to publish;
    - `applied`: `"filter"` (the QP's answer), `"brake"`, `"hold"` (the infeasible-step
      fallback) or `"stop"` (zero velocity: a stale or missing input);
    - `status`: the :class:`~fscbf.StepStatus` name of the step, or `"NOT_RUN"`;
    - `reason`: why the command is not the filter's (empty when it is);
    - `level`: :class:`Level`;
    - `a` (m/s^2): the filtered (or fallback) acceleration; `u_ref: (2,)` the nominal
      `(a_ref, omega_ref)`; `x: (4,)` the state the step ran at (NaN when none);
    - `step_s`: the compiled step's wall time (s; 0 when none ran);
    - `fs_slack`, `fs_volume`, `fs_row`: the FS-CBF-QP's slack, its estimator's volume and
      whether the FS row was in the QP (NaN / False for the CBF-QP);
    - `conflicts`: names of the rows that prove an infeasible step (e.g. `"wall 90deg"`,
      `"human 3"`, `"speed <= max"`);
    - `warnings`: input notes that did not stop the robot (e.g. velocities missing);
    - `A: (N, 2)`, `b: (N,)`, `mask: (N,)`: the polytope `U_c` of the step (None when
      none ran); `points: (P, 2)`: the live obstacle and human centres (world frame);
    - `volume`, `volume_status`, `margin`, `margin_status`: the exact area of `U_c`
      ((m/s^2)(rad/s)) and its signed Chebyshev radius (< 0: empty, by how much), filled in
      by :meth:`CommandFilter.measure` after the command went out;
    - `dt` (s): the period the speed was integrated over (NaN when no step ran);
    - `stamps`: the header stamps (ns) of the messages the step used, by input
      (`"odom"`, `"scan"` or `"map"`, `"humans"`, `"velocities"`, `"nominal"`; None
      where that input was missing, e.g. velocities that did not match the poses);
    - `warm`: the :class:`~fscbf.FilterState` the step started from (its warm start).

    With `x`, `u_ref`, `dt`, `warm` and the messages named by `stamps`, the command can be
    recomputed with the library's filter alone (`report_inputs` puts them in the node's
    state).
    """

    v: float
    omega: float
    applied: str
    status: str
    reason: str = ""
    level: Level = Level.OK
    a: float = 0.0
    u_ref: np.ndarray | None = None
    x: np.ndarray | None = None
    step_s: float = 0.0
    fs_slack: float = math.nan
    fs_volume: float = math.nan
    fs_row: bool = False
    conflicts: list[str] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)
    A: np.ndarray | None = None
    b: np.ndarray | None = None
    mask: np.ndarray | None = None
    points: np.ndarray | None = None
    volume: float = math.nan
    volume_status: str = ""
    margin: float = math.nan
    margin_status: str = ""
    dt: float = math.nan
    stamps: dict[str, int | None] = dataclasses.field(default_factory=dict)
    warm: FilterState | None = None


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float | None:
    """The yaw (rad) of the rotation `(x, y, z, w)`, or None when it is not a unit
    quaternion (norm off 1 by more than 1e-3, or not finite)."""
    n2 = x * x + y * y + z * z + w * w
    if not (math.isfinite(n2) and abs(n2 - 1.0) <= 2e-3):
        return None
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def polygon_vertices(
    A: np.ndarray, b: np.ndarray, mask: np.ndarray, tol: float = 1e-9
) -> np.ndarray:
    """The vertices of the bounded 2-D polygon `{u | A u <= b}` (live rows `mask`),
    counter-clockwise: `(V, 2)`, empty when the polygon is empty or a point. For drawing
    (the RViz marker); the area and its gradient are :func:`fscbf.volume`'s."""
    A, b = np.asarray(A, float)[mask], np.asarray(b, float)[mask]
    n = np.linalg.norm(A, axis=1)
    keep = n > 0
    A, b = A[keep] / n[keep, None], b[keep] / n[keep]
    i, j = np.triu_indices(len(b), 1)
    det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
    ok = np.abs(det) > 1e-12
    i, j, det = i[ok], j[ok], det[ok]
    vx = (b[i] * A[j, 1] - b[j] * A[i, 1]) / det
    vy = (A[i, 0] * b[j] - A[j, 0] * b[i]) / det
    V = np.stack([vx, vy], axis=1)
    scale = max(1.0, float(np.max(np.abs(b), initial=0.0)))
    V = V[np.all(V @ A.T <= b + tol * scale, axis=1)]
    if len(V) < 3:
        return np.zeros((0, 2))
    c = V.mean(axis=0)
    V = V[np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))]
    # drop repeated corners (three or more rows through one vertex)
    d = np.linalg.norm(np.diff(V, axis=0, append=V[:1]), axis=1)
    V = V[d > tol * scale]
    return V if len(V) >= 3 else np.zeros((0, 2))


def filter_spec(params: FilterParams) -> SafetyFilterSpec:
    """The robot's safety filter of the node's parameters: the one
    :class:`~fscbf.navigation.SafetyFilterSpec` the hospital study builds its filter from
    too (walls `obstacle_margin`, `obstacle_alphas`; humans `human_radius`,
    `human_margin`, `human_alphas`; speed limits `[min_speed, max_speed]`; the filter
    `controller` with the FS settings; `on_infeasible`)."""
    renamed = {"wall_margin": "obstacle_margin", "wall_alphas": "obstacle_alphas"}
    values = {
        f.name: getattr(params, renamed.get(f.name, f.name))
        for f in dataclasses.fields(SafetyFilterSpec)
        if f.name != "extra"
    }
    return SafetyFilterSpec(**values)


class CommandFilter:
    """The filter node's logic for parameters `params` (see the module docstring).

    Builds the robot, the barriers and the filter from :func:`filter_spec` (the dynamic
    unicycle in the input box; walls `HOCBF(GroupCircle("hits", robot_radius +
    obstacle_margin))`, humans `HOCBF(GroupCircle("humans", robot_radius + human_radius +
    human_margin))`, the speed limits `HOCBF(StateBounds(3, min_speed, max_speed))`; the
    registered `controller`), the scene's sources (:mod:`fscbf.ros2._sources`: the walls'
    `obstacles`, the `people`) and compiles the filter's warm-started step and the
    report's geometry once, here, so that no message waits for a compilation.

    Inputs take `now` (s, the receiving clock) and return `None` when accepted, else the
    reason for rejecting the message. :meth:`command` is one filter step with the latest
    inputs; :meth:`watchdog` the stop when an input went stale; :meth:`measure` the
    report's volume and margin. `row_labels` names every row of `U_c` by the family that
    produced it (:meth:`SafetyFilterSpec.row_labels`), `row_names` as reports print them.
    """

    def __init__(self, params: FilterParams):
        self.params = p = params
        self.dtype = jnp.float64 if p.precision == "float64" else jnp.float32
        if self.dtype == jnp.float64 and not jax.config.read("jax_enable_x64"):
            raise ParameterError(
                "FilterParams",
                "precision",
                "float64, but JAX's x64 mode is off in this process: `fscbf ros2 filter` "
                "turns it on; elsewhere call jax.config.update('jax_enable_x64', True) first, "
                "or set precision: float32.",
            )
        self.dt = 1.0 / p.rate
        dt_ = self.dtype
        self.spec = spec = filter_spec(p)
        self.dynamics = spec.dynamics(dt_)
        self.cbfs = spec.barriers()
        self.filter = spec.filter(self.dynamics, self.cbfs)  # the scene's own time dependence
        # hold a solved command as long as a nominal command would be followed, then brake
        self.fallback = spec.fallback(hold_timeout=p.cmd_timeout)
        # the scene's sources, by the group each fills (the Env's groups)
        if p.obstacle_source == "scan":
            self.obstacles: ScanSource | MapSource | NoObstacles = ScanSource(p)
        elif p.obstacle_source == "map":
            self.obstacles = MapSource(p, dt_)
        else:
            self.obstacles = NoObstacles(p)
        self.people = HumansSource(p)
        self.sources = {src.group: src for src in (self.obstacles, self.people)}
        env0 = Env(
            jnp.asarray(0.0, dt_),
            **{
                g: Group(jnp.zeros((src.size, 2), dt_), None, jnp.zeros(src.size, bool))
                for g, src in self.sources.items()
            },
        )
        self.row_labels: tuple[RowLabel, ...] = spec.row_labels(env0)
        self.row_names = [self._row_name(label) for label in self.row_labels]
        x0 = np.zeros(4)
        self.step = compile_step(self.filter, 0.0, jnp.asarray(x0, dt_), env0, jnp.zeros(2, dt_))
        self.state = self.step.init
        # each step passes numpy leaves straight to the compiled program (building an Env
        # of JAX arrays cost 1.6 ms a step, the step itself 0.7 ms): what each leaf is, the
        # time or (group, field), is read off the Env itself, unflattened with its leaves'
        # indices as leaves
        leaves, self._env_def = jax.tree_util.tree_flatten(env0)
        at = jax.tree_util.tree_unflatten(self._env_def, range(len(leaves)))
        self._env_slots: list[tuple[str, str] | None] = [None] * len(leaves)
        for g in self.sources:
            for field in ("positions", "velocities", "active"):
                self._env_slots[getattr(at[g], field)] = (g, field)
        assert self._env_slots.count(None) == 1 and self._env_slots[at.time] is None
        self._np_dtype = np.dtype(dt_)
        blank = {g: src.reading(x0, 0.0) for g, src in self.sources.items()}
        self.step.call_flat(self._leaves(x0, np.zeros(2), blank))  # warm up the numpy path
        N = len(self.row_labels)
        P0 = Polytope(jnp.zeros((N, 2), dt_), jnp.ones(N, dt_))
        self._measure = jax.jit(_measure).lower(P0).compile()
        # the latest inputs of the robot itself: (receive time, payload..., header stamp)
        self._odom: tuple[float, np.ndarray, int] | None = None
        self._nominal: tuple[float, float, float, int] | None = None
        self._v: float | None = None  # the last published speed (open loop)
        self._now = 0.0  # the time of the step being computed
        self._last: tuple[float, float, float] | None = None  # last solved (t, v, omega)
        self._t_step: float | None = None  # when the last command was computed

    # ------------------------------------------------------------------ inputs

    def odometry(
        self,
        now: float,
        frame: str,
        child: str,
        x: float,
        y: float,
        yaw: float,
        v: float,
        stamp: int = 0,
    ) -> str | None:
        """An `Odometry` message: pose `(x, y, yaw)` of `child` in `frame`, speed `v`,
        header stamp `stamp` (ns)."""
        p = self.params
        if frame != p.world_frame or child != p.base_frame:
            return (
                f"odometry from {frame!r} to {child!r}, expected {p.world_frame!r} to "
                f"{p.base_frame!r} (parameters world_frame, base_frame)"
            )
        vals = np.array([x, y, yaw, v], dtype=float)
        if not np.all(np.isfinite(vals)):
            return f"odometry is not finite: (x, y, yaw, v) = {vals.tolist()}"
        last = None if self._odom is None else (self._odom[0], self._odom[2])
        why = out_of_order("odometry", now, stamp, last, p.source_timeout)
        if why:
            return why
        self._odom = (now, vals, int(stamp))
        return None

    def scan(self, now: float, *message: Any, stamp: int = 0) -> str | None:
        """A `LaserScan` (`frame, ranges, angle_min, angle_increment, range_min,
        range_max`, as :meth:`ScanSource.accept` takes them) in `scan_frame` (default
        `base_frame`), mounted at `scan_offset` in the robot's frame (no tf is looked up)."""
        if not isinstance(self.obstacles, ScanSource):
            return f"a scan arrived, but obstacle_source is {self.params.obstacle_source!r}"
        return self.obstacles.accept(now, *message, stamp=stamp)

    def occupancy(self, now: float, *message: Any, stamp: int = 0) -> str | None:
        """An `OccupancyGrid` (`frame, data, width, height, resolution, origin`, as
        :meth:`MapSource.accept` takes them; `data` row-major from the bottom row, -1
        unknown)."""
        if not isinstance(self.obstacles, MapSource):
            return f"a map arrived, but obstacle_source is {self.params.obstacle_source!r}"
        return self.obstacles.accept(now, *message, stamp=stamp)

    def humans(self, now: float, frame: str, positions: Any, stamp: int = 0) -> str | None:
        """A `PoseArray` of the humans' positions `(M, 2)` in the world frame, header
        stamp `stamp` (ns)."""
        return self.people.accept(now, frame, positions, stamp)

    def human_velocities(
        self, now: float, values: Any, stamp: int = 0, frame: str | None = None
    ) -> str | None:
        """The humans' `(vx, vy)` (flat or `(M, 2)`), in the order of the poses they belong
        to: a `MultiDOFJointState`'s twists (header stamp `stamp` in ns, `frame`) or, with
        no header (`frame` None), a `Float64MultiArray`'s data. They are used with the
        poses of the same stamp and count (:class:`~fscbf.ros2._sources.HumansSource`)."""
        return self.people.accept_velocities(now, values, stamp, frame)

    def nominal(self, now: float, v: float, omega: float, stamp: int = 0) -> str | None:
        """The nominal `Twist`: `v` (m/s), `omega` (rad/s); a `TwistStamped`'s stamp (ns)."""
        if not (math.isfinite(v) and math.isfinite(omega)):
            return f"nominal command is not finite: (v, omega) = ({v}, {omega})"
        last = None if self._nominal is None else (self._nominal[0], self._nominal[3])
        why = out_of_order("nominal command", now, stamp, last, self.params.cmd_timeout)
        if why:
            return why
        self._nominal = (now, float(v), float(omega), int(stamp))
        return None

    # ------------------------------------------------------------------ decisions

    def stale(self, now: float) -> str:
        """Why the robot must stop now (an input missing or too old), or `""`."""
        p = self.params

        def old(item: Any, what: str, limit: float, param: str) -> str:
            if item is None:
                return f"no {what} received yet"
            age = now - item[0]
            if age > limit:
                return f"{what} is {age:.2f} s old (> {param} {limit:g} s)"
            return ""

        checks = [old(self._odom, "odometry", p.source_timeout, "source_timeout")]
        # the scene's sources (stale humans' velocities do not stop the robot: they count
        # as missing, see the humans' reading)
        checks += [src.stale(now) for src in (self.obstacles, self.people)]
        checks.append(old(self._nominal, "nominal command", p.cmd_timeout, "cmd_timeout"))
        return "; ".join(c for c in checks if c)

    def _stop(self, reason: str) -> Command:
        self.reset()
        return Command(0.0, 0.0, "stop", "NOT_RUN", reason, Level.ERROR)

    def reset(self) -> None:
        """Forget the commands so far (after a stop, or when the node deactivates): the
        speed is 0 again and `hold` has nothing to hold."""
        self._v, self._last, self._t_step = 0.0, None, None

    def watchdog(self, now: float) -> Command | None:
        """The stop command when an input is stale or missing, else None."""
        why = self.stale(now)
        return self._stop(why) if why else None

    def scene(self, x: np.ndarray) -> tuple[Env, np.ndarray, list[str], list[int]]:
        """The scene seen from pose `x: (4,)` with the latest inputs: the `Env`, the live
        obstacle and human centres `(P, 2)`, notes, and the message index of each human
        slot (-1: empty)."""
        readings = self._readings(x)
        leaves = [jnp.asarray(v) for v in self._env_leaves(readings)]
        env = jax.tree_util.tree_unflatten(self._env_def, leaves)
        return env, self._points(readings), self._notes(readings), self._slots(readings)

    def _readings(self, x: np.ndarray) -> dict[str, Reading]:
        return {g: src.reading(x, self._now) for g, src in self.sources.items()}

    @staticmethod
    def _points(readings: dict[str, Reading]) -> np.ndarray:
        return np.concatenate([r.positions[r.active] for r in readings.values()])

    @staticmethod
    def _notes(readings: dict[str, Reading]) -> list[str]:
        return [n for r in readings.values() for n in r.notes]

    def _slots(self, readings: dict[str, Reading]) -> list[int]:
        return list(readings[self.people.group].members or ())

    def _env_leaves(self, readings: dict[str, Reading]) -> list[np.ndarray]:
        """The scene's leaves (numpy), in the step's `Env`'s order: each group's arrays go
        where the Env's own flattening puts that group's fields."""
        d = self._np_dtype
        return [
            np.zeros((), d)  # the time
            if slot is None
            else np.asarray(getattr(readings[slot[0]], slot[1]), bool if slot[1] == "active" else d)
            for slot in self._env_slots
        ]

    def _leaves(self, x: np.ndarray, u_ref: np.ndarray, readings: dict[str, Reading]) -> list[Any]:
        d = self._np_dtype
        return [
            *jax.tree_util.tree_leaves(self.state),
            np.zeros((), d),
            np.asarray(x, d),
            *self._env_leaves(readings),
            np.asarray(u_ref, d),
        ]

    def state_now(self) -> np.ndarray:
        """The filter's state `(p_x, p_y, psi, v)`: odometry's pose, the speed by
        `velocity_feedback`."""
        assert self._odom is not None
        x = self._odom[1].copy()
        if self.params.velocity_feedback == "open_loop" and self._v is not None:
            x[3] = self._v
        return x

    def command(self, now: float) -> Command:
        """One filter step with the latest inputs (a stop when one is stale)."""
        why = self.stale(now)
        if why:
            return self._stop(why)
        p = self.params
        assert self._nominal is not None
        # the step the speed is integrated over: the commands' period, at most 1 / rate
        # (commands faster than `rate` must not make the acceleration exceed its bounds)
        dt = self.dt if self._t_step is None else min(self.dt, max(now - self._t_step, 1e-3))
        self._t_step = now
        self._now = now
        x = self.state_now()
        readings = self._readings(x)
        notes = self._notes(readings)
        v_ref, omega_ref = self._nominal[1], self._nominal[2]
        u_ref = np.array([p.nominal_gain * (v_ref - x[3]), omega_ref])
        assert self._odom is not None
        stamps: dict[str, int | None] = {"odom": self._odom[2]}
        for r in readings.values():
            stamps.update(r.used)
        stamps["nominal"] = self._nominal[3]
        warm = self.state
        t0 = time.perf_counter()
        res, state = self.step.call_flat(self._leaves(x, u_ref, readings))
        u = np.asarray(res.u, dtype=float)  # blocks until the step is done
        step_s = time.perf_counter() - t0
        self.state = state
        status = StepStatus(int(res.status))
        qp = res.qp
        cmd = Command(
            v=0.0, omega=0.0, applied="filter", status=status.name, u_ref=u_ref, x=x,
            step_s=step_s, warnings=notes, points=self._points(readings),
            A=np.asarray(res.polytope.A, float), b=np.asarray(res.polytope.b, float),
            mask=np.asarray(res.polytope.mask),
            fs_slack=float(res.fs.slack), fs_volume=float(res.fs.volume),
            fs_row=bool(res.fs.fs_row), dt=dt, stamps=stamps, warm=warm,
        )  # fmt: skip
        if notes:
            cmd.level = Level.WARN
        if status == StepStatus.SOLVED:
            a, omega = float(u[0]), float(u[1])
            v = float(np.clip(x[3] + a * dt, p.min_speed, p.max_speed))
            self._last = (now, v, omega)
        else:
            cmd.level = Level.ERROR
            cmd.conflicts = [
                self._row_name(label, readings)
                for label in named_rows(self.row_labels, np.asarray(qp.conflict))
            ]
            a, omega, how = self._fallback(now, x, dt)
            v = x[3] + a * dt
            cmd.applied = how.name.lower()
            conflict = ", ".join(cmd.conflicts) or "none named"
            cmd.reason = f"step {status.name} (conflicting rows: {conflict}): {cmd.applied}"
        cmd.v, cmd.omega, cmd.a = v, omega, a
        self._v = v
        return cmd

    def _fallback(self, now: float, x: np.ndarray, dt: float) -> tuple[float, float, Applied]:
        """The `on_infeasible` command `(a, omega)` at state `x` (:class:`~fscbf.sim.Fallback`,
        its hold limited to `cmd_timeout`), in float64 on the host: `brake` is the dynamic
        unicycle's (`DynamicUnicycle.brake`: `a = -v / dt` within the input bounds, no
        turning); `hold` re-applies the last solved command, a Twist: its turn rate, and
        its speed reached within the input bounds."""
        a_lo, a_hi = self.params.input_lo[0], self.params.input_hi[0]
        brake = np.array([np.clip(-x[3] / dt, a_lo, a_hi), 0.0])
        has_last = self._last is not None
        held, age = brake, math.inf
        if self._last is not None:
            t_last, v_hold, omega_hold = self._last
            held = np.array([np.clip((v_hold - x[3]) / dt, a_lo, a_hi), omega_hold])
            age = now - t_last
        u, how = self.fallback.command(False, brake, brake, held, has_last, age, xp=np)
        return float(u[0]), float(u[1]), Applied(int(how))

    def _row_name(self, label: RowLabel, readings: dict[str, Reading] | None = None) -> str:
        """A row's name in reports: a scene group's member as its source names it (a
        wall's direction, a human's index in the message), any other row by its label."""
        src = self.sources.get(label.family)
        if src is None or label.is_input:
            return str(label)
        return src.row_name(label.member, None if readings is None else readings[src.group])

    def measure(self, cmd: Command) -> Command:
        """`cmd` with the exact area of its `U_c` and the signed Chebyshev radius (one
        compiled call, meant for after the command was published)."""
        if cmd.A is None:
            return cmd
        d = self.dtype
        P = Polytope(jnp.asarray(cmd.A, d), jnp.asarray(cmd.b, d), jnp.asarray(cmd.mask))
        vol, vst, rad, rst = self._measure(P)
        cmd.volume, cmd.margin = float(vol), float(rad)
        cmd.volume_status = GeometryStatus(int(vst)).name
        cmd.margin_status = GeometryStatus(int(rst)).name
        return cmd


def _measure(P: Polytope) -> tuple[jax.Array, ...]:
    vr = volume_result(P, "exact")
    ball = chebyshev_ball(P)
    return vr.volume, vr.status, ball.radius, ball.status
