"""Closed-loop rollouts: safe while feasible, stop at the first infeasible step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import CBFQP, HOCBF, QPStatus, rollout
from fscbf.barriers import Circle, Env, EnvCircle, Halfspace
from fscbf.dynamics import DynamicUnicycle, SingleIntegrator2D
from fscbf.nominal import GoToGoal
from fscbf.sim import NOT_RUN
from fscbf.studies import three_circles


def test_demo_scenario_is_safe_and_reaches_goal():
    sc = three_circles.load_scenario()
    traj = three_circles.simulate(sc)
    assert np.all(np.asarray(traj.status) == QPStatus.SOLVED)
    assert float(jnp.min(traj.h)) >= 0.0  # every barrier, every step
    assert np.all(np.asarray(traj.margin) >= -1e-9)  # the applied u satisfied every row
    assert float(jnp.linalg.norm(traj.x[-1] - jnp.asarray(sc["goal"]))) < 0.2
    assert float(traj.run_time) == pytest.approx(sc["steps"] * sc["dt"])
    # the nominal control left the box: the filter was doing something
    assert float(jnp.max(jnp.abs(traj.u_ref - traj.u))) > 0.1


def _unicycle_scene(v0: float):
    """Dynamic unicycle driving at a wall x >= 0 and two moving discs (HOCBF, r = 2)."""
    dyn = DynamicUnicycle()
    env = Env(
        0.0,
        positions=jnp.array([[2.0, 1.2], [2.0, -1.2]]),
        velocities=jnp.array([[0.0, -0.2], [0.0, 0.2]]),
    )
    cbfs = [HOCBF(Halfspace(jnp.array([1.0, 0.0]), 0.0), (1.0, 1.0))] + [
        HOCBF(EnvCircle(k, 0.5), (2.0, 6.0)) for k in range(2)
    ]

    def nominal(t, x, env):
        return jnp.array([-1.0, 0.0])  # accelerate straight at the wall

    x0 = jnp.array([3.0, 0.0, jnp.pi, v0])
    return CBFQP(dyn, cbfs), nominal, x0, env


def test_moving_obstacles_safe_while_feasible():
    ctrl, nominal, x0, env = _unicycle_scene(v0=1.0)
    traj = rollout(ctrl, nominal, x0, dt=0.01, steps=400, env=env)
    ok = np.asarray(traj.solved)
    assert ok.all()
    assert float(jnp.min(traj.h)) >= 0.0
    assert float(traj.x[-1, 0]) > 0.0  # stopped before the wall


def test_stops_at_first_infeasible_step():
    # 3 m/s at 1 m from the wall needs a <= -5 m/s^2; the bound is -2: infeasible at once
    ctrl, nominal, _, env = _unicycle_scene(v0=0.0)
    x0 = jnp.array([1.0, 0.0, jnp.pi, 3.0])
    traj = rollout(ctrl, nominal, x0, dt=0.01, steps=50, env=env)
    status = np.asarray(traj.status)
    assert status[0] == QPStatus.INFEASIBLE
    assert np.all(status[1:] == NOT_RUN)
    assert float(traj.run_time) == 0.0
    np.testing.assert_array_equal(traj.x[-1], x0)  # held
    res = ctrl(0.0, x0, env, nominal(0.0, x0, env))
    # the certificate: the wall row against the lower acceleration bound (row 3 + 2)
    conflict = np.flatnonzero(np.asarray(res.qp.conflict))
    assert 0 in conflict and 5 in conflict
    # without stopping, the rollout goes on (and the wall is crossed)
    cont = rollout(ctrl, nominal, x0, dt=0.01, steps=50, env=env, stop_on_infeasible=False)
    assert np.all(np.asarray(cont.status) != NOT_RUN)


def test_vmap_over_initial_states_matches_single_rollouts():
    ctrl, nominal, x0, env = _unicycle_scene(v0=1.0)
    x0s = jnp.stack([x0, x0.at[3].set(2.5), x0.at[1].set(0.3)])
    run = jax.jit(jax.vmap(lambda x: rollout(ctrl, nominal, x, dt=0.01, steps=100, env=env)))
    batch = run(x0s)
    for i in range(3):
        single = rollout(ctrl, nominal, x0s[i], dt=0.01, steps=100, env=env)
        np.testing.assert_allclose(batch.x[i], single.x, atol=1e-10)
        np.testing.assert_array_equal(batch.status[i], single.status)


def test_nice_errors():
    dyn = SingleIntegrator2D()
    ctrl = CBFQP(dyn, [HOCBF(Circle(jnp.array([1.0, 0.0]), 0.3), 1.0)])
    nominal = GoToGoal(jnp.array([2.0, 0.0]))
    with pytest.raises(ValueError, match="`dt`"):
        rollout(ctrl, nominal, jnp.zeros(2), dt=0.0, steps=10)
    with pytest.raises(ValueError, match="`steps`"):
        rollout(ctrl, nominal, jnp.zeros(2), dt=0.1, steps=0)
    with pytest.raises(ValueError, match="`x0`"):
        rollout(ctrl, nominal, jnp.array([jnp.nan, 0.0]), dt=0.1, steps=10)
    with pytest.raises(ValueError, match="`x0`"):
        rollout(ctrl, nominal, jnp.zeros(3), dt=0.1, steps=10)
    with pytest.raises(ValueError, match="relative degree"):
        bad = CBFQP(DynamicUnicycle(), [HOCBF(Circle(jnp.array([1.0, 0.0]), 0.3), 1.0)])
        rollout(
            bad, lambda t, x, e: jnp.zeros(2), jnp.array([0.0, 0.0, 0.0, 1.0]), dt=0.1, steps=10
        )
    with pytest.raises(TypeError, match="`cbfs\\[0\\]`"):
        CBFQP(dyn, [Circle(jnp.zeros(2), 1.0)])


def test_nan_midway_gives_status_not_crash():
    dyn = SingleIntegrator2D()
    ctrl = CBFQP(dyn, [HOCBF(Circle(jnp.array([5.0, 0.0]), 0.3), 1.0)])

    def nominal(t, x, env):  # goes NaN after 1 s
        return jnp.where(t > 1.0, jnp.nan, 1.0) * jnp.ones(2)

    traj = rollout(ctrl, nominal, jnp.zeros(2), dt=0.1, steps=30)
    status = np.asarray(traj.status)
    first = np.flatnonzero(status != QPStatus.SOLVED)[0]
    assert status[first] == QPStatus.BAD_INPUT
    assert np.all(np.isfinite(np.asarray(traj.x)))
    assert float(traj.run_time) == pytest.approx(first * 0.1)
