"""Case study 3 (paper V-C) on a short route of the built-in floor plan: the study's files,
true-geometry metrics against a brute-force reference, the comparison over seeds against
single runs, and errors before computing."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from fscbf.cli import app
from fscbf.navigation import PlanningError
from fscbf.studies import HospitalRun, HospitalScenario, hospital, hospital_compare

# out of the south-west ward through its door into the main corridor (about 10 m)
SHORT = HospitalScenario.load().replace(
    map={"start": [5.0, 3.2], "goal": [10.0, 9.0]}, humans={"count": 3}, dt=0.1, horizon=60.0
)


@functools.cache
def _setup(seed: int = 0):
    return hospital.build(SHORT, seed=seed)


# the FS-CBF-QP alone in the default tier (one rollout to compile); both in `make test-all`
FS = ("fs-cbf-qp",)
BOTH = ("cbf-qp", "fs-cbf-qp")


@functools.cache
def _run(tmp: str, controllers: tuple[str, ...]):
    return hospital.run(SHORT, tmp, seed=0, animate=False, controllers=controllers)


def _ran(tmp_path_factory, controllers: tuple[str, ...]):
    out = tmp_path_factory.mktemp("hospital")
    return out, _run(str(out), controllers)


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    return _ran(tmp_path_factory, FS)


@pytest.mark.parametrize("controllers", [FS, pytest.param(BOTH, marks=pytest.mark.slow)])
def test_run_writes_metrics_and_figures(ran, tmp_path_factory, controllers) -> None:
    out, _ = ran if controllers == FS else _ran(tmp_path_factory, controllers)
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["controllers"].keys() == set(controllers)
    for name, d in on_disk["controllers"].items():
        assert d["reached_goal"], name
        assert 0 < d["time_to_goal"] < 60.0
        assert d["collisions_walls"] == 0 and d["min_wall_clearance"] > 0
        assert d["path_length"] >= np.hypot(5.0, 5.8) - 0.3
        assert d["wall_s_per_sim_s"] > 0
        assert len(d["volume_exact"]["t"]) == len(d["volume_exact"]["value"]) > 10
    assert on_disk["controllers"]["fs-cbf-qp"]["method"] == "chebyshev"
    assert HospitalRun.load(out) == _run(str(out), controllers)  # typed again, as written
    for f in ("hospital.png", "volume.png"):
        assert (out / f).stat().st_size > 10_000


def _reference(setup, tr) -> dict:
    """The metrics by brute force in numpy: every occupied cell's square, every human."""
    x = np.asarray(tr.x)[:, :2]
    r, rh = setup.sc.robot.radius, setup.sc.humans.radius
    at = np.linalg.norm(x - setup.goal[None], axis=1) <= setup.sc.goal_tolerance
    k = int(np.argmax(at)) if at.any() else len(x) - 1
    x = x[: k + 1]
    res = setup.map.resolution
    rc = np.argwhere(np.asarray(setup.map.occupied))
    lo = rc[:, ::-1] * res + np.asarray(setup.map.origin[:2])[None]
    wall = np.empty(len(x))
    for i, p in enumerate(x):
        q = np.clip(p[None], lo, lo + res)
        wall[i] = np.min(np.linalg.norm(p[None] - q, axis=1))
    hp = np.asarray(tr.env["humans"].positions)[: k + 1]
    gap = np.linalg.norm(x[:, None] - hp, axis=2) - (r + rh)

    def events(hit):
        return int(hit[0].sum() + (hit[1:] & ~hit[:-1]).sum())

    return {
        "reached_goal": bool(at.any()),
        "collisions_walls": events(wall < r),
        "collisions_humans": events(gap < 0),
        "min_wall_clearance": min(wall.min(), hospital.CLEARANCE_CAP) - r,
        "min_human_gap": gap.min(),
        "path_length": np.sum(np.linalg.norm(np.diff(x, axis=0), axis=1)),
    }


_measure = eqx.filter_jit(hospital.measure)  # one compilation for both trajectories


def _numbers(metrics: dict) -> dict:
    return {k: np.asarray(v).item() for k, v in metrics.items()}


