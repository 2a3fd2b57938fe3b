"""The dense dual active-set QP against daqp and cvxpy + Clarabel.

Instances are padded with masked rows to fixed shapes (`NQP` rows for batches,
`helpers.NPAD` for single instances), so the solver compiles once per dimension. Masked
rows never enter the active set, so a padded solve takes the same steps as the unpadded
one; only its iteration cap `5 (N + m)` is larger, which the tests check separately
against the unpadded `N`."""

import cvxpy as cp
import daqp
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import NPAD, pad_batch, pad_to, random_qp, run_batched
from hypothesis import given, settings
from hypothesis import strategies as st

import fscbf
from fscbf import Polytope, QPStatus, cbf_qp, solve_qp

NQP = 64  # rows every batched QP instance is padded to


def _cbf_qp(A, b, mask, u):
    return cbf_qp(Polytope(A, b, mask), u)


def batched_cbf_qp(A, b, u):
    """`cbf_qp` on each instance (`A: (K, N, m)`, `b: (K, N)`, `u: (K, m)`), padded to
    `NQP` rows; numpy results for the `N` rows given."""
    N = A.shape[1]
    res = run_batched(_cbf_qp, *pad_batch(A, b, N=NQP), u)
    assert np.all(res.iterations < 5 * (N + A.shape[2])), "over the unpadded iteration cap"
    return jax.tree_util.tree_map(
        lambda x: x[:, :N] if x.ndim == 2 and x.shape[1] == NQP else x, res
    )


def padded_cbf_qp(A, b, u, mask=None):
    """`cbf_qp` on one instance padded to `NPAD` rows (`A: (N, m)` with `N <= NPAD`);
    numpy results for the `N` rows given, the padding checked to stay out of it."""
    N, m = np.shape(A)
    res = jax.tree_util.tree_map(np.asarray, cbf_qp(Polytope(*pad_to(A, b, mask)), jnp.asarray(u)))
    assert res.iterations < 5 * (N + m), "over the unpadded iteration cap"
    assert not np.any(res.active[N:] | res.conflict[N:]) and np.all(res.multipliers[N:] == 0)
    return eqx.tree_at(
        lambda r: (r.active, r.multipliers, r.conflict),
        res,
        (res.active[:N], res.multipliers[:N], res.conflict[:N]),
    )


def _daqp(H, c, A, b):
    x, _, flag, _ = daqp.solve(
        np.asarray(H, float), np.asarray(c, float), np.asarray(A, float), np.asarray(b, float)
    )
    assert flag in (1, -1), f"daqp exit flag {flag}"
    return x, flag == 1


def _batch(seed, m, N, count):
    rng = np.random.default_rng(seed)
    data = [random_qp(rng, m, N, infeasible=bool(i % 2)) for i in range(count)]
    return tuple(np.stack([d[k] for d in data]) for k in range(3))


@pytest.mark.parametrize("m", [1, 2, 3, 4])
@pytest.mark.parametrize("N", [4, 13, 32, 64])
def test_against_daqp(m, N):
    """4 x 4 x 250 = 4000 random instances, half infeasible by construction."""
    A, b, u = _batch(1000 * m + N, m, N, 250)
    res = batched_cbf_qp(A, b, u)
    status = res.status
    assert set(np.unique(status)) <= {QPStatus.SOLVED, QPStatus.INFEASIBLE}
    for i in range(len(A)):
        x, feasible = _daqp(np.eye(m), -u[i], A[i], b[i])
        assert feasible == (i % 2 == 0)
        assert (status[i] == QPStatus.SOLVED) == feasible, f"instance {i}"
        if feasible:
            np.testing.assert_allclose(res.u[i], x, atol=1e-6)
            # KKT: stationarity, complementary slackness, dual feasibility
            lam = res.multipliers[i]
            assert np.all(lam >= 0)
            np.testing.assert_allclose(res.u[i] - u[i] + A[i].T @ lam, 0, atol=1e-8)
            slack = b[i] - A[i] @ res.u[i]
            assert np.all(slack >= -1e-8)
            np.testing.assert_allclose(lam * slack, 0, atol=1e-8)
        else:
            # the conflict rows alone are infeasible: a certificate, not a guess
            rows = res.conflict[i]
            assert 1 <= rows.sum() <= m + 1
            _, sub_feasible = _daqp(np.eye(m), -u[i], A[i][rows], b[i][rows])
            assert not sub_feasible


