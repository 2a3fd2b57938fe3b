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
odometry's speed lags the command) or odometry's (`closed_loop`).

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
frame and a `Float64MultiArray` of `(vx, vy)` per pose, in the same order (flat
`[vx0, vy0, vx1, ...]`). The nearest `max_humans` within `sensing_range` get a row; with
no fresh velocity message of the poses' count the humans are taken as standing still
(said in the report). Humans move at constant velocity within a step (the FS-CBF-QP's
`d env / dt`).

**Faults.** A message that is malformed (NaN, the wrong frame, an empty scan, a negative
range) is rejected (the method returns why) and the previous one stays in use. When
odometry, the scan or the humans are older than `source_timeout`, or the nominal command
older than `cmd_timeout`, the command is zero velocity with the reason (ages are taken on
the receiving clock, `now`, not from header stamps). An infeasible step publishes the
`on_infeasible` fallback: `brake` (full deceleration, `a = -v / dt` clipped to the input
bounds, no turning) or `hold` (the last solved command's speed, reached within the input
bounds, and turn rate, for at most `cmd_timeout` after it was solved; then `brake`). A stop
forgets the commands so far (:meth:`CommandFilter.reset`).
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

from ..barriers import HOCBF, GroupCircle, StateBounds
from ..compiled import compile_step
from ..controllers import CBFQP, FSCBFQP, StepStatus
from ..dynamics import DynamicUnicycle
from ..geometry import GeometryStatus, chebyshev_ball, volume_result
from ..navigation import OccupancyMap, cast_rays
from ..polytope import Box, Polytope
from ..scene import Env, Group
from ._params import FilterParams, ParameterError

__all__ = [
    "OCCUPIED_THRESHOLD",
    "Command",
    "CommandFilter",
    "Level",
    "polygon_vertices",
    "scan_sectors",
]

#: `OccupancyGrid` cells at or above this value are walls (map_server's 0.65)
OCCUPIED_THRESHOLD = 65
HITS, HUMANS = "hits", "humans"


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
      by :meth:`CommandFilter.measure` after the command went out.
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


