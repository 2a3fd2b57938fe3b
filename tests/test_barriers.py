"""HOCBF rows against hand-derived Lie derivatives (paper section V-B), and barrier
families (K members, one vmap) against their members one by one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fscbf
from fscbf import Env, Group, dynamics
from fscbf.barriers import (
    HOCBF,
    AbstractBarrier,
    Barrier,
    Circle,
    ClassK,
    GroupCircle,
    Halfspace,
    hocbf_rows,
    relative_degree,
)

C = jnp.array([0.4, -0.3])
W = jnp.array([0.7, -0.2])  # obstacle velocity
R = 0.5


def row(cbf, dyn, t, x, env=None):
    """The first member's row `(a: (m,), b: ())`."""
    P = hocbf_rows(cbf, dyn, t, x, env)
    return P.A[0], P.b[0]


def e(th):
    return np.array([np.cos(th), np.sin(th)])


def eperp(th):
    return np.array([-np.sin(th), np.cos(th)])


def test_single_integrator_moving_circle():
    dyn = dynamics.SingleIntegrator2D()
    t, x, alpha = 0.8, jnp.array([1.3, 0.9]), 1.7
    cbf = HOCBF(Circle(C, R, velocity=W), (alpha,))
    a, b = row(cbf, dyn, t, x)
    c = np.asarray(C + W * t)
    d = np.asarray(x) - c
    h = d @ d - R**2
    # hdot = 2 d.(u - w) >= -alpha h  <=>  -2 d u <= -2 d.w + alpha h
    np.testing.assert_allclose(a, -2 * d, rtol=1e-12)
    np.testing.assert_allclose(b, -2 * d @ np.asarray(W) + alpha * h, rtol=1e-12)


def test_unicycle_degree_one():
    dyn = dynamics.Unicycle()
    x, alpha = jnp.array([1.3, 0.9, 2.1]), 0.8
    a, b = row(HOCBF(Circle(C, R), alpha), dyn, 0.0, x)
    d = np.asarray(x[:2] - C)
    np.testing.assert_allclose(a, [-2 * d @ e(2.1), 0.0], atol=1e-14)
    np.testing.assert_allclose(b, alpha * (d @ d - R**2), rtol=1e-12)


def test_dubins_hocbf():
    v, th = 1.3, 0.6
    dyn = dynamics.DubinsCar(speed=v)
    x, (a1, a2) = jnp.array([1.3, 0.9, th]), (2.0, 6.0)
    a, b = row(HOCBF(Circle(C, R), (a1, a2)), dyn, 0.0, x)
    d = np.asarray(x[:2] - C)
    h = d @ d - R**2
    hd = 2 * v * d @ e(th)
    # hddot = 2 v^2 + 2 v d.e_perp omega
    np.testing.assert_allclose(a, [-2 * v * d @ eperp(th)], rtol=1e-12)
    np.testing.assert_allclose(b, 2 * v**2 + (a1 + a2) * hd + a1 * a2 * h, rtol=1e-12)


@pytest.mark.parametrize("moving", [False, True])
def test_dynamic_unicycle_hocbf(moving):
    dyn = dynamics.DynamicUnicycle()
    th, v, t = 2.4, 1.3, 0.35
    x, (a1, a2) = jnp.array([1.0, 1.0, th, v]), (2.0, 6.0)
    w = np.asarray(W) if moving else np.zeros(2)
    a, b = row(HOCBF(Circle(C, R, velocity=jnp.asarray(w)), (a1, a2)), dyn, t, x)
    d = np.asarray(x[:2]) - (np.asarray(C) + w * t)
    rel = v * e(th) - w
    h = d @ d - R**2
    hd = 2 * d @ rel
    # hddot = 2 |pdot - w|^2 + 2 d.(a e + v omega e_perp)
    np.testing.assert_allclose(a, [-2 * d @ e(th), -2 * v * d @ eperp(th)], rtol=1e-12)
    np.testing.assert_allclose(b, 2 * rel @ rel + (a1 + a2) * hd + a1 * a2 * h, rtol=1e-12)