def test_against_clarabel():
    """cvxpy + Clarabel as a second, interior-point reference."""
    for m in (2, 3):
        A, b, u = _batch(7 + m, m, 20, 100)
        res = batched_cbf_qp(A, b, u)
        x = cp.Variable(m)
        Ap, bp, up = cp.Parameter((20, m)), cp.Parameter(20), cp.Parameter(m)
        prob = cp.Problem(cp.Minimize(cp.sum_squares(x - up)), [Ap @ x <= bp])
        for i in range(len(A)):
            Ap.value, bp.value, up.value = A[i], b[i], u[i]
            prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
            feasible = prob.status == cp.OPTIMAL
            assert prob.status in (cp.OPTIMAL, cp.INFEASIBLE)
            assert (int(res.status[i]) == QPStatus.SOLVED) == feasible
            if feasible:
                np.testing.assert_allclose(res.u[i], x.value, atol=1e-6)


def test_general_hessian_against_daqp():
    rng = np.random.default_rng(3)
    for _ in range(200):
        m, N = 3, 15
        A, b, _ = random_qp(rng, m, N, infeasible=False)
        M = rng.normal(size=(m, m))
        H = M @ M.T + 0.1 * np.eye(m)
        c = rng.normal(size=m) * 3
        res = solve_qp(jnp.asarray(H), jnp.asarray(c), Polytope(A, b))
        x, feasible = _daqp(H, c, A, b)
        assert feasible and int(res.status) == QPStatus.SOLVED
        np.testing.assert_allclose(res.u, x, atol=1e-6)
        np.testing.assert_allclose(H @ res.u + c + A.T @ res.multipliers, 0, atol=1e-8)


def test_degenerate_rows():
    box = fscbf.Box(-jnp.ones(2), jnp.ones(2)).as_polytope()
    # the same row three times, a nearly parallel one, and the box: a vertex at (1, 1)
    A = np.concatenate([np.array([[1.0, 1.0]] * 3 + [[1.0, 1.0 + 1e-9]]), box.A])
    b = np.concatenate([np.array([1.0, 1.0, 1.0, 1.0]), box.b])
    res = padded_cbf_qp(A, b, [3.0, 3.0])
    assert int(res.status) == QPStatus.SOLVED
    np.testing.assert_allclose(res.u, [0.5, 0.5], atol=1e-8)
    # a zero row: vacuous with b >= 0, infeasible alone with b < 0
    Z = np.concatenate([np.zeros((1, 2)), box.A])
    ok = padded_cbf_qp(Z, np.r_[0.0, box.b], [2.0, 0.0])
    assert int(ok.status) == QPStatus.SOLVED
    np.testing.assert_allclose(ok.u, [1.0, 0.0])
    bad = padded_cbf_qp(Z, np.r_[-1.0, box.b], np.zeros(2))
    assert int(bad.status) == QPStatus.INFEASIBLE
    np.testing.assert_array_equal(bad.conflict, [True, False, False, False, False])


def test_mask_and_bad_input():
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [np.nan, 1.0]])
    b = np.array([-1.0, -1.0, 0.0])
    # rows 0 and 1 conflict (u0 <= -1 and u0 >= 1); masked out, garbage included, they vanish
    free = padded_cbf_qp(A, b, np.zeros(2), mask=np.array([True, False, False]))
    assert int(free.status) == QPStatus.SOLVED
    np.testing.assert_allclose(free.u, [-1.0, 0.0])
    both = padded_cbf_qp(A[:2], b[:2], np.zeros(2))
    assert int(both.status) == QPStatus.INFEASIBLE
    np.testing.assert_array_equal(both.conflict, [True, True])
    nan_row = padded_cbf_qp(A, b, np.zeros(2))
    assert int(nan_row.status) == QPStatus.BAD_INPUT
    assert np.all(np.isfinite(nan_row.u))
    nan_ref = padded_cbf_qp(A[:1], b[:1], [np.inf, 0.0])
    assert int(nan_ref.status) == QPStatus.BAD_INPUT
    # no rows at all (a shape of its own): the answer is u_ref
    empty = cbf_qp(Polytope(jnp.zeros((0, 2)), jnp.zeros(0)), jnp.array([0.3, 0.4]))
    np.testing.assert_allclose(empty.u, [0.3, 0.4])


