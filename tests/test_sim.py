"""Closed-loop rollouts: safe while feasible, the infeasible-step policies, the filter state
in the scan, and one trajectory shape for every filter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import CBFQP, FSCBFQP, HOCBF, Applied, Env, Group, Polytope, StepStatus, rollout
from fscbf.barriers import Barrier, Circle, GroupCircle, Halfspace
from fscbf.dynamics import DoubleIntegrator2D, DynamicUnicycle, SingleIntegrator2D
from fscbf.nominal import GoToGoal
from fscbf.studies import ThreeCirclesScenario, three_circles


def test_demo_scenario_is_safe_and_reaches_goal():
    sc = ThreeCirclesScenario.load()
    traj = three_circles.one_run(three_circles.batch(three_circles.build(sc)))
    assert np.all(np.asarray(traj.status) == StepStatus.SOLVED)
    assert np.all(np.asarray(traj.applied) == Applied.FILTER)
    assert float(jnp.min(traj.h)) >= 0.0  # every barrier, every step
    assert np.all(np.asarray(traj.min_slack) >= -1e-9)  # the applied u satisfied every row
    assert float(jnp.linalg.norm(traj.x[-1] - jnp.asarray(sc.goal))) < 0.2
    assert float(traj.run_time) == pytest.approx(sc.steps * sc.dt)
    # the nominal control left the box: the filter was doing something
    assert float(jnp.max(jnp.abs(traj.u_ref - traj.u))) > 0.1


def _unicycle_scene():
    """Dynamic unicycle driving at a wall x >= 0 and two moving discs (HOCBF, r = 2)."""
    dyn = DynamicUnicycle()
    env = Env(
        0.0,
        humans=Group(jnp.array([[2.0, 1.2], [2.0, -1.2]]), jnp.array([[0.0, -0.2], [0.0, 0.2]])),
    )
    cbfs = [
        HOCBF(Halfspace(jnp.array([1.0, 0.0]), 0.0), (1.0, 1.0)),
        HOCBF(GroupCircle("humans", 0.5), (2.0, 6.0)),
    ]

    def nominal(t, x, env):
        return jnp.array([-1.0, 0.0])  # accelerate straight at the wall

    return CBFQP(dyn, cbfs), nominal, env


X0 = jnp.array([3.0, 0.0, jnp.pi, 1.0])
X0_DOOMED = jnp.array([1.0, 0.0, jnp.pi, 3.0])  # 3 m/s at 1 m from the wall


@pytest.mark.slow
def test_moving_obstacles_safe_while_feasible():
    ctrl, nominal, env = _unicycle_scene()
    traj = rollout(ctrl, nominal, X0, dt=0.01, steps=400, env=env)
    assert np.asarray(traj.solved).all()
    assert float(jnp.min(traj.h)) >= 0.0
    assert float(traj.x[-1, 0]) > 0.0  # stopped before the wall


@pytest.mark.slow
def test_stops_at_first_infeasible_step():
    # 3 m/s at 1 m from the wall needs a <= -5 m/s^2; the bound is -2: infeasible at once
    ctrl, nominal, env = _unicycle_scene()
    traj = rollout(ctrl, nominal, X0_DOOMED, dt=0.01, steps=50, env=env)
    status = np.asarray(traj.status)
    assert status[0] == StepStatus.INFEASIBLE
    assert np.all(status[1:] == StepStatus.NOT_RUN)
    assert np.all(np.asarray(traj.applied) == Applied.NONE)
    assert np.all(np.isnan(np.asarray(traj.u_applied)))
    assert float(traj.run_time) == 0.0
    np.testing.assert_array_equal(traj.x[-1], X0_DOOMED)  # held
    # nothing of the filter's is recorded after the stop
    assert np.all(np.isnan(np.asarray(traj.u)[1:])) and np.all(np.isnan(traj.min_slack[1:]))
    assert not np.any(np.asarray(traj.fs.fs_row)) and np.all(np.asarray(traj.num_rows)[1:] == 0)
    res = ctrl(0.0, X0_DOOMED, env, nominal(0.0, X0_DOOMED, env))
    # the certificate: the wall row against the lower acceleration bound (row 3 + 2)
    conflict = np.flatnonzero(np.asarray(res.qp.conflict))
    assert 0 in conflict and 5 in conflict


@pytest.mark.slow
def test_brake_policy_applies_full_deceleration_and_goes_on():
    ctrl, nominal, env = _unicycle_scene()
    dt = 0.01
    traj = rollout(ctrl, nominal, X0_DOOMED, dt=dt, steps=60, env=env, on_infeasible="brake")
    status, applied = np.asarray(traj.status), np.asarray(traj.applied)
    assert status[0] == StepStatus.INFEASIBLE and float(traj.run_time) == 0.0
    assert np.all(status != StepStatus.NOT_RUN)
    fails = status != StepStatus.SOLVED
    np.testing.assert_array_equal(applied[fails], Applied.BRAKE)
    np.testing.assert_array_equal(applied[~fails], Applied.FILTER)
    u = np.asarray(traj.u_applied)
    # brake = (a = -v / dt clipped to the box, omega = 0): here the box's -2 m/s^2
    np.testing.assert_allclose(u[fails], np.tile([-2.0, 0.0], (fails.sum(), 1)))
    v = np.asarray(traj.x)[:, 3]
    k = np.flatnonzero(fails)
    np.testing.assert_allclose(v[k + 1], v[k] - 2.0 * dt, rtol=1e-12)  # the Euler step of it


@pytest.mark.slow  # a rollout of its own, ~8 s
def test_hold_policy_reuses_the_last_applied_command():
    # a wall accelerating at 3 m/s^2 towards a robot that can reach 2: feasible for 0.47 s
    dyn = DynamicUnicycle()
    wall = CBFQP(dyn, [HOCBF(Barrier(lambda t, x, env: x[0] - 1.5 * t**2), (1.0, 1.0))])
    x0 = jnp.array([3.0, 0.0, jnp.pi, 0.0])
    traj = rollout(wall, lambda t, x, e: jnp.zeros(2), x0, dt=0.01, steps=80, on_infeasible="hold")
    status, applied = np.asarray(traj.status), np.asarray(traj.applied)
    fails = np.flatnonzero(status != StepStatus.SOLVED)
    assert fails[0] == 47 and float(traj.run_time) == pytest.approx(0.47)
    u = np.asarray(traj.u_applied)
    assert np.all(applied[fails] == Applied.HOLD) and np.all(applied[:47] == Applied.FILTER)
    np.testing.assert_array_equal(u[fails], np.tile(u[46], (len(fails), 1)))
    # before any command: hold falls back to brake
    ctrl, nominal, env = _unicycle_scene()
    first = rollout(ctrl, nominal, X0_DOOMED, dt=0.01, steps=3, env=env, on_infeasible="hold")
    assert int(first.applied[0]) == Applied.BRAKE


@pytest.mark.slow
def test_hold_never_reapplies_a_stale_brake():
    """Before the filter has solved once, every failed step brakes afresh at its own state:
    a double integrator comes to rest instead of accelerating backwards."""
    dyn = DoubleIntegrator2D()
    # p_x >= 10 from p_x = 0 needs a_x >= 10 - p_x - 2 v_x > 1, the bound: never feasible
    never = CBFQP(dyn, [HOCBF(Barrier(lambda t, x, env: x[0] - 10.0), (1.0, 1.0))])
    x0 = jnp.array([0.0, 0.0, 0.05, 0.0])
    tr = rollout(never, lambda t, x, e: jnp.zeros(2), x0, dt=0.1, steps=5, on_infeasible="hold")
    assert np.all(np.asarray(tr.applied) == Applied.BRAKE)
    np.testing.assert_allclose(np.asarray(tr.x)[1:, 2], 0.0, atol=1e-15)


@pytest.mark.slow
def test_empty_and_inactive_members_do_not_block_a_rollout():
    """A group with no members, and inactive members with NaN positions (rays that hit
    nothing), take no part: the eager checks skip them and the rows are masked."""
    ctrl, nominal, _ = _unicycle_scene()
    for humans in (
        Group(jnp.zeros((0, 2))),
        Group(jnp.array([[jnp.nan, jnp.nan], [2.0, 1.2]]), active=jnp.array([False, True])),
    ):
        tr = rollout(ctrl, nominal, X0, dt=0.01, steps=20, env=Env(0.0, humans=humans))
        assert np.asarray(tr.solved).all()


@pytest.mark.slow  # a float32 rollout, ~8 s
def test_float32_state_with_x64_enabled():
    """A float32 `x0` runs in float32 even where the filter's parameters are float64."""
    ctrl, nominal, env = _unicycle_scene()
    for policy in ("stop", "hold"):
        tr = rollout(ctrl, nominal, X0.astype(jnp.float32), dt=0.01, steps=30, env=env,
                     on_infeasible=policy)  # fmt: skip
        assert tr.x.dtype == jnp.float32 and np.asarray(tr.solved).all()


