r"""A small dense QP solver for safety filters: exact, jit/vmap-compatible, infeasibility-aware.

Solves

$$\min_u \tfrac12 u^\top H u + c^\top u \quad \text{s.t.}\quad a_i u \le b_i
\ \ (\text{live rows } i)$$

with `H` symmetric positive definite, `m` small (1 to ~6) and `N` up to ~100 rows, by the
dual active-set method of Goldfarb & Idnani (1983). It starts from the unconstrained
minimum (or from a warm working set, the `warm` rows of a nearby QP, when that is a valid
dual-feasible start) and adds violated rows one at a time, keeping every iterate dual
feasible, so

- the answer is exact up to round-off (no iteration tolerance on the solution);
- infeasibility is *detected*, not guessed: the method stops with a Farkas certificate
  (a violated row that is a non-negative combination of active rows), and the rows of
  that certificate are reported as `conflict`;
- the work per iteration is an `m x m` solve, and the loop count is at most a few
  times `N` (a `lax.while_loop`, which under `vmap` runs to the slowest instance).

Precision: float64 gives solutions to ~1e-12; float32 works with tolerances to ~1e-5.

Derivatives (forward and reverse mode, with respect to `H`, `c`, `A`, `b`): the active
set is chosen without gradient (the loop runs on `stop_gradient`-ed data), and `u` and
the multipliers are differentiated through the KKT system of that final working set
`W`, $H u + c + A_W^\top \lambda_W = 0$, $A_W u = b_W$ (one `jax.custom_jvp`, linear in
the tangents, so JAX transposes it for `grad`). Where strict complementarity holds this
is the exact derivative; where the active set is about to change (an active row with a
zero multiplier, or an inactive row with zero slack) it is the one-sided derivative of
the side on which the final working set stays optimal: rows in `W` are held as
equalities, rows outside it are ignored. A step that is not `SOLVED` (infeasible, not
converged, bad input) has a zero derivative; its status says so.

Reference: D. Goldfarb and A. Idnani, "A numerically stable dual method for solving
strictly convex quadratic programs", Math. Programming 27 (1983) 1-33.
"""

from __future__ import annotations

import enum
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ._linalg import spd_solve
from .polytope import Polytope, normalize_rows

__all__ = ["QPResult", "QPStatus", "cbf_qp", "solve_qp"]


class QPStatus(enum.IntEnum):
    """Outcome of a QP solve (stored in results as an `int32`)."""

    #: optimal solution found; `u` satisfies every live row
    SOLVED = 0
    #: the live rows admit no common `u`; `conflict` marks rows that prove it
    INFEASIBLE = 1
    #: the iteration cap was hit (degenerate cycling); `u` is the last iterate
    NOT_CONVERGED = 2
    #: NaN/inf in `H`, `c`, `A`, `b` (live rows) or `u_ref`; `u` is zero
    BAD_INPUT = 3


class QPResult(eqx.Module):
    """Result of :func:`solve_qp` / :func:`cbf_qp`. Unbatched shapes:

    - `u: (m,)` the minimiser (meaningful when `status == SOLVED`);
    - `status: ()` int32, a :class:`QPStatus`;
    - `active: (N,)` bool, the rows of the final active set;
    - `multipliers: (N,)` Lagrange multipliers `lambda >= 0` (`H u + c + A^T lambda = 0`);
    - `conflict: (N,)` bool, for `INFEASIBLE` the rows of the infeasibility certificate
      (they alone admit no solution); all `False` otherwise;
    - `iterations: ()` int32.
    """

    u: Array
    status: Array
    active: Array
    multipliers: Array
    conflict: Array
    iterations: Array

    @property
    def feasible(self) -> Array:
        """`status == SOLVED`, bool."""
        return self.status == QPStatus.SOLVED


