"""The FS-CBF-QP (paper eq. (12)): its row against finite differences of the volume along
the closed loop (through the humans), and its QP against cvxpy + Clarabel."""

from __future__ import annotations

import functools

import cvxpy as cp
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import scipy_volume

import fscbf
from fscbf import CBFQP, FSCBFQP, GeometryStatus, Group, QPStatus, feasible_polytope, rollout
from fscbf.barriers import HOCBF, Circle
from fscbf.controllers import EstimatedVolume, GivenVolume
from fscbf.dynamics import SingleIntegrator2D
from fscbf.sim import sweep
from fscbf.studies import crowd

SCENE = crowd.build()


@functools.cache
def _states(n: int = 4, steps: int = 60) -> list[tuple[float, jax.Array, object]]:
    """`(t, x, env)` along an FS-CBF-QP rollout of the crowd scene (humans moving); one
    rollout for the whole module."""
    ctrl = crowd.controller(SCENE, "fs-cbf-qp", method="exact", compute_radius=False)
    tr = crowd.simulate(SCENE, ctrl, record=True)  # at the scenario's dt = 0.01
    assert int(tr.steps_run) > steps
    ks = np.linspace(5, steps, n).astype(int)
    envs = tr.env
    return [
        (float(tr.t[k]), tr.x[k], jax.tree_util.tree_map(lambda a, k=k: a[k], envs)) for k in ks
    ]


# compiled once per filter structure (times as arrays: a Python float would be static):
# run eagerly, every small op of a filter step (its while loops, its conds) compiles on
# its own, ~40 s for one test
_step = eqx.filter_jit(lambda ctrl, t, x, env, u: ctrl(t, x, env, u))
_volume = eqx.filter_jit(lambda ctrl, t, x, env: ctrl.volume(t, x, env)[0])
_rate = eqx.filter_jit(lambda ctrl, t, x, env: ctrl.volume_rate(t, x, env))


@eqx.filter_jit
def _shifted(t: float, x: jax.Array, env: object, u: jax.Array, h: float):
    rate = SCENE.crowd.rate(t, env, x)
    env_h = jax.tree_util.tree_map(
        lambda e, r: e + h * r if jnp.issubdtype(e.dtype, jnp.floating) else e, env, rate
    )
    return t + h, x + h * SCENE.dynamics(x, u), env_h


def _along(ctrl: FSCBFQP, t: float, x: jax.Array, env: object, u: jax.Array, h: float) -> float:
    """V at (t + h, x + h xdot, env + h env_rate): the closed loop, first order in h."""
    return float(_volume(ctrl, *_shifted(jnp.asarray(t), x, env, u, jnp.asarray(h))))


@pytest.mark.parametrize(
    "method",
    [
        pytest.param("exact", marks=pytest.mark.slow),
        pytest.param("ellipsoid", marks=pytest.mark.slow),
        pytest.param("chebyshev", marks=pytest.mark.slow),
    ],
)  # 20-40 s each, in `make test-all`; the default tier checks the predicted rate against
# the rollout's volume differences (test_rollout_volume_differences_match_the_predicted_rate)
def test_volume_rate_is_the_derivative_along_the_closed_loop(method: str) -> None:
    ctrl = crowd.controller(SCENE, "fs-cbf-qp", method=method, compute_radius=False)
    rng = np.random.default_rng(0)
    for t, x, env in _states():
        V, status, drift, lgv, _ = _rate(ctrl, jnp.asarray(t), x, env)
        assert int(status) == GeometryStatus.OK
        for u in rng.uniform(-2, 2, (2, 2)):
            u = jnp.asarray(u)
            h = 1e-6
            fd = (_along(ctrl, t, x, env, u, h) - _along(ctrl, t, x, env, u, -h)) / (2 * h)
            pred = float(drift + lgv @ u)
            assert pred == pytest.approx(fd, rel=1e-4, abs=1e-6 * max(1.0, abs(float(V))))


