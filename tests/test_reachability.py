"""HJ refinement (fscbf.reachability) on coarse grids: the turning-radius closed form, the
CBF condition of the refined value, idempotence, the interpolant's gradient, the
feasible-space table against scipy, and the FS-CBF-QP with a given V_c against cvxpy."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import far_rows

import fscbf
from fscbf import HOCBF, Box
from fscbf.barriers import Circle
from fscbf.dynamics import DubinsCar
from fscbf.reachability import (
    Grid,
    RefineStatus,
    Table,
    TableBarrier,
    feasible_space_table,
    fs_candidate,
    interval,
    load_tables,
    refine,
    save_tables,
)
from fscbf.reachability import interpolate as interpolate_table

pytest.importorskip("hj_reachability")

V_CAR, U_MAX, R_OBS = 1.0, 0.5, 0.5


def _one_disc_grid(n: int = 51, nt: int = 32) -> Grid:
    return Grid((-4.0, -4.0, -math.pi), (4.0, 4.0, math.pi), (n, n, nt), (False, False, True))


@pytest.fixture(scope="module")
def one_disc():
    """The Dubins car and one disc of radius 0.5 at the origin, refined on 51 x 51 x 32."""
    grid = _one_disc_grid()
    p = np.asarray(grid.states())[..., :2]
    l = np.sum(p**2, axis=-1) - R_OBS**2
    dyn = DubinsCar(speed=V_CAR, input_set=Box(jnp.array([-U_MAX]), jnp.array([U_MAX])))
    res = refine(dyn, grid, l, tolerance=1e-3)
    return grid, dyn, l, res


def _crossing(values: np.ndarray, coords: np.ndarray) -> float:
    """The coordinate where `values` (increasing index = increasing coordinate) first
    changes sign from + to -, linearly interpolated."""
    k = np.flatnonzero((values[:-1] > 0) & (values[1:] <= 0))[0]
    v0, v1 = values[k], values[k + 1]
    return float(coords[k] + v0 * (coords[k + 1] - coords[k]) / (v0 - v1))


def test_turning_radius_boundary(one_disc):
    r"""The refined safe set's boundary for headings straight at the disc.

    The car at distance `d` from the disc's centre `O`, heading at it, turning at the full
    rate `u_max`, drives a circle of radius `R = v / u_max` about a centre `C` at distance
    `R` from the car, perpendicular to its heading, so `|CO| = sqrt(R^2 + d^2)`. Its closest
    approach to `O` is `|CO| - R` (reached within the first quarter turn, on the ray from
    `C` through `O`). A full turn is the best escape from a head-on start, so the start is
    safe iff `sqrt(R^2 + d^2) - R >= r`, i.e.

        d >= d* = sqrt((R + r)^2 - R^2) = sqrt(r^2 + 2 R r),

    which for v = 1, u_max = 0.5 (R = 2) and r = 0.5 is d* = 1.5 m. The zero level set of
    the refined value along each of the four axis-aligned head-on lines must lie within
    two grid cells of it.
    """
    grid, _, _, res = one_disc
    assert res.status == RefineStatus.CONVERGED
    R = V_CAR / U_MAX
    d_star = math.sqrt(R_OBS**2 + 2 * R * R_OBS)
    assert d_star == pytest.approx(1.5)
    V = np.asarray(res.table.values)
    xs, ys, ts = grid.axes()
    j0 = int(np.argmin(np.abs(xs)))
    dx = grid.spacing[0]

    def k(theta: float) -> int:
        return int(np.argmin(np.abs(np.angle(np.exp(1j * (ts - theta))))))

    # from -x heading +x (theta 0); from +x heading -x (theta pi); from -y heading +y; +y
    # each line walks from far away towards the disc: safe first, then unsafe
    lines = {
        "from -x": (V[: j0 + 1, j0, k(0.0)], xs[: j0 + 1]),
        "from +x": (V[j0:, j0, k(math.pi)][::-1], xs[j0:][::-1]),
        "from -y": (V[j0, : j0 + 1, k(math.pi / 2)], ys[: j0 + 1]),
        "from +y": (V[j0, j0:, k(-math.pi / 2)][::-1], ys[j0:][::-1]),
    }
    for name, (vals, coords) in lines.items():
        d = abs(_crossing(vals, coords))
        assert abs(d - d_star) <= 2 * dx, (name, d, d_star)


def test_refined_below_candidate_with_a_smaller_set(one_disc):
    """`V <= l` everywhere, strictly below on the head-on side; the zero superlevel set
    is smaller than the candidate's."""
    _, _, l, res = one_disc
    V = np.asarray(res.table.values)
    assert np.all(V <= l + 1e-12)
    assert np.any(V < l - 0.1)
    assert (V >= 0).sum() < (l >= 0).sum()


