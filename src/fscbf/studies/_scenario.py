"""The studies' scenario files: typed, validated schemas (the language is
:mod:`fscbf.schema`'s, shared with the ROS 2 nodes' parameter files).

A scenario is read once (``Schema.load(path)``), checked once (every rule about its values
lives in its sections' ``validate``) and changed only by
``scenario.replace(**overrides)`` (the CLI turns its options into overrides), so that a bad
value names the file (or ``<overrides>``) and the full key path (``fs.alpha_v``,
``table1.scenes[1].ranges.k_v``; array indices count from 0).

The schemas of the studies: :class:`CrowdScenario` (``scenarios/crowd.toml``) and
:class:`ThreeCirclesScenario` (``scenarios/three_circles.toml``) and :class:`HospitalScenario`
(``scenarios/hospital.toml``) and :class:`DubinsScenario` (``scenarios/dubins.toml``); each has
``Schema.load(path=None)`` reading its built-in file by default (``Schema.DEFAULT``).
"""

import dataclasses
import difflib
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar, Self

from .. import schema
from ..geometry import METHODS, estimator
from ..navigation import MAPS
from ..reachability import ACCURACIES, min_nodes
from ..schema import Problem, increasing, load, nonempty, one_of, positive, problem, toml_key

__all__ = [
    "CircleObstacle",
    "CrowdScenario",
    "DubinsScenario",
    "FSParams",
    "FollowerGains",
    "HospitalScenario",
    "Humans",
    "KvSweepParams",
    "MPCParams",
    "MapSpec",
    "NominalGains",
    "Obstacles",
    "PaperTimes",
    "PlannerParams",
    "Robot",
    "Scenario",
    "ScenarioError",
    "Section",
    "SocialForceParams",
    "Table1",
    "Table1Scene",
    "ThreeCirclesScenario",
    "WalkerParams",
    "Walls",
]

_SCENARIOS = Path(__file__).parent / "scenarios"


class ScenarioError(schema.SchemaError):
    """A scenario that cannot be read or does not fit its schema (`source`, `key`,
    `problem` as :class:`fscbf.schema.SchemaError`'s)."""


class Section(schema.Section):
    """A section of a scenario: its problems are :class:`ScenarioError` s."""

    ERROR: ClassVar[type[schema.SchemaError]] = ScenarioError


class Scenario(Section):
    """Base of a whole scenario file: ``Schema.load(path=None)`` reads `path`, or the
    schema's built-in file `DEFAULT`."""

    DEFAULT: ClassVar[Path]

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> Self:
        """`path` is a TOML file, or the name of a built-in variant (a file
        `scenarios/<name>.toml` next to `DEFAULT`, e.g. `"crowd_walking"`); `None` is the
        built-in default."""
        return load(cls.DEFAULT if path is None else cls.resolve(path), cls)

    @classmethod
    def variants(cls) -> tuple[str, ...]:
        """The names of the built-in variants of this schema (its default's stem first)."""
        stem = cls.DEFAULT.stem
        others = sorted(p.stem for p in _SCENARIOS.glob(f"{stem}_*.toml"))
        return (stem, *others)

    @classmethod
    def resolve(cls, path: str | os.PathLike[str]) -> Path:
        """A built-in variant's file for its name (unless a file of that name exists here),
        else `path` itself."""
        name = os.fspath(path)
        if name in cls.variants() and not Path(name).is_file():
            return _SCENARIOS / f"{name}.toml"
        return Path(path)


# ---------------------------------------------------------------- crowd (paper V-B)


