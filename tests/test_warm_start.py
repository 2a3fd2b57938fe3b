"""Warm starts (QP working set, LP basis, the LP's ball as the ellipsoid's start) give the
cold path's answers: against the cold solves of the same problems and daqp."""

import daqp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_polytope, random_qp

import fscbf
from fscbf import Polytope, QPStatus, cbf_qp, chebyshev_ball, inscribed_ellipsoid
from fscbf.geometry import GeometryStatus
from fscbf.studies import crowd

SCENE = crowd.build()


@jax.jit
def _qp(P, u, warm):
    return cbf_qp(P, u), cbf_qp(P, u, warm=warm)


@pytest.mark.parametrize("m", [2, 3])
def test_qp_warm_start_gives_the_cold_answer(m: int) -> None:
    """Each QP warm-started from the active set of a perturbed copy (or from junk sets)
    has the cold answer and status, and daqp's minimiser; the warm start saves steps."""
    rng = np.random.default_rng(m)
    N = 12
    saved, warm_its, cold_its = 0, 0, 0
    for i in range(40):
        A, b, u = random_qp(rng, m, N, infeasible=i % 8 == 0)
        P = Polytope(jnp.asarray(A), jnp.asarray(b), jnp.ones(N, bool))
        near = Polytope(P.A + 1e-3 * rng.normal(size=A.shape), P.b + 1e-3, P.mask)
        prev = cbf_qp(near, jnp.asarray(u)).active
        for warm in (prev, jnp.asarray(rng.random(N) < 0.3), jnp.ones(N, bool)):
            cold, hot = _qp(P, jnp.asarray(u), warm)
            assert int(hot.status) == int(cold.status)
            if int(cold.status) == QPStatus.SOLVED:
                np.testing.assert_allclose(hot.u, cold.u, atol=1e-10)
                x, _, flag, _ = daqp.solve(np.eye(m), -u, A, b)
                assert flag == 1
                np.testing.assert_allclose(hot.u, x, atol=1e-8)
            if warm is prev:
                warm_its += int(hot.iterations)
                cold_its += int(cold.iterations)
                saved += int(hot.iterations) < int(cold.iterations)
    assert warm_its < cold_its and saved > 10


def test_qp_warm_shape_is_checked() -> None:
    P = Polytope(jnp.eye(2), jnp.ones(2))
    with pytest.raises(ValueError, match="`warm` must have shape"):
        cbf_qp(P, jnp.zeros(2), warm=jnp.ones(3, bool))


def _polytopes(k: int = 12) -> list[Polytope]:
    """Polytopes `U_c` along the FS-CBF-QP rollout of the crowd scene, every 5th step."""
    ctrl = crowd.controller(SCENE, "fs-cbf-qp")
    tr = crowd.simulate(SCENE, ctrl, dt=0.03)
    steps = int(tr.steps_run)
    out = []
    for j in range(0, min(steps, 5 * k), 5):
        for i in (j, j + 1):
            env = jax.tree_util.tree_map(lambda a, i=i: a[i], tr.env)
            out.append(ctrl.constraints(tr.t[i], tr.x[i], env))
    return out


@pytest.fixture(scope="module")
def polys() -> list[Polytope]:
    return _polytopes()


@jax.jit
def _balls(P, basis):
    return chebyshev_ball(P), chebyshev_ball(P, basis=basis)


@jax.jit
def _ellipsoids(P, basis):
    return inscribed_ellipsoid(P), inscribed_ellipsoid(P, chebyshev_ball(P, basis=basis))


def test_lp_warm_basis_and_ball_start_give_the_cold_answers(polys: list[Polytope]) -> None:
    """Along a crowd rollout: the LP warm-started from the previous step's basis gives the
    cold radius and centre, and the ellipsoid started from that ball the same B and d as
    the one started by phase I (to 1e-8, the float64 path-following's agreement)."""
    for P0, P1 in zip(polys[::2], polys[1::2], strict=True):
        basis = chebyshev_ball(P0).basis
        cold, warm = _balls(P1, basis)
        assert int(warm.status) == int(cold.status) == GeometryStatus.OK
        np.testing.assert_allclose(warm.radius, cold.radius, rtol=1e-12)
        np.testing.assert_allclose(warm.center, cold.center, atol=1e-10)
        e1, e2 = _ellipsoids(P1, basis)
        assert int(e1.status) == int(e2.status) == GeometryStatus.OK
        np.testing.assert_allclose(e2.B, e1.B, atol=1e-8)
        np.testing.assert_allclose(e2.d, e1.d, atol=1e-8)
        assert int(e2.iterations) < int(e1.iterations)  # phase I's steps are saved