@pytest.mark.slow
def test_cbf_condition_holds_inside(one_disc):
    """max_u dV/dt >= 0 inside the refined safe set, up to interpolation error: at random
    states with V > 0 inside [-3, 3]^2, by the interpolant's own gradient (the
    one a filter row uses). The interpolant's gradient is a cell's difference quotient,
    O(dx) = 0.16 m off the value's, and kinks (where two escape manoeuvres tie) spread
    over a cell: 95 % of the states meet it to 10 % of |grad V| (at the car's 1 m/s).
    The candidate is not a CBF: heading at the disc nothing keeps d^2 - r^2 from falling,
    and it misses by half of |grad V| at 5 % of the states or more."""
    _, dyn, l, res = one_disc
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform([-3.0, -3.0, -math.pi], [3.0, 3.0, math.pi], size=(4000, 3)))

    def best_rate(table: Table, xi: jax.Array) -> tuple[jax.Array, jax.Array]:
        v, g = jax.value_and_grad(table)(xi)
        rate = g @ dyn.f(xi) + U_MAX * jnp.abs((g @ dyn.g(xi))[0])
        return v, rate / jnp.linalg.norm(g)

    V, H = map(np.asarray, jax.vmap(lambda xi: best_rate(res.table, xi))(x))
    assert (V > 0).sum() > 1000
    assert np.quantile(H[V > 0], 0.05) >= -0.1
    assert np.median(H[V > 0]) >= 0.0
    Vc, Hc = map(np.asarray, jax.vmap(lambda xi: best_rate(Table(res.table.grid, l), xi))(x))
    assert np.quantile(Hc[Vc > 0], 0.05) <= -0.5


def test_refining_twice_changes_nothing(one_disc):
    grid, dyn, _, res = one_disc
    again = refine(dyn, grid, res.table.values, tolerance=1e-3)
    assert again.status == RefineStatus.CONVERGED
    assert again.slices <= 2
    assert np.max(np.abs(np.asarray(again.table.values - res.table.values))) <= 2e-3


def test_grid_matches_hj_reachability():
    import hj_reachability as hj

    grid = Grid((0.0, -1.0, -math.pi), (4.0, 2.0, math.pi), (9, 7, 12), (False, False, True))
    box = hj.sets.Box(np.array(grid.lo), np.array(grid.hi))
    ref = hj.Grid.from_lattice_parameters_and_boundary_conditions(box, grid.shape, periodic_dims=2)
    np.testing.assert_allclose(np.asarray(grid.states()), np.asarray(ref.states), atol=1e-12)
    for i in range(3):
        np.testing.assert_allclose(grid.spacing[i], float(ref.spacings[i]), rtol=1e-12)


def _smooth_table(n: int = 41) -> tuple[Grid, Table]:
    grid = Grid((-2.0, -1.0, -math.pi), (2.0, 3.0, math.pi), (n, n, 24), (False, False, True))
    s = np.asarray(grid.states())
    vals = np.sin(s[..., 0]) * np.cos(0.5 * s[..., 1]) + np.cos(s[..., 2]) * s[..., 0]
    return grid, Table(grid, vals)