class _State(eqx.Module):
    z: Array  # (m,) primal iterate in whitened coordinates
    lam: Array  # (N,) multipliers
    W: Array  # (m,) int32 active rows, -1 = empty slot
    in_w: Array  # (N,) bool, the same set as a row mask
    p: Array  # () int32 row being added, -1 = none
    it: Array  # () int32
    status: Array  # () int32, -1 while running
    conflict: Array  # (N,) bool


def _tolerances(dtype: jnp.dtype) -> tuple[float, float]:
    eps = float(jnp.finfo(dtype).eps)
    # (primal feasibility on unit-norm rows, linear-dependence threshold on ||d||^2/||g||^2)
    return (1e-9, 100 * eps) if eps < 1e-10 else (1e-5, 100 * eps)


def _warm_state(
    G: Array, h: Array, live: Array, z0: Array, warm: Array, feas_tol: float, dep_tol: float
) -> _State:
    """The dual-feasible start on a warm working set: the first `m` rows of `warm` (the
    previous step's active rows), `z` the projection of `z0` onto their equality set and
    `lambda` its multipliers; the cold start (no rows) unless those rows are live, linearly
    independent (Gram determinant above `dep_tol`), met with equality and have
    `lambda >= 0` -- the conditions under which Goldfarb-Idnani may start there."""
    N, m = G.shape
    want = warm & live
    order = jnp.cumsum(want) - 1  # slot of each wanted row
    take = want & (order < m)
    W = (
        jnp.full(m, -1, jnp.int32)
        .at[jnp.where(take, order, m)]
        .set(jnp.arange(N, dtype=jnp.int32), mode="drop")
    )
    valid = W >= 0
    Wi = jnp.where(valid, W, 0)
    GW = jnp.where(valid[:, None], G[Wi], 0.0)
    hW = jnp.where(valid, h[Wi], 0.0)
    K = jnp.sum(GW[:, None, :] * GW[None, :, :], axis=2) + jnp.diag(jnp.where(valid, 0.0, 1.0))
    lamW = jnp.where(valid, spd_solve(K, jnp.sum(GW * z0[None, :], axis=1) - hW), 0.0)
    z = z0 - jnp.sum(GW * lamW[:, None], axis=0)
    res = jnp.where(valid, jnp.sum(GW * z[None, :], axis=1) - hW, 0.0)
    ok = jnp.any(valid) & (jnp.linalg.det(K) > dep_tol) & jnp.all(lamW >= 0.0)
    ok = ok & jnp.all(jnp.isfinite(z)) & jnp.all(jnp.abs(res) <= feas_tol * (1.0 + jnp.abs(hW)))
    lam = jnp.zeros(N, G.dtype).at[jnp.where(valid, W, N)].set(lamW, mode="drop")
    return _State(
        z=jnp.where(ok, z, z0),
        lam=jnp.where(ok, lam, 0.0),
        W=jnp.where(ok, W, -1),
        in_w=take & ok,
        p=jnp.asarray(-1, dtype=jnp.int32),
        it=jnp.asarray(0, dtype=jnp.int32),
        status=jnp.asarray(-1, dtype=jnp.int32),
        conflict=jnp.zeros(N, dtype=bool),
    )


