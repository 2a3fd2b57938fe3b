r"""Barrier families: `K` barriers of one shape, evaluated by one `vmap`.

A barrier is a family of `K >= 1` functions $h_k(t, x, \mathrm{env})$ whose
0-superlevel sets are safe (paper eq. (2)). A family holds (or reads from the scene) one
parameter set per member, `theta_k` (a disc's centre and radius, a human's position and
velocity), and evaluates one member as `value(theta_k, t, x, env, dynamics)`. Everything
downstream (values, active masks, the HOCBF rows) is a `jax.vmap` over the members, so a
scene with 72 humans traces and compiles like a scene with one.

Write your own shape by subclassing :class:`AbstractBarrier` (three methods), or wrap a
plain function `h(t, x, env) -> ()` as a one-member :class:`Barrier`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .._leaves import eval_shape
from ..dynamics import AbstractDynamics

__all__ = ["AbstractBarrier", "Barrier"]


def _members(barrier: AbstractBarrier, env: Any) -> Any:
    return barrier.members(env)


class AbstractBarrier(eqx.Module):
    """`K` barriers of one shape. Subclasses give:

    - `members(env) -> theta`: a pytree whose leaves have a leading axis `K`, one slice per
      member (e.g. `(K, 2)` centres and `(K,)` radii, or a scene group's positions);
    - `value(theta_k, t, x, env, dynamics) -> ()`: member `k`'s `h` at time `t: ()`, state
      `x: (n,)` (read the robot's position as `dynamics.position(x)`);
    - `active(env) -> (K,)` bool: which members' rows take part (default all).

    and may give, for the rows' labels (:func:`fscbf.constraints.feasible_row_labels`):

    - `label() -> str`: the family's name (default the class name in lower case; a scene
      group's shape names itself after the group);
    - `member_kind(k) -> str`: what member `k`'s row bounds (default `""`: the member is
      named by its index).
    """

    @abc.abstractmethod
    def members(self, env: Any) -> Any: ...

    @abc.abstractmethod
    def value(
        self, theta: Any, t: Array, x: Array, env: Any, dynamics: AbstractDynamics
    ) -> Array: ...

    def active(self, env: Any) -> Array:
        """Which members take part: `(K,)` bool; default all."""
        return jnp.ones(self.size(env), dtype=bool)

    def label(self) -> str:
        """The family's name in row labels; default the class name in lower case."""
        return type(self).__name__.lower()

    def member_kind(self, k: int) -> str:
        """What member `k`'s row bounds, for its label; default `""` (named by `k`)."""
        return ""

    def size(self, env: Any) -> int:
        """`K`, the number of members (static: it is an array shape)."""
        leaves = jax.tree_util.tree_leaves(eval_shape(_members, self, env))
        if not leaves:
            raise TypeError(f"{type(self).__name__}.members(env) returned no arrays.")
        return leaves[0].shape[0]

    def values(self, dynamics: AbstractDynamics, t: Array, x: Array, env: Any) -> Array:
        """`h_k(t, x, env)` for every member: `(K,)`."""
        t = jnp.asarray(t, dtype=x.dtype)
        theta = self.members(env)
        if self.size(env) == 0:
            return jnp.zeros((0,), dtype=x.dtype)
        return jax.vmap(lambda th: self.value(th, t, x, env, dynamics))(theta)


class Barrier(AbstractBarrier):
    """Wrap a user function `fn(t, x, env) -> scalar` as a one-member barrier."""

    fn: Callable[[Array, Array, Any], Array] = eqx.field(static=True)

    def members(self, env: Any) -> Array:
        return jnp.zeros((1,))

    def value(self, theta: Any, t: Array, x: Array, env: Any, dynamics: AbstractDynamics) -> Array:
        return self.fn(t, x, env)

    def label(self) -> str:
        """The wrapped function's name (`"barrier"` for a lambda)."""
        name = getattr(self.fn, "__name__", "")
        return name if name.isidentifier() else "barrier"