@pytest.mark.slow
def test_interpolant_exact_at_nodes_and_periodic():
    grid, tab = _smooth_table()
    s = grid.states().reshape(-1, 3)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(tab)(s)), np.asarray(tab.values).ravel(), atol=1e-12
    )
    x = jnp.array([0.3, 0.7, 3.0])
    wrapped = x.at[2].add(-2 * math.pi)
    assert float(tab(x)) == pytest.approx(float(tab(wrapped)), abs=1e-12)
    # across the seam at theta = +-pi the interpolant is continuous
    a = tab(jnp.array([0.3, 0.7, math.pi - 1e-9]))
    b = tab(jnp.array([0.3, 0.7, -math.pi + 1e-9]))
    assert float(a) == pytest.approx(float(b), abs=1e-7)
    # outside a non-periodic axis: NaN, never an extrapolated number
    assert np.isnan(float(tab(jnp.array([2.5, 0.7, 0.0]))))
    assert np.isnan(float(tab(jnp.array([0.0, -1.01, 0.0]))))


@pytest.mark.slow
def test_interpolant_finite_at_every_node_float32():
    """Every node of a float32 grid is inside, the top edge too: on [0, 4] with 62 nodes
    the last node's coordinate comes out a rounding past the end."""
    grid = Grid((0.0, 0.0, -math.pi), (4.0, 4.0, math.pi), (62, 5, 4), (False, False, True))
    s = np.asarray(grid.states(jnp.float32)).reshape(-1, 3)
    vals = jnp.asarray(np.arange(62 * 5 * 4, dtype=np.float32).reshape(62, 5, 4))
    out = np.asarray(jax.vmap(lambda x: interpolate_table(grid, vals, x))(jnp.asarray(s)))
    np.testing.assert_allclose(out, np.asarray(vals).ravel(), rtol=1e-6)
    edge = jnp.array([4.0, 4.0, 0.0], jnp.float32)
    assert np.isfinite(float(interpolate_table(grid, vals, edge)))
    assert np.isnan(float(interpolate_table(grid, vals, edge.at[0].set(4.01))))


@pytest.mark.slow
def test_interpolant_gradient_against_finite_differences():
    """Inside a cell the interpolant is smooth: its autodiff gradient matches its own
    central differences (step 1e-6, points kept 1e-2 cells from the faces) to 1e-7; and
    it matches the grid's central-difference gradient (interpolated) to O(dx) on a
    smooth function."""
    grid, tab = _smooth_table()
    rng = np.random.default_rng(1)
    dx = grid.spacing
    cells = rng.integers([1, 1, 0], [39, 39, 24], size=(200, 3))
    frac = rng.uniform(0.01, 0.99, size=(200, 3))
    x = jnp.asarray(np.array(grid.lo) + (cells + frac) * dx)
    g = np.asarray(jax.vmap(jax.grad(tab))(x))
    h = 1e-6
    fd = np.stack(
        [
            (
                np.asarray(jax.vmap(tab)(x + h * e[None]))
                - np.asarray(jax.vmap(tab)(x - h * e[None]))
            )
            / (2 * h)
            for e in jnp.eye(3)
        ],
        axis=-1,
    )
    np.testing.assert_allclose(g, fd, atol=1e-7)
    G = tab.gradients()
    central = np.stack([np.asarray(jax.vmap(Table(grid, G[..., i]))(x)) for i in range(3)], axis=-1)
    assert np.max(np.abs(g - central)) <= 2.0 * float(np.max(dx))