def _projection_dual(
    G: Array,
    h: Array,
    live: Array,
    z0: Array,
    max_iter: int,
    feas_tol: float,
    dep_tol: float,
    warm: Array | None = None,
) -> _State:
    """Goldfarb-Idnani for `min 0.5 ||z - z0||^2  s.t.  G z <= h` on the `live` rows,
    from the unconstrained minimum or, with `warm: (N,)` bool, from the working set of
    those rows when it is a valid start (see `_warm_state`).

    Rows of `G` are unit norm (or zero); dead rows must be `G_i = 0, h_i = 1`.
    """
    N, m = G.shape
    slots = jnp.arange(m)

    def cond(s: _State) -> Array:
        return s.status < 0

    def body(s: _State) -> _State:
        # choose the most violated row, unless a previous partial step left one pending
        viol = G @ s.z - h
        cand = jnp.where(live & ~s.in_w, viol, -jnp.inf)
        p_new = jnp.argmax(cand).astype(jnp.int32)
        optimal = (s.p < 0) & (cand[p_new] <= feas_tol * (1.0 + jnp.abs(h[p_new])))
        p = jnp.where(s.p >= 0, s.p, p_new)

        valid = s.W >= 0
        Wi = jnp.where(valid, s.W, 0)
        GW = jnp.where(valid[:, None], G[Wi], 0.0)  # (m, m)
        gp = G[p]
        K = GW @ GW.T + jnp.diag(jnp.where(valid, 0.0, 1.0))
        r = spd_solve(K, GW @ gp)  # dual step direction on the active rows
        r = jnp.where(valid, r, 0.0)
        d = gp - GW.T @ r  # gp projected onto the null space of the active rows
        dd = d @ d
        gg = gp @ gp
        s_p = gp @ s.z - h[p]

        has_free = jnp.any(~valid)
        full_ok = (dd > dep_tol * jnp.maximum(gg, 1e-300)) & has_free
        t1 = jnp.where(full_ok, s_p / jnp.where(full_ok, dd, 1.0), jnp.inf)
        pos = valid & (r > dep_tol)
        ratios = jnp.where(pos, s.lam[Wi] / jnp.where(pos, r, 1.0), jnp.inf)
        j = jnp.argmin(ratios)
        t2 = ratios[j]
        infeasible = ~optimal & ~jnp.isfinite(t1) & ~jnp.isfinite(t2)
        full = t1 <= t2
        t = jnp.minimum(t1, t2)
        t = jnp.where(jnp.isfinite(t), t, 0.0)

        step = ~optimal & ~infeasible
        z = jnp.where(step, s.z - t * d, s.z)
        lam = s.lam.at[Wi].add(jnp.where(step & valid, -t * r, 0.0))
        lam = lam.at[p].add(jnp.where(step, t, 0.0))
        # full step: p joins the first free slot; partial step: active row W[j] leaves
        free = jnp.argmax(~valid)
        W_full = s.W.at[free].set(p)
        lam_part = lam.at[Wi[j]].set(0.0)
        W_part = jnp.where(slots == j, -1, s.W)
        W = jnp.where(step & full, W_full, jnp.where(step, W_part, s.W))
        in_w = jnp.where(
            step & full,
            s.in_w.at[p].set(True),
            jnp.where(step, s.in_w.at[Wi[j]].set(False), s.in_w),
        )
        lam = jnp.where(step & ~full, lam_part, lam)
        lam = jnp.maximum(lam, 0.0)
        p_next = jnp.where(step & ~full, p, -1).astype(jnp.int32)

        it = s.it + 1
        status = jnp.where(
            optimal,
            QPStatus.SOLVED,
            jnp.where(
                infeasible,
                QPStatus.INFEASIBLE,
                jnp.where(it >= max_iter, QPStatus.NOT_CONVERGED, -1),
            ),
        ).astype(jnp.int32)
        # certificate: e_p - sum_j r_j e_{W_j} >= 0 with G^T y = 0 and h^T y < 0
        conflict = jnp.zeros(N, dtype=bool).at[p].set(True)
        conflict = conflict.at[jnp.where(valid & (r < -dep_tol), Wi, N)].set(True, mode="drop")
        conflict = jnp.where(infeasible, conflict, s.conflict)
        return _State(z, lam, W, in_w, p_next, it, status, conflict)

    if warm is None:
        init = _State(
            z=z0,
            lam=jnp.zeros(N, dtype=G.dtype),
            W=jnp.full(m, -1, dtype=jnp.int32),
            in_w=jnp.zeros(N, dtype=bool),
            p=jnp.asarray(-1, dtype=jnp.int32),
            it=jnp.asarray(0, dtype=jnp.int32),
            status=jnp.asarray(-1, dtype=jnp.int32),
            conflict=jnp.zeros(N, dtype=bool),
        )
    else:
        init = _warm_state(G, h, live, z0, warm, feas_tol, dep_tol)
    return jax.lax.while_loop(cond, body, init)


