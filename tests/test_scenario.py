"""The typed scenario loader: the built-in files load to the expected values, and every
kind of bad file is a ScenarioError naming the file and the full key path."""

import dataclasses
import math
import pickle
from pathlib import Path

import pytest

from fscbf.schema import SchemaError, load, parse
from fscbf.studies._scenario import CrowdScenario, ScenarioError, ThreeCirclesScenario

CROWD = CrowdScenario.DEFAULT.read_text()
CIRCLES = ThreeCirclesScenario.DEFAULT.read_text()


def edited(tmp_path: Path, text: str, old: str, new: str, name: str = "edited.toml") -> Path:
    """`text` with the one occurrence of `old` replaced by `new`, written under `tmp_path`."""
    assert text.count(old) == 1, f"the edit {old!r} must match exactly once"
    path = tmp_path / name
    path.write_text(text.replace(old, new))
    return path


def test_crowd_walking_variant_differs_only_where_documented() -> None:
    """`crowd_walking` is fscbf's earlier scene: humans walking at t = 0, the plain law
    with k_omega = 2, the package's step width; loaded by name."""
    assert CrowdScenario.variants() == ("crowd", "crowd_walking")
    walk, proto = CrowdScenario.load("crowd_walking"), CrowdScenario.load()
    assert walk.name == "crowd_walking"
    assert walk.humans.initial_speed == 1.0 and walk.social_force.step_width == 0.4
    assert (walk.nominal.k_omega, walk.nominal.taper, walk.nominal.min_distance) == (
        2.0,
        False,
        0.0,
    )
    same = dataclasses.replace(
        walk,
        name=proto.name,
        nominal=proto.nominal,
        humans=proto.humans,
        social_force=proto.social_force,
    )
    assert same == proto
    # a file of that name in the working directory would win over the built-in one
    assert CrowdScenario.resolve("no_such_variant") == Path("no_such_variant")


def test_crowd_builtin_values() -> None:
    sc = CrowdScenario.load()
    assert sc == load(CrowdScenario.DEFAULT, CrowdScenario)
    assert sc.name == "crowd"
    assert (sc.dt, sc.horizon) == (0.01, 7.0)
    assert sc.start == (1.0, 1.0, math.pi, 1.3)
    assert sc.goal == (-3.0, -1.0)
    assert (sc.input_lo, sc.input_hi) == ((-2.0, -2.0), (2.0, 2.0))
    assert sc.alphas == (2.0, 6.0)
    assert sc.snapshot_times == (0.05, 0.12, 0.5, 2.5)
    # the authors' prototype where the paper is silent (issue 11)
    assert (sc.nominal.k_omega, sc.nominal.k_x, sc.nominal.k_v) == (3.0, 1.0, 2.5)
    assert (sc.nominal.taper, sc.nominal.min_distance) == (True, 0.1)
    assert sc.obstacles.centers[2] == (-1.0, 2.2)
    assert sc.obstacles.safe_distance == 0.5
    assert len(sc.humans.start) == len(sc.humans.goals) == 5
    assert sc.humans.goals[1] == (4.0, -0.4)
    assert sc.humans.initial_speed == 0.0
    assert sc.social_force.step_width is None  # the simulation's dt
    assert sc.social_force.fov_deg == 200.0
    assert sc.social_force.goal_radius == 0.5
    assert dataclasses.asdict(sc.fs) == {
        "method": "ellipsoid",
        "alpha_v": 1.0,
        "epsilon": 0.01,
        "penalty": 1000.0,
        "barrier": "linear",
    }
    assert sc.table1.alpha_v == (0.8, 1.0, 2.0)
    assert [s.scene for s in sc.table1.scenes] == [1, 2, 3]
    assert sc.table1.scenes[1].ranges["k_v"] == (2.5, 2.6)
    assert sc.table1.scenes[2].ranges == {
        "px": (0.8, 1.2),
        "py": (0.0, 1.5),
        "v": (1.0, 1.5),
        "k_x": (0.5, 3.0),
        "k_v": (0.5, 4.0),
    }
    paper = sc.table1.scenes[0].paper
    assert paper is not None and (paper.T1, paper.T2) == (1.67, (4.07, 4.37, 3.53))
    assert sc.kv_sweep.k_v == (1.0, 1.5, 2.5)  # Fig. 5 a-b