@pytest.mark.slow
def test_table_barrier_rows_and_outside_status():
    """A TableBarrier's HOCBF row is the interpolant's Lie derivative; outside the grid
    the filter step is BAD_INPUT, not a made-up row."""
    _, tab = _smooth_table()
    dyn = DubinsCar()
    cbf = HOCBF(TableBarrier.of([tab]), (2.0,))
    x = jnp.array([0.31, 0.77, 0.4])
    P = cbf.rows(dyn, 0.0, x, None)
    g = jax.grad(tab)(x)
    np.testing.assert_allclose(np.asarray(P.A[0]), -np.asarray(g @ dyn.g(x)), atol=1e-12)
    np.testing.assert_allclose(float(P.b[0]), float(g @ dyn.f(x) + 2.0 * tab(x)), atol=1e-12)
    filt = fscbf.CBFQP(dyn, [cbf])
    out = jnp.array([5.0, 0.0, 0.0])
    res, _ = filt.step(filt.init(0.0, out), 0.0, out, None, jnp.zeros(1))
    assert int(res.status) == int(fscbf.StepStatus.BAD_INPUT)


def test_save_and_load_tables(tmp_path):
    grid, tab = _smooth_table(9)
    save_tables(tmp_path / "t.npz", {"a": tab, "b": Table(grid, 2 * tab.values)})
    back = load_tables(tmp_path / "t.npz")
    assert set(back) == {"a", "b"}
    assert back["a"].grid == grid
    np.testing.assert_array_equal(np.asarray(back["b"].values), 2 * np.asarray(tab.values))
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a table file"):
        load_tables(tmp_path / "x.npz")


@pytest.mark.slow
def test_feasible_space_table_against_linprog():
    """The interval of U_c (HOCBF rows of three discs, relative degree 2, plus the input
    box) at every node, against scipy's linprog (min and max u)."""
    from scipy.optimize import linprog

    grid = Grid((0.0, 0.0, -math.pi), (4.0, 4.0, math.pi), (7, 7, 8), (False, False, True))
    dyn = DubinsCar()
    discs = Circle(jnp.array([[2.0, 2.0], [1.0, 3.0], [2.7, 3.0]]), 0.5)
    cbfs = [HOCBF(discs, (3.0, 3.0))]
    space = feasible_space_table(dyn, cbfs, grid, batch=64)
    lo, hi = space.bounds()
    states = grid.states().reshape(-1, 3)
    rows = jax.jit(jax.vmap(lambda x: fscbf.feasible_polytope(dyn, cbfs, 0.0, x)))(states)
    n_empty = 0
    for q in range(states.shape[0]):
        A, b = np.asarray(rows.A[q]), np.asarray(rows.b[q])
        idx = np.unravel_index(q, grid.shape)
        lo_ref = linprog([1.0], A_ub=A, b_ub=b, bounds=[(None, None)], method="highs")
        if lo_ref.status == 2:  # infeasible
            n_empty += 1
            assert float(space.volume[idx]) == 0.0
            assert float(space.radius[idx]) < 0
            assert int(space.status[idx]) == int(fscbf.GeometryStatus.EMPTY)
            continue
        hi_ref = linprog([-1.0], A_ub=A, b_ub=b, bounds=[(None, None)], method="highs")
        assert float(lo[idx][0]) == pytest.approx(lo_ref.x[0], abs=1e-9)
        assert float(hi[idx][0]) == pytest.approx(hi_ref.x[0], abs=1e-9)
        assert float(space.volume[idx]) == pytest.approx(hi_ref.x[0] - lo_ref.x[0], abs=1e-9)
    assert 0 < n_empty < states.shape[0]
    # the candidate is positive exactly where the interval has a length, bounded below
    c = np.asarray(fs_candidate(space))
    assert np.array_equal(c > 0, np.asarray(space.volume) > 0)
    assert c.min() >= -2 * U_MAX - 1e-12


