r"""From a robot and its CBFs to the feasible control polytope (paper eq. (10)).

$$U_c(t, x) = \{u \mid A(t, x)\, u \le b(t, x)\}
          = \bigcap_i \{u \mid a_i(x) u \le b_i(x)\} \cap U,$$

the HOCBF rows of every barrier (masked by whether it is active, e.g. a human in range)
stacked over the input-bound rows $A_u u \le b_u$.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp
from jax import Array

from .barriers import HOCBF
from .dynamics import AbstractDynamics
from .polytope import Polytope, concatenate, input_polytope

__all__ = ["cbf_polytope", "feasible_polytope"]


def cbf_polytope(
    dynamics: AbstractDynamics, cbfs: Sequence[HOCBF], t: Array, x: Array, env: Any = None
) -> Polytope:
    """The CBF rows alone, family after family: `A: (K, m)`, `b: (K,)`, `mask: (K,)` with
    `K` the members of all `cbfs` together (each family's rows from one `vmap`)."""
    if len(cbfs) == 0:
        m = dynamics.m
        return Polytope(jnp.zeros((0, m), dtype=x.dtype), jnp.zeros((0,), dtype=x.dtype))
    # each family's own `rows` (an HOCBF subclass may write its rows another way)
    return concatenate(*(c.rows(dynamics, t, x, env) for c in cbfs))


def feasible_polytope(
    dynamics: AbstractDynamics, cbfs: Sequence[HOCBF], t: Array, x: Array, env: Any = None
) -> Polytope:
    """The feasible polytope `U_c(t, x)`: CBF rows first, then the input-bound rows.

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
    U = input_polytope(dynamics.input_set)
    P = cbf_polytope(dynamics, cbfs, t, x, env)
    U = Polytope(U.A.astype(P.A.dtype), U.b.astype(P.A.dtype), U.mask)
    return concatenate(P, U)
