"""The studies' public surface: every study is a `Study`, its results are typed and read
back as written, and a scenario changes one way (`replace`, checked as a file is)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fscbf.schema import SchemaError, as_data, parse
from fscbf.studies import (
    STUDIES,
    CrowdScenario,
    DubinsScenario,
    HospitalScenario,
    Result,
    ScenarioError,
    ThreeCirclesRun,
    ThreeCirclesScenario,
    three_circles,
)


@pytest.mark.parametrize("name", sorted(STUDIES))
def test_every_study_has_the_protocol(name: str) -> None:
    study = STUDIES[name]
    for piece in ("build", "batch", "one_run", "measure"):
        assert callable(getattr(study, piece)), (name, piece)
    # and a typed result with the four methods
    results = [  # the result sets (a base such as hospital.SceneResult names no file)
        v
        for v in vars(study).values()
        if isinstance(v, type) and issubclass(v, Result) and hasattr(v, "JSON")
    ]
    assert results, name
    for r in results:
        assert r.JSON.endswith(".json")
        for m in ("to_json", "to_markdown", "write", "load"):
            assert callable(getattr(r, m))


@pytest.mark.parametrize(
    "schema", [CrowdScenario, HospitalScenario, DubinsScenario, ThreeCirclesScenario]
)
def test_a_scenario_is_the_table_it_was_read_from(schema: type) -> None:
    for variant in schema.variants():
        sc = schema.load(variant)
        assert parse(as_data(sc), schema) == sc
        assert sc.replace() == sc


def test_replace_is_checked_like_a_file() -> None:
    sc = CrowdScenario.load()
    new = sc.replace(dt=0.05, fs={"method": "exact"}, nominal={"k_v": 3})
    assert (new.dt, new.fs.method, new.nominal.k_v) == (0.05, "exact", 3.0)
    assert isinstance(new.nominal.k_v, float)  # converted as the loader converts
    assert new.fs.alpha_v == sc.fs.alpha_v and new.table1 == sc.table1  # the rest kept
    cases = [
        (dict(dt=8.0), "dt", "at most the horizon"),
        (dict(dt=float("nan")), "dt", "finite number > 0"),
        (dict(fs={"method": "nonsense"}), "fs.method", "one of"),
        (dict(kv_sweep={"k_v": [1.0, -2.0]}), "kv_sweep.k_v[1]", "> 0"),
        (dict(nominal={"k_vv": 1.0}), "nominal.k_vv", "did you mean 'k_v'"),
        (dict(snapshot_times=[9.0]), "snapshot_times[0]", "a time in [0, 7] s"),
    ]
    for overrides, key, problem in cases:
        with pytest.raises(ScenarioError) as info:
            sc.replace("<mine>", **overrides)
        assert info.value.key == key and problem in info.value.problem, info.value
        assert info.value.source == "<mine>"
    h = HospitalScenario.load()
    with pytest.raises(ScenarioError, match=r"dt: .*at most the horizon"):
        h.replace(dt=1.0, horizon=0.5)
    assert h.replace(horizon=None) == h  # None restores an option's default
    with pytest.raises(ScenarioError, match=r"grid\.shape\[2\]: expected an integer >= 3"):
        DubinsScenario.load().replace(grid={"shape": [21, 21, 2]})


def test_a_schema_error_is_the_root_schemas_error() -> None:
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Plain:
        n: int

    with pytest.raises(SchemaError, match=r"^<data>: n: expected an integer"):
        parse({"n": 1.5}, Plain)
    with pytest.raises(ScenarioError):  # a scenario's nested section raises ScenarioError
        parse({**as_data(CrowdScenario.load()), "dt": -1.0}, CrowdScenario)


def test_a_result_reads_back_as_written(tmp_path) -> None:
    """`three-circles`: the typed result, its JSON and its `load` agree, and the study's
    `measure` gives the result's numbers (the built-in scene: its programs are shared with
    the other three-circles tests)."""
    sc = ThreeCirclesScenario.load()
    res = three_circles.run(sc, tmp_path)
    assert ThreeCirclesRun.load(tmp_path) == res
    assert ThreeCirclesRun.load(tmp_path / "summary.json") == res
    assert json.loads((tmp_path / "summary.json").read_text()) == res.to_json()
    assert res.steps == sc.steps and "| steps_solved |" in res.to_markdown()
    setup = three_circles.build(sc)
    m = three_circles.batch(setup)
    got = three_circles.measure(m, three_circles.one_run(m))
    assert int(got["steps_solved"]) == res.steps_solved
    assert int(got["max_active_rows"]) == res.max_active_rows
    np.testing.assert_allclose(float(got["min_barrier_value"]), res.min_barrier_value, rtol=1e-12)
    np.testing.assert_allclose(
        float(got["final_distance_to_goal"]), res.final_distance_to_goal, rtol=1e-12
    )
    # a file that does not fit the result's types is named, key and file
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.json").write_text(json.dumps({**res.to_json(), "steps": "many"}))
    with pytest.raises(SchemaError, match=r"summary\.json: steps: expected an integer"):
        ThreeCirclesRun.load(bad)