def test_brake_of_acceleration_models_is_rest_in_one_step_when_possible():
    dyn = DoubleIntegrator2D()
    x = jnp.array([0.0, 0.0, 0.004, -0.5])
    np.testing.assert_allclose(dyn.brake(x, 0.01), [-0.4, 1.0])  # -v / dt, clipped to [-1, 1]
    np.testing.assert_allclose(SingleIntegrator2D().brake(x[:2], 0.01), [0.0, 0.0])
    # a polytope input set: the brake is projected onto it (here {u_1 >= 0.5, |u| <= 2})
    U = Polytope(jnp.array([[-1.0, 0.0], *np.eye(2), *-np.eye(2)]), jnp.array([-0.5, 2, 2, 2, 2.0]))
    np.testing.assert_allclose(SingleIntegrator2D(input_set=U).brake(x[:2], 0.01), [0.5, 0.0])


def test_the_filter_state_is_carried_through_the_scan():
    ctrl, nominal, env = _unicycle_scene()
    state = ctrl.init(0.0, X0, env)
    assert int(state.steps) == 0 and int(state.status) == StepStatus.NOT_RUN
    assert state.active.shape == (2 + 1 + 4,) and not bool(state.active.any())
    x, t = X0, 0.0
    for _ in range(3):
        u_ref = nominal(t, x, env)
        res, state = ctrl.step(state, t, x, env, u_ref)
        np.testing.assert_array_equal(state.active, res.qp.active)
        np.testing.assert_array_equal(state.u, res.u)
        # the stateless call is a step from a fresh init
        np.testing.assert_array_equal(ctrl(t, x, env, u_ref).u, res.u)
        x = x + 0.01 * ctrl.dynamics(x, res.u)
        t += 0.01
    assert int(state.steps) == 3


