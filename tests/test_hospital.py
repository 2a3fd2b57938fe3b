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

from fscbf import StepStatus
from fscbf.cli import app
from fscbf.navigation import PlanningError
from fscbf.sim import Applied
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

    # each contact's first state, classified one by one
    xs = np.asarray(tr.x)[: k + 1]
    vel = xs[:, 3:4] * np.column_stack([np.cos(xs[:, 2]), np.sin(xs[:, 2])])
    status, applied = np.asarray(tr.status), np.asarray(tr.applied)
    window = int(np.ceil(hospital.WARN_TIME / setup.sc.dt - 1e-9))
    active = passive = 0
    before = {"passive_foreseen": 0, "passive_in_fallback": 0, "passive_at_rest": 0}
    for i, j in zip(*np.nonzero(gap < 0), strict=True):
        if i > 0 and gap[i - 1, j] < 0:
            continue  # not a first state
        d = np.linalg.norm(hp[i, j] - x[i])
        to_h = (hp[i, j] - x[i]) / d if d > 0 else np.zeros(2)  # on the robot: no direction
        closed = 0.0
        if i > 0:
            closed = np.linalg.norm(x[i - 1] - hp[i - 1, j]) - np.linalg.norm(x[i] - hp[i - 1, j])
        speed = hospital.ACTIVE_SPEED
        if vel[i] @ to_h > speed or closed / setup.sc.dt > speed:
            active += 1
        else:
            passive += 1
            steps = status[max(0, i - window) : i]  # the steps into states i-w+1 .. i
            before["passive_foreseen"] += bool(np.any(steps != StepStatus.SOLVED))
            before["passive_in_fallback"] += i > 0 and applied[i - 1] != Applied.FILTER
            before["passive_at_rest"] += abs(xs[i, 3]) <= speed

    return {
        "reached_goal": bool(at.any()),
        "collisions_walls": events(wall < r),
        "collisions_humans": events(gap < 0),
        "collisions_humans_active": active,
        "collisions_humans_passive": passive,
        "min_wall_clearance": min(wall.min(), hospital.CLEARANCE_CAP) - r,
        "min_human_gap": gap.min(),
        "path_length": np.sum(np.linalg.norm(np.diff(x, axis=0), axis=1)),
        **before,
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
    # and human 1 walks into the robot, standing after braking since an infeasible step
    xs = np.array(tr.x)
    hp[30:34, 1] = xs[30, :2] + np.array([[0.6, 0.0], [0.5, 0.0], [0.4, 0.0], [0.3, 0.0]])
    xs[30:34, :2], xs[30:34, 3] = xs[30, :2], 0.0
    status, applied = np.array(tr.status), np.array(tr.applied)
    status[25], applied[25:32] = StepStatus.INFEASIBLE, Applied.BRAKE
    tr2 = eqx.tree_at(
        lambda t: (t.env.groups["humans"].positions, t.x, t.status, t.applied),
        tr,
        (jnp.asarray(hp), jnp.asarray(xs), jnp.asarray(status), jnp.asarray(applied)),
    )
    got2 = _numbers(_measure(hospital.batch(setup, ctrl, record=True), tr2))
    ref2 = _reference(setup, tr2)
    assert got2["collisions_humans"] == ref2["collisions_humans"] >= 2
    assert ref2["passive_foreseen"] >= 1 and ref2["passive_in_fallback"] >= 1
    assert ref2["passive_at_rest"] >= 1
    for key in (
        "collisions_humans_active",
        "collisions_humans_passive",
        "passive_foreseen",
        "passive_in_fallback",
        "passive_at_rest",
    ):
        assert got2[key] == ref2[key], key


def test_foreseen_looks_back_warn_time() -> None:
    """State k is foreseen when a step in [k - w, k) did not solve, w = ceil(warn / dt)."""
    status = np.full(60, int(StepStatus.SOLVED))
    status[10] = StepStatus.INFEASIBLE  # step 10 moves state 10 to 11
    status[50] = StepStatus.NOT_CONVERGED
    got = np.asarray(jax.jit(hospital.foreseen)(jnp.asarray(status), 0.05, 1.0))
    want = np.zeros(61, bool)
    want[11:31] = True  # 20 steps of 0.05 s after step 10
    want[51:61] = True
    np.testing.assert_array_equal(got, want)
    coarse = np.asarray(hospital.foreseen(jnp.asarray(status), 0.1))  # default 1 s: 10 steps
    np.testing.assert_array_equal(coarse, np.isin(np.arange(61), [*range(11, 21), *range(51, 61)]))


def test_the_figure_marks_contacts_by_kind(tmp_path, monkeypatch) -> None:
    """The made-up contact of the geometry test, drawn: the legend names its kind."""
    from fscbf import viz

    setup = _setup()
    ctrl = hospital.controller(setup, "cbf-qp")
    tr = hospital.simulate(setup, ctrl)
    hp = np.array(tr.env["humans"].positions)
    hp[5:9, 0] = np.asarray(tr.x)[5:9, :2]
    tr = eqx.tree_at(lambda t: t.env.groups["humans"].positions, tr, jnp.asarray(hp))
    m = hospital.batch(setup, ctrl, record=True)
    kind = np.asarray(eqx.filter_jit(hospital.contacts)(m, tr).kind)
    got = _numbers(_measure(m, tr))
    saved = []
    real = viz._common._save
    monkeypatch.setattr(viz._common, "_save", lambda f, p, dpi: (saved.append(f), real(f, p, dpi)))
    trs = {"cbf-qp": jax.tree_util.tree_map(np.asarray, tr)}
    snaps = {"cbf-qp": [10]}
    viz.plot_hospital(str(tmp_path / "h.png"), setup.map, np.asarray(setup.path.points), trs,
                      snaps, setup.goal, contacts={"cbf-qp": kind})  # fmt: skip
    labels = {t.get_text() for t in saved[0].legends[0].get_texts()}
    for key, label in (("active", "human contact, active"), ("passive", "human contact, passive")):
        assert (got[f"collisions_humans_{key}"] > 0) == any(label in t for t in labels), key
    assert got["collisions_humans"] >= 1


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
        assert [b["human_speed"] for b in res.controllers[name]["by_speed"]] == [1.0]
        table = res.controllers[name]["by_speed"][0]["table"]
        assert table["reached_goal"]["n"] == 2


@pytest.mark.slow  # a yielding run and a comparison of two yielding scenes, ~30 s
def test_yielding_compare_runs_each_seed_as_a_single_run_would(tmp_path, ran) -> None:
    """The stacked yielding scenes carry the robot into each run's humans (and the FS row's
    scene rate): seed 1 of a comparison equals its single run; the humans' reaction
    changes the run."""
    _, agnostic0 = ran
    fs = ("fs-cbf-qp",)
    sc = SHORT.replace(humans={"yield_to_robot": True})
    single1 = hospital.run(sc, tmp_path / "one", seed=1, animate=False, controllers=fs)
    res = hospital_compare.compare(sc, tmp_path / "cmp", runs=2, seed=0, chunk=2, controllers=fs)
    assert json.loads((tmp_path / "cmp" / "compare.json").read_text())["humans_yield"] is True
    got, one = res.controllers["fs-cbf-qp"]["runs"][1], single1.controllers["fs-cbf-qp"]
    for key in ("reached_goal", "infeasible_steps", "collisions_humans", "collisions_walls"):
        assert got[key] == one[key], key
    for key in ("time_to_goal", "path_length", "min_human_gap", "min_wall_clearance"):
        np.testing.assert_allclose(got[key], one[key], rtol=1e-6, err_msg=key)
    seed0 = res.controllers["fs-cbf-qp"]["runs"][0]
    assert seed0["min_human_gap"] != agnostic0.controllers["fs-cbf-qp"]["min_human_gap"]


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


# ---------------------------------------------------------------- contacts by fault

#: robot radius + human radius of the scenario (m)
REACH = SHORT.robot.radius + SHORT.humans.radius
_classify = jax.jit(hospital.human_contacts)


def _scripted(
    heading: float,
    robot_speed: float,
    humans_p0: list[list[float]],
    humans_v: list[list[float]],
    steps: int,
    dt: float = 0.05,
    stop_in_contact: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """A scripted run without a filter: the robot from the origin at a constant heading and
    `robot_speed` (m/s; 0 from the first state in contact when `stop_in_contact`), the
    humans from `humans_p0` at constant velocities `humans_v` (m/s), Euler steps of `dt`.
    Returns the states `x: (T+1, 4)` = (p_x, p_y, psi, v) and the humans `(T+1, N, 2)`."""
    e = np.array([np.cos(heading), np.sin(heading)])
    p, hp, v = [np.zeros(2)], [np.asarray(humans_p0, float)], []
    for k in range(steps + 1):
        touching = np.any(np.linalg.norm(hp[k] - p[k], axis=1) < REACH)
        v.append(0.0 if stop_in_contact and touching else robot_speed)
        if k < steps:
            p.append(p[k] + dt * v[k] * e)
            hp.append(hp[k] + dt * np.asarray(humans_v, float))
    x = np.column_stack([np.array(p), np.full(steps + 1, heading), np.array(v)])
    return x, np.array(hp)


def _contacts(x: np.ndarray, hp: np.ndarray, dt: float = 0.05, **kw: Any):
    c = _classify(
        jnp.asarray(x[:, :2]), hospital.robot_velocity(jnp.asarray(x)), jnp.asarray(hp),
        REACH, dt, **kw,
    )  # fmt: skip
    return jax.tree_util.tree_map(np.asarray, c)


def _kinds(c) -> tuple[int, int]:
    """(active, passive) contacts."""
    return int(c.active.sum()), int(c.start.sum() - c.active.sum())


def test_a_human_walking_into_a_stopped_robot_is_passive() -> None:
    x, hp = _scripted(0.0, 0.0, [[1.5, 0.0]], [[-1.0, 0.0]], steps=40)
    c = _contacts(x, hp)
    assert _kinds(c) == (0, 1)
    k = int(np.argmax(c.start[:, 0]))  # the first state of the contact: the gap just closed
    assert c.gap[k, 0] < 0 <= c.gap[k - 1, 0]
    assert c.approach[k, 0] == 0 and c.closing[k, 0] == 0  # the robot did not move
    assert np.all((c.kind == hospital.PASSIVE) == c.hit) and c.hit.sum() > 1


def test_a_robot_driving_into_a_standing_human_is_active() -> None:
    x, hp = _scripted(0.0, 0.26, [[1.0, 0.0]], [[0.0, 0.0]], steps=60)
    c = _contacts(x, hp)
    assert _kinds(c) == (1, 0)
    k = int(np.argmax(c.start[:, 0]))
    np.testing.assert_allclose(c.approach[k, 0], 0.26, rtol=1e-12)
    np.testing.assert_allclose(c.closing[k, 0], 0.26, rtol=1e-12)  # straight at the human
    assert np.all((c.kind == hospital.ACTIVE) == c.hit)
    # the robot stops at the contact's first state: its last step closed the gap (active)
    x, hp = _scripted(0.0, 0.26, [[1.0, 0.0]], [[0.0, 0.0]], steps=60, stop_in_contact=True)
    c = _contacts(x, hp)
    k = int(np.argmax(c.start[:, 0]))
    assert _kinds(c) == (1, 0) and c.approach[k, 0] == 0 < c.closing[k, 0]


def test_contacts_when_both_move() -> None:
    # the robot catches up with a human walking away more slowly: the robot closed the gap
    c = _contacts(*_scripted(0.0, 0.26, [[1.0, 0.0]], [[0.1, 0.0]], steps=50, dt=0.1), dt=0.1)
    assert _kinds(c) == (1, 0)
    # a human faster than the robot walks into it head on: the robot moved in too (active)
    assert _kinds(_contacts(*_scripted(0.0, 0.26, [[2.0, 0.0]], [[-1.0, 0.0]], 40))) == (1, 0)
    # the robot backs away and a faster human catches it up (passive)
    assert _kinds(_contacts(*_scripted(np.pi, 0.2, [[1.5, 0.0]], [[-1.0, 0.0]], 60))) == (0, 1)
    # a robot creeping in below the threshold is standing; a lower threshold says active
    creep = _scripted(0.0, 0.01, [[1.5, 0.0]], [[-1.0, 0.0]], steps=40)
    assert _kinds(_contacts(*creep)) == (0, 1)
    assert _kinds(_contacts(*creep, threshold=0.005)) == (1, 0)
    # two humans in one run: one walks into the robot from behind, the robot drives into
    # the other; states not counted (after the goal, say) have no contacts
    x, hp = _scripted(0.0, 0.26, [[-1.5, 0.0], [1.2, 0.3]], [[1.0, 0.0], [0.0, 0.0]], 90)
    c = _contacts(x, hp)
    assert _kinds(c) == (1, 1)
    assert not c.active[:, 0].any() and c.active[:, 1].sum() == 1
    k1 = int(np.argmax(c.start[:, 1]))
    c = _contacts(x, hp, counted=jnp.arange(91) < k1)
    assert _kinds(c) == (0, 1) and not c.hit[k1:, 1].any()


def test_contacts_vmap_over_runs() -> None:
    runs = [_scripted(0.0, v, [[1.5, 0.0]], [[-1.0 + v, 0.0]], 40) for v in (0.0, 0.26)]
    x = jnp.stack([jnp.asarray(r[0]) for r in runs])
    hp = jnp.stack([jnp.asarray(r[1]) for r in runs])
    batched = jax.jit(jax.vmap(hospital.human_contacts, in_axes=(0, 0, 0, None, None)))
    got = batched(x[..., :2], hospital.robot_velocity(x), hp, REACH, 0.05)
    for i, r in enumerate(runs):
        one = _contacts(*r)
        for a, b in zip(got, one, strict=True):
            np.testing.assert_array_equal(np.asarray(a[i]), b)
    assert [_kinds(_contacts(*r)) for r in runs] == [(0, 1), (1, 0)]


# ---------------------------------------------------------------- human speed, robot limit


def test_human_speed_reaches_the_humans() -> None:
    """A scene at another human speed keeps the routes and starts; its humans walk at that
    speed (the walkers' own steps, no filter) and the initial scene is the one `build`
    makes at that speed."""
    setup = _setup()
    same = hospital.with_human_speed(setup, SHORT.humans.desired_speed)
    for name in setup.env.names:
        np.testing.assert_array_equal(same.env[name].positions, setup.env[name].positions)
        np.testing.assert_array_equal(same.env[name].velocities, setup.env[name].velocities)
    mean_speed = {}
    for v in (0.3, 1.3):
        s = hospital.with_human_speed(setup, v)
        assert s.sc.humans.desired_speed == v
        np.testing.assert_array_equal(s.scene.walkers.routes, setup.scene.walkers.routes)
        np.testing.assert_array_equal(s.env["humans"].positions, setup.env["humans"].positions)
        w = s.scene.walkers

        def walk(env, _, w=w):
            env = w.step(0.0, env, setup.x0, jnp.zeros(2), 0.1)
            return env, jnp.linalg.norm(env["humans"].velocities, axis=-1)

        _, speeds = jax.lax.scan(walk, s.env, None, length=30)
        mean_speed[v] = float(jnp.mean(speeds))
        cap = SHORT.social_force.max_speed_factor * v
        assert float(jnp.max(speeds)) <= cap + 1e-9
    assert mean_speed[0.3] < 0.3 * SHORT.social_force.max_speed_factor < mean_speed[1.3]
    with pytest.raises(ValueError, match="speed"):
        hospital.with_human_speed(setup, 0.0)
    for bad in ([], [0.5, 0.5], [0.5, -1.0], [float("nan")], ["fast"]):
        with pytest.raises(ValueError, match="human_speeds"):
            hospital_compare.speeds(bad)


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["run", "--max-speed", "0"], "--max-speed"),
        (["run", "--human-speed", "nan"], "--human-speed"),
        (["compare", "--max-speed", "-0.1"], "--max-speed"),
        (["compare", "--human-speed", "0.5,fast"], "--human-speed"),
        (["compare", "--human-speed", "0.5,0"], "--human-speed"),
        (["compare", "--human-speed", "0.5,0.5"], "--human-speed"),
        (["compare", "--human-speed", ""], "--human-speed"),
        (["run", "--on-infeasible", "stop"], "--on-infeasible"),
        (["compare", "--on-infeasible", "ignore"], "--on-infeasible"),
    ],
)
def test_bad_speeds_are_named_before_computing(tmp_path, args, option) -> None:
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["hospital", *args, "--out", str(out)], env={"COLUMNS": "200"})
    assert r.exit_code == 2 and option in r.output and "Traceback" not in r.output, r.output
    assert not out.exists()