#: refinement passes of the float32 final working-set projection (see _polish)
POLISH_STEPS = 3


def _polish(G: Array, h: Array, z0: Array, s: _State) -> Array:
    """The solution recomputed from the final working set: the projection of `z0` onto
    `{z | G_W z = h_W}`, `z = z0 - G_W^T K^{-1} (G_W z0 - h_W)`, `K = G_W G_W^T`, with
    iterative refinement. Goldfarb-Idnani updates `z` step by step; a long step (a large
    FS slack) on nearly dependent active rows drifts off the active rows, by up to ~0.1 in
    float32 and ~1e-8 in float64, which this removes."""
    valid = s.W >= 0
    Wi = jnp.where(valid, s.W, 0)
    GW = jnp.where(valid[:, None], G[Wi], 0.0)
    hW = jnp.where(valid, h[Wi], 0.0)
    K = GW @ GW.T + jnp.diag(jnp.where(valid, 0.0, 1.0))
    z = z0
    for _ in range(POLISH_STEPS + 1):
        res = jnp.where(valid, GW @ z - hW, 0.0)
        z = z - GW.T @ jnp.where(valid, spd_solve(K, res), 0.0)
    return z


@jax.custom_jvp
def _on_working_set(
    H: Array, c: Array, A: Array, b: Array, u: Array, lam: Array, W: Array, ok: Array
) -> tuple[Array, Array]:
    """`(u, lam)` as solved; the JVP is that of the equality-constrained QP on the working
    set `W: (m,)` (row indices, -1 = empty slot): the KKT system
    `[[H, A_W^T], [A_W, 0]] (du, dlam_W) = (-(dH u + dc + dA^T lam), db_W - dA_W u)`,
    zero where `ok` is False. `A: (N, m)` with `N >= 1`."""
    return u, lam


@_on_working_set.defjvp
def _on_working_set_jvp(primals, tangents):  # type: ignore[no-untyped-def]
    H, _, A, _, u, lam, W, ok = primals
    dH, dc, dA, db = tangents[:4]
    N, m = A.shape
    valid = W >= 0
    Wi = jnp.where(valid, W, 0)
    AW = jnp.where(valid[:, None], A[Wi], 0.0)
    Hs = 0.5 * (H + H.T)
    dHs = 0.5 * (dH + dH.T)
    K = jnp.block([[Hs, AW.T], [AW, -jnp.diag(jnp.where(valid, 0.0, 1.0))]])
    K = jnp.where(ok, K, jnp.eye(2 * m, dtype=K.dtype))  # never a singular solve
    r1 = -(dHs @ u + dc + dA.T @ lam)
    r2 = jnp.where(valid, db[Wi] - jnp.sum(dA[Wi] * u[None, :], axis=1), 0.0)
    sol = jnp.linalg.solve(K, jnp.concatenate([r1, r2]))
    du = jnp.where(ok, sol[:m], 0.0)
    dlam = jnp.zeros(N, sol.dtype).at[jnp.where(valid, W, N)].set(sol[m:], mode="drop")
    return (u, lam), (du, jnp.where(ok, dlam, 0.0))


