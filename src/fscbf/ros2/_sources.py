r"""The filter node's inputs of the scene, one class per source (as nav2's
collision_monitor has its `Scan`, `PointCloud`, `Range` sources).

A source fills one scene group (`"hits"`: the walls, `"humans"`) of a fixed size. It
takes its message (`accept(now, ...)`, returning None when accepted or the reason for
rejecting it, the previous message then staying in use), says why the robot must stop
for it (`stale(now)`, `""` when it need not), and gives its :class:`Reading` at a robot
pose (`reading(x, now)`: the group's points in the world frame, which are live, their
velocities and the age of the data). It names its members in reports (`row_name`).

- :class:`ScanSource`: a `LaserScan`, the nearest return per sector of the robot's frame
  (:func:`scan_sectors`), moved into the world frame with the pose;
- :class:`MapSource`: an `OccupancyGrid`, rays cast from the pose in world-frame
  directions (:func:`fscbf.navigation.cast_rays`, as the hospital study's sensor);
- :class:`NoObstacles`: no wall rows at all (`obstacle_source: none`);
- :class:`HumansSource`: a `PoseArray` of positions and their velocities, a
  `MultiDOFJointState` paired with the poses by header stamp (or, `unstamped`, a
  `Float64MultiArray` paired by arrival), the nearest `max_humans` within `sensing_range`.

Ages are on the receiving clock (`now`), not from header stamps; stamps (integer
nanoseconds, `sec * 10**9 + nanosec`; 0 where a caller has none) pair the humans'
velocities with their poses, refuse a message stamped at or before the last accepted one
of its input (:func:`out_of_order`: a replayed message must not refresh an input's age)
and name, in the report, the messages a command used.
"""

from __future__ import annotations

import collections
import math
import re
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..navigation import HITS, HUMANS, OccupancyMap, cast_rays
from ._params import FilterParams

__all__ = [
    "OCCUPIED_THRESHOLD",
    "HumansSource",
    "MapSource",
    "NoObstacles",
    "Reading",
    "ScanSource",
    "out_of_order",
    "rejection_kind",
    "scan_sectors",
    "stamp_text",
]

#: `OccupancyGrid` cells at or above this value are walls (map_server's 0.65)
OCCUPIED_THRESHOLD = 65


class Reading(NamedTuple):
    """A source's scene group at one robot pose and time.

    - `positions: (K, 2)` (m, world frame; zeros where not live);
    - `velocities: (K, 2)` (m/s; zeros for walls);
    - `active: (K,)` bool, which members are live (get a row);
    - `age`: seconds since the data were received (`inf` when none was);
    - `notes`: what the reading could not do as asked (e.g. velocities missing);
    - `members`: per member, its index in the message (-1: empty), or None;
    - `used`: the messages the reading was made from, `(input, header stamp)` (the stamp
      None where that input was missing, e.g. `("velocities", None)`).
    """

    positions: np.ndarray
    velocities: np.ndarray
    active: np.ndarray
    age: float
    notes: tuple[str, ...] = ()
    members: tuple[int, ...] | None = None
    used: tuple[tuple[str, int | None], ...] = ()


def _empty(size: int) -> Reading:
    return Reading(np.zeros((size, 2)), np.zeros((size, 2)), np.zeros(size, bool), math.inf)


def stamp_text(stamp: int) -> str:
    """A header stamp in integer nanoseconds as `"sec.nanosec"` (`"12.000000500"`)."""
    sec, nsec = divmod(int(stamp), 10**9)
    return f"{sec}.{nsec:09d}"


# a quoted name opens after a non-word character (not the apostrophe of "humans' poses")
_QUOTED = re.compile(r"(?<!\w)'(?:[^'\\]|\\.)*'" + r'|(?<!\w)"(?:[^"\\]|\\.)*"')
# numbers standing alone (not the 32 of float32), and Python's nan / inf (not prose "NaN")
_NUMBER = re.compile(
    r"(?<![\w.])[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?(?![\w.])|[-+]?\b(?:nan|inf)\b"
)


def rejection_kind(why: str) -> str:
    """`why` without its numbers and quoted names (frames, reprs): the kind of a
    rejection, counted in the state's `rejections`."""
    return _NUMBER.sub("#", _QUOTED.sub("'…'", why))


def _age(received: float | None, now: float) -> float:
    return math.inf if received is None else now - received