@pytest.mark.slow  # a scene of its own compiled, ~14 s (the walkers' yielding: default tier)
def test_yielding_humans_are_a_named_variant() -> None:
    """`humans.yield_to_robot` (`--humans-yield`) gives the walkers the robot's dynamics,
    kept by the stacked scenes of a comparison and said in every result's header; the
    default is the paper's robot-agnostic humans."""
    setup = _setup()
    assert setup.scene.walkers.robot is None and not hospital.header(setup)["humans_yield"]
    sc = SHORT.replace(humans={"yield_to_robot": True})
    y = hospital.build(sc, seed=0, grid=setup.map, route=setup.path)
    assert y.scene.walkers.robot == y.dynamics and hospital.header(y)["humans_yield"]
    walkers, _ = hospital_compare.stack_scenes([y, y])  # every leaf with a run axis
    assert type(walkers.robot) is type(y.dynamics)
    # the same routes; the humans near the robot feel it (the FS row's scene rate too)
    np.testing.assert_array_equal(y.scene.walkers.routes, setup.scene.walkers.routes)
    x = jnp.concatenate(
        [y.env["humans"].positions[0] + jnp.array([0.3, 0.0]), jnp.array([0.0, 0.2])]
    )
    a0 = setup.scene.rate(0.0, setup.env, x)["humans"].velocities
    a1 = y.scene.rate(0.0, y.env, x)["humans"].velocities
    assert not np.allclose(a0[0], a1[0])
    r = CliRunner().invoke(app, ["scenarios", "hospital"])
    assert "yield_to_robot = false" in r.output