@dataclasses.dataclass(frozen=True, kw_only=True)
class NominalGains(Section):
    """The unicycle's go-to-goal gains (:class:`fscbf.nominal.UnicycleToGoal`):
    ``omega_ref = -k_omega psi_e`` (1/s), ``v_ref = k_x d cos psi_e`` (1/s),
    ``a_ref = k_v (v_ref - v)`` (1/s), with ``d = max(|p - g|, min_distance)`` (m) and,
    with `taper`, ``omega_ref`` times ``tanh(d)`` (the authors' prototype)."""

    k_omega: float
    k_x: float
    k_v: float
    taper: bool = False
    min_distance: float = 0.0

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "k_omega", "k_x", "k_v")
        yield from positive(self, "min_distance", allow_zero=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Obstacles(Section):
    """The static prohibited zones: disc `centers` (m) of radius `safe_distance` (m)."""

    centers: tuple[tuple[float, float], ...]
    safe_distance: float

    def validate(self) -> Iterator[Problem]:
        yield from nonempty(self, "centers")
        yield from positive(self, "safe_distance")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Humans(Section):
    """The social-force crowd: one `start` and one `goal` position (m) per human, the
    robot's `safe_distance` to each (m), their `desired_speed` and `initial_speed` (m/s;
    at t = 0 each walks towards its goal at `initial_speed`)."""

    start: tuple[tuple[float, float], ...]
    goals: tuple[tuple[float, float], ...]
    safe_distance: float
    desired_speed: float
    initial_speed: float

    def validate(self) -> Iterator[Problem]:
        yield from nonempty(self, "start")
        if len(self.goals) != len(self.start):
            yield (
                "goals",
                (
                    f"expected one goal per human in `start` ({len(self.start)}), "
                    f"got {len(self.goals)}"
                ),
            )
        yield from positive(self, "safe_distance", "desired_speed")
        yield from positive(self, "initial_speed", allow_zero=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SocialForceParams(Section):
    """Helbing & Molnár's social force model; the keyword arguments of
    :class:`fscbf.humans.SocialForce` (``SocialForce(**dataclasses.asdict(p))``):
    relaxation time `tau` (s), potential strength `v0` (m^2/s^2) and range `sigma` (m),
    `step_width` (s; left out: the simulation's time step, as in the authors' prototype),
    full field of view `fov_deg` (degrees), `out_of_view` weight, `max_speed_factor` (of
    the desired speed) and `goal_radius` (m)."""

    tau: float
    v0: float
    sigma: float
    step_width: float | None = None
    fov_deg: float
    out_of_view: float
    max_speed_factor: float
    goal_radius: float

    def model_kwargs(self, dt: float) -> dict[str, float]:
        """The keyword arguments of :class:`fscbf.humans.SocialForce`, a left-out
        `step_width` set to the simulation's time step `dt` (s)."""
        kw = dataclasses.asdict(self)
        if kw["step_width"] is None:
            kw["step_width"] = float(dt)
        return kw

    def validate(self) -> Iterator[Problem]:
        # the same bounds as SocialForce's own checks, but reported at the file's key
        yield from positive(self, "tau", "sigma", "max_speed_factor")
        if self.step_width is not None:
            yield from positive(self, "step_width")
        yield from positive(self, "v0", "goal_radius", "out_of_view", allow_zero=True)
        if not 0 < self.fov_deg <= 360:
            yield problem("fov_deg", "a number in (0, 360]", self.fov_deg)


@dataclasses.dataclass(frozen=True, kw_only=True)
class FSParams(Section):
    """The FS-CBF-QP (paper eq. (12), :class:`fscbf.FSCBFQP`): volume estimator `method`,
    class-K gain `alpha_v` (1/s), volume threshold `epsilon` (the volume's units: input
    units squared for two inputs), slack `penalty` and `barrier` shape."""

    #: the registry's estimators with a gradient (the FS row needs one)
    METHODS: ClassVar[tuple[str, ...]] = tuple(n for n in METHODS if estimator(n).differentiable)
    BARRIERS: ClassVar[tuple[str, ...]] = ("linear", "log")

    method: str
    alpha_v: float
    epsilon: float
    penalty: float
    barrier: str

    def validate(self) -> Iterator[Problem]:
        yield from one_of(self, "method", self.METHODS)
        yield from one_of(self, "barrier", self.BARRIERS)
        yield from positive(self, "alpha_v", "penalty")
        # log(V / epsilon) needs epsilon > 0; the linear barrier allows the paper's 0
        yield from positive(self, "epsilon", allow_zero=self.barrier != "log")


@dataclasses.dataclass(frozen=True, kw_only=True)
class MPCParams(Section):
    """The MPC filters (:class:`fscbf.CBFMPC`, :class:`fscbf.FSCBFMPC`; the FS-CBF-MPC
    also takes the `[fs]` section's `method`, `alpha_v`, `epsilon`, `penalty`): knots
    `horizon`, their spacing `dt_mpc` (s), the barrier rows at the knots `cbf_rows`
    (`"hocbf"` or `"dcbf"` with decay `gamma` in (0, 1]), linearised QPs per step
    `iterations`, the knots' slack weights `slack_weight` (linear) and `slack_penalty`
    (quadratic), and how the humans are predicted, `humans`: `"scene"` (the scene's own
    social-force step, reacting to the planned robot) or `"constant-velocity"`."""

    CBF_ROWS: ClassVar[tuple[str, ...]] = ("hocbf", "dcbf")
    HUMANS: ClassVar[tuple[str, ...]] = ("scene", "constant-velocity")

    horizon: int = 8
    dt_mpc: float = 0.1
    cbf_rows: str = "hocbf"
    gamma: float = 0.1
    iterations: int = 1
    slack_weight: float = 1000.0
    slack_penalty: float = 1000.0
    humans: str = "scene"

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "horizon", "dt_mpc", "gamma", "slack_weight", "slack_penalty")
        yield from positive(self, "iterations")
        yield from one_of(self, "cbf_rows", self.CBF_ROWS)
        yield from one_of(self, "humans", self.HUMANS)
        if self.gamma > 1:
            yield problem("gamma", "a decay rate in (0, 1]", self.gamma)
        if not 1 <= self.iterations <= 10:
            yield problem("iterations", "an int from 1 to 10", self.iterations)


@dataclasses.dataclass(frozen=True, kw_only=True)
class PaperTimes(Section):
    """The paper's Table 1 mean run times (s): `T1` under the CBF-QP, `T2` under the
    FS-CBF-QP, one per `table1.alpha_v`."""

    T1: float
    T2: tuple[float, ...]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Table1Scene(Section):
    """One Table 1 scene: its number `scene` (also the random stream), the uniform sampling
    `ranges` ``(lo, hi)`` of each of `PARAMS` (start position px, py in m, speed v in m/s,
    gains k_x, k_v in 1/s) and, optionally, the `paper`'s run times."""

    PARAMS: ClassVar[tuple[str, ...]] = ("px", "py", "v", "k_x", "k_v")

    scene: int
    ranges: dict[str, tuple[float, float]]
    paper: PaperTimes | None = None

    def validate(self) -> Iterator[Problem]:
        if self.scene < 0:
            yield problem("scene", "an integer >= 0", self.scene)
        for key in self.ranges:
            if key not in self.PARAMS:
                close = difflib.get_close_matches(key, self.PARAMS, n=1)
                hint = f"did you mean '{close[0]}'? " if close else ""
                yield (
                    f"ranges.{toml_key(key)}",
                    f"unknown key; {hint}expected one of: {', '.join(self.PARAMS)}",
                )
        for key in self.PARAMS:
            if key not in self.ranges:
                yield f"ranges.{key}", "missing required key; expected an array of 2 numbers"
            elif not (
                math.isfinite(self.ranges[key][0])
                and math.isfinite(self.ranges[key][1])
                and self.ranges[key][0] <= self.ranges[key][1]
            ):
                yield problem(f"ranges.{key}", "finite [lo, hi] with lo <= hi", self.ranges[key])


@dataclasses.dataclass(frozen=True, kw_only=True)
class Table1(Section):
    """The Table 1 Monte Carlo: the FS-CBF-QP gains `alpha_v` (1/s) to compare, and the
    `scenes`."""

    alpha_v: tuple[float, ...]
    scenes: tuple[Table1Scene, ...]

    def validate(self) -> Iterator[Problem]:
        yield from nonempty(self, "alpha_v", "scenes")
        yield from positive(self, "alpha_v")
        seen: set[int] = set()
        for i, s in enumerate(self.scenes):
            if s.scene in seen:
                yield problem(f"scenes[{i}].scene", "a scene number not used before", s.scene)
            seen.add(s.scene)
            if s.paper is not None and len(s.paper.T2) != len(self.alpha_v):
                yield (
                    f"scenes[{i}].paper.T2",
                    f"expected one time per alpha_v ({len(self.alpha_v)}), got {len(s.paper.T2)}",
                )


@dataclasses.dataclass(frozen=True, kw_only=True)
class KvSweepParams(Section):
    """Fig. 5 a-b: the nominal speed gains `k_v` (1/s) compared under both filters."""

    k_v: tuple[float, ...]

    def validate(self) -> Iterator[Problem]:
        yield from nonempty(self, "k_v")
        yield from positive(self, "k_v")


@dataclasses.dataclass(frozen=True, kw_only=True)
class CrowdScenario(Scenario):
    """Paper case study 2 (section V-B, Fig. 5, Table 1): a dynamic unicycle among static
    zones and social-force humans. Time step `dt` and `horizon` (s); `start`
    ``(p_x, p_y, psi, v)`` (m, m, rad, m/s); `goal` (m); the input box `input_lo`,
    `input_hi` ``(a, omega)`` (m/s^2, rad/s); the HOCBF class-K gains `alphas` (one per
    derivative); `snapshot_times` (s) of the polygon panels."""

    DEFAULT: ClassVar[Path] = _SCENARIOS / "crowd.toml"

    name: str
    dt: float
    horizon: float
    start: tuple[float, float, float, float]
    goal: tuple[float, float]
    input_lo: tuple[float, float]
    input_hi: tuple[float, float]
    alphas: tuple[float, ...]
    snapshot_times: tuple[float, ...]
    nominal: NominalGains
    obstacles: Obstacles
    humans: Humans
    social_force: SocialForceParams
    fs: FSParams
    table1: Table1
    kv_sweep: KvSweepParams
    mpc: MPCParams = dataclasses.field(default_factory=MPCParams)

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "dt", "horizon")
        if self.dt > self.horizon:
            yield problem("dt", f"a time step of at most the horizon, {self.horizon:g} s", self.dt)
        yield from increasing(self, "input_lo", "input_hi")
        yield from nonempty(self, "alphas")
        yield from positive(self, "alphas")
        yield from _times(self.snapshot_times, self.horizon)


