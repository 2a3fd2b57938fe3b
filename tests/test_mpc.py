"""The MPC filters (fscbf.mpc): the protocol of every filter, the horizon of one knot is the
CBF-QP, one real-time iteration's QP against cvxpy + Clarabel, the converged plan against
an independent nonlinear MPC in CasADi + IPOPT (tests/mpc_reference.py), the FS rows'
linearisation against finite differences."""

import cvxpy as cp
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import CBFMPC, CBFQP, CONTROLLERS, FSCBFMPC, HOCBF, Applied, StepStatus, rollout
from fscbf.barriers import Circle, Halfspace
from fscbf.dynamics import DynamicUnicycle, SingleIntegrator2D
from fscbf.qp import cbf_qp
from fscbf.studies import crowd

STEP = eqx.filter_jit(lambda c, *a: c.step(*a))


def _integrator():
    """A single integrator heading at two discs (relative degree 1)."""
    dyn = SingleIntegrator2D()
    cbfs = [HOCBF(Circle(jnp.array([[1.5, 0.3], [3.0, -0.4]]), 0.5), 2.0)]
    return dyn, cbfs, (lambda t, x, e: jnp.array([1.0, 0.0]))


def _crowd_state(k: int):
    """The crowd scene at step `k` of a braking CBF-QP rollout: `(setup, t, x, env, u_ref)`."""
    s = crowd.build()
    tr = rollout(
        crowd.controller(s, "cbf-qp"),
        s.nominal,
        s.x0,
        dt=0.01,
        steps=max(k, 1),
        env=s.env,
        env_step=s.crowd.step,
        record_env=True,
        on_infeasible="brake",
    )
    env = jax.tree_util.tree_map(lambda a: a[k], tr.env)
    return s, tr.t[k], tr.x[k], env, s.nominal(tr.t[k], tr.x[k], env)


def test_the_registry_names_the_mpc_filters():
    assert CONTROLLERS["cbf-mpc"] is CBFMPC and CONTROLLERS["fs-cbf-mpc"] is FSCBFMPC
    assert [CBFMPC.label, FSCBFMPC.label] == ["CBF-MPC", "FS-CBF-MPC"]


@pytest.mark.slow  # an MPC rollout compiled, ~7 s
def test_a_horizon_of_one_knot_is_the_cbf_qp():
    dyn, cbfs, nominal = _integrator()
    qp = rollout(CBFQP(dyn, cbfs), nominal, jnp.zeros(2), dt=0.05, steps=60)
    mpc = rollout(
        CBFMPC(dyn, cbfs, horizon=1, dt_mpc=0.05), nominal, jnp.zeros(2), dt=0.05, steps=60
    )
    np.testing.assert_array_equal(mpc.status, qp.status)
    np.testing.assert_allclose(mpc.u, qp.u, atol=1e-10)
    np.testing.assert_allclose(mpc.x, qp.x, atol=1e-10)
    assert float(jnp.max(mpc.mpc.relaxation)) < 1e-12  # the knot's rows always held