def _old(received: float | None, now: float, what: str, limit: float, param: str) -> str:
    """Why data received at `received` are too old at `now` (or missing), else `""`."""
    if received is None:
        return f"no {what} received yet"
    age = now - received
    if age > limit:
        return f"{what} is {age:.2f} s old (> {param} {limit:g} s)"
    return ""


def out_of_order(
    what: str, now: float, stamp: int, last: tuple[float, int] | None, timeout: float
) -> str | None:
    """Why a message of `what` stamped `stamp` (ns) is refused as late or repeated, or
    None: its stamp is at or before `last = (receive time, stamp)` of the last accepted
    one, while that one is younger than `timeout` (a replayed message would otherwise
    refresh an input's age). Stamp 0 (none) is never refused, nor a message after the last
    went stale: a restarted source, or a clock that jumped back, is taken again."""
    if not stamp or last is None or not last[1] or now - last[0] > timeout:
        return None
    if stamp <= last[1]:
        return (
            f"{what} stamped {stamp_text(stamp)}, not after the last accepted "
            f"{stamp_text(last[1])} (late, out of order or repeated)"
        )
    return None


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


class _Walls:
    """The walls' group: one member per direction `2 pi k / sectors`."""

    group = HITS
    #: where the directions are bearings: the robot's frame ("") or the world's
    frame = ""

    def __init__(self, params: FilterParams):
        self.params = params
        self.size = params.sectors

    def row_name(self, k: int, reading: Reading | None = None) -> str:
        """`"wall 30deg"`: the direction of member `k` (`" world"` for the map's)."""
        return f"wall {360.0 * k / self.size:g}deg" + self.frame

    def stale(self, now: float) -> str:
        return ""


class NoObstacles(_Walls):
    """No walls (`obstacle_source: none`): every wall row masked."""

    def reading(self, x: np.ndarray, now: float) -> Reading:
        return _empty(self.size)


class ScanSource(_Walls):
    """Walls from a `LaserScan` in `scan_frame` (default `base_frame`), mounted at
    `scan_offset` in the robot's frame (no tf is looked up): the nearest return per
    sector (:func:`scan_sectors`, ranges beyond `max_range` ignored). Stale after
    `source_timeout`."""

    def __init__(self, params: FilterParams):
        super().__init__(params)
        #: the latest accepted scan: (receive time, points in the robot's frame, seen,
        #: header stamp)
        self.latest: tuple[float, np.ndarray, np.ndarray, int] | None = None

    def accept(
        self,
        now: float,
        frame: str,
        ranges: Any,
        angle_min: float,
        angle_increment: float,
        range_min: float,
        range_max: float,
        stamp: int = 0,
    ) -> str | None:
        """A `LaserScan` (its header stamp `stamp`, ns): None when accepted, else why not."""
        p = self.params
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
        last = None if self.latest is None else (self.latest[0], self.latest[3])
        why = out_of_order("scan", now, stamp, last, p.source_timeout)
        if why:
            return why
        hi = min(range_max, p.max_range)
        off = tuple(p.scan_offset)
        pts, seen = scan_sectors(r, angle_min, angle_increment, range_min, hi, self.size, off)
        self.latest = (now, pts, seen, int(stamp))
        return None

    def stale(self, now: float) -> str:
        t = None if self.latest is None else self.latest[0]
        return _old(t, now, "scan", self.params.source_timeout, "source_timeout")

    def reading(self, x: np.ndarray, now: float) -> Reading:
        """The sectors' points moved into the world frame at pose `x = (p_x, p_y, psi,
        ...)` (the robot moves at most `v / scan rate` between the scan and the pose)."""
        if self.latest is None:
            return _empty(self.size)
        t, body, seen, stamp = self.latest
        c, s = math.cos(x[2]), math.sin(x[2])
        hits = x[None, :2] + body @ np.array([[c, s], [-s, c]])
        return Reading(hits, np.zeros(hits.shape), seen, now - t, used=(("scan", stamp),))