def _times(times: tuple[float, ...], horizon: float) -> Iterator[Problem]:
    for i, t in enumerate(times):
        if not 0 <= t <= horizon:
            yield problem(f"snapshot_times[{i}]", f"a time in [0, {horizon:g}] s", t)


# ---------------------------------------------------------------- three circles (Fig. 3)


@dataclasses.dataclass(frozen=True, kw_only=True)
class CircleObstacle(Section):
    """A disc to keep out of: `center` and `radius` (m)."""

    center: tuple[float, float]
    radius: float

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "radius")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ThreeCirclesScenario(Scenario):
    """Paper Fig. 3's setting: a single integrator crossing circles under the
    CBF-QP. `steps` of `dt` (s); `start`, `goal` (m); the velocity box `input_lo`,
    `input_hi` (m/s); the CBFs' linear class-K gain `alpha` (1/s); the go-to-goal
    `nominal_gain` (1/s) and `nominal_max_speed` (m/s); `snapshot_times` (s); the
    `obstacles` (``[[obstacles]]``)."""

    DEFAULT: ClassVar[Path] = _SCENARIOS / "three_circles.toml"

    name: str
    dt: float
    steps: int
    start: tuple[float, float]
    goal: tuple[float, float]
    input_lo: tuple[float, float]
    input_hi: tuple[float, float]
    alpha: float
    nominal_gain: float
    nominal_max_speed: float
    snapshot_times: tuple[float, ...]
    obstacles: tuple[CircleObstacle, ...]

    def validate(self) -> Iterator[Problem]:
        if self.steps < 1:
            yield problem("steps", "an integer >= 1", self.steps)
        yield from nonempty(self, "obstacles")
        yield from positive(self, "dt", "alpha", "nominal_gain", "nominal_max_speed")
        yield from increasing(self, "input_lo", "input_hi")
        yield from _times(self.snapshot_times, self.steps * self.dt)


