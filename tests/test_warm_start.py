"""Warm starts (QP working set, LP basis, the LP's ball as the ellipsoid's start) give the
cold path's answers: against the cold solves of the same problems and daqp."""

import daqp
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import cast_floats, random_polytope, random_qp

import fscbf
from fscbf import Polytope, QPStatus, cbf_qp, chebyshev_ball, inscribed_ellipsoid
from fscbf.geometry import GeometryStatus
from fscbf.studies import crowd

# run in a pytest of its own: see tests/helpers.py (run_in_child)
pytestmark = pytest.mark.child_only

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
    with pytest.raises(ValueError, match="`basis` must have shape"):
        chebyshev_ball(P, basis=jnp.zeros(2, jnp.int32))


@pytest.fixture(scope="module")
def walk() -> tuple[list[tuple], fscbf.CompiledStep]:
    """60 states `(t, x, env)` of the crowd scene (dt 0.03), walked with the cold
    FS-CBF-QP's compiled step (no rollout to compile), and that step."""
    ctrl = crowd.controller(SCENE, "fs-cbf-qp", warm_start=False)
    dt, t, x, env = 0.03, jnp.asarray(0.0), SCENE.x0, SCENE.env
    step = fscbf.compile_step(ctrl, t, x, env, SCENE.nominal(t, x, env))
    move = eqx.filter_jit(lambda x, u: x + dt * SCENE.dynamics(x, u))
    env_step = eqx.filter_jit(SCENE.crowd.step)
    states, state = [], step.init
    for _ in range(60):
        states.append((t, x, env))
        res, state = step(state, t, x, env, SCENE.nominal(t, x, env))
        assert int(res.status) == 0
        x, env, t = move(x, res.u), env_step(t, env, x, res.u, dt), t + dt
    return states, step


@pytest.fixture(scope="module")
def rollout(walk: tuple[list[tuple], fscbf.CompiledStep]) -> list[tuple]:
    return walk[0]


@pytest.fixture(scope="module")
def polys(rollout: list[tuple]) -> list[Polytope]:
    """Polytopes `U_c` along the walk: pairs of consecutive steps, every 5th step."""
    ctrl = crowd.controller(SCENE, "fs-cbf-qp")
    rows = eqx.filter_jit(ctrl.constraints)
    return [rows(*rollout[i]) for j in range(0, len(rollout) - 1, 5) for i in (j, j + 1)]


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
    np.testing.assert_allclose(warm.center, cold.center, atol=1e-10)  # unique here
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


def _walk(states: list[tuple], ctrl_cold, ctrl_warm, cold=None):
    """Both filters' compiled steps at the given states, each threading its own state
    (`cold`: the cold filter's compiled step, if at hand)."""
    t, x, env = states[0]
    u_ref = SCENE.nominal(t, x, env)
    cold = cold or fscbf.compile_step(ctrl_cold, t, x, env, u_ref)
    warm = fscbf.compile_step(ctrl_warm, t, x, env, u_ref)
    sc, sw, out = cold.init, warm.init, []
    for t, x, env in states:
        u_ref = SCENE.nominal(t, x, env)
        rc, sc = cold(sc, t, x, env, u_ref)
        rw, sw = warm(sw, t, x, env, u_ref)
        out.append((rc, rw))
    return out


def test_warm_filter_steps_equal_the_cold_ones_along_a_rollout(
    walk: tuple[list[tuple], fscbf.CompiledStep],
) -> None:
    """The FS-CBF-QP (ellipsoid, radius LP) warm-started step by step -- the QP on the
    previous working set, the LP on the previous basis, its ball as the ellipsoid's start
    -- gives the cold pipeline's u, V and Chebyshev radius at every state of a crowd
    rollout (1e-8), in fewer QP iterations and LP pivots; so does the CBF-QP's u."""
    for name in ("fs-cbf-qp", "cbf-qp"):
        warm = crowd.controller(SCENE, name)
        cold = crowd.controller(SCENE, name, warm_start=False)
        assert warm.warm_start and not cold.warm_start
        its = {"cold": 0, "warm": 0}
        states, cold_fs = walk
        for rc, rw in _walk(states, cold, warm, cold_fs if name == "fs-cbf-qp" else None):
            assert int(rw.status) == int(rc.status)
            np.testing.assert_allclose(rw.u, rc.u, atol=1e-8)
            its["cold"] += int(rc.qp.iterations)
            its["warm"] += int(rw.qp.iterations)
            if name == "fs-cbf-qp":
                np.testing.assert_allclose(rw.fs.volume, rc.fs.volume, rtol=1e-8)
                np.testing.assert_allclose(
                    rw.fs.chebyshev_radius, rc.fs.chebyshev_radius, rtol=1e-10
                )
        assert its["warm"] < its["cold"], its


