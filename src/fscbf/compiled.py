r"""An ahead-of-time compiled filter step for real-time loops.

```python
step = fscbf.compile_step(ctrl, t, x, env, u_ref)      # compiles once, here
state = step.init                                      # FilterState before the first step
res, state = step(state, t, x, env, u_ref)             # no tracing, no compilation
```

`compile_step` compiles `filter.step` for the shapes and dtypes of the example arguments
when it is called, so no later call waits for a compilation (a ROS 2 callback, a 50 Hz
loop). The filter's own arrays (gains, obstacle tables) are compiled in as constants. The
step is compiled as a function of the flat leaves of `(state, t, x, env, u_ref)` and
called through `jax.jit`'s C++ dispatch, which measured faster per call than
`jax.stages.Compiled.__call__` (50 vs 60 us for a 13-row CBF-QP step); each leaf is
checked against the compiled shape and dtype first, so a mismatch is an error naming the
argument, never a silent recompilation. :meth:`CompiledStep.call_flat` skips the
flattening, for a caller that keeps its inputs as a flat list of arrays.

**Latency on CPU.** JAX dispatches CPU computations asynchronously by default; for one
small step at a time the hand-off to another thread costs more than it saves (a 13-row
CBF-QP step: median 154 us with it, 64 us without, on 2 cores). A real-time application
(not the library, which never changes JAX's configuration) should turn it off once at
start-up: `jax.config.update("jax_cpu_enable_async_dispatch", False)`; `fscbf bench`
does so for its single-call entries.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .controllers import AbstractFilter, FilterResult, FilterState

__all__ = ["CompiledStep", "compile_step"]

_ARGS = ("state", "t", "x", "env", "u_ref")


class CompiledStep:
    """`filter.step` compiled once for one set of argument shapes; see the module
    docstring. Attributes: `filter` and `init` (the :class:`~fscbf.FilterState` before
    the first step, at the example arguments)."""

    def __init__(self, filt: AbstractFilter, example: tuple[Any, ...], fn: Any, out_tree: Any):
        self.filter = filt
        self.init: FilterState = example[0]
        leaves, self._treedef = jax.tree_util.tree_flatten(example)
        self._avals = [(v.shape, v.dtype) for v in leaves]
        self._names = _leaf_names(example)
        self._fn = fn
        self._out_tree = out_tree

    def __call__(
        self, state: FilterState, t: Any, x: Any, env: Any, u_ref: Any
    ) -> tuple[FilterResult, FilterState]:
        """One step: `(FilterResult, next FilterState)`, as `filter.step` would give."""
        leaves, treedef = jax.tree_util.tree_flatten((state, t, x, env, u_ref))
        if treedef != self._treedef:
            raise ValueError(
                "the arguments' structure differs from the compiled one (e.g. another "
                f"scene layout or a missing field); compiled for {self._treedef}, got {treedef}."
            )
        return self.call_flat(leaves)

    def call_flat(self, leaves: list[Any]) -> tuple[FilterResult, FilterState]:
        """One step from the already flattened leaves of `(state, t, x, env, u_ref)` (as
        `jax.tree_util.tree_leaves` orders them). Leaves that are numpy arrays of the
        compiled dtype go to the compiled program unconverted (the cheapest call; the
        first such call adds an entry to jit's dispatch cache, so warm it up once)."""
        if len(leaves) != len(self._avals):
            raise ValueError(f"expected {len(self._avals)} array leaves, got {len(leaves)}.")
        for name, v, (shape, dtype) in zip(self._names, leaves, self._avals, strict=True):
            # checked here so that a mismatch is an error, never a silent recompilation
            if getattr(v, "shape", None) != shape or getattr(v, "dtype", None) != dtype:
                v = np.asarray(v)
                if v.shape != shape or not np.can_cast(v.dtype, dtype, "same_kind"):
                    raise ValueError(
                        f"`{name}` must have shape {shape} and dtype {dtype} (as compiled); "
                        f"got shape {v.shape} and dtype {v.dtype}. Compile another step "
                        "for new shapes."
                    )
        # python scalars and weak-typed arrays would each make jit trace again: pass
        # strongly typed JAX arrays and numpy arrays of the compiled dtype as they are
        # (numpy straight to jit's C++ dispatch: ~2 us a leaf, against ~27 us to convert)
        leaves = [
            v
            if getattr(v, "dtype", None) == dt
            and (isinstance(v, np.ndarray) or not getattr(v, "weak_type", True))
            else jnp.asarray(v, dt)
            for v, (_, dt) in zip(leaves, self._avals, strict=True)
        ]
        return jax.tree_util.tree_unflatten(self._out_tree, self._fn(*leaves))


def _leaf_names(example: tuple[Any, ...]) -> list[str]:
    paths = jax.tree_util.tree_flatten_with_path(example)[0]
    out = []
    for path, _ in paths:
        head = _ARGS[path[0].idx] if hasattr(path[0], "idx") else str(path[0])
        out.append(head + jax.tree_util.keystr(path[1:]))
    return out


def compile_step(
    filt: AbstractFilter,
    t: float | Array,
    x: Array,
    env: Any = None,
    u_ref: Array | None = None,
    *,
    state: FilterState | None = None,
) -> CompiledStep:
    """Compile `filt.step` ahead of time for arguments shaped like the examples.

    **Arguments:**

    - `filt`: a filter (:class:`~fscbf.CBFQP`, :class:`~fscbf.FSCBFQP`).
    - `t`, `x: (n,)`, `env`, `u_ref: (m,)`: example arguments; their shapes and dtypes
      (float32 or float64, as `x` is) are the compiled ones. `u_ref` defaults to zeros.
    - `state`: the example state (default `filt.init(t, x, env)`).

    **Returns:** a :class:`CompiledStep`. Raises `ValueError` for an `x` of the wrong
    shape or a non-finite `x` (`filt.check`), before compiling.
    """
    if not isinstance(filt, AbstractFilter):
        raise TypeError(f"`filt` must be a fscbf filter; got {type(filt).__name__}.")
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    filt.check(t, x, env)
    dtype = x.dtype
    t = jnp.asarray(t, dtype)
    m = filt.dynamics.m
    u_ref = jnp.zeros(m, dtype) if u_ref is None else jnp.asarray(u_ref, dtype)
    if u_ref.shape != (m,):
        raise ValueError(f"`u_ref` must have shape ({m},); got {u_ref.shape}.")
    env = jax.tree_util.tree_map(
        lambda v: (
            jnp.asarray(v, dtype)
            if jnp.issubdtype(jnp.asarray(v).dtype, jnp.floating)
            else jnp.asarray(v)
        ),
        env,
    )
    state = filt.init(t, x, env) if state is None else state
    # every leaf strongly typed, as each call passes them (a weak-typed or python leaf
    # here would make the first live call compile again)
    example = jax.tree_util.tree_map(
        lambda v: jnp.asarray(v, jnp.asarray(v).dtype), (state, t, x, env, u_ref)
    )
    dynamic, static = eqx.partition(filt, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(example)

    def flat_step(*leaves: Array) -> list[Array]:
        s, t_, x_, e_, u_ = jax.tree_util.tree_unflatten(treedef, leaves)
        return jax.tree_util.tree_leaves(eqx.combine(dynamic, static).step(s, t_, x_, e_, u_))

    fn = jax.jit(flat_step)
    out_tree = jax.tree_util.tree_structure(jax.eval_shape(lambda: filt.step(*example)))
    jax.block_until_ready(fn(*leaves))  # compile now, never during a later call
    return CompiledStep(filt, example, fn, out_tree)