# ---------------------------------------------------------------- hospital (paper V-C)


@dataclasses.dataclass(frozen=True, kw_only=True)
class MapSpec(Section):
    """The floor: `source`, a built-in map's name (:data:`fscbf.navigation.MAPS`:
    ``"floor-plan"``, drawn by :func:`fscbf.navigation.floor_plan`; ``"aws-hospital"``,
    the AWS RoboMaker hospital, the paper's) or a map_server YAML path (relative to the
    working directory); the robot's `start` and `goal` (m), by default a built-in map's
    own route (a map file needs both); optional `occupied_thresh` / `free_thresh`
    overriding the YAML's."""

    source: str = "floor-plan"
    start: tuple[float, float] | None = None
    goal: tuple[float, float] | None = None
    occupied_thresh: float | None = None
    free_thresh: float | None = None

    def validate(self) -> Iterator[Problem]:
        close = difflib.get_close_matches(self.source, list(MAPS), n=1)
        if not self.source or (
            self.source not in MAPS and close and not os.path.exists(self.source)
        ):
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            expected = "a built-in map (" + ", ".join(MAPS) + ") or a map_server YAML file"
            key, message = problem("source", expected, self.source)
            yield key, message + hint
            return
        drawn = self.source in MAPS and MAPS[self.source].yaml is None
        for name in ("occupied_thresh", "free_thresh"):
            v = getattr(self, name)
            if v is not None and drawn:
                yield name, f"applies only to a map read from a file, not {self.source!r}"
            elif v is not None and not 0 <= v <= 1:
                yield problem(name, "a number in [0, 1]", v)
        for name in ("start", "goal"):
            v = getattr(self, name)
            if v is None and self.source not in MAPS:
                yield (
                    name,
                    (
                        "required with a map file: only the built-in maps ("
                        + ", ".join(MAPS)
                        + ") have a default route"
                    ),
                )
            elif v is not None and not all(math.isfinite(c) for c in v):
                yield problem(name, "finite coordinates (m)", v)

    def route(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """`(start, goal)` (m): the given ones, else the built-in map's."""
        builtin = MAPS.get(self.source)
        start = self.start if self.start is not None else builtin.start  # type: ignore[union-attr]
        goal = self.goal if self.goal is not None else builtin.goal  # type: ignore[union-attr]
        return start, goal


@dataclasses.dataclass(frozen=True, kw_only=True)
class Robot(Section):
    """The turtlebot-size dynamic unicycle: disc `radius` (m), input box `input_lo`,
    `input_hi` ``(a, omega)`` (m/s^2, rad/s), speed limit `max_speed` (m/s; two CBFs
    ``v +- max_speed`` with class-K gain `speed_alpha`, 1/s)."""

    radius: float
    input_lo: tuple[float, float]
    input_hi: tuple[float, float]
    max_speed: float
    speed_alpha: float

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "radius", "max_speed", "speed_alpha")
        yield from increasing(self, "input_lo", "input_hi")