class MapSource(_Walls):
    """Walls from an `OccupancyGrid` in `world_frame` (cells >= :data:`OCCUPIED_THRESHOLD`
    occupied, -1 unknown): `sectors` rays cast from the robot's position in world-frame
    directions, to `max_range` (:func:`fscbf.navigation.cast_rays`, compiled per map
    size when the map arrives). A map is not stale once received."""

    frame = " world"

    def __init__(self, params: FilterParams, dtype: Any):
        super().__init__(params)
        self.dtype = dtype
        #: the latest accepted map: (receive time, the map, its compiled ray caster,
        #: header stamp)
        self.latest: tuple[float, OccupancyMap, Any, int] | None = None

    def accept(
        self,
        now: float,
        frame: str,
        data: Any,
        width: int,
        height: int,
        resolution: float,
        origin: tuple[float, float, float],
        stamp: int = 0,
    ) -> str | None:
        """An `OccupancyGrid` (`data` row-major from the bottom row; header stamp `stamp`,
        ns): None when accepted, else why not."""
        p = self.params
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
        angles = jnp.asarray(2 * np.pi * np.arange(self.size) / self.size, self.dtype)
        rng = jnp.asarray(p.max_range, self.dtype)
        res = jnp.asarray(resolution, self.dtype)

        def cast(q: Any) -> Any:  # the grid is an argument: a map of a known size compiles nothing
            return cast_rays(occ_j, res, org, q, angles, rng)

        jax.block_until_ready(cast(jnp.zeros(2, self.dtype)))  # a new size compiles here
        self.latest = (now, m, cast, int(stamp))
        return None

    def stale(self, now: float) -> str:
        return "no map received yet" if self.latest is None else ""

    def reading(self, x: np.ndarray, now: float) -> Reading:
        """The rays' hit points from the position of pose `x`."""
        if self.latest is None:
            return _empty(self.size)
        t, _, cast, stamp = self.latest
        rays = cast(jnp.asarray(x[:2], self.dtype))
        hits = np.asarray(rays.points, float)
        used = (("map", stamp),)
        return Reading(hits, np.zeros(hits.shape), np.asarray(rays.hit), now - t, used=used)