@pytest.mark.parametrize("basis", [[0, 0, 0], [-1, 2, 3], [0, 1, 99], [0, 1, 2]])
def test_invalid_or_foreign_warm_basis_is_ignored(basis: list[int]) -> None:
    """A repeated, negative, out-of-range or merely wrong basis changes nothing."""
    A, b = random_polytope(np.random.default_rng(0), 2, 10)
    P = Polytope(jnp.asarray(A), jnp.asarray(b))
    cold, warm = _balls(P, jnp.asarray(basis, jnp.int32))
    np.testing.assert_allclose(warm.radius, cold.radius, rtol=1e-12)
    assert int(warm.status) == int(cold.status)


@pytest.mark.parametrize(
    ("b", "status"),
    [
        ([1.0, 1.0, -2.0, 1.0], GeometryStatus.EMPTY),  # u0 <= 1 and u0 >= 2
        ([1.0, 1.0, -1.0, 1.0], GeometryStatus.DEGENERATE),  # a segment u0 = 1
        ([1.0, 1.0, 1.0, 1.0], GeometryStatus.OK),
    ],
)
def test_ball_start_keeps_the_verdicts(b: list[float], status: GeometryStatus) -> None:
    """The ball's verdict on empty and thin sets is the ellipsoid's, as phase I's is."""
    A = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    P = Polytope(A, jnp.asarray(b))
    e1, e2 = _ellipsoids(P, jnp.full(3, -1, jnp.int32))
    assert int(e1.status) == int(e2.status) == status


def _walk(ctrl_cold, ctrl_warm, steps: int = 60):
    """Both filters' compiled steps at the states of the cold filter's rollout, each
    threading its own state."""
    tr = crowd.simulate(SCENE, ctrl_cold, dt=0.03)
    at = lambda k: (  # noqa: E731
        tr.t[k],
        tr.x[k],
        jax.tree_util.tree_map(lambda a: a[k], tr.env),
    )
    t, x, env = at(0)
    u_ref = SCENE.nominal(t, x, env)
    cold = fscbf.compile_step(ctrl_cold, t, x, env, u_ref)
    warm = fscbf.compile_step(ctrl_warm, t, x, env, u_ref)
    sc, sw, out = cold.init, warm.init, []
    for k in range(min(steps, int(tr.steps_run))):
        t, x, env = at(k)
        u_ref = SCENE.nominal(t, x, env)
        rc, sc = cold(sc, t, x, env, u_ref)
        rw, sw = warm(sw, t, x, env, u_ref)
        out.append((rc, rw))
    return out


def test_warm_filter_steps_equal_the_cold_ones_along_a_rollout() -> None:
    """The FS-CBF-QP (ellipsoid, radius LP) warm-started step by step gives the cold
    step's u, V and Chebyshev radius at every state of a crowd rollout (1e-8), and so
    does the CBF-QP's u."""
    for name in ("fs-cbf-qp", "cbf-qp"):
        ctrl = crowd.controller(SCENE, name)
        cold = type(ctrl)(
            **{
                **{k: getattr(ctrl, k) for k in ("dynamics", "cbfs")},
                **(
                    {
                        k: getattr(ctrl, k)
                        for k in ("method", "alpha_v", "epsilon", "penalty", "env_rate")
                    }
                    if name == "fs-cbf-qp"
                    else {}
                ),
            },
            warm_start=False,
        )
        assert ctrl.warm_start and not cold.warm_start
        for rc, rw in _walk(cold, ctrl):
            assert int(rw.status) == int(rc.status)
            np.testing.assert_allclose(rw.u, rc.u, atol=1e-8)
            if name == "fs-cbf-qp":
                np.testing.assert_allclose(rw.fs.volume, rc.fs.volume, rtol=1e-8)
                np.testing.assert_allclose(
                    rw.fs.chebyshev_radius, rc.fs.chebyshev_radius, rtol=1e-10
                )
