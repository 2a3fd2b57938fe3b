r"""From a robot and its CBFs to the feasible control polytope (paper eq. (10)).

$$U_c(t, x) = \{u \mid A(t, x)\, u \le b(t, x)\}
          = \bigcap_i \{u \mid a_i(x) u \le b_i(x)\} \cap U,$$

the HOCBF rows of every barrier (masked by whether it is active, e.g. a human in range)
stacked over the input-bound rows $A_u u \le b_u$.

Which family produced each row is known here too: :func:`feasible_polytope` and
:func:`feasible_row_labels` walk the same blocks (:func:`_blocks`: each family, then the
input set) and ask each block for its rows or its labels (:meth:`HOCBF.rows` /
:meth:`HOCBF.row_labels`, both sized by the barrier's `size(env)`;
:func:`~fscbf.polytope.input_polytope` / :func:`~fscbf.polytope.input_row_labels`, in the
box's own row order). So a conflict certificate (`FilterResult.qp.conflict`) is named by
:func:`named_rows` for any family, with no hand-kept list of names.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np
from jax import Array

from .barriers import HOCBF
from .dynamics import AbstractDynamics
from .polytope import Box, Polytope, RowLabel, concatenate, input_polytope, input_row_labels

__all__ = ["cbf_polytope", "feasible_polytope", "feasible_row_labels", "named_rows"]


def _blocks(cbfs: Sequence[HOCBF], input_set: Box | Polytope | None) -> tuple[Any, ...]:
    """The row blocks of `U_c` in row order: each CBF family, then the input set (if any)."""
    if isinstance(cbfs, HOCBF):
        cbfs = (cbfs,)
    for k, c in enumerate(cbfs):
        if not isinstance(c, HOCBF):
            raise TypeError(f"`cbfs[{k}]` must be a fscbf.HOCBF; got {type(c).__name__}.")
    return (*cbfs, *(() if input_set is None else (input_set,)))


def cbf_polytope(
    dynamics: AbstractDynamics, cbfs: Sequence[HOCBF], t: Array, x: Array, env: Any = None
) -> Polytope:
    """The CBF rows alone, family after family: `A: (K, m)`, `b: (K,)`, `mask: (K,)` with
    `K` the members of all `cbfs` together (each family's rows from one `vmap`)."""
    families = _blocks(cbfs, None)
    if not families:
        m = dynamics.m
        return Polytope(jnp.zeros((0, m), dtype=x.dtype), jnp.zeros((0,), dtype=x.dtype))
    # each family's own `rows` (an HOCBF subclass may write its rows another way)
    return concatenate(*(c.rows(dynamics, t, x, env) for c in families))


def feasible_polytope(
    dynamics: AbstractDynamics, cbfs: Sequence[HOCBF], t: Array, x: Array, env: Any = None
) -> Polytope:
    """The feasible polytope `U_c(t, x)`: CBF rows first, then the input-bound rows
    (labelled by :func:`feasible_row_labels`).

    **Arguments:** `dynamics` (its `input_set` gives the bound rows), `cbfs`, time `t: ()`,
    state `x: (n,)`, scene `env`.

    **Returns:** a :class:`~fscbf.Polytope` with `N = K + N_u` rows (`K` the members of
    all `cbfs`).
    """
    x = jnp.asarray(x)
    if x.shape != (dynamics.n,):
        raise ValueError(
            f"`x` must have shape ({dynamics.n},) for {type(dynamics).__name__}; got {x.shape}."
        )
    *families, input_set = _blocks(cbfs, dynamics.input_set)
    P = cbf_polytope(dynamics, families, t, x, env)
    U = input_polytope(input_set)
    U = Polytope(U.A.astype(P.A.dtype), U.b.astype(P.A.dtype), U.mask)
    return concatenate(P, U)


def feasible_row_labels(
    dynamics: AbstractDynamics | None, cbfs: Sequence[HOCBF], env: Any = None
) -> tuple[RowLabel, ...]:
    """The label of every row of `feasible_polytope(dynamics, cbfs, t, x, env)`, in its
    row order: each family's `K` rows (:meth:`HOCBF.row_labels`), then the rows of
    `dynamics.input_set` (`dynamics` None: the CBF rows alone, as :func:`cbf_polytope`).

    **Arguments:** `dynamics`, `cbfs`, the scene `env` (it sizes a scene group's family).

    **Returns:** `N = K + N_u` :class:`~fscbf.polytope.RowLabel` s (static: sizes only, no
    computing; call it outside `jit`).
    """
    input_set = None if dynamics is None else dynamics.input_set
    labels: list[RowLabel] = []
    for block in _blocks(cbfs, input_set):
        if isinstance(block, HOCBF):
            labels.extend(block.row_labels(env))
        else:
            labels.extend(input_row_labels(block))
    return tuple(labels)


def named_rows(labels: Sequence[RowLabel], rows: Any) -> tuple[RowLabel, ...]:
    """The labels of the rows where `rows: (N,)` bool holds (e.g. a step's
    `FilterResult.qp.conflict`, the rows of its Farkas certificate), in row order."""
    rows = np.asarray(rows, dtype=bool)
    if rows.shape != (len(labels),):
        raise ValueError(
            f"`rows` must be a bool array of shape ({len(labels)},), one per label; "
            f"got shape {rows.shape}."
        )
    return tuple(labels[i] for i in np.flatnonzero(rows))
