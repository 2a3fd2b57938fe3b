"""Gain tuning (fscbf.tune, fscbf crowd tune): the soft survival time against its
definition, the relaxed fallback against cvxpy + Clarabel, the parameter space, the three
optimisers on a function with a known maximum, the crowd surrogate's gradient against
central differences (slow tier) and the command's files."""

from __future__ import annotations

import json
import math

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_diff
from typer.testing import CliRunner

import fscbf
from fscbf import StepStatus
from fscbf.cli import app
from fscbf.polytope import Polytope
from fscbf.sim import Applied, relaxed_command
from fscbf.studies import CrowdScenario, TuneComparison, TuneResult, crowd, crowd_tune
from fscbf.tune import Param, Space, soft_survival, tune_cmaes, tune_grad, tune_random

# ---------------------------------------------------------------- the surrogate


def test_soft_survival_is_its_definition_and_tends_to_the_run_time() -> None:
    rng = np.random.default_rng(0)
    r = rng.normal(0.2, 0.3, 50)
    tau, dt = 0.07, 0.05
    sig = 1 / (1 + np.exp(-r / tau))
    want = dt * sum(np.prod(sig[: t + 1]) for t in range(len(r)))
    np.testing.assert_allclose(float(soft_survival(jnp.asarray(r), dt, tau)), want, rtol=1e-12)
    # tau -> 0: the time of the leading steps with a positive margin (the run time)
    margin = np.array([0.3, 0.2, 0.1, 0.05, -0.01, 0.4, 0.5])
    got = float(soft_survival(jnp.asarray(margin), dt, 1e-5))
    np.testing.assert_allclose(got, 4 * dt, rtol=1e-9)
    # a long run of empty sets underflows to 0, not NaN, and its gradient is finite
    g = jax.grad(lambda m: soft_survival(m, dt, 1e-3))(jnp.full(200, -1.0))
    assert np.all(np.isfinite(np.asarray(g)))


# ---------------------------------------------------------------- the relaxed fallback


def _relaxed_reference(A: np.ndarray, b: np.ndarray, k: int, u_ref: np.ndarray, rho: float):
    u, s = cp.Variable(A.shape[1]), cp.Variable()
    cons = [A[:k] @ u <= b[:k] + s, A[k:] @ u <= b[k:], s >= 0]
    cp.Problem(cp.Minimize(cp.sum_squares(u - u_ref) + rho * cp.square(s)), cons).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12
    )
    return u.value, float(s.value)


def test_relaxed_command_is_the_least_violating_command() -> None:
    """Against cvxpy + Clarabel on random sets that are empty (conflicting barrier rows)
    and one that is not (then the relaxed QP is the CBF-QP: no slack)."""
    rng = np.random.default_rng(3)
    box = np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]]), np.array([2.0, 2.0, 1.5, 1.5])
    run = jax.jit(relaxed_command, static_argnums=2)
    for trial in range(12):
        k = 4
        A = rng.normal(size=(k, 2))
        b = rng.normal(-0.5 if trial < 10 else 3.0, 0.5, k)
        AA, bb = np.vstack([A, box[0]]), np.concatenate([b, box[1]])
        u_ref = rng.normal(size=2)
        rho = float(10 ** rng.uniform(0, 3))
        u, s, ok = run(Polytope(jnp.asarray(AA), jnp.asarray(bb)), jnp.asarray(u_ref), k, rho)
        want_u, want_s = _relaxed_reference(AA, bb, k, u_ref, rho)
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(u), want_u, atol=1e-7)
        np.testing.assert_allclose(float(s), max(want_s, 0.0), atol=1e-7)
        # float32 (JAX's default): the same command to its round-off, also solved
        u32, s32, ok32 = run(
            Polytope(jnp.asarray(AA, jnp.float32), jnp.asarray(bb, jnp.float32)),
            jnp.asarray(u_ref, jnp.float32),
            k,
            rho,
        )
        assert bool(ok32) and u32.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(u32), want_u, atol=2e-4)
        np.testing.assert_allclose(float(s32), max(want_s, 0.0), atol=2e-4)
        if trial >= 10:  # feasible: the plain CBF-QP's answer
            assert float(s) < 1e-9
            qp = fscbf.cbf_qp(Polytope(jnp.asarray(AA), jnp.asarray(bb)), jnp.asarray(u_ref))
            np.testing.assert_allclose(np.asarray(u), np.asarray(qp.u), atol=1e-8)