@dataclasses.dataclass(frozen=True, kw_only=True)
class PlannerParams(Section):
    """The global planner (:func:`fscbf.navigation.plan`): inflation `margin` beyond the
    robot radius (m) and the waypoints' maximal `spacing` (m)."""

    margin: float
    spacing: float

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "margin", allow_zero=True)
        yield from positive(self, "spacing")


@dataclasses.dataclass(frozen=True, kw_only=True)
class FollowerGains(Section):
    """The waypoint follower (:class:`fscbf.nominal.WaypointFollower`): gains `k_omega`,
    `k_x`, `k_v` (1/s); waypoints nearer than `reach` (m) are skipped."""

    k_omega: float
    k_x: float
    k_v: float
    reach: float

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "k_omega", "k_x", "k_v", "reach")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Walls(Section):
    """The ray-cast wall CBFs (:class:`fscbf.navigation.RangeSensor`): `num_rays` world-frame
    directions, sensing `max_range` (m), safe distance robot radius + `margin` (m), HOCBF
    gains `alphas` (1/s)."""

    num_rays: int
    max_range: float
    margin: float
    alphas: tuple[float, ...]

    def validate(self) -> Iterator[Problem]:
        if self.num_rays < 1:
            yield problem("num_rays", "an integer >= 1", self.num_rays)
        yield from positive(self, "max_range", "alphas")
        yield from positive(self, "margin", allow_zero=True)
        yield from nonempty(self, "alphas")


