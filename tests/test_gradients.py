"""Differentiable end to end: the QP, the volume estimators and rollouts, in forward and
reverse mode, against central finite differences (float64), cvxpylayers and each other."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fscbf
from fscbf.barriers import Circle
from fscbf.nominal import UnicycleToGoal

# ---------------------------------------------------------------------------- the QP


def _random_qps(seed: int, count: int, N: int, m: int) -> tuple[np.ndarray, ...]:
    """`count` random strictly convex QPs with `N` rows around the origin (nonempty), with
    a general `H` and `c` (helpers.random_qp gives the CBF-QP's identity objective)."""
    rng = np.random.default_rng(seed)
    R = rng.normal(size=(count, m, m))
    H = np.einsum("kij,klj->kil", R, R) + 0.5 * np.eye(m)
    c = 2.0 * rng.normal(size=(count, m))
    A = rng.normal(size=(count, N, m))
    b = rng.uniform(0.1, 1.0, size=(count, N))
    return H, c, A, b


def _directions(seed: int, H: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray):
    rng = np.random.default_rng(seed + 1)
    dH = rng.normal(size=H.shape)
    return (
        0.5 * (dH + np.swapaxes(dH, 1, 2)),
        rng.normal(size=c.shape),
        rng.normal(size=A.shape),
        rng.normal(size=b.shape),
    )


def _u(H, c, A, b):
    return fscbf.solve_qp(H, c, fscbf.Polytope(A, b)).u


@pytest.mark.parametrize("m", [2, pytest.param(3, marks=pytest.mark.slow)])  # m = 3: test-all
def test_qp_jvp_and_vjp_against_central_differences(m: int) -> None:
    """500 random QPs in all (250 per m): JVPs and VJPs of `u*` in random directions of
    `(H, c, A, b)` against central differences, on the QPs away from an active-set change
    (the same active set at +-h, multipliers and slacks > 1e-6), to 1e-6 relative."""
    count, N, h = 250, 8, 1e-6
    H, c, A, b = _random_qps(m, count, N, m)
    dH, dc, dA, db = _directions(m, H, c, A, b)
    solve = jax.vmap(lambda *a: fscbf.solve_qp(a[0], a[1], fscbf.Polytope(a[2], a[3])))
    res = solve(H, c, A, b)
    plus, minus = (solve(H + s * dH, c + s * dc, A + s * dA, b + s * db) for s in (h, -h))
    slack = b - np.einsum("kij,kj->ki", A, res.u)
    margin = np.where(res.active, res.multipliers, slack).min(axis=1)
    same = np.all(plus.active == res.active, axis=1) & np.all(minus.active == res.active, axis=1)
    use = (res.status == 0) & (margin > 1e-6) & same
    assert use.sum() > 0.8 * count, use.sum()  # most random QPs are away from a change
    fd = (plus.u - minus.u) / (2 * h)
    _, jvp = jax.vmap(lambda *a: jax.jvp(_u, a[:4], a[4:]))(H, c, A, b, dH, dc, dA, db)
    scale = 1.0 + np.abs(fd).max(axis=1, keepdims=True)
    np.testing.assert_array_less(np.abs(np.asarray(jvp) - fd)[use] / scale[use], 1e-6)
    # reverse mode: <w, J d> through the VJP, against the same differences
    w = np.random.default_rng(7).normal(size=(count, m))
    cot = jax.vmap(lambda w_, *a: jax.vjp(_u, *a)[1](w_))(w, H, c, A, b)
    dirs = (dH, dc, dA, db)
    back = sum(
        (np.asarray(g) * d).reshape(count, -1).sum(axis=1) for g, d in zip(cot, dirs, strict=True)
    )
    ref = np.einsum("ki,ki->k", w, fd)
    err = np.abs(back - ref) / (1.0 + np.abs(w).sum(axis=1) * scale[:, 0])
    np.testing.assert_array_less(err[use], 1e-6)
    # the multipliers are differentiated on the same working set
    lam = jax.vmap(
        lambda *a: jax.jvp(
            lambda H_, c_, A_, b_: fscbf.solve_qp(H_, c_, fscbf.Polytope(A_, b_)).multipliers,
            a[:4],
            a[4:],
        )[1]
    )(H, c, A, b, dH, dc, dA, db)
    fd_lam = (plus.multipliers - minus.multipliers) / (2 * h)
    lscale = 1.0 + np.abs(fd_lam).max(axis=1, keepdims=True)
    np.testing.assert_array_less(np.abs(np.asarray(lam) - fd_lam)[use] / lscale[use], 1e-6)


def test_cbf_qp_gradient_in_u_ref_and_rows() -> None:
    """`cbf_qp` (the identity path) in forward and reverse mode: one active row, so
    `u* = u_ref - a (a u_ref - b) / |a|^2`, whose Jacobian is known in closed form."""
    a, b0 = jnp.array([[1.0, 2.0]]), jnp.array([0.5])
    u_ref = jnp.array([1.0, 1.0])
    P = fscbf.Polytope(a, b0)
    J = jax.jacrev(lambda u: fscbf.cbf_qp(P, u).u)(u_ref)
    n = a[0] / jnp.linalg.norm(a[0])
    np.testing.assert_allclose(J, jnp.eye(2) - jnp.outer(n, n), atol=1e-14)
    gb = jax.grad(lambda bb: jnp.sum(fscbf.cbf_qp(fscbf.Polytope(a, bb), u_ref).u))(b0)
    np.testing.assert_allclose(gb, [jnp.sum(a[0]) / jnp.sum(a[0] ** 2)], rtol=1e-14)
    Jf = jax.jacfwd(lambda u: fscbf.cbf_qp(P, u).u)(u_ref)
    np.testing.assert_allclose(Jf, J, atol=1e-14)


def test_an_infeasible_qp_has_zero_gradient_and_says_so() -> None:
    A = jnp.array([[1.0, 0.0], [-1.0, 0.0]])
    b = jnp.array([-1.0, -1.0])  # x <= -1 and x >= 1
    res = fscbf.cbf_qp(fscbf.Polytope(A, b), jnp.zeros(2))
    assert res.status == fscbf.QPStatus.INFEASIBLE
    g = jax.grad(lambda bb: jnp.sum(fscbf.cbf_qp(fscbf.Polytope(A, bb), jnp.ones(2)).u))(b)
    assert np.all(np.asarray(g) == 0.0)


@pytest.mark.slow  # cvxpylayers + diffcp: installed by `make test-all`; ~20 s
def test_qp_gradient_matches_cvxpylayers() -> None:
    """The VJP of `u*` against cvxpylayers' (diffcp, tight tolerances) on random QPs."""
    cp = pytest.importorskip("cvxpy")
    layers = pytest.importorskip("cvxpylayers.jax")
    rng = np.random.default_rng(3)
    m, N = 3, 8
    u = cp.Variable(m)
    Lp, cpar, Ap, bp = cp.Parameter((m, m)), cp.Parameter(m), cp.Parameter((N, m)), cp.Parameter(N)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(Lp @ u) + cpar @ u), [Ap @ u <= bp])
    layer = layers.CvxpyLayer(prob, parameters=[Lp, cpar, Ap, bp], variables=[u])
    checked = 0
    for _ in range(20):
        R = rng.normal(size=(m, m)) + 2.0 * np.eye(m)
        L = np.linalg.cholesky(R @ R.T)
        c, A, b = 2.0 * rng.normal(size=m), rng.normal(size=(N, m)), rng.uniform(0.1, 1, N)
        res = fscbf.solve_qp(jnp.asarray(L @ L.T), jnp.asarray(c), fscbf.Polytope(A, b))
        slack = b - A @ np.asarray(res.u)
        if np.min(np.where(res.active, res.multipliers, slack)) < 1e-4:
            continue  # near an active-set change: no unique derivative to compare
        w = rng.normal(size=m)

        def theirs(c_, A_, b_, L=L, w=w):
            (sol,) = layer(
                jnp.asarray(L.T), c_, A_, b_, solver_args={"eps": 1e-12, "max_iters": 100000}
            )
            return jnp.dot(sol, w)

        def ours(c_, A_, b_, L=L, w=w):
            return jnp.dot(fscbf.solve_qp(jnp.asarray(L @ L.T), c_, fscbf.Polytope(A_, b_)).u, w)

        args = (jnp.asarray(c), jnp.asarray(A), jnp.asarray(b))
        g_ref = jax.grad(theirs, argnums=(0, 1, 2))(*args)
        g = jax.grad(ours, argnums=(0, 1, 2))(*args)
        for x, y in zip(g, g_ref, strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
        checked += 1
    assert checked >= 10


# ---------------------------------------------------------------------- the estimators


def _polygon(seed: int, m: int, N: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """A random bounded polytope around the origin: `N` random unit-ish normals (no box,
    unlike helpers.random_polytope: two opposite box rows can make the Chebyshev centre
    non-unique, where its derivative is one-sided)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(N, m))
    a = a / np.linalg.norm(a, axis=1, keepdims=True) * rng.uniform(0.7, 1.3, (N, 1))
    return jnp.asarray(a), jnp.asarray(rng.uniform(0.6, 1.4, N))


ESTIMATORS = [  # ~3-30 s each (cold): six compiled transforms of the estimator
    ("exact", 2, {}),
    pytest.param("chebyshev", 2, {}, marks=pytest.mark.slow),
    pytest.param("ellipsoid", 2, {}, marks=pytest.mark.slow),
    pytest.param(
        "smooth",
        2,
        {"box": fscbf.Box(-4.0 * jnp.ones(2), 4.0 * jnp.ones(2))},
        marks=pytest.mark.slow,
    ),
    pytest.param("exact", 3, {}, marks=pytest.mark.slow),
    pytest.param("chebyshev", 3, {}, marks=pytest.mark.slow),
    pytest.param("ellipsoid", 3, {}, marks=pytest.mark.slow),
]


@pytest.mark.parametrize(("method", "m", "opts"), ESTIMATORS)
def test_estimator_first_and_second_derivatives(method: str, m: int, opts: dict) -> None:
    """JVP against VJP (the adjoint identity), both against central differences, and the
    second derivative (forward over reverse and reverse over reverse, the FS-CBF-QP's
    row holds grad V) against central differences of the gradient."""
    A, b = _polygon(11 + m, m, 9 if m == 3 else 7)
    rng = np.random.default_rng(5)
    dA, db = jnp.asarray(rng.normal(size=A.shape)), jnp.asarray(rng.normal(size=b.shape))

    def V(A_, b_):
        return fscbf.volume(fscbf.Polytope(A_, b_), method, **opts)

    assert fscbf.volume_result(fscbf.Polytope(A, b), method, **opts).status == 0
    _, tangent = jax.jvp(V, (A, b), (dA, db))
    gA, gb = jax.grad(V, argnums=(0, 1))(A, b)
    adjoint = jnp.sum(gA * dA) + jnp.sum(gb * db)
    np.testing.assert_allclose(tangent, adjoint, rtol=1e-12)
    h = 1e-5
    fd = (V(A + h * dA, b + h * db) - V(A - h * dA, b - h * db)) / (2 * h)
    np.testing.assert_allclose(tangent, fd, rtol=1e-6)

    def grad_b(A_, b_):
        return jax.grad(V, argnums=1)(A_, b_)

    _, hvp = jax.jvp(grad_b, (A, b), (dA, db))  # forward over reverse
    fd2 = (grad_b(A + h * dA, b + h * db) - grad_b(A - h * dA, b - h * db)) / (2 * h)
    scale = 1.0 + float(jnp.max(jnp.abs(fd2)))
    assert float(jnp.max(jnp.abs(hvp - fd2))) / scale < 1e-5
    w = jnp.asarray(rng.normal(size=b.shape))
    rr = jax.grad(lambda A_, b_: jnp.sum(grad_b(A_, b_) * w), argnums=(0, 1))(A, b)
    back = jnp.sum(rr[0] * dA) + jnp.sum(rr[1] * db)  # reverse over reverse, <w, H d>
    # the ellipsoid's implicit derivative is of the barrier centre at t ~ 1e10, where the
    # cone slacks q_i ~ 1/t carry a relative round-off of ~1e-6 (a difference of O(1)
    # terms): its second derivatives' two modes agree to 2e-5..1.1e-4 (seen), not round-off
    tol = 5e-4 if method == "ellipsoid" else 1e-8
    np.testing.assert_allclose(back, jnp.sum(w * hvp), rtol=tol, atol=1e-10)


def test_monte_carlo_refuses_to_be_differentiated() -> None:
    A, b = _polygon(1, 2, 6)
    key = jax.random.key(0)

    def V(b_):
        return fscbf.volume(fscbf.Polytope(A, b_), "monte_carlo", key=key)

    assert float(V(b)) > 0  # the value itself is fine
    for diff in (jax.grad(V), lambda b_: jax.jvp(V, (b_,), (jnp.ones_like(b_),))):
        with pytest.raises(ValueError, match=r"monte_carlo.*zero almost everywhere"):
            diff(b)
    # stop_gradient says a zero derivative is wanted: then it is one
    g = jax.grad(lambda b_: fscbf.volume(jax.lax.stop_gradient(fscbf.Polytope(A, b_)),
                                         "monte_carlo", key=key))(b)  # fmt: skip
    assert np.all(np.asarray(g) == 0.0)


# ---------------------------------------------------------------------------- rollouts

ROBOT = fscbf.dynamics.DynamicUnicycle(input_set=fscbf.Box(-2.0 * jnp.ones(2), 2.0 * jnp.ones(2)))
ZONES = jnp.array([[2.0, 0.7], [2.0, -0.7], [3.5, 0.3], [1.0, -1.2]])
X0 = jnp.array([0.0, 0.05, 0.0, 1.0])


def _scene_loss(theta: jnp.ndarray, name: str, steps: int = 40, **kw: object) -> jnp.ndarray:
    """A smooth function of a whole trajectory and every kind of parameter: gains
    `alpha_1, alpha_2`, the FS row's `alpha_v`, the zones' radius, the nominal `k_v`, the
    input bound and the initial state."""
    a1, a2, av, radius, k_v, u_max, y0 = theta
    dt = theta.dtype  # the scene in theta's precision (float32 or float64)
    cbf = fscbf.HOCBF(Circle(ZONES.astype(dt), radius), (a1, a2))
    robot = fscbf.dynamics.DynamicUnicycle(
        input_set=fscbf.Box(-u_max * jnp.ones(2), u_max * jnp.ones(2))
    )
    if name == "cbf-qp":
        filt = fscbf.CBFQP(robot, [cbf])
    else:
        filt = fscbf.FSCBFQP(robot, [cbf], method=name, alpha_v=av)
    nominal = UnicycleToGoal(jnp.array([5.0, 0.0], dt), k_omega=2.0, k_x=1.0, k_v=k_v)
    tr = fscbf.rollout(filt, nominal, X0.astype(dt).at[1].set(y0), dt=0.02, steps=steps, **kw)
    # (+ the FS filter's Chebyshev margins; NaN, so nothing, for the CBF-QP)
    margin = jnp.nansum(tr.fs.chebyshev_radius) * 1e-2
    return jnp.sum(tr.x[-1]) + jnp.mean(tr.h) + jnp.sum(tr.u**2) * 1e-2 + margin


THETA = jnp.array([2.0, 6.0, 1.0, 0.5, 2.0, 2.0, 0.05])


def _check_rollout_gradient(name: str, steps: int = 40, forward: bool = True, **kw: object) -> None:
    loss = jax.jit(lambda th: _scene_loss(th, name, steps, **kw))
    g = jax.jit(jax.grad(lambda th: _scene_loss(th, name, steps, **kw)))(THETA)
    if forward:
        J = jax.jit(jax.jacfwd(lambda th: _scene_loss(th, name, steps, **kw)))(THETA)
        np.testing.assert_allclose(g, J, rtol=1e-5, atol=1e-9)
    h = 1e-6
    eye = jnp.eye(THETA.shape[0])
    fd = jnp.stack([(loss(THETA + h * e) - loss(THETA - h * e)) / (2 * h) for e in eye])
    if name == "cbf-qp":
        assert float(g[2]) == 0.0  # alpha_v is not a parameter of the CBF-QP
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


@pytest.mark.slow  # a 200-step rollout's gradient compiled, ~11 s
def test_cbf_qp_rollout_gradient() -> None:
    """grad = jacfwd = central differences of a CBF-QP rollout's loss, with respect to
    gains, a radius, a nominal gain, an input bound and the initial state."""
    _check_rollout_gradient("cbf-qp")


@pytest.mark.slow  # ~30-60 s each: reverse and forward passes through V's second derivative
@pytest.mark.parametrize("method", ["chebyshev", "exact", "ellipsoid"])
def test_fs_cbf_qp_rollout_gradient(method: str) -> None:
    """The same for the FS-CBF-QP, whose row holds grad V: its gradient needs V's
    second derivatives (forward over reverse and reverse over reverse)."""
    _check_rollout_gradient(method)


@pytest.mark.slow  # the FS-CBF-QP step's gradient compiled, ~14 s
def test_fs_cbf_qp_step_gradient_against_differences() -> None:
    """The default tier's FS-CBF-QP check: the Jacobian (reverse mode) of one step's `u` in
    `alpha_V` and the state, where the FS row binds (its row holds grad V: the exact
    area's second derivative), against central differences."""
    discs = Circle(
        jnp.array([[0.8, 0.3], [-0.2, 0.9]]),
        jnp.array([0.5, 0.4]),
        velocity=jnp.array([[-0.3, 0.1], [0.2, -0.2]]),
    )
    dyn = fscbf.dynamics.SingleIntegrator2D()
    t, u_ref = jnp.asarray(0.1), jnp.array([1.0, 0.6])

    def result(theta: jax.Array) -> fscbf.FilterResult:
        filt = fscbf.FSCBFQP(
            dyn, (fscbf.HOCBF(discs, 1.0),), method="exact", alpha_v=theta[0],
            epsilon=1.04, compute_radius=False,
        )  # fmt: skip
        return filt(t, theta[1:], None, u_ref)

    theta = jnp.array([2.0, 0.0, 0.1])
    step = jax.jit(result)  # one program for the step and its differences
    res = step(theta)
    assert fscbf.StepStatus(int(res.status)) == fscbf.StepStatus.SOLVED
    assert bool(res.fs.fs_active) and float(res.fs.fs_multiplier) > 0.1  # the FS row binds
    J = jax.jit(jax.jacrev(lambda th: result(th).u))(theta)
    h, eye = 1e-6, jnp.eye(3)
    fd = [(step(theta + h * e).u - step(theta - h * e).u) / (2 * h) for e in eye]
    fd = jnp.stack(fd, axis=1)
    assert float(jnp.max(jnp.abs(J[:, 0]))) > 1e-3  # alpha_V moves u
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-7)


@pytest.mark.slow  # ~20-28 s; the default tier checks one step (above)
def test_fs_cbf_qp_rollout_gradient_against_differences() -> None:
    """The quickest FS-CBF-QP rollout check: `grad` (reverse over the volume's reverse
    pass) of a Chebyshev FS rollout against central differences."""
    _check_rollout_gradient("chebyshev", steps=20, forward=False)


@pytest.mark.parametrize(
    "policy",
    [
        pytest.param("stop", marks=pytest.mark.slow),  # ~15-20 s each
        pytest.param("brake", marks=pytest.mark.slow),
        pytest.param("hold", marks=pytest.mark.slow),
    ],
)
def test_rollout_gradient_through_infeasible_steps(policy: str) -> None:
    """A rollout that turns infeasible (a wall of discs across the path, tight input
    bounds): `grad` is finite and equals `jacfwd` and central differences under each
    policy (the first failed step is the same at +-h: a smooth segment)."""
    wall = jnp.stack([jnp.full(9, 1.2), jnp.linspace(-1.6, 1.6, 9)], axis=1)
    robot = fscbf.dynamics.DynamicUnicycle(input_set=fscbf.Box(-jnp.ones(2), jnp.ones(2)))

    def loss(theta: jnp.ndarray) -> jnp.ndarray:
        cbf = fscbf.HOCBF(Circle(wall, 0.35), (theta[0], theta[1]))
        nominal = UnicycleToGoal(jnp.array([5.0, 0.0]), k_omega=2.0, k_x=1.0, k_v=theta[2])
        tr = fscbf.rollout(fscbf.CBFQP(robot, [cbf]), nominal, X0.at[3].set(1.5), dt=0.02,
                           steps=60, on_infeasible=policy)  # fmt: skip
        return jnp.sum(tr.x[-1, :2]) + jnp.sum(jnp.where(tr.solved[:, None], tr.u, 0.0) ** 2)

    theta = jnp.array([3.0, 3.0, 2.0])
    tr_status = fscbf.rollout(
        fscbf.CBFQP(robot, [fscbf.HOCBF(Circle(wall, 0.35), (3.0, 3.0))]),
        UnicycleToGoal(jnp.array([5.0, 0.0]), k_omega=2.0, k_x=1.0, k_v=2.0),
        X0.at[3].set(1.5), dt=0.02, steps=60, on_infeasible=policy,
    ).status  # fmt: skip
    assert np.any(np.asarray(tr_status) == fscbf.StepStatus.INFEASIBLE)
    g = jax.jit(jax.grad(loss))(theta)
    J = jax.jit(jax.jacfwd(loss))(theta)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(g, J, rtol=1e-6, atol=1e-9)
    h, f = 1e-6, jax.jit(loss)
    fd = jnp.stack([(f(theta + h * e) - f(theta - h * e)) / (2 * h) for e in jnp.eye(3)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


@pytest.mark.slow  # ~25 s: three compiled reverse passes
def test_checkpointed_rollout_gives_the_same_gradient() -> None:
    """Rematerialisation per step and per block (with a remainder) changes nothing."""
    grads = [
        jax.jit(jax.grad(lambda th, k=k: _scene_loss(th, "cbf-qp", 30, checkpoint=k)))(THETA)
        for k in (None, 1, 7)
    ]
    for g in grads[1:]:
        np.testing.assert_allclose(g, grads[0], rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="checkpoint"):
        _scene_loss(THETA, "cbf-qp", 30, checkpoint=0)


@pytest.mark.slow  # ~13 s: three compiled rollouts
def test_vmap_over_gains_matches_separately_built_filters() -> None:
    """One compiled rollout vmapped over `alpha_1` gives each separately built filter's
    (Python-number gains, compiled apart) trajectory."""
    nominal = UnicycleToGoal(jnp.array([5.0, 0.0]), k_omega=2.0, k_x=1.0, k_v=2.0)

    def run(a1):
        filt = fscbf.CBFQP(ROBOT, [fscbf.HOCBF(Circle(ZONES, 0.5), (a1, 6.0))])
        return fscbf.rollout(filt, nominal, X0, dt=0.02, steps=40)

    gains = [1.5, 3.0]
    batch = jax.vmap(run)(jnp.asarray(gains))
    for i, a1 in enumerate(gains):
        one = run(a1)
        for x, y in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(batch),
                        strict=True):  # fmt: skip
            np.testing.assert_allclose(np.asarray(y)[i], np.asarray(x), rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # ~10 s
def test_a_mean_over_a_vmapped_batch_is_differentiable() -> None:
    """`grad` of a batch mean (what a sweep computes) equals the mean of the runs' grads."""
    y0s = jnp.array([0.0, 0.05, -0.1])

    def mean_loss(theta: jnp.ndarray) -> jnp.ndarray:
        return jnp.mean(jax.vmap(lambda y: _scene_loss(theta.at[6].set(y), "cbf-qp", 30))(y0s))

    g = jax.jit(jax.grad(mean_loss))(THETA)
    each = [jax.jit(jax.grad(lambda th: _scene_loss(th, "cbf-qp", 30)))(THETA.at[6].set(y))
            for y in y0s]  # fmt: skip
    each = [e.at[6].set(0.0) for e in each]
    np.testing.assert_allclose(g.at[6].set(0.0), sum(each) / 3, rtol=1e-10, atol=1e-12)


def test_gains_are_data_and_still_validated_when_concrete() -> None:
    cbf = fscbf.HOCBF(Circle(ZONES, 0.5), (jnp.asarray(2.0), 6.0))
    assert isinstance(cbf.alphas[0].gain, jax.Array)  # a leaf: one compile for every value
    # a Python number is a weakly typed leaf too (it takes the rows' dtype)
    assert isinstance(cbf.alphas[1].gain, jax.Array) and cbf.alphas[1].gain.weak_type
    assert cbf.alphas[1].gain == 6.0
    with pytest.raises(ValueError, match="gain` must be > 0"):
        fscbf.HOCBF(Circle(ZONES, 0.5), (jnp.asarray(-1.0), 6.0))
    with pytest.raises(TypeError, match=r"alphas\[0\]` as an array must be a real scalar"):
        fscbf.HOCBF(Circle(ZONES, 0.5), (jnp.ones(2), 6.0))
    # under tracing the check is skipped, and the traced gain is the one used
    rows = jax.jit(lambda a: fscbf.HOCBF(Circle(ZONES, 0.5), (a, 6.0)).rows(ROBOT, 0.0, X0, None).b)
    np.testing.assert_allclose(
        rows(2.0), fscbf.HOCBF(Circle(ZONES, 0.5), (2.0, 6.0)).rows(ROBOT, 0.0, X0, None).b
    )
    # a float64 gain does not promote a float32 row
    h32 = jnp.float32(0.5)
    assert fscbf.barriers.Linear(jnp.asarray(2.0, jnp.float64))(h32).dtype == jnp.float32


def test_rollout_checks_still_run_with_traced_gains() -> None:
    """A wrong HOCBF degree is caught inside an outer `jit` over the gains (the barrier's
    own parameters concrete), before anything is compiled."""
    zones = Circle(ZONES, 0.5)
    nominal = UnicycleToGoal(jnp.array([5.0, 0.0]), k_omega=2.0, k_x=1.0, k_v=2.0)

    def run(a1: jnp.ndarray) -> jnp.ndarray:
        filt = fscbf.CBFQP(ROBOT, [fscbf.HOCBF(zones, (a1,))])  # degree 1: the barrier's is 2
        return fscbf.rollout(filt, nominal, X0, dt=0.02, steps=5).x

    with pytest.raises(ValueError, match="relative degree 2"):
        jax.jit(run)(2.0)


@pytest.mark.slow  # the float32 variant of the checks above (~15 s cold)
def test_gradients_in_float32() -> None:
    """JAX's default precision: the QP's JVP and the exact and Chebyshev volumes' first and
    second derivatives in float32 against float64's, on the same instances."""
    H, c, A, b = _random_qps(9, 100, 8, 2)
    dH, dc, dA, db = _directions(9, H, c, A, b)

    @jax.jit
    def both(*args):
        res = jax.vmap(lambda *a: fscbf.solve_qp(a[0], a[1], fscbf.Polytope(a[2], a[3])))(*args[:4])
        return res, jax.vmap(lambda *a: jax.jvp(_u, a[:4], a[4:])[1])(*args)

    def jvps(dtype):
        return both(*(jnp.asarray(v, dtype) for v in (H, c, A, b, dH, dc, dA, db)))

    r64, j64 = jvps(jnp.float64)
    r32, j32 = jvps(jnp.float32)
    slack = b - np.einsum("kij,kj->ki", A, r64.u)
    margin = np.where(r64.active, r64.multipliers, slack).min(axis=1)
    # the same working set, well away from a change (float32 rounds at ~1e-6 relative)
    use = (r64.status == 0) & (r32.status == 0) & (margin > 1e-2)
    use &= np.all(np.asarray(r32.active) == np.asarray(r64.active), axis=1)
    assert use.sum() > 50
    assert np.asarray(j32).dtype == np.float32
    scale = 1.0 + np.abs(np.asarray(j64)).max(axis=1, keepdims=True)
    np.testing.assert_array_less((np.abs(np.asarray(j32) - j64) / scale)[use], 1e-3)
    A2, b2 = _polygon(13, 2, 7)
    rng = np.random.default_rng(5)
    dA2, db2 = rng.normal(size=A2.shape), rng.normal(size=b2.shape)
    for method in ("exact", "chebyshev"):

        def grad_b(A_, b_, method=method):
            return jax.grad(lambda bb: fscbf.volume(fscbf.Polytope(A_, bb), method))(b_)

        out = {}
        for dtype in (jnp.float32, jnp.float64):
            p = [jnp.asarray(v, dtype) for v in (A2, b2, dA2, db2)]
            g, hv = jax.jit(lambda *q: jax.jvp(grad_b, q[:2], q[2:]))(*p)
            assert g.dtype == dtype
            out[dtype] = (np.asarray(g, float), np.asarray(hv, float))
        for x32, x64 in zip(out[jnp.float32], out[jnp.float64], strict=True):
            np.testing.assert_allclose(x32, x64, rtol=1e-3, atol=1e-3 * np.abs(x64).max())


@pytest.mark.slow  # ~20 s: a float32 rollout's grad compiled
def test_rollout_gradient_in_float32() -> None:
    """A float32 CBF-QP rollout's gradient against the float64 one (40 steps)."""
    g64 = jax.jit(jax.grad(lambda th: _scene_loss(th, "cbf-qp")))(THETA)
    g32 = jax.jit(jax.grad(lambda th: _scene_loss(th, "cbf-qp")))(THETA.astype(jnp.float32))
    assert g32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(g32, float), g64, rtol=1e-3, atol=1e-4)