@functools.partial(jax.jit, static_argnames=("max_iter", "tol", "identity"))
def solve_qp(
    H: Array,
    c: Array,
    P: Polytope,
    *,
    max_iter: int | None = None,
    tol: float | None = None,
    identity: bool = False,
    warm: Array | None = None,
) -> QPResult:
    r"""Solve $\min_u \tfrac12 u^\top H u + c^\top u$ s.t. `P.A u <= P.b` (live rows).

    **Arguments:**

    - `H`: `(m, m)` symmetric positive definite.
    - `c`: `(m,)`.
    - `P`: the constraint :class:`~fscbf.Polytope` with `A: (N, m)`, `b: (N,)`, `mask: (N,)`.
    - `max_iter`: iteration cap (static), default `5 (N + m)`.
    - `tol`: primal feasibility tolerance on unit-normalised rows, default `1e-9` in
      float64 and `1e-5` in float32.
    - `identity`: promise that `H` is the identity (static), skipping the whitening.
    - `warm`: `(N,)` bool, optionally, a warm start: the `active` rows of a nearby QP
      (the previous step's along a rollout). The solver starts on that working set when
      it is a valid dual-feasible start (live, independent rows with multipliers >= 0)
      and from the unconstrained minimum otherwise; the minimiser and the status are the
      same (the QP has one minimiser), reached in fewer iterations; on a degenerate or
      infeasible QP the final active set and the certificate rows may differ.

    **Returns:** a :class:`QPResult`. Unbatched; use `jax.vmap` for batches. Jit-compiled
    (once per shape and dtype). `u` and `multipliers` are differentiable (forward and
    reverse mode) in `H`, `c`, `P.A`, `P.b` through the final working set (see the
    module docstring: one-sided at active-set changes, zero when not `SOLVED`).
    """
    A, b, mask = P.A, P.b, P.mask
    N, m = A.shape
    if H.shape != (m, m):
        raise ValueError(f"`H` must have shape ({m}, {m}) to match `A` {A.shape}; got {H.shape}.")
    if c.shape != (m,):
        raise ValueError(f"`c` must have shape ({m},) to match `A` {A.shape}; got {c.shape}.")
    dtype = jnp.result_type(A.dtype, b.dtype, H.dtype, c.dtype)
    A, b, H, c = (v.astype(dtype) for v in (A, b, H, c))
    diff = (H, c, jnp.where(mask[:, None], A, 0.0), jnp.where(mask, b, 0.0))
    # the solver picks the working set without gradient; `_on_working_set` differentiates
    A, b, H, c = (jax.lax.stop_gradient(v) for v in (A, b, H, c))
    feas_tol, dep_tol = _tolerances(dtype)
    feas_tol = feas_tol if tol is None else tol
    max_iter = 5 * (N + m) if max_iter is None else int(max_iter)

    live_vals = jnp.where(mask[:, None], A, 0.0)
    bad = ~(
        jnp.all(jnp.isfinite(live_vals))
        & jnp.all(jnp.isfinite(jnp.where(mask, b, 0.0)))
        & jnp.all(jnp.isfinite(H))
        & jnp.all(jnp.isfinite(c))
    )
    A = jnp.where(mask[:, None] & ~bad, A, 0.0)
    b = jnp.where(mask & ~bad, b, 1.0)
    H = jnp.where(bad, jnp.eye(m, dtype=dtype), H)
    c = jnp.where(bad, 0.0, c)

    # whiten: z = L^T u turns the objective into 0.5 ||z - z0||^2
    if identity:
        G, z0 = A, -c
    else:
        L = jnp.linalg.cholesky(H)
        G = jax.scipy.linalg.solve_triangular(L, A.T, lower=True).T  # (N, m)
        z0 = -jax.scipy.linalg.solve_triangular(L, c, lower=True)
    G, h, scale, nonzero = normalize_rows(G, b)
    # a gain below what the dtype resolves beside its offset (`b / ||a||` overflows) is a
    # row on its offset alone, as a zero row
    nonzero = nonzero & jnp.isfinite(h)
    G = jnp.where(nonzero[:, None], G, 0.0)
    # zero rows: vacuous when b >= 0; when b < 0 they alone are infeasible, so give them
    # a huge violation that the solver picks first and cannot fix
    h = jnp.where(nonzero, h, jnp.where(b < 0, -jnp.finfo(dtype).max / 4, 1.0))
    live = mask & (nonzero | (b < 0)) & ~bad

    if N == 0:  # no rows: the unconstrained minimiser (static shape, decided at trace time)
        G, h, live = jnp.zeros((1, m), dtype), jnp.ones(1, dtype), jnp.zeros(1, dtype=bool)
    if warm is not None:
        if warm.shape != (N,):
            raise ValueError(
                f"`warm` must have shape ({N},) to match `A` {A.shape}; got {warm.shape}."
            )
        warm = warm.astype(bool)
    if N == 0:
        warm = None
    s = _projection_dual(G, h, live, z0, max_iter, feas_tol, dep_tol, warm)
    low = jnp.finfo(dtype).eps > 1e-10
    if low:  # float32: re-solve on the final working set (see _polish)
        z = _polish(G, h, z0, s)
        s = eqx.tree_at(lambda s: s.z, s, jnp.where(s.status == QPStatus.SOLVED, z, s.z))
    # never a wrong answer with status SOLVED: every live row must hold at the end (to
    # 1e-4 in float32; float64 keeps its ~1e-9 round-off drift, flagged beyond 1e-6)
    viol = jnp.max(jnp.where(live, G @ s.z - h - feas_tol * (1.0 + jnp.abs(h)), -jnp.inf))
    wrong = (s.status == QPStatus.SOLVED) & (viol > (10.0 * feas_tol if low else 1e-6))
    s = eqx.tree_at(
        lambda s: s.status, s, jnp.where(wrong, QPStatus.NOT_CONVERGED, s.status).astype(jnp.int32)
    )
    s = eqx.tree_at(lambda s: (s.lam, s.conflict), s, (s.lam[:N], s.conflict[:N]))
    scale = scale[:N]
    u = s.z if identity else jax.scipy.linalg.solve_triangular(L.T, s.z, lower=False)
    status = jnp.where(bad, QPStatus.BAD_INPUT, s.status).astype(jnp.int32)
    u = jnp.where(bad, 0.0, u)
    lam = jnp.where(bad, 0.0, s.lam / scale)
    Hd, cd, Ad, bd = diff
    if N == 0:  # one vacuous row for the derivative's shapes
        Ad, bd, lam_d = jnp.zeros((1, m), dtype), jnp.ones(1, dtype), jnp.zeros(1, dtype)
    else:
        lam_d = lam
    u, lam_d = _on_working_set(Hd, cd, Ad, bd, u, lam_d, s.W, status == QPStatus.SOLVED)
    return QPResult(
        u=u,
        status=status,
        active=s.in_w[:N] & ~bad,
        multipliers=lam_d[:N],
        conflict=s.conflict & ~bad,
        iterations=s.it,
    )


