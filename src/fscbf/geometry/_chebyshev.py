r"""The Chebyshev ball of a polytope (paper eq. (15)) and its signed margin.

$$\max_{c,\,r}\ r \quad \text{s.t.}\quad a_i c + \|a_i\|\, r \le b_i,$$

with `r` free in sign: for an empty polytope the optimum is negative and says by how
much the rows conflict. Solved exactly by the simplex method of `_lp`; at the optimal
vertex the solution solves the square system of its `m + 1` basis rows,
$G_B (c, r) = b_B$, and differentiating that system (the LP's optimality conditions on
the optimal active set) gives the exact gradient with respect to `A` and `b`. The
active set is chosen without gradient; the solve on it is differentiated.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..polytope import Box, Polytope
from ._lp import LPStatus, solve_lp
from ._status import (
    GeometryStatus,
    Rows,
    clean_rows,
    finish,
    flat_tol,
    local_scale,
    rescaled,
    status_of,
)


class ChebyshevBall(eqx.Module):
    """`center: (m,)`, `radius: ()` (signed: < 0 when empty), `status: ()` int32
    :class:`GeometryStatus`, `active: (N,)` bool the rows of the optimal basis with
    positive multiplier (for an empty polytope: a conflicting subset of rows),
    `basis: (m + 1,)` int32 the LP's final basis (row indices; `>= max(N, 1)` for an
    artificial slot), the warm start of the next, nearby ball
    (`chebyshev_ball(P, basis=...)`), `iterations: ()` int32 the LP's simplex iterations."""

    center: Array
    radius: Array
    status: Array
    active: Array
    basis: Array
    iterations: Array
    iterations: Array


def _binding_scale(rows: Rows, bases: Array, statuses: Array) -> Array:
    """The size (<= 1, in units of the farthest row) of the offsets of the rows in the
    optimal `bases: (L, k)` of `L` LPs over `rows` (`statuses: (L,)`), 1 where none is
    optimal or they are all 0; no gradient.

    The LPs are solved once in units of the farthest row, `s`, then again from their
    optimal bases in units of `s` times this: in units of `s` alone, a redundant row far
    out (a gain at round-off, `L_g h ~ 1e-3`) leaves the LP's tolerance, and so the
    overhang of the ball and of the box, at that row's distance times 30 eps (float32).
    Below :data:`REFINE_BELOW` it is worth the second solve (one pivot or none from the
    optimal basis); at or above it this is 1 and the first solve stands."""
    N = rows.b.shape[0]
    real = (bases < N) & (statuses == LPStatus.OPTIMAL)[:, None]
    offsets = jnp.abs(rows.b[jnp.where(real, bases, 0)])
    near = jax.lax.stop_gradient(jnp.max(jnp.where(real, offsets, 0.0)))
    return jnp.where((near > 0) & (near < REFINE_BELOW), near, 1.0)


#: the binding scale (in units of the farthest row) below which the LPs solve again
REFINE_BELOW = 0.5


def unit_ball_volume(m: int) -> float:
    """Volume of the unit ball in `R^m`: `pi^(m/2) / Gamma(m/2 + 1)`."""
    return math.pi ** (m / 2) / math.gamma(m / 2 + 1)