def test_three_circles_builtin_values() -> None:
    sc = ThreeCirclesScenario.load()
    assert sc.name == "three_circles"
    assert (sc.dt, sc.steps) == (0.02, 500)
    assert type(sc.steps) is int
    assert (sc.start, sc.goal) == ((0.0, 0.0), (6.0, 0.4))
    assert (sc.alpha, sc.nominal_gain, sc.nominal_max_speed) == (1.0, 1.0, 1.5)
    assert sc.snapshot_times == (0.6, 1.6, 3.0, 4.4)
    assert [(o.center, o.radius) for o in sc.obstacles] == [
        ((1.6, 0.15), 0.6),
        ((3.3, 0.95), 0.55),
        ((3.6, -0.65), 0.6),
    ]


def test_user_path_and_int_as_float(tmp_path: Path) -> None:
    path = edited(tmp_path, CROWD, "k_x = 1.0", "k_x = 3")
    sc = CrowdScenario.load(path)
    assert sc.nominal.k_x == 3.0 and type(sc.nominal.k_x) is float
    # the whole file is read into tuples and scalars: nothing mutable from TOML is left
    assert type(sc.humans.start) is tuple and type(sc.humans.start[0]) is tuple


def test_frozen_and_checked_on_replace() -> None:
    sc = CrowdScenario.load()
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.dt = 0.02  # type: ignore[misc]
    assert dataclasses.replace(sc, dt=0.03).dt == 0.03
    with pytest.raises(ScenarioError, match=r"^<CrowdScenario>: dt: expected a finite number > 0"):
        dataclasses.replace(sc, dt=0.0)
    with pytest.raises(ScenarioError, match=r"did you mean 'ellipsoid'"):
        dataclasses.replace(sc.fs, method="elipsoid")
    # `replace` with overrides: sections take a table, and the result is checked whole
    other = sc.replace(dt=0.03, fs={"method": "exact"}, nominal={"k_v": 1.5})
    assert (other.dt, other.fs.method, other.nominal.k_v) == (0.03, "exact", 1.5)
    assert other.fs.alpha_v == sc.fs.alpha_v and other.nominal.k_x == sc.nominal.k_x
    assert sc.dt == 0.01  # the original is left as it was
    over = r"^<overrides>: dt: expected a time step of at most the horizon, 7 s, got 8\.0$"
    with pytest.raises(ScenarioError, match=over):
        sc.replace(dt=8.0)  # over the horizon (7 s)


def test_optional_field_defaults_to_none(tmp_path: Path) -> None:
    path = edited(tmp_path, CROWD, "paper = { T1 = 1.29, T2 = [3.04, 2.13, 1.86] }\n", "")
    sc = CrowdScenario.load(path)
    assert sc.table1.scenes[1].paper is None
    assert sc.table1.scenes[2].paper is not None


def test_missing_section(tmp_path: Path) -> None:
    # cut the whole [social_force] table
    start, end = CROWD.index("[social_force]"), CROWD.index("[fs]")
    path = tmp_path / "no_sf.toml"
    path.write_text(CROWD[:start] + CROWD[end:])
    with pytest.raises(ScenarioError) as info:
        CrowdScenario.load(path)
    assert info.value.key == "social_force"
    assert str(info.value) == f"{path}: social_force: missing required key; expected a table"