def test_group_circle_matches_moving_circle_and_masks():
    dyn = dynamics.DynamicUnicycle()
    x, t = jnp.array([1.0, 1.0, 2.4, 1.3]), 0.35
    env = Env(0.1, humans=Group(jnp.stack([C, -C]), jnp.stack([W, W]), jnp.array([True, False])))
    ref = row(HOCBF(Circle(C, R, velocity=W, t0=0.1), (2.0, 6.0)), dyn, t, x)
    got = row(HOCBF(GroupCircle("humans", R), (2.0, 6.0)), dyn, t, x, env)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-12)
    np.testing.assert_allclose(got[1], ref[1], rtol=1e-12)
    ctrl = fscbf.CBFQP(dyn, [HOCBF(GroupCircle("humans", R), (2.0, 6.0))])
    P = ctrl.constraints(t, x, env)
    np.testing.assert_array_equal(P.mask, [True, False, True, True, True, True])
    np.testing.assert_array_equal(ctrl.barrier_mask(env), [True, False])


@pytest.mark.parametrize("K", [1, pytest.param(7, marks=pytest.mark.slow)])  # 7: ~10 s
def test_family_rows_are_the_members_rows(K):
    """K discs in one family give, row for row, the K one-disc HOCBFs' rows; so do K walls
    and a group of K humans (value, gradient and mask)."""
    rng = np.random.default_rng(K)
    dyn = dynamics.DynamicUnicycle()
    x, t = jnp.array([0.2, -0.4, 0.7, 1.1]), 0.3
    centers, radii = rng.normal(size=(K, 2)) * 3, rng.uniform(0.2, 0.8, K)
    vels = rng.normal(size=(K, 2))
    fam = rows_of(HOCBF(Circle(centers, radii, velocity=vels), (2.0, 6.0)), dyn, t, x)
    for k in range(K):
        one = rows_of(HOCBF(Circle(centers[k], radii[k], velocity=vels[k]), (2.0, 6.0)), dyn, t, x)
        np.testing.assert_allclose(fam.A[k], one.A[0], rtol=1e-13)
        np.testing.assert_allclose(fam.b[k], one.b[0], rtol=1e-13)
    normals, offsets = rng.normal(size=(K, 2)), rng.normal(size=K)
    walls = rows_of(HOCBF(Halfspace(normals, offsets), (1.0, 1.0)), dyn, t, x)
    for k in range(K):
        one = rows_of(HOCBF(Halfspace(normals[k], offsets[k]), (1.0, 1.0)), dyn, t, x)
        np.testing.assert_allclose(walls.b[k], one.b[0], rtol=1e-13)
    active = jnp.asarray(rng.random(K) < 0.6)
    env = Env(0.1, humans=Group(centers, vels, active))
    grp = HOCBF(GroupCircle("humans", 0.5), (2.0, 6.0))
    P = rows_of(grp, dyn, t, x, env)
    np.testing.assert_array_equal(P.mask, active)
    for k in range(K):
        ref = rows_of(
            HOCBF(Circle(centers[k], 0.5, velocity=vels[k], t0=0.1), (2.0, 6.0)), dyn, t, x
        )
        np.testing.assert_allclose(P.b[k], ref.b[0], rtol=1e-13)
    # gradients through the scene: d b_k / d p_j is zero off the diagonal
    gb = jax.jacobian(lambda pos: rows_of(grp, dyn, t, x, Env(0.1, humans=Group(pos, vels))).b)(
        jnp.asarray(centers)
    )
    off = np.asarray(gb)[~np.eye(K, dtype=bool)]
    assert np.all(off == 0.0) and np.all(np.abs(np.diagonal(np.asarray(gb)[:, :, 0])) > 0)


def rows_of(cbf, dyn, t, x, env=None):
    return hocbf_rows(cbf, dyn, t, x, env)