@pytest.mark.slow  # ~7 s
def test_mpc_trajectories_stack_with_the_qp_filters_and_keep_their_rows():
    dyn, cbfs, nominal = _integrator()
    qp = rollout(CBFQP(dyn, cbfs), nominal, jnp.zeros(2), dt=0.05, steps=60)
    mpc = rollout(
        CBFMPC(dyn, cbfs, horizon=6, dt_mpc=0.1), nominal, jnp.zeros(2), dt=0.05, steps=60
    )
    assert jax.tree_util.tree_structure(qp) == jax.tree_util.tree_structure(mpc)
    for a, b in zip(jax.tree_util.tree_leaves(qp), jax.tree_util.tree_leaves(mpc), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert np.all(np.isnan(np.asarray(qp.mpc.relaxation)))  # a QP filter has no horizon
    assert np.all(np.asarray(mpc.solved))
    assert np.all(np.asarray(mpc.min_slack) >= -1e-9)  # the first knot's rows held
    assert float(jnp.min(mpc.h)) >= 0.0
    assert np.all(np.asarray(mpc.mpc.iterations) > 0)
    # it looked ahead: it turned earlier than the one-step filter
    assert float(jnp.max(jnp.abs(mpc.x[:15, 1] - qp.x[:15, 1]))) > 1e-3


@pytest.mark.slow  # one MPC step, eager, ~7 s
def test_bad_input_is_a_status():
    dyn, cbfs, _ = _integrator()
    ctrl = CBFMPC(dyn, cbfs, horizon=4)
    res = ctrl(0.0, jnp.zeros(2), None, jnp.array([jnp.nan, 0.0]))
    assert int(res.status) == StepStatus.BAD_INPUT
    assert int(res.mpc.status) == StepStatus.BAD_INPUT


def test_bad_arguments_name_themselves():
    dyn, cbfs, _ = _integrator()
    for kwargs, name in (
        ({"horizon": 0}, "horizon"),
        ({"dt_mpc": -0.1}, "dt_mpc"),
        ({"cbf_rows": "cbf"}, "cbf_rows"),
        ({"gamma": 1.5}, "gamma"),
        ({"iterations": 0}, "iterations"),
        ({"slack_weight": 0.0}, "slack_weight"),
    ):
        with pytest.raises(ValueError, match=f"`{name}`"):
            CBFMPC(dyn, cbfs, **kwargs)
    with pytest.raises(TypeError, match="`env_step`"):
        CBFMPC(dyn, cbfs, env_step=3)
    with pytest.raises(ValueError, match="`alpha_v \\* dt_mpc`"):
        FSCBFMPC(dyn, cbfs, alpha_v=20.0, dt_mpc=0.1)
    with pytest.raises(ValueError, match="zero gradient"):
        FSCBFMPC(dyn, cbfs, method="monte_carlo")


@pytest.mark.slow  # the crowd's MPC rows compiled per variant, ~12 s
@pytest.mark.parametrize("rows", ["hocbf", "dcbf"])
def test_one_iterations_qp_is_clarabels(rows):
    s, t, x, env, u_ref = _crowd_state(40)
    ctrl = CBFMPC(
        s.dynamics,
        s.cbfs,
        horizon=5,
        dt_mpc=0.1,
        env_step=s.crowd.step,
        nominal=s.nominal,
        cbf_rows=rows,
    )
    plan = jnp.tile(u_ref, (5, 1)) + 0.3 * jnp.sin(jnp.arange(10.0)).reshape(5, 2)
    Q, z_ref = eqx.filter_jit(lambda c, *a: c.linearised_qp(*a))(ctrl, t, x, env, u_ref, plan)
    ours = cbf_qp(Q, z_ref)
    live = np.asarray(Q.mask)
    A, b = np.asarray(Q.A)[live], np.asarray(Q.b)[live]
    z = cp.Variable(A.shape[1])
    con = A @ z <= b
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(z - np.asarray(z_ref))), [con])
    prob.solve(
        solver=cp.CLARABEL,
        tol_gap_abs=1e-12,
        tol_gap_rel=1e-12,
        tol_feas=1e-12,
        tol_ktratio=1e-10,
    )
    assert A.shape[1] == 5 * 2 + 5 and A.shape[0] > 50  # the QP at MPC size
    np.testing.assert_allclose(np.asarray(ours.u), z.value, atol=1e-8)
    lam = np.asarray(ours.multipliers)[live]  # up to ~1e4: to 1e-10 of the largest
    np.testing.assert_allclose(lam, con.dual_value, atol=1e-10 * max(1.0, lam.max()))
    np.testing.assert_array_equal(lam > 1e-6 * lam.max(), con.dual_value > 1e-6 * lam.max())