def test_jit_matches_eager_and_float32():
    """One instance at a time (unpadded: N = NPAD) against the padded vmapped batch, in
    float64 and float32."""
    A, b, u = _batch(11, 2, NPAD, 20)
    eager = [padded_cbf_qp(A[i], b[i], u[i]) for i in range(20)]
    batched = batched_cbf_qp(A, b, u)
    f32 = batched_cbf_qp(A.astype(np.float32), b.astype(np.float32), u.astype(np.float32))
    assert batched.u.dtype == jnp.float64 and f32.u.dtype == jnp.float32
    for i, e in enumerate(eager):
        assert int(e.status) == int(batched.status[i]) == int(f32.status[i])
        np.testing.assert_allclose(e.u, batched.u[i], atol=1e-12)
        if int(e.status) == QPStatus.SOLVED:
            np.testing.assert_allclose(f32.u[i], e.u, atol=1e-4)


def test_nice_errors():
    P = Polytope(jnp.ones((3, 2)), jnp.ones(3))
    with pytest.raises(ValueError, match="`u_ref`"):
        cbf_qp(P, jnp.ones(3))
    with pytest.raises(ValueError, match="`H`"):
        solve_qp(jnp.eye(3), jnp.ones(2), P)


@settings(max_examples=200, deadline=None)
@given(
    m=st.integers(1, 3),
    N=st.integers(1, 12),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([1e-3, 1.0, 1e3]),
)
def test_property_verdict_and_solution(m, N, seed, scale):
    """Arbitrary (unstructured) rows over many scales: same verdict and solution as daqp
    (rows padded to a fixed N = 12)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(N, m)) * scale
    b = rng.normal(size=N) * scale
    u = rng.normal(size=m)
    res = padded_cbf_qp(A, b, u)
    # the same QP with unit rows: daqp's absolute primal tolerance (1e-6) would otherwise
    # accept violations of ~1e-6 / |a_i| at scale 1e-3 (found: m=1, N=3, seed=2**31-1)
    nrm = np.linalg.norm(A, axis=1)
    x, feasible = _daqp(np.eye(m), -u, A / nrm[:, None], b / nrm)
    assert (int(res.status) == QPStatus.SOLVED) == feasible
    if feasible:
        np.testing.assert_allclose(res.u, x, atol=1e-6 * max(1.0, np.abs(x).max()))


def test_float32_long_step_on_nearly_dependent_rows_is_feasible():
    """The FS-CBF-QP's lifted QP at the crowd scene's first step, in float32: a long step
    (slack z_3 ~ -813) on active rows that are nearly dependent (the FS row is within 3e-3
    of the span of two box rows). The step-by-step updates drifted 0.78 off the box row
    omega <= 2 with status SOLVED; the final working-set solve puts it back, and a wrong
    answer would read NOT_CONVERGED, never SOLVED."""
    rows = [[4.0000005, 4.1599994], [2.0000002, 4.1599998], [3.9999998, -3.1200006],
            [1.9999998, -3.1200004], [5.4000001, 1.2999994], [5.4000001, -0.7800004],
            [6.4000001, 1.5599993], [6.4000001, -1.0400006], [6.4000001, 2.3399992],
            [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]  # fmt: skip
    b = [37.500004, 22.299997, 24.060007, 8.860003, -1.299995, -3.006791, 17.020004,
         14.620003, 22.420013, 2.0, 2.0, 2.0, 2.0]  # fmt: skip
    lgv, drift, V, u_ref = (
        np.array([-20.430433, 0.934964]),
        -72.88176,
        4.442077,
        [6.750002, 0.927294],
    )
    A = np.c_[np.array(rows), np.zeros(len(rows))]
    A = np.r_[A, [[-lgv[0], -lgv[1], 1 / np.sqrt(1000.0)]]]
    b = np.r_[b, drift + (V - 0.01)]
    z_ref = np.r_[u_ref, 0.0]
    ref, feasible = _daqp(
        np.eye(3), -z_ref, A / np.linalg.norm(A, axis=1)[:, None], b / np.linalg.norm(A, axis=1)
    )
    assert feasible
    P = Polytope(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32))
    res = cbf_qp(P, jnp.asarray(z_ref, jnp.float32))
    assert int(res.status) == QPStatus.SOLVED
    assert float(jnp.max(P.residual(res.u) / jnp.linalg.norm(P.A, axis=1))) <= 1e-4
    np.testing.assert_allclose(np.asarray(res.u), ref, rtol=1e-5, atol=1e-4)