@functools.partial(jax.jit, static_argnames=("max_iter", "tol"))
def cbf_qp(
    P: Polytope,
    u_ref: Array,
    *,
    max_iter: int | None = None,
    tol: float | None = None,
    warm: Array | None = None,
) -> QPResult:
    r"""The CBF-QP (paper eq. (5)): $\arg\min_u \|u - u_{ref}\|^2$ s.t. `P.A u <= P.b`.

    **Arguments:** `P` with `A: (N, m)`, `b: (N,)`, `mask: (N,)`; `u_ref: (m,)`; keyword
    options (`max_iter`, `tol`, `warm`) as :func:`solve_qp`.

    **Returns:** a :class:`QPResult` (`u`, `status`, `feasible`, `active`, `conflict`, ...).
    """
    u_ref = jnp.asarray(u_ref)
    m = P.A.shape[1]
    if u_ref.shape != (m,):
        raise ValueError(
            f"`u_ref` must have shape ({m},) to match `P.A` {P.A.shape}; got {u_ref.shape}."
        )
    dtype = jnp.result_type(P.A.dtype, u_ref.dtype)
    eye = jnp.eye(m, dtype=dtype)
    return solve_qp(
        eye, -u_ref.astype(dtype), P, max_iter=max_iter, tol=tol, identity=True, warm=warm
    )