@pytest.mark.slow  # the crowd's MPC rows compiled per variant; IPOPT on 6 problems, ~40 s
@pytest.mark.parametrize("rows", ["hocbf", "dcbf"])
def test_the_converged_plan_is_an_optimum_of_the_nonlinear_mpc(rows):
    """Real-time iterations on a fixed state converge to a KKT point of the nonlinear MPC:
    IPOPT started there stays there (to 1e-6), and IPOPT from the MPC's own cold start (the
    CBF-QP's command held) finds the same optimum (to 1e-4; measured 2e-8 to 1e-7), with
    the same relaxation. The problem is not convex: from `u_ref` at every knot instead
    (the nominal's 6.7 m/s^2, outside the box) IPOPT and the iterations end in different
    local optima at 2 of these 6 states."""
    import mpc_reference as ref

    H = 5
    for k in (0, 30, 60):
        s, t, x, env, u_ref = _crowd_state(k)
        ctrl = CBFMPC(s.dynamics, s.cbfs, horizon=H, dt_mpc=0.1, cbf_rows=rows, iterations=10)
        state = ctrl.init(t, x, env)
        for _ in range(6):
            res, state = STEP(ctrl, state, t, x, env, u_ref)
        assert int(res.mpc.status) == 0
        g = env["humans"]
        kw = dict(
            zones=np.asarray(s.sc.obstacles.centers),
            zone_radius=0.5,
            humans=np.asarray(g.positions),
            human_vel=np.asarray(g.velocities),
            human_active=np.asarray(g.active),
            human_radius=0.5,
            env_time=float(env.time),
            alphas=(2.0, 6.0),
            lo=s.sc.input_lo,
            hi=s.sc.input_hi,
            horizon=H,
            dt=0.1,
            rows=rows,
        )
        plan = np.asarray(state.plan)
        U_warm, _ = ref.solve(np.asarray(x), float(t), np.asarray(u_ref), start=plan, **kw)
        np.testing.assert_allclose(plan, U_warm, atol=1e-6)
        # the same cold start as the MPC's: the CBF-QP's command at x held over the horizon
        held = np.tile(np.asarray(cbf_qp(ctrl.constraints(t, x, env), u_ref).u), (H, 1))
        U_cold, sigma = ref.solve(np.asarray(x), float(t), np.asarray(u_ref), start=held, **kw)
        np.testing.assert_allclose(plan, U_cold, atol=1e-4)  # measured: 2e-8 .. 1e-7
        assert float(res.mpc.relaxation) == pytest.approx(max(float(sigma.max()), 0.0), abs=1e-6)


@pytest.mark.slow  # the FS-CBF-MPC's rows compiled twice, ~30 s
@pytest.mark.parametrize("method", ["ellipsoid", "margin"])
def test_the_fs_rows_are_linearised_by_their_derivative(method):
    s, t, x, env, u_ref = _crowd_state(0)
    H = 4
    ctrl = FSCBFMPC(s.dynamics, s.cbfs, horizon=H, dt_mpc=0.1, env_step=s.crowd.step, method=method)
    rows = eqx.filter_jit(lambda c, U: c._fs_rows(t, x, env, U))
    # a plan that keeps U_c open along the horizon (braking, turning a little)
    plan = jnp.tile(jnp.array([-1.0, 0.2]), (H, 1)).reshape(-1)
    _, dphi, ok, V, _ = rows(ctrl, plan)
    assert np.all(np.asarray(ok)) and np.all(np.isfinite(np.asarray(V)))
    eps = 1e-6
    fd = np.stack(
        [
            (np.asarray(rows(ctrl, plan + eps * e)[0]) - np.asarray(rows(ctrl, plan - eps * e)[0]))
            / (2 * eps)
            for e in np.eye(2 * H)
        ],
        axis=1,
    )
    np.testing.assert_allclose(np.asarray(dphi), fd, rtol=1e-5, atol=1e-7)
    # full acceleration at the humans empties U_c from the fourth knot on: the volume's
    # rows drop there (V = 0, EMPTY), the margin's stay, negative
    _, _, ok, V, status = rows(ctrl, jnp.tile(jnp.clip(u_ref, -2.0, 2.0), (H, 1)).reshape(-1))
    ok, V, status = np.asarray(ok), np.asarray(V), np.asarray(status)
    if method == "ellipsoid":
        np.testing.assert_array_equal(status, [0, 0, 0, 1, 1])  # GeometryStatus.EMPTY
        np.testing.assert_array_equal(ok, [True, True, False, False])
        assert np.all(V[3:] == 0.0)
    else:
        assert np.all(ok) and np.all(V[3:] < 0.0)