# (base text, old, new, full key path, fragments the message must also contain)
BROKEN = {
    "missing key": (CROWD, "alpha_v = 1.0\n", "", "fs.alpha_v", ["missing", "a number"]),
    "missing top-level key": (
        CIRCLES,
        "nominal_gain = 1.0\n",
        "",
        "nominal_gain",
        ["missing required key"],
    ),
    "unknown key": (
        CROWD,
        "alpha_v = 1.0",
        "alpha_vv = 1.0",
        "fs.alpha_vv",
        ["unknown key", "did you mean 'alpha_v'"],
    ),
    "unknown table": (
        CROWD,
        "[nominal]",
        "[nominall]",
        "nominall",
        ["unknown key", "did you mean 'nominal'"],
    ),
    "unknown range": (
        CROWD,
        "k_x = [0.5, 3.0]",
        "kx = [0.5, 3.0]",
        "table1.scenes[2].ranges.kx",
        ["unknown key", "did you mean 'k_x'"],
    ),
    "string for number": (
        CROWD,
        "penalty = 1000.0",
        'penalty = "1000"',
        "fs.penalty",
        ["expected a number", "got a string '1000'"],
    ),
    "bool for number": (
        CROWD,
        "k_x = 1.0",
        "k_x = true",
        "nominal.k_x",
        ["expected a number", "got a boolean true"],
    ),
    "float for int": (
        CIRCLES,
        "steps = 500",
        "steps = 500.5",
        "steps",
        ["expected an integer", "got a float 500.5"],
    ),
    "number for string": (CROWD, '"ellipsoid"', "1", "fs.method", ["expected a string"]),
    "table for number": (
        CROWD,
        "k_x = 1.0",
        "k_x = { lo = 1.0 }",
        "nominal.k_x",
        ["expected a number", "got a table {lo = 1.0}"],
    ),
    "number for array": (
        CROWD,
        "alphas = [2.0, 6.0]",
        "alphas = 2.0",
        "alphas",
        ["expected an array of numbers", "got a float 2.0"],
    ),
    "wrong length 4": (
        CROWD,
        "start = [1.0, 1.0, 3.141592653589793, 1.3]",
        "start = [1.0, 1.0, 1.3]",
        "start",
        ["expected an array of 4 numbers", "length 3"],
    ),
    "wrong length 2": (
        CROWD,
        "goal = [-3.0, -1.0]",
        "goal = [-3.0, -1.0, 0.0]",
        "goal",
        ["expected an array of 2 numbers", "length 3"],
    ),
    "wrong length nested": (
        CROWD,
        "[-2.2, 0.4], [-2.2, 1.4]",
        "[-2.2, 0.4], [-2.2]",
        "humans.start[3]",
        ["expected an array of 2 numbers", "length 1"],
    ),
    "wrong length in array of tables": (
        CROWD,
        "k_v = [2.5, 2.6]",
        "k_v = [2.5]",
        "table1.scenes[1].ranges.k_v",
        ["expected an array of 2 numbers"],
    ),
    "element type in array of tables": (
        CIRCLES,
        "center = [3.3, 0.95]",
        'center = [3.3, "0.95"]',
        "obstacles[1].center[1]",
        ["expected a number", "got a string"],
    ),
    "bad value dt": (CROWD, "dt = 0.01", "dt = -0.01", "dt", ["> 0", "got -0.01"]),
    "bad value horizon": (CROWD, "horizon = 7.0", "horizon = nan", "horizon", ["> 0"]),
    "dt over horizon": (
        CROWD,
        "dt = 0.01",
        "dt = 7.5",
        "dt",
        ["a time step of at most the horizon, 7 s", "got 7.5"],
    ),
    "bad value kv sweep": (
        CROWD,
        "k_v = [1.0, 1.5, 2.5]",
        "k_v = [1.0, -1.5]",
        "kv_sweep.k_v[1]",
        ["> 0", "got -1.5"],
    ),
    "bad value steps": (CIRCLES, "steps = 500", "steps = 0", "steps", [">= 1", "got 0"]),
    "bad value input box": (
        CROWD,
        "input_hi = [2.0, 2.0]",
        "input_hi = [2.0, -3.0]",
        "input_hi[1]",
        ["> input_lo[1] = -2.0", "got -3.0"],
    ),
    "bad value safe distance": (
        CROWD,
        "safe_distance = 0.5\n\n[humans]",
        "safe_distance = 0.0\n\n[humans]",
        "obstacles.safe_distance",
        ["> 0"],
    ),
    "bad value radius": (CIRCLES, "radius = 0.55", "radius = -1", "obstacles[1].radius", ["> 0"]),
    "bad value humans": (
        CROWD,
        ", [4.0, 0.1]]",
        "]",
        "humans.goals",
        ["one goal per human", "(5)", "got 4"],
    ),
    "bad value range": (
        CROWD,
        "k_v = [0.5, 4.0]",
        "k_v = [4.0, 0.5]",
        "table1.scenes[2].ranges.k_v",
        ["lo <= hi", "got [4.0, 0.5]"],
    ),
    "missing range": (
        CROWD,
        "v = [1.2, 1.4], k_x = [0.9, 1.1], k_v = [2.5, 2.6]",
        "v = [1.2, 1.4], k_x = [0.9, 1.1]",
        "table1.scenes[1].ranges.k_v",
        ["missing required key"],
    ),
    "bad value method": (
        CROWD,
        '"ellipsoid"',
        '"elipsoid"',
        "fs.method",
        ["'chebyshev'", "got 'elipsoid'", "did you mean 'ellipsoid'"],
    ),
    "bad value barrier": (CROWD, '"linear"', '"quadratic"', "fs.barrier", ["'log'"]),
    "bad value paper": (
        CROWD,
        "T2 = [3.04, 2.13, 1.86]",
        "T2 = [3.04, 2.13]",
        "table1.scenes[1].paper.T2",
        ["one time per alpha_v (3)", "got 2"],
    ),
    "duplicate scene": (CROWD, "scene = 3", "scene = 1", "table1.scenes[2].scene", ["used"]),
    "bad snapshot": (
        CIRCLES,
        "4.4]",
        "40.0]",
        "snapshot_times[3]",
        ["a time in [0, 10] s", "got 40.0"],
    ),
}