def test_an_empty_group_gives_no_rows():
    dyn = dynamics.DynamicUnicycle()
    env = Env(0.0, humans=Group(jnp.zeros((0, 2))))
    ctrl = fscbf.CBFQP(dyn, [HOCBF(GroupCircle("humans", 0.5), (2.0, 6.0))])
    P = ctrl.constraints(0.0, jnp.array([0.0, 0.0, 0.0, 1.0]), env)
    assert P.A.shape == (4, 2)  # the input bounds alone
    assert ctrl.barrier_values(0.0, jnp.zeros(4), env).shape == (0,)


def test_double_integrator_nonlinear_class_k():
    dyn = dynamics.DoubleIntegrator2D()
    x = jnp.array([1.0, 0.5, -0.4, 0.3])
    a2 = 3.0
    cbf = HOCBF(Circle(C, R), (ClassK(lambda h: h**3), a2))
    a, b = row(cbf, dyn, 0.0, x)
    d, q = np.asarray(x[:2] - C), np.asarray(x[2:])
    h, hd = d @ d - R**2, 2 * d @ q
    np.testing.assert_allclose(a, -2 * d, rtol=1e-12)
    np.testing.assert_allclose(b, 2 * q @ q + 3 * h**2 * hd + a2 * (hd + h**3), rtol=1e-12)


def test_halfspace_wall():
    dyn = dynamics.SingleIntegrator2D()
    n = jnp.array([0.0, 2.0])
    a, b = row(HOCBF(Halfspace(n, 0.5), 1.5), dyn, 0.0, jnp.array([0.2, 1.0]))
    np.testing.assert_allclose(a, -np.asarray(n))
    np.testing.assert_allclose(b, 1.5 * (2.0 - 0.5))


def test_rows_jit_vmap_grad():
    dyn = dynamics.DynamicUnicycle()
    cbf = HOCBF(Circle(C, R), (2.0, 6.0))
    xs = jnp.array([[1.0, 1.0, 2.4, 1.3], [0.0, 1.5, -1.0, 0.5]])
    rows = jax.jit(jax.vmap(lambda x: row(cbf, dyn, 0.0, x)))(xs)
    np.testing.assert_allclose(rows[1][1], row(cbf, dyn, 0.0, xs[1])[1], rtol=1e-12)
    g = jax.grad(lambda x: row(cbf, dyn, 0.0, x)[1])(xs[0])
    eps = 1e-6
    fd = [
        (row(cbf, dyn, 0.0, xs[0].at[i].add(eps))[1] - row(cbf, dyn, 0.0, xs[0].at[i].add(-eps))[1])
        / (2 * eps)
        for i in range(4)
    ]
    np.testing.assert_allclose(g, fd, rtol=1e-6)


@pytest.mark.parametrize(
    ("dyn", "x", "r"),
    [
        (dynamics.SingleIntegrator2D(), [1.0, 1.0], 1),
        (dynamics.DoubleIntegrator2D(), [1.0, 1.0, 0.0, 0.0], 2),
        (dynamics.Unicycle(), [1.0, 1.0, 0.3], 1),
        (dynamics.DubinsCar(), [1.0, 1.0, 0.3], 2),
        # at v = 0 the omega column vanishes, but not identically: still degree 2
        (dynamics.DynamicUnicycle(), [1.0, 1.0, 0.3, 0.0], 2),
    ],
)
def test_relative_degree_detection(dyn, x, r):
    circle = Circle(C, R)
    assert relative_degree(circle, dyn, 0.0, jnp.array(x)) == r
    cbf = HOCBF.detect(circle, dyn, 0.0, jnp.array(x), alpha=2.0)
    assert cbf.degree == r
    cbf.check(dyn, 0.0, jnp.array(x))


