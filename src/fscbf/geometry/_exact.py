r"""Exact volume of a polytope for `m = 1, 2, 3`, with its analytic gradient.

By the divergence theorem, with unit normals $a_i$ and facets $F_i = P \cap \{a_i u = b_i\}$,

$$\mathrm{vol}_m(P) = \frac1m \sum_i b_i\, \mathrm{vol}_{m-1}(F_i), \qquad
\int_P u\, du = \frac1{m+1} \sum_i b_i \int_{F_i} u\, dS,$$

and each facet is itself a polytope of dimension `m - 1` in its hyperplane, cut by the
other rows: the recursion ends at intervals. Facets of coincident rows go to the lowest
row index, so duplicated rows are counted once. The cost is `O(N^m)`, vectorised.

The gradient, which the paper names as future work, is analytic (differentiating
the volume integral of $\prod_i H(b_i - a_i u)$):

$$\frac{\partial V}{\partial b_i} = \frac{\mathrm{vol}_{m-1}(F_i)}{\|a_i\|}, \qquad
\frac{\partial V}{\partial a_i} = -\frac{1}{\|a_i\|}\int_{F_i} u\, dS .$$

At degenerate configurations (a row through a vertex, duplicated rows) it is one
valid element of the generalised gradient and always finite. It is a `jax.custom_jvp`
(forward and reverse mode), and its second derivative is automatic differentiation of
the facet measures `F_i`, `S_i` through the vertices (piecewise smooth: exact away from
the configurations where two vertices swap order).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..polytope import Polytope
from ._status import FLAT_FLOOR, clean_rows, finish, flat_tol, rescaled, status_of

#: the dimensions `m` the facet recursion supports
DIMS = (1, 2, 3)


class _Measure(eqx.Module):
    vol: Array  # () d-volume
    moment: Array  # (d,) first moment  int_P u du
    unbounded: Array  # () bool
    nonempty: Array  # () bool
    F: Array  # (N,) (d-1)-volume of each facet
    S: Array  # (N, d) first moment of each facet  int_{F_i} u dS


def _complement_basis(a: Array) -> Array:
    """Orthonormal basis `(d, d-1)` of the hyperplane `a^perp` (`a` unit), by a
    Householder reflection that maps `a` to a multiple of `e_0`."""
    d = a.shape[0]
    s = jnp.where(a[0] >= 0, 1.0, -1.0)
    v = a.at[0].add(s)
    H = jnp.eye(d, dtype=a.dtype) - 2.0 * jnp.outer(v, v) / (v @ v)
    return H[:, 1:]


def _interval(a: Array, b: Array, live: Array) -> _Measure:
    """1-D: rows `a_j u <= b_j` with `a_j = +-1`."""
    N = a.shape[0]
    up = live & (a > 0)
    lo_rows = live & (a < 0)
    hi = jnp.min(jnp.where(up, b, jnp.inf))
    lo = jnp.max(jnp.where(lo_rows, -b, -jnp.inf))
    j_hi = jnp.argmin(jnp.where(up, b, jnp.inf))
    j_lo = jnp.argmax(jnp.where(lo_rows, -b, -jnp.inf))
    has_up, has_lo = jnp.any(up), jnp.any(lo_rows)
    nonempty = hi >= lo
    F = jnp.zeros(N, a.dtype)
    F = F.at[j_hi].add(jnp.where(has_up & nonempty, 1.0, 0.0))
    F = F.at[j_lo].add(jnp.where(has_lo & nonempty, 1.0, 0.0))
    point = jnp.where(a > 0, b, -b)  # where row j's facet sits
    S = (F * point)[:, None]
    bounded = has_up & has_lo
    vol = jnp.where(bounded & nonempty, hi - lo, 0.0)
    hi_s = jnp.where(bounded, hi, 0.0)
    lo_s = jnp.where(bounded, lo, 0.0)
    moment = jnp.where(bounded & nonempty, 0.5 * (hi_s**2 - lo_s**2), 0.0)[None]
    return _Measure(vol, moment, nonempty & ~bounded, nonempty, F, S)


def _measure(a: Array, b: Array, live: Array, d: int) -> _Measure:
    """Volume, first moment, facets of `{u in R^d | a_j u <= b_j, live j}`, unit rows."""
    if d == 1:
        return _interval(a[:, 0], b, live)
    if d == 2:
        return _polygon(a, b, live)
    N = a.shape[0]
    idx = jnp.arange(N)
    # rows within sqrt(eps) of parallel to row i count as parallel to it: the sliver so
    # ignored is of that relative size, and the trace of a row at angle theta, computed
    # separately in both facets, is off by eps / theta -- the two balance at sqrt(eps)
    eps_a = jnp.sqrt(jnp.finfo(a.dtype).eps)
    eps = jnp.finfo(a.dtype).eps

    def facet(i: Array) -> tuple[Array, Array, Array, Array]:
        T = _complement_basis(a[i])
        p = a[i] * b[i]
        a2 = a @ T  # (N, d-1): rows restricted to the hyperplane of row i
        b2 = b - a @ p
        sq2 = jnp.sum(a2 * a2, axis=1)
        par = sq2 <= eps_a * eps_a
        n2 = jnp.sqrt(jnp.where(par, 1.0, sq2))  # no sqrt(0): finite second derivatives
        other = idx != i
        same = a @ a[i] > 0
        # same direction: the tighter offset wins (ties: the lower index), decided on the
        # offsets themselves so that exactly one of the two facets survives; opposite: they
        # conflict when b_i + b_j < 0. The round-off is that of the two offsets compared
        # (not of the farthest row: a far redundant one must not merge near rows)
        eps_b = 1e3 * eps * (jnp.abs(b) + jnp.abs(b[i]))
        tighter = (b < b[i] - eps_b) | ((jnp.abs(b - b[i]) <= eps_b) & (idx < i))
        kill = live & other & par & jnp.where(same, tighter, b2 < -eps_b)
        empty = jnp.any(kill) | ~live[i]
        live2 = live & other & ~par
        n2s = jnp.where(par, 1.0, n2)
        sub = _measure(a2 / n2s[:, None], jnp.where(live2, b2 / n2s, 1.0), live2, d - 1)
        F = jnp.where(empty, 0.0, sub.vol)
        S = jnp.where(empty, 0.0, sub.vol * p + T @ sub.moment)
        return F, S, sub.unbounded & ~empty, sub.nonempty & ~empty

    F, S, unb, ne = jax.vmap(facet)(idx)
    vol = jnp.sum(b * F) / d
    moment = jnp.sum(b[:, None] * S, axis=0) / (d + 1)
    no_rows = ~jnp.any(live)
    return _Measure(vol, moment, jnp.any(unb) | no_rows, jnp.any(ne) | no_rows, F, S)


def _polygon(a: Array, b: Array, live: Array) -> _Measure:
    """The 2-D case in one pass over the `(N, N)` vertices, every decision taken on the
    same numbers, so that it stays right for nearly parallel and duplicated rows.

    Each vertex `(i, j)` is computed once by Cramer's rule, for `i < j`, and mirrored, so
    it is bitwise the same point for both edges, and `det = a_i x a_j` is antisymmetric.
    Rows parallel to each other (`|det| <= 16 eps`) are sorted out first: of two with the
    same direction the tighter (or, coincident, the lower index) keeps its edge and the
    other takes no part at all; two opposite ones with `b_i + b_j < 0` empty the set.
    Edge `i` runs along `t_i = rot90(a_i)` from its last entering vertex (`det_ij < 0`)
    to its first leaving one (`det_ij > 0`), `F_i = hi_i - lo_i`. The area is
    `sum(b_i F_i) / 2`: an ill-conditioned vertex between nearly parallel rows moves both
    their facets' ends by the same amount, and their offsets are nearly equal, so its
    error cancels. Moments come from the same vertices."""
    N = a.shape[0]
    eye = jnp.eye(N, dtype=bool)
    # computed for i < j and mirrored: XLA may fuse a*b - c*d into an FMA, which is not
    # antisymmetric bitwise, and the vertex chain needs it exactly
    upper = jnp.arange(N)[:, None] < jnp.arange(N)[None, :]
    det = a[:, None, 0] * a[None, :, 1] - a[:, None, 1] * a[None, :, 0]  # (N, N)
    det = jnp.where(upper, det, -det.T)
    # |det| is sin(angle); below its round-off the rows count as parallel (the sliver
    # between two such lines has an area of that order)
    par_tol = 16.0 * jnp.finfo(a.dtype).eps
    det = jnp.where(jnp.abs(det) <= par_tol, 0.0, det)
    dets = jnp.where(det == 0, 1.0, det)
    vx = (b[:, None] * a[None, :, 1] - b[None, :] * a[:, None, 1]) / dets
    vy = (a[:, None, 0] * b[None, :] - a[None, :, 0] * b[:, None]) / dets
    vx, vy = jnp.where(upper, vx, vx.T), jnp.where(upper, vy, vy.T)
    t = jnp.stack([-a[:, 1], a[:, 0]], axis=1)  # edge directions, counter-clockwise
    pos = vx * t[:, None, 0] + vy * t[:, None, 1]  # where vertex (i, j) sits along edge i
    idx = jnp.arange(N)
    par = live[:, None] & live[None, :] & ~eye & (det == 0)
    same = par & ((a @ a.T) > 0)
    tighter = (b[None, :] < b[:, None]) | (
        (b[None, :] == b[:, None]) & (idx[None, :] < idx[:, None])
    )
    # a row with a parallel tighter (or coincident lower-index) one is redundant: it
    # neither has an edge nor ends any (its copies' vertices differ in round-off)
    kept = live & ~jnp.any(same & tighter, axis=1)
    clash = jnp.any(par & ~same & (b[None, :] + b[:, None] < 0))  # a_j = -a_i, b_i + b_j < 0
    other = kept[None, :] & ~eye
    up = other & (det > 0)  # row j ends edge i
    dn = other & (det < 0)  # row j starts edge i
    hi = jnp.min(jnp.where(up, pos, jnp.inf), axis=1)
    lo = jnp.max(jnp.where(dn, pos, -jnp.inf), axis=1)
    j_hi = jnp.argmin(jnp.where(up, pos, jnp.inf), axis=1)
    j_lo = jnp.argmax(jnp.where(dn, pos, -jnp.inf), axis=1)
    edge = kept & ~clash
    touches = edge & (lo <= hi)  # the edge meets the set (perhaps in one point)
    alive = edge & (lo < hi)
    unbounded = jnp.any(alive & ~(jnp.isfinite(lo) & jnp.isfinite(hi)))
    no_rows = ~jnp.any(live)
    bounded = alive & ~unbounded
    rows = jnp.arange(N)
    x0, y0 = vx[rows, j_lo], vy[rows, j_lo]
    x1, y1 = vx[rows, j_hi], vy[rows, j_hi]
    F = jnp.where(bounded, hi - lo, 0.0)
    mid = 0.5 * jnp.stack([x0 + x1, y0 + y1], axis=1)
    S = jnp.where(bounded[:, None], F[:, None] * mid, 0.0)
    vol = jnp.maximum(0.5 * jnp.sum(b * F), 0.0)
    moment = jnp.sum(b[:, None] * S, axis=0) / 3.0
    return _Measure(vol, moment, unbounded | no_rows, jnp.any(touches) | no_rows, F, S)


def _facet_terms(a: Array, b: Array, live: Array) -> tuple[Array, Array]:
    """`(F, S)` of `_measure`, zero where the set is unbounded: plain JAX, so its own
    derivative (the second derivative of the volume) is autodiff through the vertices."""
    meas = _measure(a, b, live, a.shape[1])
    ok = jax.lax.stop_gradient(~meas.unbounded)
    return jnp.where(ok, meas.F, 0.0), jnp.where(ok[..., None], meas.S, 0.0)


@jax.custom_jvp
def _facets(a: Array, b: Array, live: Array, F: Array, S: Array) -> tuple[Array, Array]:
    """The given `(F, S)` (computed once, without gradient), differentiated as
    :func:`_facet_terms`."""
    return F, S


@_facets.defjvp
def _facets_jvp(primals, tangents):  # type: ignore[no-untyped-def]
    a, b, live, F, S = primals
    _, (dF, dS) = jax.jvp(lambda a_, b_: _facet_terms(a_, b_, live), (a, b), tangents[:2])
    return (F, S), (dF, dS)


@jax.custom_jvp
def _with_facet_gradient(a: Array, b: Array, live: Array, vol: Array, F: Array, S: Array) -> Array:
    """`vol`, carrying the analytic derivative `dV/db_i = F_i`, `dV/da_i = -S_i` (unit
    rows) of the measure computed once, without gradient, by `_measure`. The rule is
    linear in `(da, db)` (JAX transposes it for reverse mode) and reads `F`, `S` through
    `_facets`, so it differentiates once more: second derivatives in both modes."""
    return vol


@_with_facet_gradient.defjvp
def _with_facet_gradient_jvp(primals, tangents):  # type: ignore[no-untyped-def]
    a, b, live, vol, F, S = primals
    da, db = tangents[:2]
    out = _with_facet_gradient(a, b, live, vol, F, S)
    F, S = _facets(a, b, live, F, S)
    return out, jnp.sum(F * db) - jnp.sum(S * da)


def exact_volume(P: Polytope) -> tuple[Array, Array]:
    """`(volume, status)`: the exact `m`-volume of `P` for `m <= 3` (`m` is checked by the
    estimator registry, `DIMS`); 0 when empty, `inf` when unbounded, NaN for bad input.
    Computed in units of the scale `s = max_i |b_i| / ||a_i||` (`rescaled`); a nonempty
    set whose volume is at round-off level (`(16 eps l)^m`, `l` the largest `|b_i| /
    ||a_i||` among the rows with a facet, so that a far redundant row inflates nothing),
    or that two opposite rows pinch to within `flat_tol` of their offsets (a line is flat
    even though unbounded), is `DEGENERATE` (volume 0). A thin sliver keeps its exact
    volume (the other methods, which see its inscribed radius, may call it `DEGENERATE`).
    Differentiable in `P.A`, `P.b` (analytic)."""
    m = P.A.shape[1]
    P, s = rescaled(P)
    rows = clean_rows(P)
    meas = jax.lax.stop_gradient(_measure(rows.a, rows.b, rows.live, m))
    ok = ~meas.unbounded
    F, S = jnp.where(ok, meas.F, 0.0), jnp.where(ok, meas.S, 0.0)
    v = _with_facet_gradient(rows.a, rows.b, rows.live, meas.vol, F, S) * s**m
    empty = rows.empty_zero_row | ~meas.nonempty
    eps = jnp.finfo(rows.a.dtype).eps
    # the size of the set's own rows, those with a facet (1 without: a point, a line)
    near = jnp.max(jnp.where(rows.live & (meas.F > 0), jnp.abs(rows.b), 0.0))
    near = jnp.where(near > 0, near, 1.0)
    # two opposite rows (within the round-off `_polygon` calls parallel) whose offsets
    # nearly cancel make the set flat even where it is unbounded (a line)
    opposite = jnp.sqrt(jnp.sum((rows.a[:, None, :] + rows.a[None, :, :]) ** 2, axis=-1))
    pair = rows.live[:, None] & rows.live[None, :] & (opposite <= 16.0 * eps)
    width = jnp.abs(rows.b[:, None] + rows.b[None, :])
    size = jnp.maximum(
        jnp.maximum(jnp.abs(rows.b[:, None]), jnp.abs(rows.b[None, :])), FLAT_FLOOR * near
    )
    pinched = jnp.any(pair & (width <= flat_tol(rows.a.dtype) * size))
    # otherwise only a volume at round-off level: a thin sliver keeps its (exact) volume
    flat = pinched | (~meas.unbounded & (meas.vol <= (16.0 * eps * near) ** m))
    return finish(v, status_of(rows.bad, empty, meas.unbounded, degenerate=flat))
