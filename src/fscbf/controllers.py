r"""Safety filters: the CBF-QP (paper eq. (5)) over a robot and its HOCBFs.

A controller is a pytree with `__call__(t, x, env, u_ref) -> FilterResult`; the
simulation core needs nothing more from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from .barriers import HOCBF, barrier_values
from .constraints import feasible_polytope
from .dynamics import AbstractDynamics
from .polytope import Polytope
from .qp import QPResult, cbf_qp

__all__ = ["CBFQP", "FilterResult"]


class FilterResult(eqx.Module):
    """One safety-filter step. Unbatched shapes:

    - `u: (m,)` the filtered control (meaningful when `status == QPStatus.SOLVED`);
    - `u_ref: (m,)` the nominal control it was asked to track;
    - `status: ()` int32 :class:`~fscbf.QPStatus`;
    - `qp`: the full :class:`~fscbf.QPResult` (active set, multipliers, conflict rows);
    - `polytope`: the feasible polytope `U_c(t, x)` the step solved over.
    """

    u: Array
    u_ref: Array
    status: Array
    qp: QPResult
    polytope: Polytope


class CBFQP(eqx.Module):
    r"""The CBF-QP safety filter $\arg\min_{u \in U} \|u - u_{ref}\|^2$ s.t. every HOCBF
    row (paper eq. (5)).

    **Arguments:**

    - `dynamics`: the robot model; its `input_set` adds the bound rows.
    - `cbfs`: the HOCBFs, one row each.
    """

    dynamics: AbstractDynamics
    cbfs: tuple[HOCBF, ...]

    def __init__(self, dynamics: AbstractDynamics, cbfs: Sequence[HOCBF]):
        if not isinstance(dynamics, AbstractDynamics):
            raise TypeError(
                f"`dynamics` must be a fscbf dynamics model; got {type(dynamics).__name__}."
            )
        cbfs = tuple(cbfs)
        for k, c in enumerate(cbfs):
            if not isinstance(c, HOCBF):
                raise TypeError(f"`cbfs[{k}]` must be a fscbf.HOCBF; got {type(c).__name__}.")
        self.dynamics = dynamics
        self.cbfs = cbfs

    def constraints(self, t: Array, x: Array, env: Any = None) -> Polytope:
        """The feasible polytope `U_c(t, x)`: `A: (K + N_u, m)`."""
        return feasible_polytope(self.dynamics, self.cbfs, t, x, env)

    def barrier_values(self, t: Array, x: Array, env: Any = None) -> Array:
        """`h_i(t, x, env)`: `(K,)`."""
        return barrier_values(self.cbfs, t, x, env)

    def barrier_mask(self, env: Any = None) -> Array:
        """Which barriers are active: `(K,)` bool."""
        return jnp.stack([jnp.asarray(c.barrier.active(env), dtype=bool) for c in self.cbfs])

    def __call__(self, t: Array, x: Array, env: Any, u_ref: Array) -> FilterResult:
        P = self.constraints(t, x, env)
        res = cbf_qp(P, u_ref)
        return FilterResult(u=res.u, u_ref=u_ref, status=res.status, qp=res, polytope=P)

    def check(self, t: float | Array, x: Array, env: Any = None) -> None:
        """Eager checks before a rollout: `x` finite and of shape `(n,)`, and each HOCBF's
        degree equal to its barrier's relative degree. Raises `ValueError`."""
        x_np = np.asarray(x)
        if x_np.shape != (self.dynamics.n,):
            raise ValueError(
                f"`x0` must have shape ({self.dynamics.n},) for "
                f"{type(self.dynamics).__name__}; got {x_np.shape}."
            )
        if not np.all(np.isfinite(x_np)):
            raise ValueError(f"`x0` must be finite; got {x_np}.")
        for c in self.cbfs:
            c.check(self.dynamics, t, x, env)