def test_measure_matches_brute_force_geometry() -> None:
    setup = _setup()
    # a closer human margin than the barrier's makes contacts likely: walk through them
    ctrl = hospital.controller(setup, "cbf-qp")
    tr = hospital.simulate(setup, ctrl)
    got = _numbers(_measure(hospital.batch(setup, ctrl, record=True), tr))
    ref = _reference(setup, tr)
    for key, v in ref.items():
        if isinstance(v, bool | int):
            assert got[key] == v, key
        else:
            np.testing.assert_allclose(got[key], v, atol=1e-9, err_msg=key)
    # humans drive into the robot sometimes (they ignore it): a made-up contact is counted
    hp = np.array(tr.env["humans"].positions)
    hp[5:9, 0] = np.asarray(tr.x)[5:9, :2]  # human 0 on the robot for 4 states
    tr2 = eqx.tree_at(lambda t: t.env.groups["humans"].positions, tr, jnp.asarray(hp))
    got2 = _numbers(_measure(hospital.batch(setup, ctrl, record=True), tr2))
    assert got2["collisions_humans"] == _reference(setup, tr2)["collisions_humans"] >= 1


@pytest.mark.slow  # the stacked scenes of several seeds, ~8 s
def test_stacked_scenes_are_the_runs_scenes() -> None:
    setups = [_setup(0), _setup(1)]
    walkers, env = hospital_compare.stack_scenes(setups)
    for i, s in enumerate(setups):
        w = jax.tree_util.tree_map(lambda a, i=i: a[i], walkers)
        ref = s.scene.walkers
        assert (w.loop, w.group, w.reach) == (ref.loop, ref.group, ref.reach)
        n = ref.routes.shape[1]
        np.testing.assert_array_equal(w.routes[:, :n], ref.routes)
        np.testing.assert_array_equal(
            w.routes[:, n:], np.repeat(ref.routes[:, -1:], w.routes.shape[1] - n, 1)
        )
        np.testing.assert_array_equal(w.lengths, ref.lengths)
        e = jax.tree_util.tree_map(lambda a, i=i: a[i], env)
        for name in s.env.names:
            np.testing.assert_array_equal(e[name].positions, s.env[name].positions)


@pytest.mark.slow  # two more hospital runs and a chunked comparison, ~40 s
def test_compare_runs_each_seed_as_a_single_run_would(tmp_path, ran) -> None:
    _, single0 = ran
    # the FS-CBF-QP only: it reads the scene twice (the rollout and its env_rate row)
    fs = ("fs-cbf-qp",)
    single1 = hospital.run(SHORT, tmp_path / "one", seed=1, animate=False, controllers=fs)
    res = hospital_compare.compare(SHORT, tmp_path, runs=2, seed=0, chunk=2, controllers=fs)
    assert (tmp_path / "compare.md").read_text().startswith("# Hospital comparison")
    assert not (tmp_path / ".chunks").exists()  # removed once the set is written
    on_disk = json.loads((tmp_path / "compare.json").read_text())
    assert on_disk["seeds"] == [0, 1]
    for name in fs:
        for i, single in enumerate((single0, single1)):
            got = res.controllers[name]["runs"][i]
            one = single.controllers[name]
            for key in (
                "reached_goal",
                "infeasible_steps",
                "collisions_humans",
                "collisions_walls",
            ):
                assert got[key] == one[key], (name, i, key)
            for key in ("time_to_goal", "path_length", "min_human_gap", "min_wall_clearance"):
                np.testing.assert_allclose(
                    got[key], one[key], rtol=1e-6, err_msg=f"{name} {i} {key}"
                )
        table = res.controllers[name]["table"]
        assert table["reached_goal"]["n"] == 2