@pytest.mark.parametrize("case", BROKEN)
def test_broken_file_names_file_and_key(tmp_path: Path, case: str) -> None:
    text, old, new, key, fragments = BROKEN[case]
    schema = CrowdScenario if text is CROWD else ThreeCirclesScenario
    path = edited(tmp_path, text, old, new, name="my_scene.toml")
    with pytest.raises(ScenarioError) as info:
        schema.load(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.source, err.key) == (str(path), key)
    msg = str(err)
    assert msg.startswith(f"{path}: {key}: ")
    for fragment in fragments:
        assert fragment in msg


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.toml"
    with pytest.raises(ScenarioError, match=r"nowhere\.toml: cannot read the file") as info:
        CrowdScenario.load(path)
    assert info.value.key == ""


def test_toml_syntax_error(tmp_path: Path) -> None:
    path = edited(tmp_path, CROWD, "dt = 0.01", "dt = = 0.01", name="typo.toml")
    line = 1 + next(i for i, t in enumerate(CROWD.splitlines()) if t.startswith("dt = 0.01"))
    with pytest.raises(ScenarioError, match=rf"typo\.toml: invalid TOML: .*line {line}") as info:
        CrowdScenario.load(path)
    assert info.value.key == ""


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ScenarioError, match=r"latin1\.toml: invalid TOML"):
        CrowdScenario.load(path)


def test_parse_generic_types() -> None:
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Inner:
        flag: bool = False

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Tiny:
        x: float
        pair: tuple[float, int]
        table: dict[str, tuple[float, ...]]
        inner: Inner | None = None
        tag: str | None = None
        items: tuple[Inner, ...] = ()

    got = parse({"x": 2, "pair": [1, 2], "table": {"a b": [1, 2.5]}, "inner": {}}, Tiny)
    assert got == Tiny(x=2.0, pair=(1.0, 2), table={"a b": (1.0, 2.5)}, inner=Inner())
    assert got.tag is None
    with pytest.raises(SchemaError, match=r'^<data>: table\."a b"\[1\]: expected a number'):
        parse({"x": 2, "pair": [1, 2], "table": {"a b": [1, "2"]}}, Tiny)
    with pytest.raises(SchemaError, match=r"^mem: pair\[1\]: expected an integer, got a float"):
        parse({"x": 2, "pair": [1, 2.0], "table": {}}, Tiny, source="mem")
    with pytest.raises(SchemaError, match=r"^<data>: inner\.flag: expected a boolean"):
        parse({"x": 2, "pair": [1, 2], "table": {}, "inner": {"flag": 1}}, Tiny)
    got = parse({"x": 2, "pair": [1, 2], "table": {}, "items": [{}, {"flag": True}]}, Tiny)
    assert got.items == (Inner(), Inner(flag=True))
    with pytest.raises(SchemaError, match=r"^<data>: items: expected an array of tables, got a"):
        parse({"x": 2, "pair": [1, 2], "table": {}, "items": {"flag": True}}, Tiny)
    with pytest.raises(SchemaError, match=r"^<data>: items\[1\]: expected a table, got an"):
        parse({"x": 2, "pair": [1, 2], "table": {}, "items": [{}, 3]}, Tiny)


def test_schema_bugs_are_type_errors() -> None:
    @dataclasses.dataclass(frozen=True)
    class Bad:
        xs: list[float]

    with pytest.raises(TypeError, match="unsupported schema field type"):
        parse({"xs": [1.0]}, Bad)
    with pytest.raises(TypeError, match="must be a dataclass type"):
        parse({}, dict)


def test_error_pickles() -> None:
    err = ScenarioError("a.toml", "fs.alpha_v", "expected a number, got a string '1'")
    back = pickle.loads(pickle.dumps(err))
    assert (back.source, back.key, back.problem, str(back)) == (
        err.source,
        err.key,
        err.problem,
        "a.toml: fs.alpha_v: expected a number, got a string '1'",
    )


def test_a_left_out_step_width_is_the_time_step() -> None:
    """The social force's step width left out of a scenario is the simulation's dt, for
    the hospital's humans too."""
    from fscbf.studies import HospitalScenario

    sf = CrowdScenario.load().social_force
    assert sf.step_width is None and sf.model_kwargs(0.03)["step_width"] == 0.03
    hsf = HospitalScenario.load().social_force
    no_width = dataclasses.replace(hsf, step_width=None)
    assert no_width.model_kwargs(0.05)["step_width"] == 0.05
    assert hsf.model_kwargs(0.05)["step_width"] == hsf.step_width