@pytest.mark.slow
def test_humans_motion_enters_the_rate() -> None:
    """Dropping `env_rate` (frozen-velocity humans) changes dV/dt measurably here, so the
    test above does check the chain rule through the crowd."""
    with_rate = crowd.controller(SCENE, "fs-cbf-qp", method="exact", compute_radius=False)
    without = eqx.tree_at(lambda c: c.env_rate, with_rate, None, is_leaf=lambda v: v is None)
    diffs = []
    for t, x, env in _states():
        d1 = _rate(with_rate, jnp.asarray(t), x, env)[2]
        d0 = _rate(without, jnp.asarray(t), x, env)[2]
        diffs.append(abs(float(d1 - d0)) / max(1e-9, abs(float(d1))))
    assert max(diffs) > 1e-3


def test_rollout_volume_differences_match_the_predicted_rate() -> None:
    """(V_{k+1} - V_k) / dt along the recorded FS rollout (Euler robot, semi-implicit
    humans) against the step's predicted dV/dt: first-order agreement at dt = 1e-3."""
    ctrl = crowd.controller(SCENE, "fs-cbf-qp", method="exact", compute_radius=False)
    dt = 1e-3
    tr = rollout(
        ctrl, SCENE.nominal, SCENE.x0, dt=dt, steps=300, env=SCENE.env, env_step=SCENE.crowd.step
    )
    V = np.asarray(tr.fs.volume)
    dv = np.asarray(tr.fs.dh_v)  # linear barrier: dh_V / dt = dV / dt
    assert np.all(np.asarray(tr.solved))
    fd = np.diff(V) / dt
    mid = 0.5 * (dv[:-1] + dv[1:])
    rel = np.abs(fd - mid) / (1 + np.abs(mid))
    # the polygon's active set changes at a few steps, where V is only piecewise smooth
    assert np.quantile(rel, 0.9) < 2e-2, np.quantile(rel, 0.9)


def _fd_row(ctrl: FSCBFQP, t: float, x: jax.Array, env: object) -> tuple[float, np.ndarray]:
    """The FS row's pieces by finite differences only: c = dV/dt at u = 0, L_gV by columns."""
    h = 1e-6
    zero = jnp.zeros(2)
    c = (_along(ctrl, t, x, env, zero, h) - _along(ctrl, t, x, env, zero, -h)) / (2 * h)
    lgv = []
    for j in range(2):
        e = jnp.eye(2)[j]
        lgv.append((_along(ctrl, t, x, env, e, h) - _along(ctrl, t, x, env, e, -h)) / (2 * h) - c)
    return c, np.array(lgv)


@pytest.mark.parametrize(
    "barrier", ["linear", pytest.param("log", marks=pytest.mark.slow)]
)  # log: the same lifted QP with another row, ~7 s
def test_fs_qp_matches_cvxpy_with_finite_difference_row(barrier: str) -> None:
    base = crowd.controller(SCENE, "fs-cbf-qp", method="exact", compute_radius=True)
    ctrl = FSCBFQP(
        SCENE.dynamics,
        SCENE.cbfs,
        method="exact",
        alpha_v=0.8,
        epsilon=0.01,
        penalty=50.0,
        barrier=barrier,
        env_rate=SCENE.crowd.rate,
    )
    for t, x, env in _states():
        u_ref = SCENE.nominal(t, x, env)
        res = _step(ctrl, jnp.asarray(t), x, env, u_ref)
        assert int(res.status) == QPStatus.SOLVED
        P = res.polytope
        A, b = np.asarray(P.A), np.asarray(P.b)
        V = float(_volume(base, jnp.asarray(t), x, env))
        c, lgv = _fd_row(ctrl, t, x, env)
        h = V - 0.01 if barrier == "linear" else np.log(V / 0.01)
        s = 1.0 if barrier == "linear" else 1.0 / V
        u, d = cp.Variable(2), cp.Variable()
        prob = cp.Problem(
            cp.Minimize(cp.sum_squares(u - np.asarray(u_ref)) + 50.0 * d**2),
            [A @ u <= b, s * (c + lgv @ u) >= -0.8 * h + d],
        )
        prob.solve(solver=cp.CLARABEL)
        np.testing.assert_allclose(np.asarray(res.u), u.value, atol=2e-5)
        assert float(res.fs.slack) == pytest.approx(float(d.value), abs=2e-5)
        # the exact area of U_c against scipy's halfspace intersection + convex hull
        assert float(res.fs.volume) == pytest.approx(scipy_volume(A, b), rel=1e-9)
        assert V == pytest.approx(float(res.fs.volume), rel=1e-12)
        # the FS row holds at the solution (the sign convention of eq. (12))
        assert float(res.fs.dh_v) >= -0.8 * float(res.fs.h_v) + float(res.fs.slack) - 1e-7
        assert float(res.fs.chebyshev_radius) > 0


