"""The crowd study (issue 11): the authors' scene (the prototype's nominal law, humans at
rest, the social force's step width = dt) against hand formulas, and the safety metrics
against a brute-force distance computation over the recorded states and humans, and
through `table1`'s files."""

from __future__ import annotations

import csv
import json

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf.sim import ParameterTable, sweep
from fscbf.studies import CrowdRun, Table1Result, crowd, table1

SETUP = crowd.build()
#: the scene at the authors' dt = 0.03 (the social force's step width follows it)
SETUP_03 = crowd.build(SETUP.sc.replace(dt=0.03))


def _wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.parametrize(
    "x", [[1.0, 1.0, np.pi, 1.3], [-2.95, -1.02, 0.3, 0.2], [0.0, 2.0, -2.0, -0.5]]
)
def test_the_default_nominal_is_the_prototypes_law(x):
    """omega = k_omega wrap(psi_ref - psi) tanh(d), a = k_v (k_x d cos e - v) with
    d = max(|p - g|, 0.1) and k_omega = 3 (the second state is within 0.1 m of the goal)."""
    g = np.array([-3.0, -1.0])
    d = max(float(np.hypot(*(g - x[:2]))), 0.1)
    e = _wrap(np.arctan2(g[1] - x[1], g[0] - x[0]) - x[2])
    want = [2.5 * (1.0 * d * np.cos(e) - x[3]), 3.0 * e * np.tanh(d)]
    got = np.asarray(SETUP.nominal(0.0, jnp.asarray(x)))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_the_default_scene_starts_the_humans_at_rest_with_step_width_dt():
    assert np.all(np.asarray(SETUP.env["humans"].velocities) == 0.0)
    assert SETUP.crowd.model.step_width == SETUP.sc.dt == 0.01
    assert SETUP_03.crowd.model.step_width == SETUP_03.sc.dt == 0.03
    walking = crowd.build(crowd.CrowdScenario.load("crowd_walking").replace(dt=0.03))
    assert walking.crowd.model.step_width == 0.4  # the variant gives it
    assert np.allclose(np.linalg.norm(np.asarray(walking.env["humans"].velocities), axis=1), 1.0)


def _brute(x: np.ndarray, humans: np.ndarray, zones: np.ndarray, k: int, r: float, dt: float):
    """Loops over the reached states `0..k`: the smallest distances and the first time
    the robot is closer than `r` to a human or a zone centre."""
    dh, dz, first = np.inf, np.inf, np.nan
    for j in range(k + 1):
        p = x[j, :2]
        h = min(float(np.hypot(*(p - q))) for q in humans[j])
        z = min(float(np.hypot(*(p - c))) for c in zones)
        dh, dz = min(dh, h), min(dz, z)
        if np.isnan(first) and min(h, z) < r:
            first = j * dt
    return dh, dz, first


@pytest.mark.parametrize("name", ["cbf-qp", pytest.param("fs-cbf-qp", marks=pytest.mark.slow)])
def test_safety_metrics_against_brute_force(name):
    """One rollout per filter; then the same rollout measured with a zone moved onto the
    robot's path at step 40 (an intrusion there or earlier, as brute force says)."""
    ctrl = crowd.controller(SETUP_03, name, method="chebyshev", compute_radius=False)
    dt = SETUP_03.sc.dt
    batch = crowd.batch(SETUP_03, ctrl)
    tr = crowd.one_run(batch, {})
    x = np.asarray(tr.x)
    humans = np.asarray(tr.env["humans"].positions)
    k = int(tr.steps_run)
    zones = np.asarray(SETUP_03.sc.obstacles.centers)
    got = {q: float(v) for q, v in crowd.measure(batch, tr).items()}
    dh, dz, first = _brute(x, humans, zones, k, 0.5, dt)
    assert got["min_distance_humans"] == pytest.approx(dh, abs=1e-12)
    assert got["min_distance_zones"] == pytest.approx(dz, abs=1e-12)
    assert got["intrusion"] == (0.0 if np.isnan(first) else 1.0)
    assert np.isnan(got["intrusion_time"]) == np.isnan(first)

    j = min(40, k)
    moved = zones.copy()
    moved[0] = x[j, :2] + [0.1, 0.0]
    hit = eqx.tree_at(lambda b: b.zones, batch, jnp.asarray(moved))
    got = {q: float(v) for q, v in crowd.measure(hit, tr).items()}
    dh, dz, first = _brute(x, humans, moved, k, 0.5, dt)
    assert got["intrusion"] == 1.0 and first <= j * dt + 1e-12
    assert got["intrusion_time"] == pytest.approx(first, abs=1e-12)
    assert got["min_distance_zones"] == pytest.approx(dz, abs=1e-12) and dz <= 0.1 + 1e-12