@pytest.mark.slow  # one batched sweep of 4 short scenes (~12 s)
def test_compare_by_human_speed(tmp_path) -> None:
    """2 seeds x 2 human speeds, 10 steps: a summary row per speed and controller, a table
    per speed, every run tagged with its seed and speed; the speed reaches the humans (a
    seed's run differs between the speeds) and the robot's limit is the one given."""
    sc = SHORT.replace(horizon=1.0, robot={"max_speed": 0.2})
    cbf = ("cbf-qp",)
    res = hospital_compare.compare(
        sc, tmp_path, runs=2, seed=0, chunk=4, controllers=cbf, human_speeds=(0.3, 1.3)
    )
    on_disk = json.loads((tmp_path / "compare.json").read_text())
    assert on_disk["human_speeds"] == [0.3, 1.3] and on_disk["max_speed"] == 0.2
    assert on_disk["active_speed"] == hospital.ACTIVE_SPEED
    rows = res.rows()
    assert [(r["human_speed"], r["controller"]) for r in rows] == [(0.3, "cbf-qp"), (1.3, "cbf-qp")]
    for r in rows:
        assert r["reached_goal"]["n"] == 2 and r["min_human_gap"]["n"] == 2
        assert {m for m, _, _ in hospital_compare.SPEED_COLUMNS} <= r.keys()
    entry = on_disk["controllers"]["cbf-qp"]
    assert [b["human_speed"] for b in entry["by_speed"]] == [0.3, 1.3]
    runs = entry["runs"]
    assert [(r["seed"], r["human_speed"]) for r in runs] == [(0, 0.3), (1, 0.3), (0, 1.3), (1, 1.3)]
    for r in runs:
        assert (
            r["collisions_humans_active"] + r["collisions_humans_passive"]
            == (r["collisions_humans"])
        )
        assert r["path_length"] <= 0.2 * 1.0 + 1e-9  # the robot's limit: 0.2 m/s for 1 s
    assert runs[1]["min_human_gap"] != runs[3]["min_human_gap"]  # seed 1 at 0.3 vs 1.3 m/s
    md = (tmp_path / "compare.md").read_text()
    assert "## By human speed" in md and "## Humans at 0.3 m/s" in md and "## Humans at 1.3" in md
    assert hospital_compare.HospitalComparison.load(tmp_path) == res