@pytest.mark.slow  # both filters' rollouts, ~11 s
def test_trajectories_of_both_filters_stack_leaf_by_leaf():
    dyn = DynamicUnicycle()
    cbfs = [HOCBF(Circle(jnp.array([[0.0, 0.4], [1.0, -2.0]]), 0.5), (2.0, 6.0))]
    run = {}
    for ctrl in (CBFQP(dyn, cbfs), FSCBFQP(dyn, cbfs, method="exact", compute_radius=False)):
        run[ctrl.name] = rollout(
            ctrl, lambda t, x, e: jnp.array([0.5, 0.0]), jnp.array([-2.0, 0.0, 0.0, 1.0]),
            dt=0.02, steps=40,
        )  # fmt: skip
    a, b = run["cbf-qp"], run["fs-cbf-qp"]
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for la, lb in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        assert la.shape == lb.shape and la.dtype == lb.dtype
    both = jax.tree_util.tree_map(lambda p, q: jnp.stack([p, q]), a, b)
    assert both.x.shape == (2, 41, 4)
    assert np.all(np.isnan(np.asarray(a.fs.volume)))  # the CBF-QP has no FS row
    assert np.all(np.asarray(b.fs.volume)[np.asarray(b.solved)] > 0)


@pytest.mark.slow  # a vmapped rollout, ~8 s
def test_vmap_over_initial_states_matches_single_rollouts():
    ctrl, nominal, env = _unicycle_scene()
    x0s = jnp.stack([X0, X0.at[3].set(2.5), X0.at[1].set(0.3)])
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
    with pytest.raises(ValueError, match="`on_infeasible`"):
        rollout(ctrl, nominal, jnp.zeros(2), dt=0.1, steps=10, on_infeasible="ignore")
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


