"""Sweeps: seeded parameter tables -> chunked vmapped rollouts -> typed results, against
the same rollouts run one by one."""

import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import CBFQP, HOCBF, StepStatus, rollout
from fscbf.barriers import Circle
from fscbf.dynamics import SingleIntegrator2D
from fscbf.nominal import GoToGoal
from fscbf.sim import ParameterTable, sweep

CTRL = CBFQP(SingleIntegrator2D(), [HOCBF(Circle(jnp.array([1.5, 0.0]), 0.5), 1.0)])
NOMINAL = GoToGoal(jnp.array([3.0, 0.0]), 1.0, 2.0)


def one_run(ctrl, p):
    """Start at (0, y0); the nominal gain `gain` (its speed cap of 2 leaves the unit box)."""
    nom = GoToGoal(NOMINAL.goal, p["gain"], NOMINAL.max_speed)
    return rollout(ctrl, nom, jnp.stack([0.0 * p["y0"], p["y0"]]), dt=0.05, steps=60)


def final_x(tr):
    return tr.x[-1]


def test_uniform_draws_are_seeded_and_recorded():
    ranges = {"y0": (-0.5, 0.5), "gain": (0.5, 2.0)}
    a = ParameterTable.uniform(ranges, 7, seed=3, stream=(2,))
    b = ParameterTable.uniform(ranges, 7, seed=3, stream=(2,))
    np.testing.assert_array_equal(a.values, b.values)
    assert a.seed == 3 and a.stream == (2,) and a.names == ("y0", "gain")
    rng = np.random.default_rng([3, 2])
    lo, hi = np.array([-0.5, 0.5]), np.array([0.5, 2.0])
    np.testing.assert_array_equal(a.values, lo + (hi - lo) * rng.random((7, 2)))
    assert not np.array_equal(a.values, ParameterTable.uniform(ranges, 7, seed=4).values)
    g = ParameterTable.grid(y0=[0.0, 0.2], gain=[1.0, 2.0, 3.0])
    np.testing.assert_array_equal(g.column("gain"), [1, 2, 3, 1, 2, 3])
    np.testing.assert_array_equal(g.column("y0"), [0, 0, 0, 0.2, 0.2, 0.2])


@pytest.mark.parametrize("chunk", [None, pytest.param(3, marks=pytest.mark.slow)])
def test_sweep_matches_single_rollouts(chunk):
    table = ParameterTable.uniform({"y0": (-0.3, 0.3), "gain": (0.5, 3.0)}, 7, seed=0)
    res = sweep(one_run, CTRL, table, horizon=2.5, metrics={"x_T": final_x}, chunk=chunk)
    assert res.T.shape == (7,) and res.metrics["x_T"].shape == (7, 2)
    for i in range(7):
        tr = one_run(CTRL, {k: jnp.asarray(v) for k, v in table.row(i).items()})
        assert res.T[i] == pytest.approx(min(float(tr.run_time), 2.5))
        assert res.steps_run[i] == int(tr.steps_run)
        np.testing.assert_allclose(res.metrics["x_T"][i], tr.x[-1], atol=1e-12)
        h = np.where(np.asarray(tr.h_mask), np.asarray(tr.h), np.inf)
        assert res.metrics["min_h"][i] == pytest.approx(h.min())
    assert set(res.end_names()) == {"horizon"}
    s = res.stats()
    assert s["n"] == 7 and s["mean"] == pytest.approx(np.mean(res.T))


def test_a_failing_run_reports_its_first_failure():
    # inside a disc of radius 5 with class-K gain 50: escaping needs more than the unit box
    trapped = CBFQP(SingleIntegrator2D(), [HOCBF(Circle(jnp.array([0.0, 0.1]), 5.0), 50.0)])
    r = sweep(one_run, trapped, ParameterTable.grid(y0=[0.0], gain=[1.0]), horizon=3.0)
    assert r.end_names() == ["INFEASIBLE"] and r.T[0] == 0.0
    assert int(r.end[0]) == StepStatus.INFEASIBLE


def test_nice_errors():
    with pytest.raises(ValueError, match="`n`"):
        ParameterTable.uniform({"a": (0, 1)}, 0, seed=0)
    with pytest.raises(ValueError, match="`seed`"):
        ParameterTable.uniform({"a": (0, 1)}, 3, seed=-1)
    with pytest.raises(ValueError, match=r"lower <= upper.*'a'"):
        ParameterTable.uniform({"a": (1, 0)}, 3, seed=0)
    with pytest.raises(ValueError, match="`values`"):
        ParameterTable(("a", "b"), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="lower <= upper"):
        ParameterTable.uniform({"a": (0, np.inf)}, 3, seed=0)
    with pytest.raises(ValueError, match="`table` has no rows"):
        sweep(one_run, CTRL, ParameterTable.grid(y0=[], gain=[1.0]))
    table = ParameterTable.grid(y0=[0.0], gain=[1.0])
    with pytest.raises(ValueError, match="`chunk`"):
        sweep(one_run, CTRL, table, chunk=0)
    with pytest.raises(ValueError, match="`horizon`"):
        sweep(one_run, CTRL, table, horizon=-1.0)
    with pytest.raises(KeyError, match="`k_v`"):
        table.column("k_v")