def test_the_relax_policy_goes_on_through_infeasible_steps() -> None:
    sc = CrowdScenario.load().replace(dt=0.05, horizon=3.0, snapshot_times=[1.0, 2.0])
    s = crowd.build(sc)
    f = crowd.controller(s, "cbf-qp")
    kw = dict(
        dt=0.05, steps=60, env=s.env, env_step=s.crowd.step, record_polytope=True, record_env=True
    )
    tr = fscbf.rollout(f, s.nominal, s.x0, on_infeasible="relax", **kw)
    bad = np.asarray(tr.status) != StepStatus.SOLVED
    assert bad.any() and np.all(np.asarray(tr.status)[bad] != StepStatus.NOT_RUN)
    np.testing.assert_array_equal(np.asarray(tr.applied)[bad], Applied.RELAXED)
    np.testing.assert_array_equal(np.asarray(tr.applied)[~bad], Applied.FILTER)
    k = int(np.argmax(bad))
    assert float(tr.run_time) == pytest.approx(k * 0.05)  # T: the first failure, as ever
    P = Polytope(tr.A[k], tr.b[k], tr.mask[k])
    u, _, _ = relaxed_command(P, tr.u_ref[k], len(tr.h[k]))
    np.testing.assert_allclose(np.asarray(tr.u_applied[k]), np.asarray(u), atol=1e-12)
    # the tuning's safety metrics cover every state of the run (past the first failure)
    m = crowd_tune.problem(sc, "cbf-qp", seed=0, train=1, heldout=2).model(
        np.zeros((1, 5)), "relax"
    )
    got = {k: float(v) for k, v in crowd_tune.measure(m, tr).items()}
    x = np.asarray(tr.x)[:, :2]
    hp = np.asarray(tr.env["humans"].positions)
    zones = np.asarray(sc.obstacles.centers)
    d_h = np.linalg.norm(x[:, None] - hp, axis=2).min(axis=1)
    d_z = np.linalg.norm(x[:, None] - zones[None], axis=2).min(axis=1)
    gap = np.minimum(d_h - sc.humans.safe_distance, d_z - sc.obstacles.safe_distance)
    np.testing.assert_allclose(got["min_distance_humans"], d_h.min(), rtol=1e-12)
    np.testing.assert_allclose(got["min_distance_zones"], d_z.min(), rtol=1e-12)
    np.testing.assert_allclose(got["margin"], gap.min(), rtol=1e-12)
    assert got["intrusion"] == float((gap < 0).any())
    to_goal = np.linalg.norm(x - np.asarray(sc.goal)[None], axis=1)
    np.testing.assert_allclose(got["final_distance"], to_goal[-1], rtol=1e-12)
    with pytest.raises(ValueError, match="relaxed_ok"):  # a host has no relaxed QP to apply
        fscbf.sim.Fallback("relax").command(
            False, np.zeros(2), np.zeros(2), np.ones(2), True, xp=np
        )
    with pytest.raises(ValueError, match="relax_penalty"):
        fscbf.rollout(f, s.nominal, s.x0, on_infeasible="relax", relax_penalty=0.0, **kw)
    with pytest.raises(ValueError, match="simulation-only"):
        fscbf.navigation.SafetyFilterSpec(
            robot_radius=0.2,
            input_lo=(-1, -1),
            input_hi=(1, 1),
            max_speed=1.0,
            min_speed=-1.0,
            speed_alpha=1.0,
            wall_margin=0.1,
            wall_alphas=(1, 1),
            human_radius=0.3,
            human_margin=0.1,
            human_alphas=(1, 1),
            on_infeasible="relax",
        )


# ---------------------------------------------------------------- the parameter space


def test_space_reads_and_writes_the_filters_leaves() -> None:
    setup = crowd.build(CrowdScenario.load())
    f = crowd.controller(setup, "fs-cbf-qp")
    sp = crowd_tune.space("fs-cbf-qp")
    np.testing.assert_allclose(sp.read(f), [2.0, 6.0, 1.0])
    theta = sp.theta([3.0, 9.0, 0.5])
    np.testing.assert_allclose(theta, np.log([3.0, 9.0, 0.5]))
    g = sp.apply(f, jnp.asarray(theta))
    assert [float(c.alphas[0].gain) for c in g.cbfs] == pytest.approx([3.0, 3.0])
    assert [float(c.alphas[1].gain) for c in g.cbfs] == pytest.approx([9.0, 9.0])
    assert float(g.alpha_v) == pytest.approx(0.5)
    np.testing.assert_allclose(
        np.asarray(sp.clip(jnp.asarray([-9.0, 9.0, 0.0]))), [math.log(0.2), math.log(60.0), 0.0]
    )
    # the gradient flows into theta through apply
    d = jax.grad(lambda th: sp.apply(f, th).alpha_v)(jnp.asarray(theta))
    np.testing.assert_allclose(np.asarray(d), [0, 0, 0.5])
    assert crowd_tune.space("cbf-qp").names == ("alpha_1", "alpha_2")
    with pytest.raises(ValueError, match="alpha_v"):
        sp.theta([3.0, 9.0, 50.0])
    with pytest.raises(ValueError, match="log"):
        Param("k", lambda t: t, -1.0, 1.0)
    with pytest.raises(ValueError, match="distinct"):
        Space((Param("k", lambda t: t, 1.0, 2.0), Param("k", lambda t: t, 1.0, 2.0)))