@pytest.mark.parametrize(
    "policy",
    [
        "stop",
        pytest.param("brake", marks=pytest.mark.slow),
        pytest.param("hold", marks=pytest.mark.slow),
    ],
)
def test_nan_midway_gives_status_not_crash(policy):
    dyn = SingleIntegrator2D()
    ctrl = CBFQP(dyn, [HOCBF(Circle(jnp.array([5.0, 0.0]), 0.3), 1.0)])

    def nominal(t, x, env):  # goes NaN after 1 s
        return jnp.where(t > 1.0, jnp.nan, 1.0) * jnp.ones(2)

    traj = rollout(ctrl, nominal, jnp.zeros(2), dt=0.1, steps=30, on_infeasible=policy)
    status = np.asarray(traj.status)
    first = np.flatnonzero(status != StepStatus.SOLVED)[0]
    assert status[first] == StepStatus.BAD_INPUT
    assert np.all(np.isfinite(np.asarray(traj.x)))
    assert float(traj.run_time) == pytest.approx(first * 0.1)


@pytest.mark.slow  # an FS-CBF-QP rollout of its own, ~17 s
def test_fs_rows_dropped_are_counted_and_warned(monkeypatch, request):
    """A step that solves without its FS row (the volume not OK) is a plain CBF-QP step:
    counted by `Trajectory.fs_dropped` and warned about once, never silent. (A one-step cap
    on the ellipsoid's Newton loop makes every volume NOT_CONVERGED; JAX's compiled programs
    are dropped before and after, so that the patched constant is traced, not a program
    another test compiled, and that no later test gets the patched one.)"""
    import fscbf.geometry._ellipsoid as ellipsoid
    import fscbf.sim._rollout as rollout_module
    from fscbf import Box, GeometryStatus

    jax.clear_caches()
    monkeypatch.setattr(ellipsoid, "MAX_NEWTON", 1)
    request.addfinalizer(jax.clear_caches)
    monkeypatch.setattr(rollout_module, "_WARNED", set())
    dyn = SingleIntegrator2D(input_set=Box(-jnp.ones(2), jnp.ones(2)))
    centers = jnp.stack([jnp.array([3.0 + k, 2.0 + 0.1 * k]) for k in range(7)])
    cbfs = (HOCBF(Circle(centers, 0.4), 1.0),)
    ctrl = FSCBFQP(dyn, cbfs, method="ellipsoid", alpha_v=1.0)
    nominal = GoToGoal(jnp.array([5.0, 0.0]))
    with pytest.warns(RuntimeWarning, match="without the feasible-space row"):
        tr = rollout(ctrl, nominal, jnp.zeros(2), dt=0.05, steps=20)
    assert int(tr.steps_run) == 20 and int(tr.fs_dropped) == 20
    assert np.all(np.asarray(tr.fs.volume_status) == GeometryStatus.NOT_CONVERGED)
    cbf = rollout(CBFQP(dyn, cbfs), nominal, jnp.zeros(2), dt=0.05, steps=20)
    assert int(cbf.fs_dropped) == 0


def test_dropped_fs_row_warning_advises_other_methods(monkeypatch):
    """The warning's advice names only methods other than the one that failed, and
    float64 only in float32."""
    import types

    import fscbf.sim._rollout as rollout_module

    def warned(method: str, dtype: type) -> str:
        monkeypatch.setattr(rollout_module, "_WARNED", set())
        ctrl = types.SimpleNamespace(fs_cbf=None, method=method)
        tr = types.SimpleNamespace(fs_dropped=np.array(3), x=np.zeros(2, dtype))
        with pytest.warns(RuntimeWarning) as rec:
            rollout_module._warn_dropped(ctrl, tr)
        return str(rec[0].message)

    assert "prefer 'chebyshev' or 'exact', or enable float64." in warned("ellipsoid", np.float32)
    assert "prefer 'chebyshev', or enable float64." in warned("exact", np.float32)
    assert "prefer 'exact', or enable float64." in warned("chebyshev", np.float32)
    assert "prefer" not in warned("exact", np.float64)
