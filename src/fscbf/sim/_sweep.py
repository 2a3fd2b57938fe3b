r"""Sweeps: a table of parameters (seeded draws or a grid) -> a batch of rollouts -> a typed
result.

```python
table = ParameterTable.uniform({"k_v": (1.5, 1.6), "v": (1.2, 1.4)}, n=100, seed=0)
res = sweep(one_run, model, table, horizon=7.0)     # one_run(model, params) -> Trajectory
res.T, res.end, res.metrics["min_h"]                # (S,) each
res.stats("T")                                      # mean, std, n
```

`one_run(model, params)` maps one row of the table (`params`: a dict of scalars, traced)
to a :class:`~fscbf.sim.Trajectory`; `model` is any pytree (the filter, the scene), passed
through `equinox.filter_jit`, so two sweeps over models of one structure (e.g. the
FS-CBF-QP for several `alpha_V` stored as arrays) share one compilation. The table runs in
chunks of `chunk` rows, each one vmapped call of one compiled function (the last chunk is
padded to the same shape and its padding dropped), so memory stays bounded and every chunk
is a unit a parallel backend or a resumed run can take on its own.

A caution on knife-edge runs: XLA may round a vmapped computation differently for another
batch shape, so a run whose outcome flips under a 1e-13 change of its start (a crowd run that
fails or survives the step where `U_c` nearly vanishes) can come out differently with
another `chunk` or table size. The same table and `chunk` give the same results.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._interrupt import checkpoint
from ..controllers import StepStatus
from ._rollout import Trajectory

__all__ = ["ParameterTable", "SweepResult", "sweep"]

Metric = Callable[[Trajectory], Array]
Measure = Callable[[Any, Trajectory], dict[str, Array]]


@dataclasses.dataclass(frozen=True)
class ParameterTable:
    """`S` rows of named parameters, and how they were drawn.

    - `names: (P,)` column names; `values: (S, P)` float64;
    - `seed`: the seed of the draw (`None` for a grid or a given table); `stream`: the
      extra integers of the random stream (e.g. the scene number), recorded with it.
    """

    names: tuple[str, ...]
    values: np.ndarray
    seed: int | None = None
    stream: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=float)
        if v.ndim != 2 or v.shape[1] != len(self.names):
            raise ValueError(
                f"`values` must have shape (S, {len(self.names)}) for names {self.names}; "
                f"got {v.shape}."
            )
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"`names` must be distinct; got {self.names}.")
        object.__setattr__(self, "values", v)

    @classmethod
    def uniform(
        cls,
        ranges: Mapping[str, Sequence[float]],
        n: int,
        seed: int,
        stream: Sequence[int] = (),
    ) -> ParameterTable:
        """`n` independent uniform draws in `ranges` (`{name: (lo, hi)}`, in that column
        order) from `numpy.random.default_rng([seed, *stream])`."""
        if not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"`n` (samples) must be an int >= 1; got {n!r}.")
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"`seed` must be an int >= 0; got {seed!r}.")
        names = tuple(ranges)
        lo = np.array([ranges[p][0] for p in names], float)
        hi = np.array([ranges[p][1] for p in names], float)
        bad = [
            p
            for p, a, b in zip(names, lo, hi, strict=True)
            if not (np.isfinite(a) and np.isfinite(b) and a <= b)
        ]
        if bad:
            raise ValueError(f"`ranges` must have finite lower <= upper; not so for {bad}.")
        rng = np.random.default_rng([int(seed), *map(int, stream)])
        return cls(names, lo + (hi - lo) * rng.random((n, len(names))), int(seed), tuple(stream))

    @classmethod
    def grid(cls, **axes: Sequence[float]) -> ParameterTable:
        """Every combination of the given values, the last name varying fastest."""
        names = tuple(axes)
        mesh = np.meshgrid(*(np.asarray(axes[p], float) for p in names), indexing="ij")
        return cls(names, np.stack([m.ravel() for m in mesh], axis=1))

    def __len__(self) -> int:
        return self.values.shape[0]

    def column(self, name: str) -> np.ndarray:
        """The values of one parameter: `(S,)`."""
        if name not in self.names:
            raise KeyError(f"no parameter `{name}`; the table has {self.names}.")
        return self.values[:, self.names.index(name)]

    def row(self, i: int) -> dict[str, float]:
        return dict(zip(self.names, map(float, self.values[i]), strict=True))


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """One entry per table row (numpy arrays, `S` rows):

    - `table`: the :class:`ParameterTable` that was run (with its seed);
    - `T: (S,)` run time (s): the time of the first failed step, or the horizon;
    - `end: (S,)` int32 :class:`~fscbf.StepStatus` of the first failed step (`NOT_RUN`
      when the run reached the horizon);
    - `steps_run: (S,)` leading solved steps;
    - `metrics`: `{name: (S, ...)}`; `min_h` (the smallest active barrier value met over
      the solved steps and the state they led to) always, plus the caller's;
    - `wall_s`: wall time of the batches, compilation included.
    """

    table: ParameterTable
    T: np.ndarray
    end: np.ndarray
    steps_run: np.ndarray
    metrics: dict[str, np.ndarray]
    wall_s: float

    def __len__(self) -> int:
        return len(self.T)

    def end_names(self) -> list[str]:
        """`end` as words: `"horizon"` or the status name (`"INFEASIBLE"`, ...)."""
        return [
            "horizon" if int(e) == StepStatus.NOT_RUN else StepStatus(int(e)).name for e in self.end
        ]

    def stats(self, name: str = "T") -> dict[str, float | int]:
        """Mean, sample standard deviation and count of `T` or a scalar metric."""
        v = self.T if name == "T" else self.metrics[name]
        return {
            "mean": float(np.mean(v)),
            "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
            "n": len(v),
        }


def min_barrier(tr: Trajectory) -> Array:
    """The smallest active barrier value over the solved steps and the state they led to."""
    k = tr.steps_run
    upto = jnp.arange(tr.h.shape[0]) <= k
    return jnp.min(jnp.where(tr.h_mask & upto[:, None], tr.h, jnp.inf))


def _summary(
    tr: Trajectory, horizon: Array | None, metrics: tuple, measured: dict[str, Array]
) -> tuple[Any, ...]:
    steps = tr.status.shape[0]
    k = tr.steps_run
    end = jnp.where(k < steps, tr.status[jnp.minimum(k, steps - 1)], StepStatus.NOT_RUN)
    T = tr.run_time if horizon is None else jnp.minimum(tr.run_time, horizon)
    return T, end.astype(jnp.int32), k, {**measured, **{name: fn(tr) for name, fn in metrics}}


@eqx.filter_jit
def _chunk(
    one_run: Callable[[Any, dict[str, Array]], Trajectory],
    model: Any,
    names: tuple[str, ...],
    values: Array,
    horizon: Array | None,
    metrics: tuple[tuple[str, Metric], ...],
    measure: Measure | None,
) -> tuple[Any, ...]:
    def one(row: Array) -> tuple[Any, ...]:
        params = {p: row[i] for i, p in enumerate(names)}
        tr = one_run(model, params)
        return _summary(tr, horizon, metrics, {} if measure is None else measure(model, tr))

    return jax.vmap(one)(values)


def _chunks(n: int, size: int) -> Iterator[tuple[int, int]]:
    for start in range(0, n, size):
        yield start, min(n, start + size)


def sweep(
    one_run: Callable[[Any, dict[str, Array]], Trajectory],
    model: Any,
    table: ParameterTable,
    *,
    horizon: float | None = None,
    metrics: Mapping[str, Metric] | None = None,
    chunk: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    measure: Measure | None = None,
) -> SweepResult:
    """Run `one_run(model, params)` for every row of `table`, as chunked vmapped batches.

    **Arguments:**

    - `one_run`: a module-level function (it keys the compilation cache) from `model` and a
      row `{name: scalar}` to a :class:`~fscbf.sim.Trajectory`; it is vmapped, so it must
      be traceable (build `x0` and gains from `params` with `jnp` ops).
    - `model`: a pytree passed through to `one_run` (the filter, the scene).
    - `table`: the :class:`ParameterTable`.
    - `horizon`: clip `T` to it (s); default: no clip.
    - `metrics`: `{name: fn(Trajectory) -> array}` (module-level functions), each stacked
      to `(S, ...)`; `min_h` is always added.
    - `measure`: a module-level `measure(model, trajectory) -> {name: array}` for metrics
      that need the model too (e.g. true-geometry collisions against a map); merged into
      `metrics` (a name in `metrics` wins).
    - `chunk`: rows per vmapped call (default: all rows in one call).
    - `progress`: called as `progress(rows_done, rows_total)` after each chunk.

    Between chunks, once a chunk's results are on the host, it calls
    :func:`fscbf._interrupt.checkpoint`: under :func:`~fscbf._interrupt.defer_sigint` (as in
    the CLI) a Ctrl-C stops the sweep there with :class:`~fscbf._interrupt.Interrupted`, so a
    smaller `chunk` stops sooner.

    **Returns:** a :class:`SweepResult`, assembled only when every chunk has run.
    """
    if not isinstance(table, ParameterTable):
        raise TypeError(f"`table` must be a ParameterTable; got {type(table).__name__}.")
    n = len(table)
    if n < 1:
        raise ValueError("`table` has no rows: a sweep needs at least one parameter row.")
    size = n if chunk is None else chunk
    if not isinstance(size, int | np.integer) or size < 1:
        raise ValueError(f"`chunk` must be an int >= 1; got {chunk!r}.")
    if horizon is not None and not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"`horizon` must be a positive finite number of seconds; got {horizon}.")
    all_metrics = (("min_h", min_barrier), *sorted((metrics or {}).items()))
    hz = None if horizon is None else jnp.asarray(horizon, dtype=jnp.result_type(float))
    start = time.perf_counter()
    parts = []
    for lo, hi in _chunks(n, size):
        checkpoint(model)  # a Ctrl-C under the CLI stops here, with no chunk in flight
        block = table.values[lo:hi]
        if hi - lo < size and n > size:  # pad to the compiled shape; padding dropped below
            block = np.concatenate([block, np.repeat(block[-1:], size - (hi - lo), axis=0)])
        vals = jnp.asarray(block, dtype=jnp.result_type(float))
        out = jax.device_get(_chunk(one_run, model, table.names, vals, hz, all_metrics, measure))
        parts.append(jax.tree_util.tree_map(lambda a, m=hi - lo: np.asarray(a)[:m], out))
        if progress is not None:
            progress(hi, n)
    checkpoint()
    T, end, k, mets = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
    return SweepResult(table, T, end, k, mets, time.perf_counter() - start)