@pytest.mark.slow
def test_infeasible_step_reports_status_and_no_fs_row() -> None:
    ctrl = crowd.controller(SCENE, "fs-cbf-qp", method="ellipsoid")
    x = jnp.array([-1.0, 0.2, 0.0, 2.0])  # fast, with a human placed inside the safe distance
    humans = SCENE.env["humans"]
    env = SCENE.env.replace(
        humans=Group(humans.positions.at[0].set(x[:2] + 0.3), humans.velocities)
    )
    res = _step(ctrl, jnp.asarray(0.0), x, env, jnp.zeros(2))
    assert int(res.status) == QPStatus.INFEASIBLE
    assert not bool(res.fs.fs_row)
    assert float(res.fs.chebyshev_radius) < 0
    assert int(res.fs.volume_status) == GeometryStatus.EMPTY
    assert np.all(np.isfinite(np.asarray(res.u)))


@pytest.mark.slow  # a 234-step sweep and three rollouts, ~25 s (sweeps: test_sweep.py)
def test_fs_sweep_over_gains_matches_single_rollouts_and_records_fs() -> None:
    scene = crowd.build(SCENE.sc.replace(dt=0.03))  # both runs on the same scene
    ctrl = crowd.controller(scene, "fs-cbf-qp", method="exact", compute_radius=False)
    spec = scene.sc.table1.scenes[0]
    table = crowd.table1_draws(spec, 3, seed=1)
    out = sweep(crowd.one_run, crowd.batch(scene, ctrl), table, horizon=7.0)
    assert out.T.shape == (3,) and table.seed == 1 and table.stream == (spec.scene,)
    for i in range(3):
        p = table.row(i)
        x0 = scene.x0.at[0].set(p["px"]).at[1].set(p["py"]).at[3].set(p["v"])
        tr = crowd.simulate(scene, ctrl, x0=x0, k_x=p["k_x"], k_v=p["k_v"], record=False)
        assert min(float(tr.run_time), 7.0) == pytest.approx(out.T[i])
        assert tr.fs.volume.shape == (234,)  # ceil(7 / 0.03) steps cover the horizon


def test_bad_arguments_are_named() -> None:
    d, c = SCENE.dynamics, SCENE.cbfs
    with pytest.raises(ValueError, match="monte_carlo"):
        FSCBFQP(d, c, method="monte_carlo")
    with pytest.raises(ValueError, match="method"):
        FSCBFQP(d, c, method="volume")
    with pytest.raises(ValueError, match="barrier"):
        FSCBFQP(d, c, barrier="exp")
    with pytest.raises(ValueError, match="alpha_v"):
        FSCBFQP(d, c, alpha_v=0.0)
    with pytest.raises(ValueError, match="epsilon"):
        FSCBFQP(d, c, barrier="log", epsilon=0.0)
    with pytest.raises(ValueError, match="epsilon"):
        FSCBFQP(d, c, epsilon=-0.1)
    assert float(FSCBFQP(d, c, epsilon=0.0).epsilon) == 0.0  # the paper's V_c = V
    with pytest.raises(ValueError, match="penalty"):
        FSCBFQP(d, c, penalty=-1.0)
    with pytest.raises(TypeError, match="env_rate"):
        FSCBFQP(d, c, env_rate=3)
    with pytest.raises(TypeError, match="`fs_cbf`"):
        FSCBFQP(d, c, fs_cbf=3)
    with pytest.raises(TypeError, match="cbfs"):
        FSCBFQP(d, [1.0])
    # one family of 4 zones and one of 5 humans: 9 CBF rows over the 4 bound rows
    P = CBFQP(d, c).constraints(0.0, SCENE.x0, SCENE.env)
    assert P.A.shape == (13, 2) and bool(P.mask.all())


@eqx.filter_jit
def _two_steps(ctrl: FSCBFQP, t: jax.Array, x: jax.Array, u_ref: jax.Array):
    """A cold step and the warm one after it (on the first's active rows)."""
    cold, state = ctrl.step(ctrl.init(t, x), t, x, None, u_ref)
    return cold, ctrl.step(state, t, x, None, u_ref)[0]