def test_interval_far_row_float32():
    """A row whose input gain is round-off (1e-7) sits 1e7 intervals away; the closed
    form still gives the unit interval in float32, exactly."""
    A = jnp.array([[1e-7], [1.0], [-1.0]], dtype=jnp.float32)
    b = jnp.array([2.0, 0.5, 0.5], dtype=jnp.float32)
    length, radius, center, status = interval(fscbf.Polytope(A, b))
    assert float(length) == 1.0 and float(radius) == 0.5 and float(center[0]) == 0.0
    assert int(status) == int(fscbf.GeometryStatus.OK)
    # a zero row that no input can meet empties it
    A0 = jnp.array([[0.0], [1.0], [-1.0]])
    length, radius, _, status = interval(fscbf.Polytope(A0, jnp.array([-0.1, 0.5, 0.5])))
    assert float(length) == 0.0 and float(radius) < 0
    assert int(status) == int(fscbf.GeometryStatus.EMPTY)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_interval_is_the_general_answer(dtype):
    """The closed form is only a speed path: on 300 random 1-D sets (`helpers.far_rows`:
    tiny gains 1e-9..1e-2, offsets 1e2..1e8 times the set's, empty ones) it gives the exact
    volume, the Chebyshev radius and centre, and the status of the general routines, in
    both dtypes."""
    A, b, mask, _ = far_rows(np.random.default_rng(5), 300, 1)
    A, b, mask = jnp.asarray(A, dtype), jnp.asarray(b, dtype), jnp.asarray(mask)

    def both(A, b, M):
        P = fscbf.Polytope(A, b, M)
        vr, ball = fscbf.volume_result(P, "exact"), fscbf.chebyshev_ball(P)
        return interval(P), (vr.volume, ball.radius, ball.center, vr.status, ball.status)

    (length, radius, center, status), (v, r, c, st, st_ball) = jax.jit(jax.vmap(both))(A, b, mask)
    assert np.array_equal(np.asarray(st), np.asarray(st_ball))
    assert set(np.unique(np.asarray(st)).tolist()) == {0, 1}  # OK and EMPTY both drawn
    np.testing.assert_array_equal(np.asarray(status), np.asarray(st))
    tol = 1e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(np.asarray(length), np.asarray(v), rtol=tol, atol=tol)
    ok = np.asarray(st) == 0
    np.testing.assert_allclose(np.asarray(radius)[ok], np.asarray(r)[ok], rtol=tol, atol=tol)
    np.testing.assert_allclose(np.asarray(center)[ok], np.asarray(c)[ok], rtol=tol, atol=tol)
    assert np.all(np.asarray(radius)[~ok] < 0) and np.all(np.asarray(r)[~ok] < 0)


@pytest.mark.slow
def test_refine_with_state_dependent_bounds_is_below_box_refinement():
    """Confining the input to a smaller box at every node can only shrink the refined set:
    the value with |u| <= 0.25 lies below the one with |u| <= 0.5 (same candidate), and
    nodes without inputs keep their candidate value."""
    grid = _one_disc_grid(31, 16)
    p = np.asarray(grid.states())[..., :2]
    l = np.sum(p**2, axis=-1) - R_OBS**2
    dyn = DubinsCar()
    wide = refine(dyn, grid, l)
    lo = np.full((*grid.shape, 1), -0.25)
    hi = np.full((*grid.shape, 1), 0.25)
    lo[0, 0, 0, 0], hi[0, 0, 0, 0] = 0.1, -0.1  # no input at one node
    narrow = refine(dyn, grid, l, control_bounds=(lo, hi))
    assert narrow.status == RefineStatus.CONVERGED
    Vw, Vn = np.asarray(wide.table.values), np.asarray(narrow.table.values)
    assert np.all(Vn <= Vw + 2e-3)
    assert (Vn > 0).sum() < (Vw > 0).sum()
    assert Vn[0, 0, 0] == pytest.approx(l[0, 0, 0])