# ---------------------------------------------------------------- the optimisers


_PEAK = np.array([0.3, -0.4])
_SPACE = Space(
    (Param("a", lambda t: t, -2.0, 2.0, log=False), Param("b", lambda t: t, -2, 2, log=False))
)


def _true(theta: jax.Array) -> jax.Array:
    return -jnp.sum((theta - _PEAK) ** 2)


def _evaluate(thetas: np.ndarray) -> np.ndarray:
    return np.asarray(jax.vmap(_true)(jnp.asarray(thetas)))


def test_each_optimiser_finds_a_known_maximum_within_its_budget() -> None:
    """A concave quadratic with its peak inside the box: every method reports the best
    point it evaluated, spends at most the budget, and gets close to the peak."""

    @jax.jit
    def vg(theta, tau):
        return jax.value_and_grad(lambda t: (_true(t) * (1 + tau), _true(t)), has_aux=True)(theta)

    start = jnp.asarray([-1.5, 1.5])
    g = tune_grad(vg, _SPACE, start, budget=400, per_iteration=2.0, learning_rate=0.05, seed=1)
    c = tune_cmaes(_evaluate, _SPACE, np.asarray(start), budget=400, per_candidate=1.0, seed=1)
    r = tune_random(_evaluate, _SPACE, budget=400, per_candidate=1.0, seed=1)
    for run, tol in ((g, 1e-3), (c, 1e-3), (r, 0.1)):
        assert run.rollouts <= 400
        np.testing.assert_allclose(run.theta, _PEAK, atol=tol, err_msg=run.method)
        np.testing.assert_allclose(run.value, float(_true(jnp.asarray(run.theta))), rtol=1e-12)
        vals = [v for _, v in run.curve]
        assert vals == sorted(vals)  # the best so far never falls
    assert g.iterations == 200 and c.extra["population"] >= 4 and r.iterations == 400
    # the random draws are the space's seeded table, recorded with it
    np.testing.assert_array_equal(
        _SPACE.uniform(3, 1, (23,)).values, _SPACE.uniform(3, 1, (23,)).values
    )


# ---------------------------------------------------------------- the crowd problem

TINY = CrowdScenario.load().replace(dt=0.05, horizon=1.5, snapshot_times=[0.5, 1.0])


@pytest.mark.slow  # two compiled value-and-gradient rollouts per filter, ~60 s
@pytest.mark.parametrize("controller", ["cbf-qp", "fs-cbf-qp"])
def test_the_surrogates_gradient_is_its_finite_difference(controller) -> None:
    # the safety term too: an intrusion costs 10 s (its soft form enters the gradient)
    p = crowd_tune.problem(TINY, controller, seed=0, train=2, heldout=2, safety_weight=10.0)
    m = p.model(p.train, "relax", record=True)
    tau, obj = jnp.asarray(0.05), p.objective
    assert obj == crowd_tune.Objective(1.0, 10.0, 1.0, 1.5)

    def f(th):
        return float(crowd_tune._value_and_grad(jnp.asarray(th), tau, m, obj)[0][0])

    theta = p.paper + 0.01
    (_, true), grad = crowd_tune._value_and_grad(jnp.asarray(theta), tau, m, obj)
    fd = central_diff(f, np.asarray(theta), eps=1e-5)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.abs(fd) > 1e-4)
    np.testing.assert_allclose(np.asarray(grad), fd, rtol=1e-4, atol=1e-6)
    # the true objective of the same rollouts is the baselines' (a sweep of value rollouts)
    np.testing.assert_allclose(float(true), p.evaluate(theta[None])[0], rtol=1e-12)


def _entry(T: float, intrusion: float) -> dict:
    return {
        "params": {"alpha_1": 2.0},
        "train_value": 1.0,
        "curve": [[8.0, 1.0]],
        "rollouts": 8.0,
        "wall_s": 1.0,
        "heldout_T": {"mean": T, "std": 0.1},
        "heldout_intrusion_rate": intrusion,
        "heldout_time_to_goal": {"mean": 5.0, "reached": 3, "n": 4},
    }