@dataclasses.dataclass(frozen=True, kw_only=True)
class WalkerParams(Section):
    """The walking humans (:meth:`fscbf.navigation.Walkers.random`): `count`, disc `radius`
    (m), the CBF's extra `margin` (m), `sensing_range` (m) within which a human adds a CBF
    row, HOCBF `alphas`, `desired_speed` (m/s), random route `legs`, waypoint `clearance`
    from walls (m) and `start_clearance` from the robot's start (m); the wall repulsion
    `wall_u0 exp(-d / wall_range)` (:func:`fscbf.navigation.wall_field`: strength in
    m^2/s^2, range in m); `yield_to_robot` (default false, the paper's robot-agnostic
    humans): the robot is one more pedestrian of the humans' social force (the variant
    "yielding humans", :class:`fscbf.navigation.Walkers` with `robot`)."""

    count: int
    radius: float
    margin: float
    sensing_range: float
    alphas: tuple[float, ...]
    desired_speed: float
    legs: int
    clearance: float
    start_clearance: float
    wall_u0: float
    wall_range: float
    yield_to_robot: bool = False

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "wall_u0", "wall_range")
        if self.count < 1:
            yield problem("count", "an integer >= 1", self.count)
        if self.legs < 1:
            yield problem("legs", "an integer >= 1", self.legs)
        yield from positive(self, "radius", "sensing_range", "alphas", "desired_speed")
        yield from positive(self, "margin", "clearance", "start_clearance", allow_zero=True)
        yield from nonempty(self, "alphas")


@dataclasses.dataclass(frozen=True, kw_only=True)
class HospitalScenario(Scenario):
    """Paper case study 3 (section V-C, Fig. 2): a robot on a planned route across a
    hospital floor among walking humans. Step `dt` (s); `horizon` (s; absent: `time_factor`
    times the planned length over `robot.max_speed`); `goal_tolerance` (m); the rollout's
    `on_infeasible` policy; `snapshot_times` (fractions of the time to the goal, or of the
    run, in [0, 1]) of the
    figure's obstacle points."""

    DEFAULT: ClassVar[Path] = _SCENARIOS / "hospital.toml"
    POLICIES: ClassVar[tuple[str, ...]] = ("brake", "hold")

    name: str
    dt: float
    goal_tolerance: float
    on_infeasible: str
    snapshot_times: tuple[float, ...]
    map: MapSpec
    robot: Robot
    planner: PlannerParams
    nominal: FollowerGains
    walls: Walls
    humans: WalkerParams
    social_force: SocialForceParams
    fs: FSParams
    horizon: float | None = None
    time_factor: float = 2.0
    mpc: MPCParams = dataclasses.field(
        default_factory=lambda: MPCParams(humans="constant-velocity")
    )

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "dt", "goal_tolerance", "time_factor")
        if self.mpc.humans != "constant-velocity":
            # the scene's step ray-casts the map, which has no derivative for the plan
            yield problem("mpc.humans", "'constant-velocity' in the hospital", self.mpc.humans)
        if self.horizon is not None:
            yield from positive(self, "horizon")
            if self.dt > self.horizon:
                yield problem("dt", f"at most the horizon, {self.horizon:g} s", self.dt)
        yield from one_of(self, "on_infeasible", self.POLICIES)
        for i, t in enumerate(self.snapshot_times):
            if not 0 <= t <= 1:
                yield problem(f"snapshot_times[{i}]", "a fraction of the run in [0, 1]", t)