@pytest.mark.slow  # crowd rollouts of both MPC filters, ~60 s
def test_mpc_filters_in_the_crowd_follow_the_policies():
    s = crowd.build()
    for name in ("cbf-mpc", "fs-cbf-mpc"):
        ctrl = crowd.controller(s, name)
        kw = dict(dt=0.01, steps=150, env=s.env, env_step=s.crowd.step)
        brake = rollout(ctrl, s.nominal, s.x0, on_infeasible="brake", **kw)
        ok = np.asarray(brake.solved)
        assert np.all(np.asarray(brake.applied)[ok] == Applied.FILTER)
        assert np.all(np.asarray(brake.applied)[~ok] == Applied.BRAKE)
        assert np.all(np.asarray(brake.min_slack)[ok] >= -1e-9)
        cold = rollout(
            crowd.controller(s, name, warm_start=False),
            s.nominal,
            s.x0,
            on_infeasible="brake",
            **kw,
        )
        # the same QPs from another start: equal up to the solvers' tolerances (CBF-MPC
        # 4e-14, FS-CBF-MPC 5e-8 by step 90, its volume's 1e-9 gap in the rows), which the
        # carried plan and the closed loop amplify (to 6e-6 by step 150)
        np.testing.assert_allclose(cold.u[:90], brake.u[:90], atol=1e-6)
        np.testing.assert_allclose(cold.u, brake.u, atol=1e-4)
        if name == "fs-cbf-mpc":
            assert np.all(np.asarray(brake.fs.fs_row)[ok])
            assert np.all(np.isfinite(np.asarray(brake.mpc.fs_slack)))


@pytest.mark.slow  # ~8 s
def test_the_first_knot_disposes_what_the_plan_proposes():
    """A relaxed plan never moves the robot outside U_c: where U_c is empty the step is
    INFEASIBLE (and the policy brakes), whatever the plan."""
    dyn = DynamicUnicycle()
    wall = [HOCBF(Halfspace(jnp.array([1.0, 0.0]), 0.0), (1.0, 1.0))]
    ctrl = CBFMPC(dyn, wall, horizon=4, dt_mpc=0.1)
    x0 = jnp.array([1.0, 0.0, jnp.pi, 3.0])  # 3 m/s at 1 m from the wall: U_c empty
    tr = rollout(
        ctrl, lambda t, x, e: jnp.array([-1.0, 0.0]), x0, dt=0.01, steps=5, on_infeasible="brake"
    )
    assert int(tr.status[0]) == StepStatus.INFEASIBLE
    assert int(tr.applied[0]) == Applied.BRAKE
    assert float(tr.mpc.relaxation[0]) > 0.0  # the plan needed its slack


@pytest.mark.slow  # two float32 MPC rollouts compiled, ~10 s
def test_the_mpc_filters_run_in_float32():
    f32 = jnp.float32
    dyn = SingleIntegrator2D()
    cbfs = [HOCBF(Circle(jnp.array([[1.5, 0.3], [3.0, -0.4]], f32), 0.5), 2.0)]
    nominal = lambda t, x, e: jnp.array([1.0, 0.0], f32)  # noqa: E731
    x0 = jnp.zeros(2, f32)
    qp = rollout(CBFQP(dyn, cbfs), nominal, x0, dt=0.05, steps=60)
    one = rollout(CBFMPC(dyn, cbfs, horizon=1, dt_mpc=0.05), nominal, x0, dt=0.05, steps=60)
    assert one.x.dtype == f32
    np.testing.assert_allclose(one.u, qp.u, atol=1e-5)  # measured 1.2e-7
    for ctrl in (CBFMPC(dyn, cbfs, horizon=6), FSCBFMPC(dyn, cbfs, horizon=6)):
        tr = rollout(ctrl, nominal, x0, dt=0.05, steps=60)
        assert tr.x.dtype == f32 and np.all(np.asarray(tr.solved))
        assert np.all(np.asarray(tr.mpc.status) == 0) and float(jnp.min(tr.h)) >= 0.0
        assert float(jnp.min(tr.min_slack)) >= -1e-5