def test_lp_warm_basis_is_taken_and_saves_pivots(polys: list[Polytope]) -> None:
    """The previous step's basis is accepted as a start where it is still primal
    feasible (most steps: far fewer simplex iterations than the cold two-phase start;
    elsewhere the cold start), in float64 and float32."""
    for dtype in (jnp.float64, jnp.float32):
        its = np.array(
            [
                [int(b.iterations) for b in _balls(P1, chebyshev_ball(P0).basis)]
                for P0, P1 in (
                    cast_floats(pair, dtype) for pair in zip(polys[::2], polys[1::2], strict=True)
                )
            ]
        )
        cold, warm = its[:, 0], its[:, 1]
        assert np.mean(warm < cold) >= 0.75 and warm.sum() < 0.5 * cold.sum(), its
        assert np.all(warm <= cold), its


def test_ball_start_verdict_on_unbounded_sets() -> None:
    """Unbounded sets (a strip: finite ball, infinite ellipsoid; a half-plane) get the
    phase-I path's status."""
    # 4 rows (the shape compiled above), the unused ones masked out
    A = jnp.asarray([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])
    strip = Polytope(A, jnp.ones(4), jnp.asarray([True, True, False, False]))
    half = Polytope(A, jnp.ones(4), jnp.asarray([False, False, True, False]))
    for P in (strip, half):
        e1, e2 = _ellipsoids(P, jnp.full(3, -1, jnp.int32))
        assert int(e1.status) == int(e2.status) == GeometryStatus.UNBOUNDED


@pytest.mark.slow
def test_ball_start_in_three_dimensions() -> None:
    """m = 3 (the bounding-box pre-check): the ball-started ellipsoid is phase I's."""
    A, b = random_polytope(np.random.default_rng(3), 3, 12)
    P = Polytope(jnp.asarray(A), jnp.asarray(b))
    e1, e2 = jax.jit(lambda P: (inscribed_ellipsoid(P), inscribed_ellipsoid(P, chebyshev_ball(P))))(
        P
    )
    assert int(e1.status) == int(e2.status) == GeometryStatus.OK
    np.testing.assert_allclose(e2.B, e1.B, atol=1e-8)
    np.testing.assert_allclose(e2.d, e1.d, atol=1e-8)


def test_a_ball_of_another_polytope_cannot_start_outside() -> None:
    """A ball that does not fit (another polytope's) is clamped to the centre's slack:
    the same ellipsoid, or NOT_CONVERGED when the centre is outside -- never a wrong OK."""
    box = Polytope(jnp.asarray([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]), jnp.ones(4))
    ref = inscribed_ellipsoid(box)
    good = chebyshev_ball(box)
    big = eqx.tree_at(lambda b: b.radius, good, jnp.asarray(3.0))
    out = eqx.tree_at(lambda b: b.center, good, jnp.asarray([5.0, 0.0]))
    e_big = inscribed_ellipsoid(box, big)
    assert int(e_big.status) == GeometryStatus.OK
    np.testing.assert_allclose(e_big.B, ref.B, atol=1e-8)
    assert int(inscribed_ellipsoid(box, out).status) == GeometryStatus.NOT_CONVERGED


def test_qp_warm_start_in_float32() -> None:
    """float32: the warm start keeps the cold answer to float32's tolerance."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        A, b, u = random_qp(rng, 3, 12, infeasible=False)
        P = Polytope(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32), jnp.ones(12, bool))
        u = jnp.asarray(u, jnp.float32)
        prev = cbf_qp(P, u).active
        cold, hot = _qp(P, u, prev)
        assert int(hot.status) == int(cold.status)
        if int(cold.status) == QPStatus.SOLVED:
            np.testing.assert_allclose(hot.u, cold.u, atol=1e-4)
