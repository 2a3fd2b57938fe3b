r"""A small dense LP solver: $\max_y c^\top y$ s.t. $G y \le h$ on live rows.

Two-phase revised simplex with Bland's rule on the standard-form dual
$\min h^\top\lambda$ s.t. $G^\top\lambda = c$, $\lambda \ge 0$ (k = len(y) equality rows,
N columns), which has a `k x k` basis for `k <= 5` variables and any number of rows. Its
simplex multipliers are the primal solution `y`. Every iterate is a fixed-size pytree, so
the solver runs under `jit` and `vmap`.

Each iteration inverts the `k x k` basis once, unrolled into elementwise ops
(:func:`fscbf._linalg.small_inverse`): three LAPACK solves per pivot cost several times
more on XLA:CPU than the whole rest of the iteration. A *warm basis* (the optimal basis of
a nearby LP, e.g. the previous step's along a rollout) starts phase 2 directly when it is
a valid start -- `k` distinct live rows, a nonsingular basis, `B^{-1} c >= 0` (primal
feasible in the standard form, well conditioned) -- and is ignored otherwise; the optimal
value is the same either way (the optimal vertex too where it is unique), only the pivots
to reach it differ.
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .._linalg import small_inverse


class LPStatus(enum.IntEnum):
    OPTIMAL = 0
    INFEASIBLE = 1  # the primal has no feasible y
    UNBOUNDED = 2  # c^T y is unbounded above
    NOT_CONVERGED = 3


class LPResult(eqx.Module):
    y: Array  # (k,) primal solution
    lam: Array  # (N,) dual solution (multipliers of G y <= h)
    basis: Array  # (k,) int32 basis columns; >= N are artificial
    status: Array  # () int32 LPStatus
    iterations: Array  # () int32 simplex iterations (pivots and phase changes)
    iterations: Array  # () int32 simplex iterations (pivots and phase changes)


class _S(eqx.Module):
    B: Array
    phase: Array
    it: Array
    status: Array


def _inverse(Bm: Array) -> Array:
    k = Bm.shape[0]
    inv = small_inverse([[Bm[i, j] for j in range(k)] for i in range(k)])
    return jnp.stack([jnp.stack(r) for r in inv])


def _mv(M: Array, v: Array) -> Array:
    """`M @ v` as an elementwise reduction (no tiny dot kernel)."""
    return jnp.sum(M * v[None, :], axis=1)


def solve_lp(
    G: Array,
    h: Array,
    live: Array,
    c: Array,
    max_iter: int | None = None,
    basis: Array | None = None,
    scale: Array | None = None,
) -> LPResult:
    """`max c^T y  s.t.  G[i] y <= h[i]` for live rows; `G: (N, k)`, `h: (N,)`, `c: (k,)`;
    `basis: (k,)` int32 an optional warm basis (see the module docstring); `scale` the
    size of the offsets that bind, which the tolerances are relative to (default
    `1 + max |h_i|` over live rows: a far redundant row then loosens them, so a caller
    that knows the binding rows passes theirs)."""
    N, k = G.shape
    dtype = G.dtype
    max_iter = 20 * (N + k) if max_iter is None else max_iter
    sign = jnp.where(c < 0, -1.0, 1.0).astype(dtype)
    cols = jnp.concatenate([G.T, jnp.diag(sign)], axis=1)  # (k, N + k)
    if scale is None:
        scale = 1.0 + jnp.max(jnp.where(live, jnp.abs(h), 0.0))
    low = jnp.finfo(dtype).eps > 1e-10
    # reduced-cost tolerance: a basis is optimal to within it, so the primal answer is
    # feasible to about it; 1e3 eps in float64, 30 eps in float32 (1e3 eps = 1.2e-4 there
    # left Chebyshev radii 1e-3 too large)
    tol_d = (30.0 if low else 1e3) * jnp.finfo(dtype).eps * scale
    tol_piv = 1e3 * jnp.finfo(dtype).eps
    # phase I ends infeasible (the primal unbounded) above this sum of artificials: 1e3
    # tol_d in float64; float32's would be 0.1 (an unbounded LP came out OPTIMAL with
    # artificials of ~0.1 left in the basis), so 300 tol_d there
    tol_p1 = (300.0 if low else 1e3) * tol_d
    cost1 = jnp.concatenate([jnp.zeros(N, dtype), jnp.ones(k, dtype)])
    cost2 = jnp.concatenate([jnp.where(live, h, 0.0), jnp.zeros(k, dtype)])
    allowed = jnp.concatenate([live, jnp.zeros(k, dtype=bool)])

    def body(s: _S) -> _S:
        Binv = _inverse(cols[:, s.B])
        xB = _mv(Binv, c)
        cost = jnp.where(s.phase == 1, cost1, cost2)
        y = _mv(Binv.T, cost[s.B])
        d = cost - jnp.sum(cols * y[:, None], axis=0)
        in_b = jnp.zeros(N + k, dtype=bool).at[s.B].set(True)
        enter_ok = allowed & ~in_b & (d < -tol_d)
        any_enter = jnp.any(enter_ok)
        j = jnp.argmax(enter_ok)  # Bland: lowest eligible index
        alpha = _mv(Binv, cols[:, j])
        art = s.B >= N
        forced = art & (s.phase == 2) & (jnp.abs(alpha) > tol_piv)
        pos = alpha > tol_piv
        ratio = jnp.where(
            forced, 0.0, jnp.where(pos, jnp.maximum(xB, 0.0) / jnp.where(pos, alpha, 1.0), jnp.inf)
        )
        rmin = jnp.min(ratio)
        # Bland: among ties the lowest basic index leaves
        ties = ratio <= rmin + tol_piv * (1.0 + rmin)
        leave = jnp.argmin(jnp.where(ties, s.B, N + k + 1))
        unbounded_dir = ~jnp.isfinite(rmin)
        phase1_obj = jnp.sum(cost1[s.B] * xB)
        # phase transitions and stops
        done_phase = ~any_enter
        infeasible_dual = done_phase & (s.phase == 1) & (phase1_obj > tol_p1)
        optimal = done_phase & (s.phase == 2)
        to_phase2 = done_phase & (s.phase == 1) & ~infeasible_dual
        dual_unbounded = any_enter & unbounded_dir
        pivot = any_enter & ~unbounded_dir
        B = jnp.where(pivot, s.B.at[leave].set(j.astype(jnp.int32)), s.B)
        it = s.it + 1
        status = jnp.where(
            optimal,
            LPStatus.OPTIMAL,
            jnp.where(
                infeasible_dual,
                LPStatus.UNBOUNDED,
                jnp.where(
                    dual_unbounded,
                    LPStatus.INFEASIBLE,
                    jnp.where(it >= max_iter, LPStatus.NOT_CONVERGED, -1),
                ),
            ),
        ).astype(jnp.int32)
        phase = jnp.where(to_phase2, 2, s.phase)
        return _S(B=B, phase=phase, it=it, status=status)

    cold = jnp.arange(N, N + k, dtype=jnp.int32)
    warm = jnp.asarray(False)
    if basis is not None:
        wb = jnp.clip(basis.astype(jnp.int32), 0, N - 1)
        Winv = _inverse(cols[:, wb])
        if basis.shape != (k,):
            raise ValueError(f"`basis` must have shape ({k},); got {basis.shape}.")
        distinct = jnp.all(jnp.sum(wb[:, None] == wb[None, :], axis=1) == 1)
        warm = jnp.all((basis >= 0) & (basis < N)) & distinct & jnp.all(live[wb])
        # well conditioned (a nearly singular basis of two almost parallel rows is not a
        # start) and primal feasible in the standard form to the reduced-cost tolerance
        cond = jnp.max(jnp.abs(cols[:, wb])) * jnp.max(jnp.abs(Winv))
        warm = warm & jnp.all(jnp.isfinite(Winv)) & (cond < 0.1 / jnp.sqrt(tol_piv))
        warm = warm & jnp.all(_mv(Winv, c) >= -tol_d)
        cold = jnp.where(warm, wb, cold)
    init = _S(
        B=cold,
        phase=jnp.where(warm, 2, 1).astype(jnp.int32),
        it=jnp.asarray(0, jnp.int32),
        status=jnp.asarray(-1, jnp.int32),
    )
    s = jax.lax.while_loop(lambda s: s.status < 0, body, init)
    Binv = _inverse(cols[:, s.B])
    y = _mv(Binv.T, cost2[s.B])
    xB = _mv(Binv, c)
    lam = jnp.zeros(N + k, dtype).at[s.B].set(xB)[:N]
    return LPResult(
        y=y,
        lam=jnp.where(live, jnp.maximum(lam, 0.0), 0.0),
        basis=s.B,
        status=s.status,
        iterations=s.it,
    )
