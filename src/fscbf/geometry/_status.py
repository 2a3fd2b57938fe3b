"""Status codes of the geometry routines and the input clean-up they share."""

from __future__ import annotations

import enum

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from ..polytope import Polytope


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
    become `a_i = 0, b_i = 1` so every downstream formula may ignore them safely."""
    A, b, mask = P.A, P.b, P.mask
    finite = jnp.all(jnp.isfinite(A), axis=1) & jnp.isfinite(b)
    bad = jnp.any(mask & ~finite)
    A = jnp.where(mask[:, None] & finite[:, None], A, 0.0)
    b = jnp.where(mask & finite, b, 1.0)
    sq = jnp.sum(A * A, axis=1)
    nz = sq > 0
    norm = jnp.sqrt(jnp.where(nz, sq, 1.0))  # safe for gradients at zero rows
    empty_zero_row = jnp.any(mask & finite & ~nz & (b < 0))
    live = mask & finite & nz
    a_hat = jnp.where(live[:, None], A / norm[:, None], 0.0)
    b_hat = jnp.where(live, b / norm, 1.0)
    return Rows(a=a_hat, b=b_hat, live=live, bad=bad, empty_zero_row=empty_zero_row)