def test_the_comparison_table_says_where_tuning_costs_safety() -> None:
    """A method whose held-out intrusion rate is above the paper gains' is flagged in the
    table, and the table answers the question in one line."""

    def methods(T: float, intrusion: float) -> dict:
        runs = [_entry(T, intrusion), _entry(T + 0.2, intrusion)]
        return {
            m: {
                "runs": runs,
                "heldout_T": {"mean": T + 0.1, "std": 0.14},
                "heldout_intrusion_rate": {"mean": intrusion, "std": 0.0},
                "reached": {"mean": 3.0, "std": 0.0},
            }
            for m in crowd_tune.METHODS
        }

    res = TuneComparison(
        seeds=(0, 1),
        train=2,
        heldout=4,
        budget=16.0,
        scene=3,
        dt=0.05,
        progress_weight=1.0,
        cvar=1.0,
        wall_s=1.0,
        controllers={
            "cbf-qp": {"paper": _entry(0.6, 0.0), "methods": methods(1.0, 0.25)},
            "fs-cbf-qp": {"paper": _entry(5.0, 0.0), "methods": methods(5.5, 0.0)},
        },
    )
    md = res.to_markdown()
    assert md.count("more than the paper's gains") == 3  # the CBF-QP's three methods
    assert "the tuned CBF-QP's best method by it (grad) 1.1 ± 0.14 s" in md
    assert "the FS-CBF-QP with the paper's gains 5 s" in md


def test_bad_tune_options_are_named_before_computing(tmp_path) -> None:
    out = tmp_path / "out"
    for args, option in (
        (["--method", "adam"], "--method"),
        (["--budget", "3", "--train", "8"], "--budget"),
        (["--table-scene", "9"], "--table-scene"),
        (["--compare", "--method", "grad"], "--method"),
        (["--cvar", "0"], "--cvar"),
        (["--method", "grad", "--method", "grad"], "--method"),
        (["--safety-weight", "-1"], "--safety-weight"),
    ):
        r = CliRunner().invoke(
            app, ["crowd", "tune", *args, "--out", str(out)], env={"COLUMNS": "200"}
        )
        assert r.exit_code == 2 and option in r.output and "Traceback" not in r.output, r.output
        assert not out.exists()


@pytest.mark.slow  # every method on a tiny budget, then a two-seed comparison (~3 min)
def test_tune_writes_the_issue_files(tmp_path) -> None:
    args = ["--train", "2", "--heldout", "3", "--budget", "24", "--dt", "0.05"]
    r = CliRunner().invoke(
        app,
        [
            "crowd",
            "tune",
            "--controller",
            "cbf-qp",
            "--method",
            "grad",
            "--method",
            "cmaes",
            "--method",
            "random",
            *args,
            "--out",
            str(tmp_path / "one"),
        ],
    )
    assert r.exit_code == 0, r.output
    d = json.loads((tmp_path / "one" / "tune.json").read_text())
    assert {"controller", "seed", "train", "heldout", "budget", "paper", "methods"} <= d.keys()
    keys = {"params", "heldout_T", "heldout_intrusion_rate", "heldout_time_to_goal"}
    assert keys <= d["paper"].keys()
    assert set(d["methods"]) == {"grad", "cmaes", "random"}
    for e in d["methods"].values():
        assert keys | {"curve", "rollouts", "wall_s"} <= e.keys()
        assert e["rollouts"] <= 24
        assert {"mean", "std"} <= e["heldout_T"].keys()
    assert (tmp_path / "one" / "tune.png").stat().st_size > 0
    assert TuneResult.load(tmp_path / "one").methods.keys() == d["methods"].keys()
    # the paper's gains, evaluated here, equal a plain sweep of the same held-out draws
    p = crowd_tune.problem(TINY.replace(horizon=7.0), "cbf-qp", seed=0, train=2, heldout=3)
    again = p.heldout_metrics(p.paper)
    assert again["heldout_T"] == d["paper"]["heldout_T"]
    r = CliRunner().invoke(
        app, ["crowd", "tune", "--compare", "--seeds", "2", *args, "--out", str(tmp_path / "cmp")]
    )
    assert r.exit_code == 0, r.output
    res = TuneComparison.load(tmp_path / "cmp")
    assert set(res.controllers) == {"cbf-qp", "fs-cbf-qp"} and res.seeds == (0, 1)
    for c in res.controllers.values():
        for e in c["methods"].values():
            assert len(e["runs"]) == 2 and {"mean", "std"} <= e["heldout_T"].keys()
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert "| CBF-QP | paper |" in md and "| FS-CBF-QP | grad |" in md
    assert "Held-out T: the tuned CBF-QP's best method by it" in md
