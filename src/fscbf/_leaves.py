"""Numeric parameters as pytree leaves, so that a new value is not a new program.

`equinox.filter_jit` (and so :func:`fscbf.rollout` and :func:`fscbf.sim.sweep`) treats
every leaf of a module that is not an array as static: part of the compiled program's
key. A gain stored as a Python `float` would compile a new program for every value, and a
process that builds filters with many gains would keep every one of those programs alive
(each compiled executable holds memory and memory mappings; measured: 40 CBF-QPs that
differ in `alpha_1` added ~10 MB and ~400 mappings each). So the library stores a numeric
parameter given as a Python number as a weakly typed 0-d array: a leaf, one program for
every value; weakly typed, it takes the dtype of the computation it enters, as the Python
number did (a float32 rollout stays float32 whatever `jax_enable_x64` says).

What stays static, on purpose: shapes and sizes (`steps`, member counts), switches and
names (`warm_start`, `barrier="log"`, a volume method and its options), and user
functions (`ClassK(fn)`, `Barrier(fn)`, a nominal controller written as a plain function):
each is another program, and a new function object (a fresh `lambda`) is a new program.

:func:`eval_shape` is `jax.eval_shape` for the eager checks a rollout runs on every new
filter (a barrier family's size, its value's shape): `jax.eval_shape` of a bound method
or a closure traces it again on every call (a new function object each time, ~2 ms),
this one once per structure and shapes.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["eval_shape", "leaf", "leaf_field"]


def leaf(value: Any) -> Any:
    """`value` as a pytree leaf: a Python `int` or `float` (not a `bool`) becomes a weakly
    typed float 0-d array, made concrete even under an outer `jit` (so the eager checks of
    a value keep working); anything else (an array, a tracer, a callable) is returned as
    it is."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return value
    with jax.ensure_compile_time_eval():
        return jnp.asarray(float(value))


def leaf_field(**kwargs: Any) -> Any:
    """An `equinox.field` whose value passes through :func:`leaf` after `__init__` (and
    before `__check_init__`, which so sees a concrete array)."""
    return eqx.field(converter=leaf, **kwargs)


def _traced(x: Any) -> bool:
    return eqx.is_array(x) or isinstance(x, jax.ShapeDtypeStruct)


class _Static:
    """The non-array part of some arguments as a hashable key: its leaves and treedef
    (raises `TypeError` for an unhashable leaf)."""

    def __init__(self, tree: Any):
        self.leaves, self.treedef = jax.tree_util.tree_flatten(tree)
        self._hash = hash((tuple(self.leaves), self.treedef))

    def __hash__(self) -> int:
        return self._hash

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, _Static)
            and self.treedef == other.treedef
            and len(self.leaves) == len(other.leaves)
            and all(a is b or a == b for a, b in zip(self.leaves, other.leaves, strict=True))
        )

    @property
    def tree(self) -> Any:
        return jax.tree_util.tree_unflatten(self.treedef, self.leaves)


@functools.cache  # one per module-level function: a bounded set
def _shape_fn(fn: Callable[..., Any]) -> Any:
    def run(dynamic: Any, static: _Static) -> Any:
        return fn(*eqx.combine(dynamic, static.tree))

    return jax.jit(run, static_argnums=1)


def eval_shape(fn: Callable[..., Any], *args: Any) -> Any:
    """`jax.eval_shape(fn, *args)` with any pytrees as `args` (modules with static fields,
    Python numbers: the leaves that are not arrays or `ShapeDtypeStruct` are static),
    traced once per structure, static values and shapes, not once per call. `fn` must be a
    module-level function (its trace is cached on it); the outputs are
    `ShapeDtypeStruct`s."""
    dynamic, static = eqx.partition(args, _traced)
    try:
        key = _Static(static)
    except TypeError:  # an unhashable static leaf: traced afresh, as jax.eval_shape would
        return eqx.filter_eval_shape(fn, *args)
    return _shape_fn(fn).eval_shape(dynamic, key)