class HumansSource:
    """Humans from a `PoseArray` of positions in the world frame and their velocities,
    `(vx, vy)` per pose in the same order; the nearest `max_humans` within
    `sensing_range` of the robot get a member each.

    Velocities are the poses' only when they say so (`humans_velocity_format`):

    - `stamped` (the default; a `sensor_msgs/MultiDOFJointState` in the world frame,
      `twist[i]` the velocity of pose `i`): a velocity message received within
      `source_timeout` whose header stamp is within `humans_stamp_tolerance` of the poses'
      stamp and whose count is the poses' (of several, the nearest stamp, then the latest
      received). Velocity messages are kept (up to :attr:`KEEP`, for `source_timeout`), so
      velocities that arrive before their poses still pair; a tracker that reorders its
      humans between the two messages, publishes them late or skips one is paired
      correctly or not at all, never with another instant's order;
    - `unstamped` (a `std_msgs/Float64MultiArray` `[vx0, vy0, vx1, ...]`, no header): the
      latest velocity message, when it has the poses' count, paired by arrival (a tracker
      that reorders its humans between the two messages mislabels velocities).

    Without a match the humans are taken as standing still, said in the reading's notes
    (`"humans' velocities missing (none stamped within humans_stamp_tolerance 0.001 s of
    the poses' 12.340000000; nearest 12.330000000): taken as standing still"`). The poses
    are stale after `source_timeout` when `use_humans`; poses stamped at or before the
    last accepted ones are rejected (:func:`out_of_order`)."""

    group = HUMANS
    #: velocity messages kept for pairing (a tracker at 100 Hz sends 50 in source_timeout)
    KEEP = 256

    def __init__(self, params: FilterParams):
        self.params = params
        self.size = params.max_humans
        self.stamped = params.humans_velocity_format == "stamped"
        #: the latest accepted poses: (receive time, positions (M, 2), header stamp)
        self.latest: tuple[float, np.ndarray, int] | None = None
        #: the velocity messages received lately: (receive time, stamp, velocities (M', 2))
        self.velocities: collections.deque[tuple[float, int, np.ndarray]] = collections.deque(
            maxlen=self.KEEP
        )

    @property
    def latest_velocities(self) -> tuple[float, np.ndarray] | None:
        """The latest accepted velocity message: (receive time, velocities (M', 2))."""
        return (self.velocities[-1][0], self.velocities[-1][2]) if self.velocities else None

    def accept(self, now: float, frame: str, positions: Any, stamp: int = 0) -> str | None:
        """A `PoseArray`'s positions `(M, 2)` (its header stamp `stamp`, ns): None when
        accepted, else why not."""
        p = self.params
        if frame != p.world_frame:
            return f"humans in frame {frame!r}, expected world_frame {p.world_frame!r}"
        pos = np.asarray(positions, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(pos)):
            return "humans' positions are not finite"
        last = None if self.latest is None else (self.latest[0], self.latest[2])
        why = out_of_order("humans", now, stamp, last, p.source_timeout)
        if why:
            return why
        self.latest = (now, pos, int(stamp))
        return None

    def accept_velocities(
        self, now: float, values: Any, stamp: int = 0, frame: str | None = None
    ) -> str | None:
        """The humans' `(vx, vy)` (flat `[vx0, vy0, ...]` or `(M, 2)`) of a message stamped
        `stamp` (ns) in `frame` (None: a message without a header): None when accepted,
        else why not. Any stamp is taken (no order check): the poses pick theirs."""
        p = self.params
        if frame is not None and frame != p.world_frame:
            return f"humans' velocities in frame {frame!r}, expected world_frame {p.world_frame!r}"
        v = np.asarray(values, dtype=float)
        if v.size % 2 or not np.all(np.isfinite(v)):
            return f"humans' velocities must be finite (vx, vy) pairs; got {v.size} numbers"
        while self.velocities and now - self.velocities[0][0] > p.source_timeout:
            self.velocities.popleft()
        self.velocities.append((now, int(stamp), v.reshape(-1, 2)))
        return None

    def _velocities_for(
        self, now: float, stamp: int, count: int
    ) -> tuple[tuple[int, np.ndarray] | None, str]:
        """The velocity message `(stamp, (count, 2))` of the poses stamped `stamp`, or
        `(None, why there is none)`."""
        p = self.params
        fresh = [e for e in self.velocities if now - e[0] <= p.source_timeout]
        if not fresh:
            return None, f"none received within source_timeout {p.source_timeout:g} s"
        if not self.stamped:  # by arrival: the latest one, if it has the poses' count
            _, vstamp, vel = fresh[-1]
            if len(vel) != count:
                return None, f"{len(vel)} for {count} humans"
            return (vstamp, vel), ""
        tol = round(p.humans_stamp_tolerance * 1e9)
        near = [e for e in fresh if abs(e[1] - stamp) <= tol]
        if not near:
            nearest = min(fresh, key=lambda e: abs(e[1] - stamp))[1]
            return None, (
                f"none stamped within humans_stamp_tolerance {p.humans_stamp_tolerance:g} s "
                f"of the poses' {stamp_text(stamp)}; nearest {stamp_text(nearest)}"
            )
        fit = [e for e in near if len(e[2]) == count]
        if not fit:
            counts = sorted({len(e[2]) for e in near})
            return None, (
                f"{' or '.join(map(str, counts))} stamped {stamp_text(near[-1][1])} for "
                f"{count} humans"
            )
        # the nearest stamp; of equal ones, the latest received
        _, vstamp, vel = min(reversed(fit), key=lambda e: abs(e[1] - stamp))
        return (vstamp, vel), ""

    def row_name(self, k: int, reading: Reading | None = None) -> str:
        """`"human 3"`: the message index of member `k` in `reading` (`"human slot k"`
        without one)."""
        if reading is None or reading.members is None:
            return f"human slot {k}"
        return f"human {reading.members[k]}"

    def stale(self, now: float) -> str:
        if not self.params.use_humans:
            return ""
        t = None if self.latest is None else self.latest[0]
        return _old(t, now, "humans", self.params.source_timeout, "source_timeout")

    def reading(self, x: np.ndarray, now: float) -> Reading:
        """The nearest humans to the position of pose `x`, nearest first."""
        p = self.params
        K = self.size
        notes: list[str] = []
        pos, vel = np.zeros((K, 2)), np.zeros((K, 2))
        active, slots = np.zeros(K, bool), [-1] * K
        if not p.use_humans or self.latest is None:
            return Reading(pos, vel, active, _age(None, now), (), tuple(slots))
        t, all_pos, stamp = self.latest
        all_vel = np.zeros_like(all_pos)
        used: tuple[tuple[str, int | None], ...] = (("humans", stamp), ("velocities", None))
        if len(all_pos):
            match, why = self._velocities_for(now, stamp, len(all_pos))
            if match is None:
                notes.append(f"humans' velocities missing ({why}): taken as standing still")
            else:
                used = (("humans", stamp), ("velocities", match[0]))
                all_vel = match[1]
        dist = np.linalg.norm(all_pos - x[None, :2], axis=1)
        order = [i for i in np.argsort(dist, kind="stable") if dist[i] <= p.sensing_range]
        if len(order) > K:
            notes.append(f"{len(order)} humans in range, rows for the nearest {K}")
        for j, i in enumerate(order[:K]):
            pos[j], vel[j], active[j], slots[j] = all_pos[i], all_vel[i], True, int(i)
        return Reading(pos, vel, active, now - t, tuple(notes), tuple(slots), used)