def test_nice_errors():
    dyn = dynamics.DynamicUnicycle()
    x = jnp.array([1.0, 1.0, 0.3, 1.0])
    with pytest.raises(ValueError, match="relative degree 2"):
        HOCBF(Circle(C, R), 1.0).check(dyn, 0.0, x)
    # the input never reaches a barrier of time alone
    with pytest.raises(ValueError, match="identically zero"):
        relative_degree(Barrier(lambda t, x, env: 1.0 - t), dyn, 0.0, x)
    with pytest.raises(TypeError, match="scalar"):
        row(HOCBF(Barrier(lambda t, x, env: x[:2]), 1.0), dyn, 0.0, x)
    with pytest.raises(ValueError, match="gain"):
        HOCBF(Circle(C, R), (-1.0,))
    with pytest.raises(ValueError, match="`center`"):
        Circle(jnp.zeros(3), R)
    with pytest.raises(ValueError, match="`positions`"):
        Group(jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="`radius`"):
        Circle(jnp.zeros((3, 2)), jnp.ones(2))
    with pytest.raises(KeyError, match="`humans`"):
        row(HOCBF(GroupCircle("humans", R), (2.0, 6.0)), dyn, 0.0, x, Env(0.0, hits=Group(C[None])))
    with pytest.raises(TypeError, match="`humans`"):
        row(HOCBF(GroupCircle("humans", R), (2.0, 6.0)), dyn, 0.0, x, None)
    # members of one family with different relative degrees are refused, by name
    mixed = Linear(jnp.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))  # p_x: 2, v: 1
    with pytest.raises(ValueError, match=r"different relative degrees .*\[2, 1\]"):
        relative_degree(mixed, dyn, 0.0, x)


class Linear(AbstractBarrier):
    """`h_k = w_k . x`: members that read different state components."""

    w: jax.Array

    def members(self, env):
        return self.w

    def value(self, theta, t, x, env, dynamics):
        return jnp.sum(theta * x)


@pytest.mark.slow
def test_family_rows_in_float32():
    """JAX's default precision: a family of discs and a scene group, all inputs float32,
    give float32 rows that agree with float64 to float32 round-off."""
    dyn = dynamics.DynamicUnicycle()
    rng = np.random.default_rng(5)
    centers, vels = rng.normal(size=(6, 2)) * 3, rng.normal(size=(6, 2))
    x = np.array([0.2, -0.4, 0.7, 1.1])
    out = {}
    for dt in (jnp.float32, jnp.float64):
        env = Env(
            jnp.asarray(0.1, dt), humans=Group(jnp.asarray(centers, dt), jnp.asarray(vels, dt))
        )
        cbfs = [
            HOCBF(Circle(jnp.asarray(centers, dt), jnp.asarray(0.5, dt)), (2.0, 6.0)),
            HOCBF(GroupCircle("humans", 0.5), (2.0, 6.0)),
        ]
        P = fscbf.CBFQP(dyn, cbfs).constraints(jnp.asarray(0.3, dt), jnp.asarray(x, dt), env)
        out[dt] = P
    assert out[jnp.float32].A.dtype == jnp.float32 and out[jnp.float32].b.dtype == jnp.float32
    scale = np.abs(np.asarray(out[jnp.float64].b)).max()
    np.testing.assert_allclose(out[jnp.float32].A, out[jnp.float64].A, rtol=1e-5, atol=1e-5 * scale)
    np.testing.assert_allclose(out[jnp.float32].b, out[jnp.float64].b, rtol=1e-5, atol=1e-5 * scale)