@pytest.mark.slow  # table1's sweeps and a measured sweep, ~35 s (table1 end to end: test_cli)
def test_sweep_and_table1_carry_the_safety_metrics(tmp_path):
    """`sweep(measure=crowd.measure)` gives the single rollouts' values; `table1` writes
    the rates and distances into `table1.json` and one value per run into `samples.csv`."""
    sc = SETUP.sc.replace(dt=0.1, fs={"method": "chebyshev"})
    setup = crowd.build(sc)
    ctrl = crowd.controller(setup, "cbf-qp")
    table = ParameterTable.grid(k_v=[1.5, 2.5])
    res = sweep(crowd.one_run, crowd.batch(setup, ctrl), table, horizon=7.0, measure=crowd.measure)
    for i, kv in enumerate((1.5, 2.5)):
        batch = crowd.batch(setup, ctrl)
        tr = crowd.one_run(batch, {"k_v": jnp.asarray(kv)})
        single = crowd.measure(batch, tr)
        for q in crowd.SAFETY:
            np.testing.assert_allclose(res.metrics[q][i], float(single[q]), atol=1e-12)

    result = table1.table1(sc, tmp_path, samples=2, seed=0)
    assert isinstance(result, Table1Result) and result.dt == 0.1
    assert result.volume_method == "chebyshev"
    out = result.to_json()
    scene = out["scenes"][0]
    assert result.scenes[0] == scene
    for entry in (scene["cbf-qp"], *scene["fs-cbf-qp"]):
        assert 0.0 <= entry["intrusion_rate"] <= 1.0
        assert entry["min_distance_humans"]["min"] <= entry["min_distance_humans"]["mean"]
    on_disk = json.loads((tmp_path / "table1.json").read_text())
    assert on_disk["scenes"][0]["cbf-qp"]["intrusion_rate"] == scene["cbf-qp"]["intrusion_rate"]
    with open(tmp_path / "samples.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 2 * 4  # scenes x samples x (CBF-QP + 3 alpha_V)
    for q in crowd.SAFETY:
        assert q in rows[0]
    cbf = [
        float(r["min_distance_humans"])
        for r in rows
        if r["scene"] == "1" and r["controller"] == "cbf-qp"
    ]
    assert min(cbf) == pytest.approx(scene["cbf-qp"]["min_distance_humans"]["min"], rel=1e-5)

    # the result set round-trips: its JSON and `samples.csv` read back give the result
    loaded = Table1Result.load(tmp_path)
    assert loaded == result
    assert loaded.to_json() == out
    assert loaded.sample_rows == result.sample_rows and len(loaded.sample_rows) == len(rows)
    assert Table1Result.load(tmp_path / "table1.json") == result


@pytest.mark.slow  # one CBF-QP rollout recording polytopes and the scene, ~25 s
def test_a_crowd_run_round_trips_through_its_files(tmp_path):
    """`crowd.run` returns a `CrowdRun` whose `summary.json` reads back as the same
    result, with the safety of `measure` and the scenario's overrides in it."""
    sc = SETUP.sc.replace(dt=0.1, nominal={"k_v": 2.5})
    res = crowd.run(sc, tmp_path, controllers=("cbf-qp",), animate=False)
    assert isinstance(res, CrowdRun) and res.dt == 0.1 and res.k_v == 2.5
    c = res.controllers["cbf-qp"]
    assert 0 < c.run_time_s <= sc.horizon and c.min_volume is None and c.method is None
    assert c.min_distance_humans is not None and c.min_distance_humans > 0
    assert CrowdRun.load(tmp_path) == res
    assert json.loads((tmp_path / "summary.json").read_text()) == res.to_json()
    assert "min_volume" not in res.to_json()["controllers"]["cbf-qp"]
    for name in ("paths.png", "polygons.png", "volume.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------ the prototype's rows


def _states(rng: np.random.Generator, n: int = 4):
    """Random robot states and scenes near the crowd's start (humans moving)."""
    env = SETUP.env
    hum = env["humans"]
    out = []
    for _ in range(n):
        x = np.asarray(SETUP.x0) + rng.normal(size=4) * [0.3, 0.3, 0.5, 0.3]
        pos = np.asarray(hum.positions) + rng.normal(size=(5, 2)) * 0.3
        vel = rng.normal(size=(5, 2))
        e = env.replace(
            time=jnp.asarray(0.4),
            humans=type(hum)(jnp.asarray(pos), jnp.asarray(vel), hum.active),
        )
        out.append((0.7, jnp.asarray(x), e))
    return out


def _jacobian_rows(x, c, w, r, a1, a2, d_in=None, half=False, robot_only=False):
    """The prototype's own formulation, in numpy: psi_1 = h_dot + a1 h with
    dpsi_1/dx = dh_dot/dx + a1 dh/dx written out per state entry, the row
    -(dpsi_1/dx g) u <= dpsi_1/dx f + (human-motion terms) + a2 psi_1."""
    x = np.asarray(x)
    p, psi, v = x[:2], x[2], x[3]
    f = np.array([v * np.cos(psi), v * np.sin(psi), 0.0, 0.0])
    g = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    df_dx = np.zeros((2, 4))  # d(v cos psi, v sin psi)/d(px, py, psi, v)
    df_dx[:, 2] = [-v * np.sin(psi), v * np.cos(psi)]
    df_dx[:, 3] = [np.cos(psi), np.sin(psi)]
    d = p - c
    d_in = d if d_in is None else d_in
    h = d @ d - r**2
    h_dot = 2 * d @ (f[:2] - w)
    dh_dx = np.r_[2 * d, 0.0, 0.0]
    dh_dot_dx = np.r_[(1.0 if half else 2.0) * (f[:2] - w), 0.0, 0.0] + 2 * d_in @ df_dx
    dpsi1 = dh_dot_dx + a1 * dh_dx
    psi1 = h_dot + a1 * h
    b = dpsi1 @ f + a2 * psi1
    if not robot_only:  # d psi_1 / d c . w: the disc's own motion
        b += (-2 * (f[:2] - w) - 2 * a1 * d) @ w
    return -(dpsi1 @ g), b


@pytest.mark.parametrize("switch", ["none", "human_motion", "half_term", "frozen_zones"])
def test_prototype_rows_change_exactly_as_described(switch):
    """Each switch against the prototype's Jacobian formulation in numpy; with every switch
    off the rows are the library's autodiff rows to 1e-12."""
    from fscbf.barriers import hocbf_rows
    from fscbf.studies._prototype import PrototypeHOCBF, RowChoices

    choices = RowChoices() if switch == "none" else RowChoices(**{switch: True})
    zones_cbf, humans_cbf = SETUP.cbfs
    a1, a2 = 2.0, 6.0
    for t, x, env in _states(np.random.default_rng(3)):
        for cbf in (zones_cbf, humans_cbf):
            P = PrototypeHOCBF(cbf, choices).rows(SETUP.dynamics, t, x, env)
            if switch == "none":
                ref = hocbf_rows(cbf, SETUP.dynamics, t, x, env)
                np.testing.assert_allclose(P.A, ref.A, rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(P.b, ref.b, rtol=1e-12, atol=1e-12)
            humans = cbf is humans_cbf
            if humans:
                hum = env["humans"]
                cs = np.asarray(hum.positions) + np.asarray(hum.velocities) * (t - 0.4)
                ws, r = np.asarray(hum.velocities), 0.5
            else:
                cs, ws, r = np.asarray(SETUP.sc.obstacles.centers), np.zeros((4, 2)), 0.5
            for k, (c, w) in enumerate(zip(cs, ws, strict=True)):
                frozen = choices.frozen_zones and not humans
                A, b = _jacobian_rows(
                    x,
                    c,
                    w,
                    r,
                    a1,
                    a2,
                    d_in=np.array([1.0, 1.0]) - c if frozen else None,
                    half=(choices.half_term and humans) or frozen,
                    robot_only=choices.human_motion and humans,
                )
                np.testing.assert_allclose(P.A[k], A, rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(P.b[k], b, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # a rollout of the prototype's loop, ~12 s
def test_humans_first_loop_steps_the_humans_before_each_qp():
    """With `humans_first` the scene the filter sees at step k holds the humans stepped
    to k + 1 (the first with the robot at x_0, the next with the robot at x_1)."""
    ctrl = crowd.controller(SETUP_03, "cbf-qp", rows="humans_first")
    dt = SETUP_03.sc.dt
    batch = crowd.batch(SETUP_03, ctrl, "humans_first")
    assert batch.humans_first
    tr = crowd.one_run(batch, {})
    x = np.asarray(tr.x)
    env0 = SETUP_03.env
    u0 = jnp.zeros(2)
    e1 = SETUP_03.crowd.step(0.0, env0, jnp.asarray(x[0]), u0, dt)
    np.testing.assert_allclose(tr.env["humans"].positions[0], e1["humans"].positions, atol=1e-12)
    assert float(tr.env.time[0]) == 0.0  # labelled with the robot's time
    u = np.asarray(tr.u_applied[0])
    e2 = SETUP_03.crowd.step(dt, e1, jnp.asarray(x[1]), jnp.asarray(u), dt)
    np.testing.assert_allclose(tr.env["humans"].positions[1], e2["humans"].positions, atol=1e-12)


def test_row_choice_names():
    from fscbf.studies._prototype import SWITCHES, RowChoices

    assert RowChoices.named("exact") == RowChoices()
    assert all(getattr(RowChoices.named("prototype"), s) for s in SWITCHES)
    only = RowChoices.named("half_term")
    assert only.half_term and not only.human_motion
    drop = RowChoices.named("prototype-frozen_zones")
    assert not drop.frozen_zones and drop.human_motion and drop.humans_first
    with pytest.raises(ValueError, match="`rows` must be"):
        RowChoices.named("nonsense")
