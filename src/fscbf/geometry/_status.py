"""Status codes of the geometry routines, the input clean-up they share, and the one
rule that turns an estimator's raw value and status into the reported volume."""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..polytope import Polytope, normalize_rows


class GeometryStatus(enum.IntEnum):
    """Outcome of a geometry routine (stored as `int32`)."""

    #: a finite answer for a nonempty polytope
    OK = 0
    #: the polytope is empty (volume 0, gradient 0; a margin < 0 says by how much)
    EMPTY = 1
    #: the polytope (or the problem the method solves on it) is unbounded; volume `inf`
    UNBOUNDED = 2
    #: an iteration cap was hit; the value is the last iterate
    NOT_CONVERGED = 3
    #: NaN/inf in a live row of `A` or `b`; the value is NaN
    BAD_INPUT = 4
    #: nonempty, but with no interior the method can resolve (a point, a segment, a
    #: sliver thinner than :func:`flat_tol`): volume 0, gradient 0. A CBF-QP on it is
    #: still feasible (to its tolerance); the FS row is dropped.
    DEGENERATE = 5


def flat_tol(dtype: jnp.dtype) -> float:
    """The thinness below which a set counts as `DEGENERATE` (or, beyond it on the other
    side, `EMPTY`), relative to the offsets of the rows that bind there (:func:`local_scale`;
    at most the polytope's scale `max_i |b_i| / ||a_i||`): `1e-9` in float64 and `1e-5` in
    float32, the QP's feasibility tolerances, so that the geometry's `EMPTY` and the
    CBF-QP's `INFEASIBLE` agree wherever the Chebyshev margin is beyond it."""
    return 1e-9 if float(jnp.finfo(dtype).eps) < 1e-10 else 1e-5


#: the smallest scale (in units of `max_i |b_i| / ||a_i||`) the flatness tolerance is
#: taken relative to, so that LP round-off (~1e3 eps) never counts as an interior
FLAT_FLOOR = 1e-3


def local_scale(b: Array, near: Array) -> Array:
    """The scale a flatness test is relative to: the largest `|b_i|` (unit rows, offsets
    already in units of `rescaled`'s `s`) among the rows `near: (N,)` that bind at the set
    (the optimal basis, the tightest rows), floored at :data:`FLAT_FLOOR`. A far redundant
    row (a large `b_i`) then inflates nothing: the unit box with a row `x <= 1e10` keeps its
    interior."""
    return jnp.maximum(jnp.max(jnp.where(near, jnp.abs(b), 0.0)), FLAT_FLOOR)


def rescaled(P: Polytope) -> tuple[Polytope, Array]:
    """`(P / s, s)`: the same set in units of its scale `s = max_i |b_i| / ||a_i||` over
    live finite rows (1 when that is 0), so that every routine sees offsets in [-1, 1] and
    works the same for a 1e8 box as for a unit one in float32. `s` carries no gradient;
    the identity `vol(P) = s^m vol(P / s)` holds for every `s`, so gradients stay exact."""
    A, b, mask = P.A, P.b, P.mask
    sq = jnp.sum(A * A, axis=1)
    use = mask & jnp.all(jnp.isfinite(A), axis=1) & jnp.isfinite(b) & (sq > 0)
    dist = jnp.abs(b) / jnp.sqrt(jnp.where(use, sq, 1.0))
    # a row whose distance overflows is on its offset alone (`clean_rows`): no scale
    use = use & jnp.isfinite(dist)
    s = jax.lax.stop_gradient(jnp.max(jnp.where(use, dist, 0.0)))
    s = jnp.where((s > 0) & jnp.isfinite(s), s, 1.0).astype(A.dtype)
    return Polytope(A, b / s, mask), s


class Rows(eqx.Module):
    """Live rows normalised to unit norm: `a: (N, m)`, `b: (N,)`, `live: (N,)`, plus
    whether the input was bad or made empty by a zero row with `b < 0`."""

    a: Array
    b: Array
    live: Array
    bad: Array
    empty_zero_row: Array


def clean_rows(P: Polytope) -> Rows:
    """Drop masked and vacuous rows (`a_i = 0, b_i >= 0`), flag bad input and zero rows
    with `b_i < 0` (which make the polytope empty), and normalise the rest. Dead rows
    become `a_i = 0, b_i = 1` so every downstream formula may ignore them safely.

    A row whose gain is below what the dtype resolves beside its offset (`||a_i||^2`
    underflows, or `b_i / ||a_i||` overflows: a distance beyond the largest number) is
    what it is in that dtype, a row on its offset alone: vacuous when `b_i >= 0`, empty
    when `b_i < 0`."""
    A, b, mask = P.A, P.b, P.mask
    finite = jnp.all(jnp.isfinite(A), axis=1) & jnp.isfinite(b)
    bad = jnp.any(mask & ~finite)
    A = jnp.where(mask[:, None] & finite[:, None], A, 0.0)
    b = jnp.where(mask & finite, b, 1.0)
    a_unit, b_unit, _, nz = normalize_rows(A, b)
    offset_only = ~nz | ~jnp.isfinite(b_unit)
    empty_zero_row = jnp.any(mask & finite & offset_only & (b < 0))
    live = mask & finite & ~offset_only
    a_hat = jnp.where(live[:, None], a_unit, 0.0)
    b_hat = jnp.where(live, b_unit, 1.0)
    return Rows(a=a_hat, b=b_hat, live=live, bad=bad, empty_zero_row=empty_zero_row)


def status_of(
    bad: Array | bool,
    empty: Array | bool,
    unbounded: Array | bool = False,
    not_converged: Array | bool = False,
    degenerate: Array | bool = False,
) -> Array:
    """The :class:`GeometryStatus` of a set of flags (all `()` bool): the first that holds
    of `BAD_INPUT`, `EMPTY`, `DEGENERATE` (a flat set has volume 0 even when it is
    unbounded, e.g. a line), `UNBOUNDED`, `NOT_CONVERGED`, else `OK`; `()` int32."""
    order = (
        (bad, GeometryStatus.BAD_INPUT),
        (empty, GeometryStatus.EMPTY),
        (degenerate, GeometryStatus.DEGENERATE),
        (unbounded, GeometryStatus.UNBOUNDED),
        (not_converged, GeometryStatus.NOT_CONVERGED),
    )
    status = jnp.asarray(GeometryStatus.OK)
    for flag, code in reversed(order):
        status = jnp.where(flag, code, status)
    return status.astype(jnp.int32)


def finish(value: Array, status: Array, keep: Array | bool | None = None) -> tuple[Array, Array]:
    """`(volume, status)`: what every estimator reports for its raw `value: ()` and its
    `status: ()` (a :class:`GeometryStatus`).

    The volume is `value` where `keep` (default: `status == OK`) and 0 elsewhere (so
    `EMPTY` gives 0 with gradient 0), then `inf` where `UNBOUNDED` and NaN where
    `BAD_INPUT`. `value` should already be finite wherever it is not kept, or its
    gradient is NaN. The status comes back as `int32`.
    """
    status = jnp.asarray(status).astype(jnp.int32)
    v = jnp.where(status == GeometryStatus.OK if keep is None else keep, value, 0.0)
    v = jnp.where(status == GeometryStatus.UNBOUNDED, jnp.inf, v)
    v = jnp.where(status == GeometryStatus.BAD_INPUT, jnp.nan, v)
    return v, status