def test_state_bounds_speed_limits_are_relative_degree_one():
    dyn = dynamics.DynamicUnicycle()
    cbf = HOCBF(fscbf.barriers.StateBounds(3, -0.26, 0.26), 2.0)
    x = jnp.array([0.3, -0.2, 0.7, 0.1])
    assert relative_degree(cbf.barrier, dyn, 0.0, x) == 1
    P = hocbf_rows(cbf, dyn, 0.0, x, None)
    # v >= -0.26: -a <= 2 (v + 0.26); v <= 0.26: a <= 2 (0.26 - v)
    np.testing.assert_allclose(P.A, [[-1.0, 0.0], [1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(P.b, [2 * (0.1 + 0.26), 2 * (0.26 - 0.1)], atol=1e-12)
    with pytest.raises(ValueError, match="lower"):
        fscbf.barriers.StateBounds(3, 1.0, 0.5)
    with pytest.raises(ValueError, match="index"):
        fscbf.barriers.StateBounds(-1, 0.0, 1.0)


def test_waypoint_follower_is_the_unicycle_law_towards_the_target_clipped():
    from fscbf.nominal import UnicycleToGoal, WaypointFollower

    target = jnp.array([[3.0, 1.0]])
    env = Env(0.0, route=Group(target, jnp.zeros((1, 2))))
    x = jnp.array([0.0, 0.0, 0.3, 0.1])
    free = UnicycleToGoal(target[0], 2.0, 1.5, 3.0)(0.0, x)
    fol = WaypointFollower(2.0, 1.5, 3.0, max_speed=100.0)(0.0, x, env)
    np.testing.assert_allclose(fol, free, atol=1e-12)  # no clipping when the cap is far
    capped = WaypointFollower(2.0, 1.5, 3.0, max_speed=0.26)(0.0, x, env)
    np.testing.assert_allclose(capped, [3.0 * (0.26 - 0.1), free[1]], atol=1e-12)


@pytest.mark.slow  # ~7 s of eager rows; the default tier labels the hospital's (test_safety_filter)
def test_row_labels_follow_the_polytope_rows_family_by_family():
    """`row_labels` against `feasible_polytope`: the rows labelled as a family's are that
    family's own rows, computed alone; the families name themselves."""
    from fscbf.barriers import StateBounds
    from fscbf.constraints import feasible_row_labels, named_rows

    dyn = dynamics.DynamicUnicycle(
        input_set=fscbf.Box(-2 * jnp.ones(2), 2 * jnp.ones(2), names=("a", "omega"))
    )
    rng = np.random.default_rng(3)
    env = Env(
        0.0,
        humans=Group(
            jnp.asarray(rng.normal(size=(3, 2)) * 2), jnp.asarray(rng.normal(size=(3, 2)))
        ),
        hits=Group(jnp.asarray(rng.normal(size=(5, 2)) * 2)),
    )

    def gap(t, x, env):
        return x[0] - 3.0

    cbfs = (
        HOCBF(GroupCircle("hits", R), (2.0, 6.0)),
        HOCBF(Circle(jnp.asarray(rng.normal(size=(2, 2))), 0.3), (1.0, 1.0), name="pillars"),
        HOCBF(StateBounds(3, -0.5, 0.5), (2.0,)),
        HOCBF(GroupCircle("humans", R), (2.0, 6.0)),
        HOCBF(gap, (1.0, 1.0)),
    )
    x = jnp.array([0.3, -0.2, 0.7, 0.1])
    P = fscbf.feasible_polytope(dyn, cbfs, 0.0, x, env)
    labels = feasible_row_labels(dyn, cbfs, env)
    assert len(labels) == P.num_rows == 5 + 2 + 2 + 3 + 1 + 4
    families = ["hits", "pillars", "x[3]", "humans", "gap"]
    assert [c.label for c in cbfs] == families
    for c, fam in zip(cbfs, families, strict=True):
        at = [i for i, lab in enumerate(labels) if lab.family == fam]
        assert [labels[i].member for i in at] == list(range(len(at)))
        alone = c.rows(dyn, 0.0, x, env)
        np.testing.assert_array_equal(P.A[np.array(at)], alone.A)
        np.testing.assert_array_equal(P.b[np.array(at)], alone.b)
    assert [str(labels[i]) for i in (7, 8)] == ["x[3] >= min", "x[3] <= max"]
    assert [str(lab) for lab in labels[-4:]] == [
        "a <= max",
        "omega <= max",
        "a >= min",
        "omega >= min",
    ]
    rows = np.zeros(P.num_rows, bool)
    rows[[1, 12, 15]] = True
    assert [str(lab) for lab in named_rows(labels, rows)] == ["hits 1", "gap 0", "a >= min"]
    with pytest.raises(ValueError, match="`rows`"):
        named_rows(labels, rows[:-1])
    with pytest.raises(ValueError, match="`name`"):
        HOCBF(gap, 1.0, name="")