def scan_sectors(
    ranges: np.ndarray,
    angle_min: float,
    angle_increment: float,
    range_min: float,
    range_max: float,
    sectors: int,
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """The nearest return per sector of a `LaserScan`, in the robot's frame.

    Beam `i` points at `angle_min + i angle_increment` in the scan's frame, which sits at
    `offset = (x, y, yaw)` in the robot's frame (the laser's mounting). Each return is
    moved into the robot's frame; sector `k` holds the returns whose bearing from the
    robot's origin lies in `[2 pi k / S - pi / S, 2 pi k / S + pi / S)` (`S = sectors`),
    and its nearest one (to the origin) is the sector's point. REP 117: `-inf` (too close
    to measure) is a return at `range_min`; NaN, `+inf` and finite ranges outside
    `[range_min, range_max]` are no return.

    **Returns:** `points: (sectors, 2)` (m; zeros where none) and `seen: (sectors,)` bool.
    """
    r = np.asarray(ranges, dtype=float)
    theta = angle_min + angle_increment * np.arange(r.size)
    r = np.where(r == -np.inf, range_min, r)
    valid = np.isfinite(r) & (r >= range_min) & (r <= range_max)
    ox, oy, oyaw = offset
    rv = np.where(valid, r, 0.0)
    beam = np.stack([ox + rv * np.cos(theta + oyaw), oy + rv * np.sin(theta + oyaw)], axis=1)
    dist = np.hypot(beam[:, 0], beam[:, 1])
    width = 2 * math.pi / sectors
    # sector k: bearings in [2 pi k / S - pi / S, 2 pi k / S + pi / S)
    bearing = np.arctan2(beam[:, 1], beam[:, 0])
    k = np.floor((bearing + width / 2) / width).astype(np.int64) % sectors
    idx = np.flatnonzero(valid)
    # by sector, then distance, then beam: the first of each sector is its nearest return
    sel = idx[np.lexsort((idx, dist[idx], k[idx]))]
    ks = k[sel]
    first = np.ones(len(sel), bool)
    first[1:] = ks[1:] != ks[:-1]
    sel, ks = sel[first], ks[first]
    pts = np.zeros((sectors, 2))
    pts[ks] = beam[sel]
    seen = np.zeros(sectors, bool)
    seen[ks] = True
    return pts, seen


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


class CommandFilter:
    """The filter node's logic for parameters `params` (see the module docstring).

    Builds the robot (:class:`~fscbf.dynamics.DynamicUnicycle` with the input box), the
    barriers (walls `HOCBF(GroupCircle("hits", robot_radius + obstacle_margin))`, humans
    `HOCBF(GroupCircle("humans", robot_radius + human_radius + human_margin))`, the speed
    limits `HOCBF(StateBounds(3, min_speed, max_speed))`), the filter
    (:class:`~fscbf.CBFQP` or :class:`~fscbf.FSCBFQP`) and compiles its warm-started step
    and the report's geometry once, here, so that no message waits for a compilation.

    Inputs take `now` (s, the receiving clock) and return `None` when accepted, else the
    reason for rejecting the message. :meth:`command` is one filter step with the latest
    inputs; :meth:`watchdog` the stop when an input went stale; :meth:`measure` the
    report's volume and margin.
    """

    def __init__(self, params: FilterParams):
        self.params = p = params
        self.dtype = jnp.float64 if p.precision == "float64" else jnp.float32
        if self.dtype == jnp.float64 and not jax.config.read("jax_enable_x64"):
            raise ParameterError(
                "parameter 'precision' is float64, but JAX's x64 mode is off in this process: "
                "`fscbf ros2 filter` turns it on; elsewhere call "
                "jax.config.update('jax_enable_x64', True) first, or set precision: float32."
            )
        self.dt = 1.0 / p.rate
        dt_ = self.dtype
        self.dynamics = DynamicUnicycle(
            input_set=Box(jnp.asarray(p.input_lo, dt_), jnp.asarray(p.input_hi, dt_))
        )
        r = p.robot_radius
        self.cbfs = (
            HOCBF(GroupCircle(HITS, r + p.obstacle_margin), tuple(p.obstacle_alphas)),
            HOCBF(GroupCircle(HUMANS, r + p.human_radius + p.human_margin), tuple(p.human_alphas)),
            HOCBF(StateBounds(3, p.min_speed, p.max_speed), (p.speed_alpha,)),
        )
        if p.controller == "cbf-qp":
            self.filter: CBFQP | FSCBFQP = CBFQP(self.dynamics, self.cbfs)
        else:
            self.filter = FSCBFQP(
                self.dynamics,
                self.cbfs,
                method=p.method,
                alpha_v=p.alpha_v,
                epsilon=p.epsilon,
                penalty=p.penalty,
                barrier=p.barrier,
                env_rate=None,  # the scene's own time dependence: constant-velocity humans
            )
        self.row_names = (
            # a scan's sectors are bearings in the robot's frame, the map's rays the world's
            [f"wall {360.0 * k / p.sectors:g}deg" + (" world" if p.obstacle_source == "map" else "")
             for k in range(p.sectors)]
            + [f"human slot {j}" for j in range(p.max_humans)]
            + ["speed >= min", "speed <= max", "a <= max", "omega <= max", "a >= min",
               "omega >= min"]
        )  # fmt: skip
        x0 = np.zeros(4)
        S, K = p.sectors, p.max_humans
        env0 = Env(
            jnp.asarray(0.0, dt_),
            **{
                HITS: Group(jnp.zeros((S, 2), dt_), None, jnp.zeros(S, bool)),
                HUMANS: Group(jnp.zeros((K, 2), dt_), None, jnp.zeros(K, bool)),
            },
        )
        self.step = compile_step(self.filter, 0.0, jnp.asarray(x0, dt_), env0, jnp.zeros(2, dt_))
        self.state = self.step.init
        # each step passes numpy leaves straight to the compiled program (building an Env
        # of JAX arrays cost 1.6 ms a step, the step itself 0.7 ms): where each goes
        paths, self._env_def = jax.tree_util.tree_flatten_with_path(env0)
        self._env_keys = [jax.tree_util.keystr(k) for k, _ in paths]
        self._np_dtype = np.dtype(dt_)
        blank = self._arrays(np.zeros((S, 2)), np.zeros(S, bool), np.zeros((K, 2)),
                             np.zeros((K, 2)), np.zeros(K, bool))  # fmt: skip
        assert sorted(blank) == sorted(self._env_keys), (blank.keys(), self._env_keys)
        self.step.call_flat(self._leaves(x0, np.zeros(2), blank))  # warm up the numpy path
        N = len(self.row_names)
        P0 = Polytope(jnp.zeros((N, 2), dt_), jnp.ones(N, dt_))
        self._measure = jax.jit(_measure).lower(P0).compile()
        # the latest inputs: (receive time, payload)
        self._odom: tuple[float, np.ndarray] | None = None
        self._scan: tuple[float, np.ndarray, np.ndarray] | None = None
        self._grid: tuple[float, OccupancyMap, Any] | None = None
        self._humans: tuple[float, np.ndarray] | None = None
        self._human_vel: tuple[float, np.ndarray] | None = None
        self._nominal: tuple[float, float, float] | None = None
        self._v: float | None = None  # the last published speed (open loop)
        self._now = 0.0  # the time of the step being computed
        self._last: tuple[float, float, float] | None = None  # last solved (t, v, omega)
        self._t_step: float | None = None  # when the last command was computed

    # ------------------------------------------------------------------ inputs

    def odometry(
        self, now: float, frame: str, child: str, x: float, y: float, yaw: float, v: float
    ) -> str | None:
        """An `Odometry` message: pose `(x, y, yaw)` of `child` in `frame`, speed `v`."""
        p = self.params
        if frame != p.world_frame or child != p.base_frame:
            return (
                f"odometry from {frame!r} to {child!r}, expected {p.world_frame!r} to "
                f"{p.base_frame!r} (parameters world_frame, base_frame)"
            )
        vals = np.array([x, y, yaw, v], dtype=float)
        if not np.all(np.isfinite(vals)):
            return f"odometry is not finite: (x, y, yaw, v) = {vals.tolist()}"
        self._odom = (now, vals)
        return None

    def scan(
        self,
        now: float,
        frame: str,
        ranges: Any,
        angle_min: float,
        angle_increment: float,
        range_min: float,
        range_max: float,
    ) -> str | None:
        """A `LaserScan` in `scan_frame` (default `base_frame`), mounted at `scan_offset`
        in the robot's frame (no tf is looked up)."""
        p = self.params
        if p.obstacle_source != "scan":
            return f"a scan arrived, but obstacle_source is {p.obstacle_source!r}"
        want = p.scan_frame or p.base_frame
        if frame != want:
            return (
                f"scan in frame {frame!r}, expected {want!r} (set scan_frame, and scan_offset "
                "to its pose in base_frame)"
            )
        r = np.asarray(ranges, dtype=float)
        if r.size == 0:
            return "empty scan (no ranges)"
        finite = r[np.isfinite(r)]
        if np.any(finite < 0):
            return f"scan has negative ranges (min {finite.min():g} m)"
        if np.all(np.isnan(r)):
            return "scan has no valid beam (all NaN: the sensor reports errors)"
        head = (angle_min, angle_increment, range_min, range_max)
        if not all(math.isfinite(v) for v in head[:3]) or angle_increment == 0:
            return f"scan angles or range_min not finite / zero increment: {head}"
        if not range_max > range_min:
            return f"scan range_max {range_max} <= range_min {range_min}"
        hi = min(range_max, p.max_range)
        off = tuple(p.scan_offset)
        pts, seen = scan_sectors(r, angle_min, angle_increment, range_min, hi, p.sectors, off)
        self._scan = (now, pts, seen)
        return None

    def occupancy(
        self,
        now: float,
        frame: str,
        data: Any,
        width: int,
        height: int,
        resolution: float,
        origin: tuple[float, float, float],
    ) -> str | None:
        """An `OccupancyGrid` (`data` row-major from the bottom row, -1 unknown)."""
        p = self.params
        if p.obstacle_source != "map":
            return f"a map arrived, but obstacle_source is {p.obstacle_source!r}"
        if frame != p.world_frame:
            return f"map in frame {frame!r}, expected world_frame {p.world_frame!r}"
        d = np.asarray(data, dtype=np.int16)
        if width <= 0 or height <= 0 or d.size != width * height:
            return f"map data has {d.size} cells, expected width {width} x height {height}"
        if not (math.isfinite(resolution) and resolution > 0):
            return f"map resolution must be > 0 m/cell; got {resolution}"
        if not all(math.isfinite(v) for v in origin):
            return f"map origin is not finite: {origin}"
        if origin[2] != 0:
            return f"map origin yaw must be 0 for ray casting; got {origin[2]}"
        grid = d.reshape(height, width)
        occ = grid >= OCCUPIED_THRESHOLD
        m = OccupancyMap(occ, (grid >= 0) & ~occ, resolution, origin)
        occ_j = jnp.asarray(m.occupied)
        org = jnp.asarray(origin[:2], self.dtype)
        angles = jnp.asarray(2 * np.pi * np.arange(p.sectors) / p.sectors, self.dtype)
        rng = jnp.asarray(p.max_range, self.dtype)
        res = jnp.asarray(resolution, self.dtype)

        def cast(q: Any) -> Any:  # the grid is an argument: a map of a known size compiles nothing
            return cast_rays(occ_j, res, org, q, angles, rng)

        jax.block_until_ready(cast(jnp.zeros(2, self.dtype)))  # a new size compiles here
        self._grid = (now, m, cast)
        return None

    def humans(self, now: float, frame: str, positions: Any) -> str | None:
        """A `PoseArray` of the humans' positions `(M, 2)` in the world frame."""
        p = self.params
        if frame != p.world_frame:
            return f"humans in frame {frame!r}, expected world_frame {p.world_frame!r}"
        pos = np.asarray(positions, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(pos)):
            return "humans' positions are not finite"
        self._humans = (now, pos)
        return None

    def human_velocities(self, now: float, values: Any) -> str | None:
        """The humans' `(vx, vy)` as a flat array, in the order of the latest poses."""
        v = np.asarray(values, dtype=float)
        if v.size % 2 or not np.all(np.isfinite(v)):
            return f"humans' velocities must be finite (vx, vy) pairs; got {v.size} numbers"
        self._human_vel = (now, v.reshape(-1, 2))
        return None

    def nominal(self, now: float, v: float, omega: float) -> str | None:
        """The nominal `Twist`: `v` (m/s), `omega` (rad/s)."""
        if not (math.isfinite(v) and math.isfinite(omega)):
            return f"nominal command is not finite: (v, omega) = ({v}, {omega})"
        self._nominal = (now, float(v), float(omega))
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
        if p.obstacle_source == "scan":
            checks.append(old(self._scan, "scan", p.source_timeout, "source_timeout"))
        elif p.obstacle_source == "map" and self._grid is None:
            checks.append("no map received yet")
        if p.use_humans:
            checks.append(old(self._humans, "humans", p.source_timeout, "source_timeout"))
        # (stale humans' velocities do not stop the robot: they count as missing, see scene)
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
        groups, points, notes, slots = self._scene(x)
        arrays = self._arrays(*groups)
        leaves = [jnp.asarray(arrays[k]) for k in self._env_keys]
        return jax.tree_util.tree_unflatten(self._env_def, leaves), points, notes, slots

    def _scene(
        self, x: np.ndarray
    ) -> tuple[tuple[np.ndarray, ...], np.ndarray, list[str], list[int]]:
        p = self.params
        notes: list[str] = []
        S, K = p.sectors, p.max_humans
        if p.obstacle_source == "scan" and self._scan is not None:
            _, body, seen = self._scan
            c, s = math.cos(x[2]), math.sin(x[2])
            hits = x[None, :2] + body @ np.array([[c, s], [-s, c]])
        elif p.obstacle_source == "map" and self._grid is not None:
            rays = self._grid[2](jnp.asarray(x[:2], self.dtype))
            hits, seen = np.asarray(rays.points, float), np.asarray(rays.hit)
        else:
            hits, seen = np.zeros((S, 2)), np.zeros(S, bool)
        pos, vel = np.zeros((K, 2)), np.zeros((K, 2))
        active, slots = np.zeros(K, bool), [-1] * K
        if p.use_humans and self._humans is not None:
            all_pos = self._humans[1]
            all_vel = np.zeros_like(all_pos)
            if len(all_pos):
                hv = self._human_vel
                fresh = hv is not None and self._now - hv[0] <= p.source_timeout
                if fresh and hv[1].shape == all_pos.shape:
                    all_vel = hv[1]
                else:
                    got = "none" if hv is None else f"{hv[1].shape[0]}"
                    got = got if hv is None or fresh else f"{got} stale"
                    notes.append(
                        f"humans' velocities missing ({got} for {len(all_pos)} humans): "
                        "taken as standing still"
                    )
            dist = np.linalg.norm(all_pos - x[None, :2], axis=1)
            order = [i for i in np.argsort(dist, kind="stable") if dist[i] <= p.sensing_range]
            if len(order) > K:
                notes.append(f"{len(order)} humans in range, rows for the nearest {K}")
            for j, i in enumerate(order[:K]):
                pos[j], vel[j], active[j], slots[j] = all_pos[i], all_vel[i], True, int(i)
        points = np.concatenate([hits[seen], pos[active]])
        return (hits, seen, pos, vel, active), points, notes, slots

    def _arrays(
        self,
        hits: np.ndarray,
        seen: np.ndarray,
        pos: np.ndarray,
        vel: np.ndarray,
        active: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """The scene's leaves by key path (as the step's `Env` holds them), numpy."""
        d = self._np_dtype
        return {
            ".time": np.zeros((), d),
            f".groups['{HITS}'].positions": np.asarray(hits, d),
            f".groups['{HITS}'].velocities": np.zeros(hits.shape, d),
            f".groups['{HITS}'].active": np.asarray(seen, bool),
            f".groups['{HUMANS}'].positions": np.asarray(pos, d),
            f".groups['{HUMANS}'].velocities": np.asarray(vel, d),
            f".groups['{HUMANS}'].active": np.asarray(active, bool),
        }

    def _leaves(self, x: np.ndarray, u_ref: np.ndarray, env: dict[str, np.ndarray]) -> list[Any]:
        d = self._np_dtype
        return [
            *jax.tree_util.tree_leaves(self.state),
            np.zeros((), d),
            np.asarray(x, d),
            *(env[k] for k in self._env_keys),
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
        groups, points, notes, slots = self._scene(x)
        v_ref, omega_ref = self._nominal[1], self._nominal[2]
        u_ref = np.array([p.nominal_gain * (v_ref - x[3]), omega_ref])
        t0 = time.perf_counter()
        res, state = self.step.call_flat(self._leaves(x, u_ref, self._arrays(*groups)))
        u = np.asarray(res.u, dtype=float)  # blocks until the step is done
        step_s = time.perf_counter() - t0
        self.state = state
        status = StepStatus(int(res.status))
        qp = res.qp
        cmd = Command(
            v=0.0, omega=0.0, applied="filter", status=status.name, u_ref=u_ref, x=x,
            step_s=step_s, warnings=notes, points=points,
            A=np.asarray(res.polytope.A, float), b=np.asarray(res.polytope.b, float),
            mask=np.asarray(res.polytope.mask),
            fs_slack=float(res.fs.slack), fs_volume=float(res.fs.volume),
            fs_row=bool(res.fs.fs_row),
        )  # fmt: skip
        if notes:
            cmd.level = Level.WARN
        a_lo, a_hi = p.input_lo[0], p.input_hi[0]
        if status == StepStatus.SOLVED:
            a, omega = float(u[0]), float(u[1])
            v = float(np.clip(x[3] + a * dt, p.min_speed, p.max_speed))
            self._last = (now, v, omega)
        else:
            cmd.level = Level.ERROR
            cmd.conflicts = self._names(np.asarray(qp.conflict), slots)
            if p.on_infeasible == "hold" and self._last and now - self._last[0] <= p.cmd_timeout:
                # the last solved command, for at most cmd_timeout, reached within the bounds
                _, v_hold, omega = self._last
                a = float(np.clip((v_hold - x[3]) / dt, a_lo, a_hi))
                v, cmd.applied = x[3] + a * dt, "hold"
            else:
                a = float(np.clip(-x[3] / dt, a_lo, a_hi))
                v, omega = x[3] + a * dt, 0.0
                cmd.applied = "brake"
            conflict = ", ".join(cmd.conflicts) or "none named"
            cmd.reason = f"step {status.name} (conflicting rows: {conflict}): {cmd.applied}"
        cmd.v, cmd.omega, cmd.a = v, omega, a
        self._v = v
        return cmd

    def _names(self, rows: np.ndarray, slots: list[int]) -> list[str]:
        K = self.params.max_humans
        S = self.params.sectors
        out = []
        for i in np.flatnonzero(rows):
            if S <= i < S + K:
                out.append(f"human {slots[i - S]}")
            else:
                out.append(self.row_names[i])
        return out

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