@pytest.mark.slow  # ~11 s: four filter steps to compile; every FS test takes the estimator path
def test_a_given_vc_and_an_estimator_are_one_volume_source() -> None:
    """Both volume sources go through the filter's one path: a given `V_c` equal to the
    exact area of `U_c` (moving discs: its row has a time derivative) gives the steps of
    `method="exact"`, cold and warm, where the FS row binds."""
    d = SingleIntegrator2D()
    discs = Circle(
        jnp.array([[0.8, 0.3], [-0.2, 0.9]]),
        jnp.array([0.5, 0.4]),
        velocity=jnp.array([[-0.3, 0.1], [0.2, -0.2]]),
    )
    c = (HOCBF(discs, 1.0),)

    def area(t, x, env):
        return fscbf.volume(feasible_polytope(d, c, t, x, env), "exact")

    kw = dict(alpha_v=2.0, epsilon=1.04, compute_radius=False)
    by_method = FSCBFQP(d, c, method="exact", **kw)
    given = FSCBFQP(d, c, fs_cbf=area, **kw)
    assert isinstance(by_method.volume_source, EstimatedVolume)
    assert isinstance(given.volume_source, GivenVolume)
    assert (by_method.method, given.method) == ("exact", "fs_cbf")
    assert by_method.fs_cbf is None and given.fs_cbf is given.volume_source.barrier
    assert given.volume_source.signed and not by_method.volume_source.signed
    assert not by_method.volume_source.takes_ball
    assert FSCBFQP(d, c).volume_source.takes_ball  # the ellipsoid: the registry says so
    t, x, u_ref = jnp.asarray(0.1), jnp.array([0.0, 0.1]), jnp.array([1.0, 0.6])
    for a, b in zip(
        _two_steps(by_method, t, x, u_ref), _two_steps(given, t, x, u_ref), strict=True
    ):
        assert bool(a.fs.fs_row) and bool(b.fs.fs_row)
        assert int(a.fs.volume_status) == int(b.fs.volume_status) == GeometryStatus.OK
        for name in ("volume", "h_v", "dh_v", "slack", "fs_multiplier"):
            va, vb = float(getattr(a.fs, name)), float(getattr(b.fs, name))
            assert vb == pytest.approx(va, rel=1e-12, abs=1e-12), name
        np.testing.assert_allclose(np.asarray(b.u), np.asarray(a.u), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(np.asarray(b.qp.active), np.asarray(a.qp.active))
        assert bool(a.fs.fs_active) and float(a.fs.fs_multiplier) > 0.1  # the FS row binds


@pytest.mark.slow
def test_lifted_qp_is_projected_onto_the_rows_of_u_c() -> None:
    """`FilterResult.qp` of the FS-CBF-QP describes the N rows of U_c and `fs` the FS row:
    together they satisfy the KKT conditions of eq. (12) in u (stationarity with the FS
    row's multiplier, complementary slackness, dual feasibility)."""
    ctrl = crowd.controller(SCENE, "fs-cbf-qp", method="exact", compute_radius=False)
    for t, x, env in _states():
        u_ref = SCENE.nominal(t, x, env)
        res = _step(ctrl, jnp.asarray(t), x, env, u_ref)
        P, qp = res.polytope, res.qp
        assert qp.active.shape == qp.multipliers.shape == (P.A.shape[0],)
        assert bool(res.fs.fs_row)
        _, _, _, lgv, _ = _rate(ctrl, jnp.asarray(t), x, env)
        lam, mu = np.asarray(qp.multipliers), float(res.fs.fs_multiplier)
        A, b, u = np.asarray(P.A), np.asarray(P.b), np.asarray(res.u)
        grad = (u - np.asarray(u_ref)) + A.T @ lam + mu * (-np.asarray(lgv))
        np.testing.assert_allclose(grad, 0.0, atol=1e-9)
        assert np.all(lam >= -1e-12) and mu >= -1e-12
        # complementary slackness: rows with a multiplier are tight (to the QP's 1e-9)
        np.testing.assert_allclose((b - A @ u)[lam > 1e-9], 0.0, atol=1e-8)
        assert (mu > 1e-9) <= bool(res.fs.fs_active)
        np.testing.assert_array_equal(np.asarray(qp.active) & (lam > 1e-9), lam > 1e-9)