def test_refine_rejects_bad_input():
    grid = _one_disc_grid(9, 8)
    dyn = DubinsCar()
    l = np.ones(grid.shape)
    with pytest.raises(ValueError, match="candidate"):
        refine(dyn, grid, np.ones((9, 9, 7)))
    bad = l.copy()
    bad[1, 1, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        refine(dyn, grid, bad)
    with pytest.raises(ValueError, match="tolerance"):
        refine(dyn, grid, l, tolerance=0.0)
    with pytest.raises(ValueError, match="accuracy"):
        refine(dyn, grid, l, accuracy="ultra")
    with pytest.raises(ValueError, match="max_time"):
        refine(dyn, grid, l, slice_time=1.0, max_time=0.5)
    with pytest.raises(ValueError, match="axes"):
        refine(fscbf.dynamics.SingleIntegrator2D(), grid, l)
    poly = fscbf.Box(jnp.array([-0.5]), jnp.array([0.5])).as_polytope()
    with pytest.raises(ValueError, match="box input set"):
        refine(DubinsCar(input_set=poly), grid, l)
    wide = (np.full((*grid.shape, 1), -0.9), np.full((*grid.shape, 1), 0.9))
    with pytest.raises(ValueError, match="inside the input box"):
        refine(dyn, grid, l, control_bounds=wide)
    with pytest.raises(ValueError, match=r"control_bounds\[0\]"):
        refine(dyn, grid, l, control_bounds=(np.zeros((9, 9, 8)), np.zeros((9, 9, 8))))
    for kwargs, match in (
        ({"shape": (9, 1, 8)}, r"shape\[1\]"),
        ({"hi": (4.0, -5.0, 1.0)}, "axis 1"),
        ({"periodic": (False, True)}, "periodic"),
    ):
        args = {"lo": (-4.0, -4.0, -1.0), "hi": (4.0, 4.0, 1.0), "shape": (9, 9, 8)} | kwargs
        with pytest.raises(ValueError, match=match):
            Grid(**args)


def test_not_converged_status():
    grid = _one_disc_grid(21, 12)
    p = np.asarray(grid.states())[..., :2]
    l = np.sum(p**2, axis=-1) - R_OBS**2
    res = refine(DubinsCar(), grid, l, slice_time=0.25, max_time=0.5)
    assert res.status == RefineStatus.NOT_CONVERGED
    assert res.time == pytest.approx(0.5) and res.slices == 2 and res.change > 1e-3


@pytest.mark.slow
def test_fs_cbf_qp_with_given_vc_against_cvxpy():
    """The FS-CBF-QP with a given V_c: min ||u - u_ref||^2 + M delta^2 subject to the HOCBF
    rows, the input box and dV_c/dt >= -alpha_V V_c + delta, against cvxpy + Clarabel."""
    cp = pytest.importorskip("cvxpy")
    dyn = DubinsCar()
    discs = Circle(jnp.array([[2.0, 2.0]]), 0.5)
    cbfs = [HOCBF(discs, (1.0, 1.0))]

    def vc(t, x, env):
        return 0.3 - 0.2 * x[0] + 0.4 * jnp.sin(x[2])

    M, alpha = 50.0, 1.5
    filt = fscbf.FSCBFQP(dyn, cbfs, fs_cbf=vc, alpha_v=alpha, epsilon=0.0, penalty=M)
    for x, u_ref in (((0.5, 0.4, 0.3), -0.4), ((1.0, 0.2, -1.2), 0.45), ((0.2, 1.5, 2.0), 0.0)):
        x = jnp.asarray(x)
        res, _ = filt.step(filt.init(0.0, x), 0.0, x, None, jnp.array([u_ref]))
        P = fscbf.feasible_polytope(dyn, cbfs, 0.0, x)
        v, g = jax.value_and_grad(lambda xx: vc(0.0, xx, None))(x)
        u, d = cp.Variable(1), cp.Variable()
        cons = [np.asarray(P.A) @ u <= np.asarray(P.b)]
        gf, gg = float(g @ dyn.f(x)), float((g @ dyn.g(x))[0])
        cons.append(gf + gg * u[0] >= -alpha * float(v) + d)
        prob = cp.Problem(cp.Minimize(cp.sum_squares(u - u_ref) + M * cp.square(d)), cons)
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        assert int(res.status) == int(fscbf.StepStatus.SOLVED)
        assert bool(res.fs.fs_row)
        assert float(res.u[0]) == pytest.approx(float(u.value[0]), abs=1e-6)
        assert float(res.fs.slack) == pytest.approx(float(d.value), abs=1e-6)
        assert float(res.fs.volume) == pytest.approx(float(v), abs=1e-12)
    with pytest.raises(ValueError, match="linear"):
        fscbf.FSCBFQP(dyn, cbfs, fs_cbf=vc, barrier="log")
    two = Circle(jnp.array([[2.0, 2.0], [1.0, 1.0]]), 0.5)
    with pytest.raises(ValueError, match="one member"):
        fscbf.FSCBFQP(dyn, cbfs, fs_cbf=two)


def _small_scenario(tmp_path) -> str:
    """The built-in scenario with a 5 s closed loop from (0, 0, pi/3) only."""
    from fscbf.studies import DubinsScenario

    text = DubinsScenario.DEFAULT.read_text()
    text = text.replace("horizon = 12.0", "horizon = 5.0")
    start = text.index("starts = ")
    end = text.index("\n", start)
    text = text[:start] + "starts = [[0.0, 0.0, 1.0472]]" + text[end:]
    path = tmp_path / "small.toml"
    path.write_text(text)
    return str(path)


def _keep_figures(monkeypatch) -> list:
    from fscbf import viz

    figures = []
    save = viz._common._save

    def keep(fig, path, dpi):
        figures.append(fig)
        save(fig, path, dpi)

    monkeypatch.setattr(viz._common, "_save", keep)
    return figures


def _labelled(fig) -> int:
    """The number of image panels of `fig`, each checked for axis labels and a title."""
    panels = [ax for ax in fig.axes if ax.images]
    for ax in panels:
        assert ax.get_xlabel() and ax.get_ylabel() and ax.get_title()
    return len(panels)


@pytest.mark.slow  # 41 x 41 x 32 and two closed loops, ~60 s
def test_cli_reach_dubins_case1_closed_loop(tmp_path, monkeypatch):
    """`fscbf reach dubins --case 1` on 41 x 41 x 32 in float32 (its default): the files,
    the fractions and the solver's numbers; and the closed loop from (0, 0, pi/3): the
    FS-CBF-QP with the refined FS-CBF reaches (3, 4) with U_c never empty, V_c > 0, its
    row in every step and no disc touched."""
    import json

    from typer.testing import CliRunner

    from fscbf.cli import app

    figures = _keep_figures(monkeypatch)
    out = tmp_path / "out"
    try:  # the command's default precision, float32 (it switches x64 off for the process)
        res = CliRunner().invoke(
            app,
            [
                "reach", "dubins", "--case", "1", "--grid", "41", "41", "32",
                "--out", str(out), "--scenario", _small_scenario(tmp_path),
            ],
        )  # fmt: skip
    finally:
        jax.config.update("jax_enable_x64", True)
    assert res.exit_code == 0, res.output
    names = {p.name for p in out.iterdir()}
    assert names == {"case1.png", "case1_tables.npz", "case1_paths.png", "summary.json"}
    s = json.loads((out / "summary.json").read_text())
    assert s["grid"]["shape"] == [41, 41, 32] and s["precision"] == "float32"
    assert s["wall_s"] > 0 and s["solver_s"] > 0
    c = s["cases"]["1"]
    fractions = {key: v for key, v in c.items() if "fraction" in key}
    assert len(fractions) == 4 and all(0 <= v <= 1 for v in fractions.values())
    assert c["fs_safe_fraction"] < c["compatible_fraction"]
    assert set(c["refinements"]) == {"h_1", "h_2", "h_3", "fs-cbf"}
    for r in c["refinements"].values():
        assert r["status"] == "CONVERGED" and r["change"] < r["tolerance"]
    fs, plain = sorted(c["closed_loop"], key=lambda r: not r["fs_row"])
    assert fs["fs_row"] and fs["outcome"] == "goal"
    assert fs["min_volume"] > 0 and fs["min_fs_cbf"] > 0 and fs["fs_row_dropped_steps"] == 0
    assert not fs["collision"] and fs["min_clearance_m"] > 0
    assert not plain["fs_row"] and not plain["collision"]
    tables = load_tables(out / "case1_tables.npz")
    assert {"h_1", "h_2", "h_3", "volume", "fs_candidate", "fs_cbf"} == set(tables)
    fs_v, cand = (np.asarray(tables[k].values) for k in ("fs_cbf", "fs_candidate"))
    assert np.all(fs_v <= cand + 1e-12)
    assert len(figures) == 2 and sum(_labelled(f) for f in figures) == 3


def test_reach_one_case_on_a_tiny_grid(tmp_path, monkeypatch):
    """The default tier's run of the Dubins study: case 2 on a tiny grid (no closed
    loop), its figure labelled; the aggressive gains leave part of the compatible space
    outside the invariant set (all three cases and Fig. 4: the slow test below)."""
    from fscbf.studies import DubinsResult, DubinsScenario, dubins

    figures = _keep_figures(monkeypatch)
    sc = DubinsScenario.load().replace(grid={"shape": [21, 21, 12]})
    s = dubins.run(sc, tmp_path, case=2, loop=False)
    assert isinstance(s, DubinsResult) and set(s.cases) == {"2"}
    assert {p.name for p in tmp_path.iterdir()} == {"case2.png", "case2_tables.npz", "summary.json"}
    assert [_labelled(f) for f in figures] == [2]
    assert s.cases["2"].compatible_not_invariant_fraction > 0
    assert s.cases["2"].closed_loop is None  # loop=False


@pytest.mark.slow  # three cases' refinements on a small grid, ~19 s
def test_reach_all_cases_figure(tmp_path, monkeypatch):
    """All three cases on a tiny grid (no closed loop): the six-panel Fig. 4 and one
    figure per case, every panel labelled; the aggressive gains leave part of the
    compatible space outside the invariant set."""
    from fscbf.studies import DubinsResult, DubinsScenario, dubins

    figures = _keep_figures(monkeypatch)
    sc = DubinsScenario.load().replace(grid={"shape": [21, 21, 12]})
    s = dubins.run(sc, tmp_path, case="all", loop=False)
    assert isinstance(s, DubinsResult) and s.grid["shape"] == [21, 21, 12]
    assert {p.name for p in tmp_path.iterdir()} == {
        *(f"case{k}{e}" for k in (1, 2, 3) for e in (".png", "_tables.npz")),
        "fig4.png",
        "summary.json",
    }
    assert [_labelled(f) for f in figures] == [2, 2, 2, 6]
    assert set(s.cases) == {"1", "2", "3"}
    assert s.cases["2"].compatible_not_invariant_fraction > 0
    assert s.to_json()["cases"]["2"]["compatible_not_invariant_fraction"] > 0
    assert all(c.closed_loop is None for c in s.cases.values())  # loop=False
    with pytest.raises(ValueError, match="case"):
        dubins.run(sc, tmp_path / "x", case=4)


def test_refine_takes_a_candidate_of_another_float_dtype():
    """A float32 candidate with x64 on (or an integer one) is solved in JAX's default
    float, like hj-reachability's grid; it used to end in a dtype error inside the solver."""
    grid = _one_disc_grid(21, 12)
    p = np.asarray(grid.states())[..., :2]
    l = np.sum(p**2, axis=-1) - R_OBS**2
    ref = refine(DubinsCar(), grid, l)
    res = refine(DubinsCar(), grid, jnp.asarray(l, jnp.float32))
    assert res.status == RefineStatus.CONVERGED
    assert res.table.values.dtype == jnp.result_type(float)
    np.testing.assert_allclose(
        np.asarray(res.table.values), np.asarray(ref.table.values), atol=1e-5
    )