@eqx.filter_jit
def chebyshev_ball(P: Polytope, basis: Array | None = None) -> ChebyshevBall:
    """The largest ball `{c + r v : ||v|| <= 1}` inside `P` (paper eq. (15)).

    **Arguments:** `P` with `A: (N, m)`, `b: (N,)`, `mask: (N,)`; `basis: (m + 1,)` int32,
    optionally, a warm start: the `basis` of a nearby ball (the previous step's along a
    rollout), used when it is a valid start for this `P` and ignored otherwise -- the
    radius and status are the cold start's (the centre too where it is unique: a strip's
    is not), only cheaper to reach.

    **Returns:** a :class:`ChebyshevBall`; `radius` is `+inf` with status `UNBOUNDED` when
    balls of any size fit, and negative with status `EMPTY` when `P` is empty (the relaxed
    LP's optimum: the largest `r` with `a_i c + ||a_i|| r <= b_i`; minus the other rows'
    radius where a row on its offset alone, a zero gain or one below what the dtype
    resolves beside its offset, has `b_i < 0`: no input meets it). Within
    `+-flat_tol(dtype)` of 0, relative to the offsets of the rows that bind, the status is
    `DEGENERATE`: a point, a segment or a sliver, nonempty with no resolvable interior.
    Differentiable in `P.A` and `P.b`.

    It solves in units of the farthest row, `s = max_i |b_i| / ||a_i||`, then, where the
    rows of the optimal basis are well inside that (below half of `s`: a redundant row
    farther out, as a gain at round-off makes), once more from that basis in units of
    theirs, so that such a row leaves the ball inside `P` to the precision of the set
    itself, not of the far row. `iterations` counts both solves.
    """
    P = P.padded(1)  # no rows: the whole space (unbounded), not a crash
    P, s = rescaled(P)
    rows = clean_rows(P)
    N, m = P.A.shape
    G = jnp.concatenate([rows.a, jnp.ones((N, 1), rows.a.dtype)], axis=1)
    c = jnp.zeros(m + 1, rows.a.dtype).at[m].set(1.0)
    lp = jax.lax.stop_gradient(solve_lp(G, rows.b, rows.live, c, basis=basis))
    first_iterations = lp.iterations
    # again in units of the rows that bind, where they are far inside (`_binding_scale`)
    k = _binding_scale(rows, lp.basis[None], lp.status[None])
    rows = eqx.tree_at(lambda r: r.b, rows, jnp.where(rows.live, rows.b / k, 1.0))
    s = s * k
    two = jnp.asarray(2.0, G.dtype)
    lp = jax.lax.cond(
        k < 1,
        lambda: jax.lax.stop_gradient(solve_lp(G, rows.b, rows.live, c, basis=lp.basis, scale=two)),
        lambda: eqx.tree_at(lambda r: r.iterations, lp, jnp.zeros_like(lp.iterations)),
    )
    lp = eqx.tree_at(lambda r: r.iterations, lp, lp.iterations + first_iterations)
    basis = lp.basis
    real = basis < N
    # differentiable re-solve on the optimal basis rows (artificial slots: y_j = 0)
    Bi = jnp.where(real, basis, 0)
    GB = jnp.where(real[:, None], G[Bi], jnp.eye(m + 1, dtype=G.dtype)[jnp.clip(basis - N, 0, m)])
    hB = jnp.where(real, rows.b[Bi], 0.0)
    y = jnp.linalg.solve(GB, hB)
    ok = lp.status == LPStatus.OPTIMAL
    y = jnp.where(ok, y, jax.lax.stop_gradient(lp.y))
    radius = y[m]
    unbounded = lp.status == LPStatus.UNBOUNDED
    capped = lp.status == LPStatus.NOT_CONVERGED
    # the radius decides only where the LP's answer stands: EMPTY below -flat_tol,
    # DEGENERATE within it (offsets are in units of the scale s here)
    stands = ~unbounded & ~capped
    # relative to the rows of the optimal basis (those that bind), not a far redundant one
    binding = jnp.zeros(N, dtype=bool).at[jnp.where(real, basis, N)].set(True, mode="drop")
    tol = flat_tol(rows.a.dtype) * local_scale(rows.b, binding & rows.live)
    empty = rows.empty_zero_row | (stands & (radius < -tol))
    # a row on its offset alone that no input meets (`clean_rows`) takes no part in the
    # LP: the set is empty whatever the radius of the rest, so the signed radius is < 0
    radius = jnp.where(rows.empty_zero_row, -jnp.abs(radius), radius)
    status = status_of(rows.bad, empty, unbounded, capped, stands & (radius <= tol))
    radius, status = finish(radius * s, status, keep=True)  # inf / NaN; kept otherwise
    active = binding & (lp.lam > 0) & (status != GeometryStatus.BAD_INPUT)
    return ChebyshevBall(
        center=y[:m] * s,
        radius=radius,
        status=status,
        active=active,
        basis=basis,
        iterations=lp.iterations,
    )


def chebyshev_volume(P: Polytope) -> tuple[Array, Array]:
    """`(kappa_m r^m, status)`: the Chebyshev ball's volume; 0 when empty."""
    ball = chebyshev_ball(P)
    m = P.A.shape[1]
    r = jnp.where(ball.status == GeometryStatus.OK, ball.radius, 1.0)
    return finish(unit_ball_volume(m) * r**m, ball.status)