def test_bad_input_is_named_before_computing(tmp_path) -> None:
    sc = HospitalScenario.load().replace(humans={"count": 1})
    with pytest.raises(PlanningError, match=r"start .* (inside an obstacle|lethal)"):
        hospital.run(sc.replace(map={"start": [0.05, 0.05], "goal": [10.0, 9.0]}), tmp_path)
    with pytest.raises(PlanningError, match=r"goal .* outside the map"):
        hospital.run(sc.replace(map={"start": [5.0, 3.2], "goal": [50.0, 9.0]}), tmp_path)
    with pytest.raises(ValueError, match=r"humans\.count: expected an integer >= 1"):
        sc.replace(humans={"count": 0})
    with pytest.raises(ValueError, match="seed"):
        hospital.build(sc, seed=-1)
    with pytest.raises(ValueError, match=r"cbf|controller|unknown"):
        hospital.run(sc, tmp_path, controllers=("nonsense",))
    assert not any(tmp_path.iterdir())
    r = CliRunner().invoke(
        app, ["hospital", "run", "--start", "0.05", "0.05", "--out", str(tmp_path)]
    )
    assert r.exit_code == 2 and "start" in r.output
    wide = {"COLUMNS": "400"}  # a long temporary path must not wrap inside the error panel
    point = ["--start", "0", "0", "--goal", "1", "1"]
    args = ["hospital", "run", "--map", str(tmp_path / "none.yaml")]
    r = CliRunner().invoke(app, [*args, *point], env=wide)
    assert r.exit_code == 2 and "none.yaml" in r.output and "built-in maps" in r.output
    r = CliRunner().invoke(app, args, env=wide)  # a map file and no start: no default route
    assert r.exit_code == 2 and "--start" in r.output and "default route" in r.output
    r = CliRunner().invoke(app, ["hospital", "run", "--map", "aws-hospitl"], env=wide)
    assert r.exit_code == 2 and "did you mean 'aws-hospital'" in r.output


@pytest.mark.slow  # another hospital rollout, ~10 s (the GIF itself: test_figures)
def test_animation_frames(tmp_path) -> None:
    from PIL import Image

    from fscbf import viz

    setup = _setup()
    tr = hospital.simulate(setup, hospital.controller(setup, "fs-cbf-qp"))
    tr = jax.tree_util.tree_map(np.asarray, tr)
    gif = tmp_path / "a.gif"
    planned = np.asarray(setup.path.points)
    viz.animate_hospital(str(gif), setup.map, planned, tr, setup.goal, title="t", max_frames=4)
    with Image.open(gif) as im:
        assert im.n_frames == 4


#: the AWS hospital map this project was given, outside the repository (the packaged copy's
#: original; tests/test_navigation_map.py checks them pixel for pixel)
ORIGINAL_AWS = Path(__file__).parents[2] / "shared" / "maps" / "aws_hospital" / "hospital.yaml"


def _numbers(d: Any) -> Any:
    """A metrics.json without what differs between two runs of one scene: timings, the
    paths of the files written, and the map's name as it was given."""
    if isinstance(d, dict):
        drop = {"compile_s", "wall_s", "wall_s_per_sim_s", "figures", "map"}
        return {k: _numbers(v) for k, v in d.items() if k not in drop}
    if isinstance(d, list):
        return [_numbers(v) for v in d]
    return d


@pytest.mark.slow  # two AWS-hospital rollouts per controller (~40 s)
def test_builtin_aws_map_runs_as_its_file(tmp_path) -> None:
    """`--map aws-hospital` (its default route) writes the metrics that the original map
    file with that route given writes: the packaged map is the map."""
    if not ORIGINAL_AWS.is_file():
        pytest.skip(f"the original AWS hospital map is not present at {ORIGINAL_AWS}")
    common = ["--horizon", "4", "--humans", "4", "--no-animate"]
    by_name = ["hospital", "run", "--map", "aws-hospital", *common]
    by_file = ["hospital", "run", "--map", str(ORIGINAL_AWS), "--start", "0", "-33"]
    by_file += ["--goal", "-10", "18", *common]
    out = {}
    for key, args in (("name", by_name), ("file", by_file)):
        r = CliRunner().invoke(app, [*args, "--out", str(tmp_path / key)])
        assert r.exit_code == 0, r.output
        out[key] = json.loads((tmp_path / key / "metrics.json").read_text())
    assert out["name"]["map"] == "aws-hospital" and out["file"]["map"] == str(ORIGINAL_AWS)
    assert out["name"]["start"] == [0.0, -33.0] and out["name"]["goal"] == [-10.0, 18.0]
    assert _numbers(out["name"]) == _numbers(out["file"])
    assert out["name"]["steps"] == 80 and len(out["name"]["controllers"]) == 2
