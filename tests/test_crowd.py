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
from fscbf.studies import crowd

SETUP = crowd.build()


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
    assert crowd.build(dt=0.03).crowd.model.step_width == 0.03
    walking = crowd.build(crowd.CrowdScenario.load("crowd_walking"), dt=0.03)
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


@pytest.mark.parametrize("name", ["cbf-qp", "fs-cbf-qp"])
def test_safety_metrics_against_brute_force(name):
    """One rollout per filter; then the same rollout measured with a zone moved onto the
    robot's path at step 40 (an intrusion there or earlier, as brute force says)."""
    ctrl = crowd.controller(SETUP, name, method="chebyshev", compute_radius=False)
    dt = 0.03
    batch = crowd._batch(SETUP, ctrl, dt)
    tr = crowd._one_run(batch, {})
    x = np.asarray(tr.x)
    humans = np.asarray(tr.env["humans"].positions)
    k = int(tr.steps_run)
    zones = np.asarray(SETUP.sc.obstacles.centers)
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


def test_sweep_and_table1_carry_the_safety_metrics(tmp_path):
    """`sweep(measure=crowd.measure)` gives the single rollouts' values; `table1` writes
    the rates and distances into `table1.json` and one value per run into `samples.csv`."""
    ctrl = crowd.controller(SETUP, "cbf-qp")
    table = ParameterTable.grid(k_v=[1.5, 2.5])
    res = sweep(
        crowd._one_run, crowd._batch(SETUP, ctrl, 0.03), table, horizon=7.0, measure=crowd.measure
    )
    for i, kv in enumerate((1.5, 2.5)):
        batch = crowd._batch(SETUP, ctrl, 0.03)
        tr = crowd._one_run(batch, {"k_v": jnp.asarray(kv)})
        single = crowd.measure(batch, tr)
        for q in crowd.SAFETY:
            np.testing.assert_allclose(res.metrics[q][i], float(single[q]), atol=1e-12)

    out = crowd.table1(tmp_path, samples=2, seed=0, dt=0.03, method="chebyshev")
    scene = out["scenes"][0]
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