@eqx.filter_jit
def bounding_box(P: Polytope) -> tuple[Array, Array, Array]:
    """The axis-aligned bounding box of `P` by `2m` LPs: `(lo: (m,), hi: (m,), status)`.

    `status` is `EMPTY` (bounds NaN-free but meaningless: `lo > hi` is not guaranteed),
    `UNBOUNDED` (some bound infinite), `OK`, or `BAD_INPUT`. Not differentiated.
    """
    P = P.padded(1)  # no rows: the whole space (unbounded), not a crash
    P, s = rescaled(jax.lax.stop_gradient(P))
    rows = clean_rows(P)
    m = P.A.shape[1]
    dirs = jnp.concatenate([jnp.eye(m, dtype=rows.a.dtype), -jnp.eye(m, dtype=rows.a.dtype)])
    lps = jax.vmap(lambda c: solve_lp(rows.a, rows.b, rows.live, c))(dirs)
    # again in units of the rows that bind, where they are far inside (`_binding_scale`)
    k = _binding_scale(rows, lps.basis, lps.status)
    b = jnp.where(rows.live, rows.b / k, 1.0)
    two = jnp.asarray(2.0, rows.a.dtype)
    lps = jax.lax.cond(
        k < 1,
        lambda: jax.vmap(lambda c, B: solve_lp(rows.a, b, rows.live, c, basis=B, scale=two))(
            dirs, lps.basis
        ),
        lambda: lps,
    )
    s = s * k
    vals = jnp.einsum("kj,kj->k", lps.y, dirs)
    unb = lps.status == LPStatus.UNBOUNDED
    inf = jnp.any(lps.status == LPStatus.INFEASIBLE)
    hi = jnp.where(unb[:m], jnp.inf, vals[:m])
    lo = jnp.where(unb[m:], -jnp.inf, -vals[m:])
    status = status_of(
        rows.bad,
        # an LP's ratio test may let a slightly empty set through (lo > hi then says so)
        inf | rows.empty_zero_row | jnp.any(lo > hi + 2.0 * flat_tol(rows.a.dtype)),
        jnp.any(unb),
        jnp.any(lps.status == LPStatus.NOT_CONVERGED),
    )
    return lo * s, hi * s, status


def sampling_box(P: Polytope, rows: Rows, box: Box | None) -> tuple[Array, Array, Array]:
    """The box that Monte Carlo and the smooth quadrature integrate over: `box` if given
    (checked against `m`), else the bounding box of `P`; with the status that goes with it
    (for the bounding box: `EMPTY` or `DEGENERATE` as the Chebyshev ball says)."""
    m = P.A.shape[1]
    if box is None:
        # the Chebyshev ball's verdict on EMPTY / DEGENERATE, so that all methods share it
        lo, hi, status = bounding_box(P)
        ball = chebyshev_ball(jax.lax.stop_gradient(P)).status
        thin = (ball == GeometryStatus.EMPTY) | (ball == GeometryStatus.DEGENERATE)
        # the ball decides EMPTY vs DEGENERATE (the box's LPs may round a point either way)
        open_ = (status == GeometryStatus.OK) | (status == GeometryStatus.UNBOUNDED)
        open_ = open_ | (status == GeometryStatus.EMPTY)
        return lo, hi, jnp.where(open_ & thin, ball, status)
    if box.dim != m:
        raise ValueError(f"`box` must be {m}-dimensional to match `P.A` {P.A.shape}.")
    status = status_of(rows.bad, rows.empty_zero_row)
    return box.lo.astype(rows.a.dtype), box.hi.astype(rows.a.dtype), status


class SamplingRegion(NamedTuple):
    """What Monte Carlo and the smooth quadrature share before they integrate: the
    rescaled polytope's clean `rows` and scale `s` (:func:`~._status.rescaled`), the box
    `lo, hi` of the rescaled space with its `status`, whether it can be integrated (`ok`),
    whether the Chebyshev ball found it flat (`flat`, a `DEGENERATE` verdict), and whether
    the box was `given`."""

    rows: Rows
    s: Array
    lo: Array
    hi: Array
    status: Array
    ok: Array
    flat: Array
    given: bool

    def verdict(self, nothing_inside: Array) -> Array:
        """The status once integrated: thin (flat, or `nothing_inside` an open box) is
        `EMPTY` with a given box (all there is to go on), else `DEGENERATE`."""
        thin = self.flat | (self.ok & nothing_inside)
        empty = GeometryStatus.EMPTY if self.given else GeometryStatus.DEGENERATE
        return jnp.where(thin, empty, self.status)


def sampling_region(P: Polytope, box: Box | None) -> SamplingRegion:
    """The :class:`SamplingRegion` of `P` in `box` (default the bounding box of `P`; a
    given box is rescaled with `P`)."""
    P, s = rescaled(P)
    rows = clean_rows(P)
    given = box is not None
    if box is not None:
        box = Box(box.lo / s, box.hi / s)
    lo, hi, status = sampling_box(P, rows, box)
    ok = status == GeometryStatus.OK
    flat = status == GeometryStatus.DEGENERATE  # the Chebyshev ball's verdict
    ok = ok & ~flat
    return SamplingRegion(rows, s, lo, hi, status, ok, flat, given)