# ---------------------------------------------------------------- Dubins car (paper V-A)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReachGrid(Section):
    """The state grid: `x` and `y` ranges (m) and nodes `shape = [NX, NY, NTHETA]`; the
    heading axis is periodic over [-pi, pi)."""

    x: tuple[float, float]
    y: tuple[float, float]
    shape: tuple[int, int, int]

    def validate(self) -> Iterator[Problem]:
        for key, (lo, hi) in (("x", self.x), ("y", self.y)):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                yield problem(key, "a range [lo, hi] with lo < hi", [lo, hi])
        for i, n in enumerate(self.shape):
            least = min_nodes(periodic=i == 2)
            if n < least:
                yield problem(f"shape[{i}]", f"an integer >= {least}", n)


@dataclasses.dataclass(frozen=True, kw_only=True)
class RefineParams(Section):
    """The HJ refinement (:func:`fscbf.reachability.refine`): stop when one slice of
    `slice_time` (s) changes the value by less than `tolerance` (the value's units), or at
    `max_time` (s); hj-reachability's `accuracy` preset."""

    ACCURACIES: ClassVar[tuple[str, ...]] = ACCURACIES

    tolerance: float
    slice_time: float
    max_time: float
    accuracy: str

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "tolerance", "slice_time", "max_time")
        yield from increasing(self, "slice_time", "max_time", strict=False)
        yield from one_of(self, "accuracy", self.ACCURACIES)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReachCases(Section):
    """The three cases of Fig. 4: `valid_alpha` (1/s), the linear class-K gain of the
    rows of the refined (valid, relative degree 1) CBFs of case 1; `aggressive` and
    `conservative` (1/s each), the gains `[alpha_1, alpha_2]` of the candidates as
    second-order HOCBFs in cases 2 and 3; `alpha_v` (1/s), the gain of the refined FS-CBF's
    row in the closed loop."""

    valid_alpha: float
    aggressive: tuple[float, float]
    conservative: tuple[float, float]
    alpha_v: float

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "valid_alpha", "aggressive", "conservative", "alpha_v")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReachLoop(Section):
    """The closed loop: Euler steps of `dt` (s) up to `horizon` (s), the turn-to-goal
    nominal controller (`gain`, 1/s) towards `goal` (m), reached within `goal_radius` (m),
    from each of `starts` (`[p_x, p_y, theta]`, m and rad)."""

    dt: float
    horizon: float
    goal: tuple[float, float]
    goal_radius: float
    gain: float
    starts: tuple[tuple[float, float, float], ...]

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "dt", "horizon", "goal_radius", "gain")
        yield from increasing(self, "dt", "horizon", strict=False)
        yield from nonempty(self, "starts")


@dataclasses.dataclass(frozen=True, kw_only=True)
class DubinsScenario(Scenario):
    """Paper case study 1 (section V-A, Fig. 4): a Dubins car at fixed `speed` (m/s),
    turn rate `|u| <= omega_max` (rad/s), among the `obstacles` (candidate CBFs
    `c_i = d_i^2 - r_i^2`); the panels are drawn at `heading_deg` (degrees)."""

    DEFAULT: ClassVar[Path] = _SCENARIOS / "dubins.toml"

    name: str
    speed: float
    omega_max: float
    heading_deg: float
    grid: ReachGrid
    refine: RefineParams
    cases: ReachCases
    closed_loop: ReachLoop
    obstacles: tuple[CircleObstacle, ...]

    def validate(self) -> Iterator[Problem]:
        yield from positive(self, "speed", "omega_max")
        yield from nonempty(self, "obstacles")
        if not -180.0 <= self.heading_deg <= 180.0:
            yield problem("heading_deg", "an angle in [-180, 180] degrees", self.heading_deg)
        (x0, x1), (y0, y1) = self.grid.x, self.grid.y
        box = f"a point of the grid [{x0:g}, {x1:g}] x [{y0:g}, {y1:g}]"
        points = [("closed_loop.goal", self.closed_loop.goal)]
        points += [(f"closed_loop.starts[{i}]", s) for i, s in enumerate(self.closed_loop.starts)]
        for key, pt in points:
            if not (x0 <= pt[0] <= x1 and y0 <= pt[1] <= y1):
                yield problem(key, box, list(pt))
