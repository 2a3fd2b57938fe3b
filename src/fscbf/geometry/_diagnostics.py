"""Compatibility diagnostics: is `U_c` empty, by how much do its rows conflict, which."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from ..polytope import Polytope
from ._chebyshev import chebyshev_ball
from ._status import GeometryStatus, clean_rows


class Diagnostics(eqx.Module):
    """Unbatched:

    - `empty: ()` bool, whether no `u` satisfies every live row;
    - `margin: ()` the signed Chebyshev radius: the largest `r` such that some `c` has
      `a_i c + ||a_i|| r <= b_i` for every row. Positive: a ball of radius `r` fits;
      negative: even the best `c` violates some row by `|r|` (distance units of `u`);
    - `center: (m,)` the point achieving it (the least-violating `u` when empty);
    - `conflict: (N,)` bool, when empty, at most `m + 1` rows that alone admit no `u`
      (the optimal basis of the relaxed Chebyshev LP with positive multipliers: for
      rows in general position, an irreducible infeasible subset); else all `False`;
    - `status: ()` int32 :class:`GeometryStatus`.
    """

    empty: Array
    margin: Array
    center: Array
    conflict: Array
    status: Array


@eqx.filter_jit
def diagnose(P: Polytope) -> Diagnostics:
    """Compatibility diagnostics of the polytope `P` (`A: (N, m)`, `b: (N,)`)."""
    n = P.num_rows
    P = P.padded(1)  # no rows: the whole space (unbounded), not a crash
    rows = clean_rows(P)
    ball = chebyshev_ball(P)
    zero_conflict = P.mask & (jnp.sum(P.A * P.A, axis=1) == 0) & (P.b < 0)
    # one zero row with b < 0 is a conflict on its own
    first_zero = jnp.zeros_like(zero_conflict).at[jnp.argmax(zero_conflict)].set(True)
    empty = ball.status == GeometryStatus.EMPTY
    conflict = jnp.where(
        rows.empty_zero_row, first_zero & zero_conflict, jnp.where(empty, ball.active, False)
    )
    margin = jnp.where(rows.empty_zero_row, -jnp.inf, ball.radius)
    return Diagnostics(
        empty=empty, margin=margin, center=ball.center, conflict=conflict[:n], status=ball.status
    )
