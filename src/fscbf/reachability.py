r"""Valid CBFs from Hamilton-Jacobi reachability (paper section V-A, Theorem 1).

A candidate CBF $l(x)$ (a distance, a feasible-space margin) need not be *valid*: from
some states of $\{l \ge 0\}$ no admissible input keeps $l \ge 0$. Its largest control
invariant subset is the zero superlevel set of the viability value function

$$V(x) = \max_{u(\cdot)} \min_{\tau \ge 0} l(x(\tau)),$$

the limit $t \to -\infty$ of the HJ variational inequality solved backwards in time,
$\min\{\,l(x) - V,\ \partial_t V + \max_{u \in U(x)} \nabla V \cdot (f(x) + g(x) u)\,\} = 0$,
$V(0, x) = l(x)$ (the refinement of refineCBF, Tonkens and Herbert 2022). :func:`refine`
solves it on a grid with `hj-reachability` (the optional extra ``fscbf[hj]``), clamping
the value by the candidate after every step ($V \leftarrow \min(V, l)$, and from below by
$\min_x l$, a bound the exact value never crosses) and stopping when one slice of
`slice_time` seconds changes the value by less than `tolerance` (away from the grid's
edges; see :func:`refine`).

- :class:`Grid`: a box of states sampled uniformly, periodic axes (a heading) honoured;
- :class:`Table`: values on a grid, their central-difference gradients, multilinear
  interpolation (differentiable; NaN outside the grid's non-periodic extent), `.npz` I/O
  (:func:`save_tables`, :func:`load_tables`);
- :class:`TableBarrier`: `K` tables of one grid as a barrier family (relative degree 1),
  for :class:`~fscbf.HOCBF`, :class:`~fscbf.CBFQP` and :class:`~fscbf.FSCBFQP`;
- :func:`refine` -> :class:`Refined` (the table, :class:`RefineStatus`, the change reached);
- :func:`interval`: a 1-D polytope's interval in closed form;
- :func:`feasible_space_table`: the feasible set `U_c(x)` of some CBFs at every grid
  state (its volume, signed Chebyshev margin and, for `m = 1`, the interval), and
  :func:`fs_candidate` built from it, the candidate FS-CBF that :func:`refine` turns into
  a valid one.

Only :func:`refine` needs `hj-reachability`; tables, barriers and the feasible-space
table work without it.
"""

from __future__ import annotations

import enum
import functools
import itertools
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .barriers import HOCBF, AbstractBarrier
from .constraints import feasible_polytope
from .dynamics import AbstractDynamics
from .geometry import GeometryStatus, chebyshev_ball, volume_result
from .geometry._status import clean_rows
from .polytope import Box, Polytope, input_polytope

__all__ = [
    "ACCURACIES",
    "FeasibleSpaceTable",
    "Grid",
    "RefineStatus",
    "Refined",
    "Table",
    "TableBarrier",
    "feasible_space_table",
    "fs_candidate",
    "interpolate",
    "interval",
    "load_tables",
    "min_nodes",
    "refine",
    "save_tables",
]

#: hj-reachability's accuracy presets (upwind scheme and Runge-Kutta order)
ACCURACIES = ("low", "medium", "high", "very_high")


def min_nodes(periodic: bool) -> int:
    """The fewest nodes a grid axis may have: 2 (a periodic axis 3, so that its ends are
    not neighbours of each other only)."""
    return 3 if periodic else 2


# ---------------------------------------------------------------- grids and tables


class Grid(eqx.Module):
    """States sampled on a uniform grid over the box `[lo, hi]` (all fields static).

    **Arguments:**

    - `lo`, `hi`: `(n,)` the box, `hi > lo` (state units, e.g. m, m, rad).
    - `shape`: `(n,)` nodes per axis, each >= 2 (>= 3 on a periodic axis).
    - `periodic`: `(n,)` bool, which axes wrap (`hi` is then the same point as `lo` and
      is not a node: node `i` sits at `lo + i (hi - lo) / shape`). Default none.

    The nodes are those of `hj_reachability.Grid` for the same box, shape and periodic
    axes, so a table and an hj-reachability solve line up node for node.
    """

    lo: tuple[float, ...] = eqx.field(static=True)
    hi: tuple[float, ...] = eqx.field(static=True)
    shape: tuple[int, ...] = eqx.field(static=True)
    periodic: tuple[bool, ...] = eqx.field(static=True)

    def __init__(
        self,
        lo: Sequence[float],
        hi: Sequence[float],
        shape: Sequence[int],
        periodic: Sequence[bool] | None = None,
    ):
        n = len(shape)
        periodic = (False,) * n if periodic is None else tuple(bool(p) for p in periodic)
        for name, v in (("lo", lo), ("hi", hi), ("periodic", periodic)):
            if len(v) != n:
                raise ValueError(
                    f"Grid: `{name}` has {len(v)} entries but `shape` has {n}; give one per axis."
                )
        lo_f, hi_f = tuple(float(v) for v in lo), tuple(float(v) for v in hi)
        for i in range(n):
            if not (np.isfinite(lo_f[i]) and np.isfinite(hi_f[i]) and hi_f[i] > lo_f[i]):
                raise ValueError(
                    f"Grid: axis {i} needs finite `lo` < `hi`; got lo={lo_f[i]}, hi={hi_f[i]}."
                )
            k = shape[i]
            least = min_nodes(periodic[i])
            if isinstance(k, bool) or int(k) != k or k < least:
                raise ValueError(f"Grid: `shape[{i}]` must be an integer >= {least}; got {k!r}.")
        self.lo, self.hi = lo_f, hi_f
        self.shape = tuple(int(k) for k in shape)
        self.periodic = periodic

    @property
    def ndim(self) -> int:
        """`n`, the state dimension."""
        return len(self.shape)

    @property
    def spacing(self) -> np.ndarray:
        """`(n,)` node spacing per axis."""
        cells = np.array(
            [k if p else k - 1 for k, p in zip(self.shape, self.periodic, strict=True)]
        )
        return (np.array(self.hi) - np.array(self.lo)) / cells

    def axes(self) -> list[np.ndarray]:
        """The node coordinates of each axis: `n` arrays of shapes `shape[i]`."""
        return [
            lo + dx * np.arange(k)
            for lo, dx, k in zip(self.lo, self.spacing, self.shape, strict=True)
        ]

    def states(self, dtype: Any = None) -> Array:
        """Every node: `(*shape, n)`."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        mesh = np.meshgrid(*self.axes(), indexing="ij")
        return jnp.asarray(np.stack(mesh, axis=-1), dtype=dtype)

    def contains(self, x: Array) -> Array:
        """`()` bool: `x: (n,)` inside the box on every non-periodic axis."""
        lo, hi = jnp.asarray(self.lo, x.dtype), jnp.asarray(self.hi, x.dtype)
        inside = (x >= lo) & (x <= hi)
        return jnp.all(inside | jnp.asarray(self.periodic))

    def index(self, x: Array) -> Array:
        """`(n,)` int32: the nearest node of `x: (n,)` (wrapped on periodic axes, clipped
        to the grid on the others)."""
        p = (x - jnp.asarray(self.lo, x.dtype)) / jnp.asarray(self.spacing, x.dtype)
        i = jnp.round(p).astype(jnp.int32)
        n = jnp.asarray(self.shape, jnp.int32)
        return jnp.where(jnp.asarray(self.periodic), i % n, jnp.clip(i, 0, n - 1))

    def check_values(self, name: str, values: Any, lead: int = 0) -> np.ndarray:
        """`values` as an array of shape `(*lead_dims, *shape)` or a `ValueError` naming
        `name`, its shape and the grid's."""
        a = np.asarray(values)
        if a.ndim != lead + self.ndim or a.shape[lead:] != self.shape:
            raise ValueError(
                f"`{name}` must have the grid's shape {self.shape} after {lead} leading "
                f"axes; got {a.shape}."
            )
        return a


def interpolate(grid: Grid, values: Array, x: Array) -> Array:
    """Multilinear interpolation of `values: (*grid.shape)` at `x: (n,)`: `()`.

    Periodic axes wrap; outside the grid's non-periodic extent the value is NaN (a filter
    row built from it then gives the step status `BAD_INPUT`). At a node it is the node's
    value; its derivative (automatic differentiation) is the exact gradient of the
    interpolant, the forward difference at a node."""
    n = grid.ndim
    dtype = values.dtype
    lo = jnp.asarray(grid.lo, dtype)
    dx = jnp.asarray(grid.spacing, dtype)
    size = np.asarray(grid.shape)
    periodic = np.asarray(grid.periodic)
    p = (x.astype(dtype) - lo) / dx
    # a node's coordinate is recovered as i - epsilon at times: snap it to cell i, so that
    # the derivative there is the forward difference every time
    snap = 64 * jnp.finfo(dtype).eps * jnp.maximum(1.0, jnp.abs(p))
    cell = jnp.floor(p + snap)
    cell = jnp.where(periodic, cell, jnp.clip(cell, 0, size - 2))
    w = p - cell  # the weight of the upper node; gradient flows through it
    i0 = cell.astype(jnp.int32)
    i0 = jnp.where(periodic, i0 % size, i0)
    i1 = jnp.where(periodic, (i0 + 1) % size, i0 + 1)
    out = jnp.zeros((), dtype)
    for corner in itertools.product((0, 1), repeat=n):
        idx = tuple(i1[d] if c else i0[d] for d, c in enumerate(corner))
        weight = jnp.prod(jnp.stack([w[d] if c else 1.0 - w[d] for d, c in enumerate(corner)]))
        out = out + weight * values[idx]
    # the last node's own coordinate may come out a rounding past `size - 1`: the same
    # slack as the snap keeps it inside
    outside = ~periodic & ((p < -snap) | (p > size - 1 + snap))
    return jnp.where(jnp.any(outside), jnp.nan, out)


def central_gradients(grid: Grid, values: Array) -> Array:
    """Spatial gradient of `values: (*shape)` by central differences: `(*shape, n)`
    (wrapped on periodic axes; first order one-sided at the ends of the others)."""
    parts = []
    for i, (dx, per) in enumerate(zip(grid.spacing, grid.periodic, strict=True)):
        if per:
            d = (jnp.roll(values, -1, axis=i) - jnp.roll(values, 1, axis=i)) / (2 * dx)
        else:
            d = jnp.gradient(values, float(dx), axis=i)
        parts.append(d)
    return jnp.stack(parts, axis=-1)


class Table(eqx.Module):
    """A function tabulated on a :class:`Grid`: `values: (*grid.shape)`.

    `table(x)` is the multilinear interpolant at `x: (n,)` (differentiable, jit/vmap-able;
    NaN outside the grid), `table.gradients()` the central differences at the nodes."""

    grid: Grid
    values: Array

    def __init__(self, grid: Grid, values: Any):
        self.grid = grid
        self.values = jnp.asarray(grid.check_values("values", values))

    def __call__(self, x: Array) -> Array:
        return interpolate(self.grid, self.values, jnp.asarray(x))

    def gradients(self) -> Array:
        """`(*shape, n)`: the spatial gradient at every node, by central differences."""
        return central_gradients(self.grid, self.values)

    def slice_at(self, axis: int, coordinate: float) -> Array:
        """The table on the other axes' nodes at `coordinate` of `axis` (interpolated):
        `shape` without `axis`. E.g. the `(x, y)` panel at a heading."""
        states = np.asarray(self.grid.states(self.values.dtype))
        states = np.take(states, 0, axis=axis).copy()
        states[..., axis] = coordinate
        flat = jnp.asarray(states.reshape(-1, self.grid.ndim))
        vals = jax.vmap(self)(flat)
        return vals.reshape(states.shape[:-1])


class TableBarrier(AbstractBarrier):
    r"""`K` tabulated barriers of one grid as a family: $h_k(x)$ = the multilinear
    interpolant of table `k` at the state (relative degree 1 for a model whose input
    moves the state directly, as the Dubins car's heading).

    **Arguments:** `grid`, `tables: (K, *grid.shape)` (or `(*grid.shape)` for one).

    Outside the grid's non-periodic extent every member is NaN, so a filter step there
    has status `BAD_INPUT` rather than a made-up row.
    """

    grid: Grid
    tables: Array

    def __init__(self, grid: Grid, tables: Any):
        a = np.asarray(tables)
        if a.ndim == grid.ndim:
            a = a[None]
        self.grid = grid
        self.tables = jnp.asarray(grid.check_values("tables", a, lead=1))

    @classmethod
    def of(cls, tables: Sequence[Table]) -> TableBarrier:
        """One family from tables of one grid."""
        grids = {t.grid for t in tables}
        if len(grids) != 1:
            raise ValueError("TableBarrier.of: the tables must share one grid.")
        return cls(tables[0].grid, jnp.stack([t.values for t in tables]))

    def members(self, env: Any) -> Array:
        return self.tables

    def value(self, theta: Any, t: Array, x: Array, env: Any, dynamics: AbstractDynamics) -> Array:
        return interpolate(self.grid, theta, x).astype(x.dtype)


def save_tables(path: str | os.PathLike, tables: Mapping[str, Table]) -> None:
    """Write tables of one grid to the `.npz` file `path`: one array per name, plus the
    grid (`grid_lo`, `grid_hi`, `grid_shape`, `grid_periodic`). Read with :func:`load_tables`."""
    if not tables:
        raise ValueError("save_tables: no tables to write.")
    grids = {t.grid for t in tables.values()}
    if len(grids) != 1:
        raise ValueError("save_tables: the tables must share one grid.")
    (grid,) = grids
    reserved = {"grid_lo", "grid_hi", "grid_shape", "grid_periodic"}
    clash = reserved & set(tables)
    if clash:
        raise ValueError(f"save_tables: table names {sorted(clash)} are reserved for the grid.")
    arrays = {k: np.asarray(t.values) for k, t in tables.items()}
    with open(path, "wb") as f:
        np.savez_compressed(
            f,
            grid_lo=np.array(grid.lo),
            grid_hi=np.array(grid.hi),
            grid_shape=np.array(grid.shape),
            grid_periodic=np.array(grid.periodic),
            **arrays,
        )


def load_tables(path: str | os.PathLike) -> dict[str, Table]:
    """The tables written by :func:`save_tables`, by name."""
    with np.load(path) as z:
        keys = ("grid_lo", "grid_hi", "grid_shape", "grid_periodic")
        missing = [k for k in keys if k not in z]
        if missing:
            raise ValueError(
                f"{os.fspath(path)!r} holds no grid ({missing} missing): not a table file."
            )
        grid = Grid(
            z["grid_lo"].tolist(),
            z["grid_hi"].tolist(),
            z["grid_shape"].tolist(),
            z["grid_periodic"].tolist(),
        )
        return {k: Table(grid, z[k]) for k in z.files if k not in keys}


# ---------------------------------------------------------------- refinement


class RefineStatus(enum.IntEnum):
    """How :func:`refine` ended."""

    #: one slice changed the value by less than `tolerance`
    CONVERGED = 0
    #: `max_time` passed first: raise it, or loosen `tolerance` (`Refined.change` is the
    #: last slice's change)
    NOT_CONVERGED = 1
    #: the value became NaN/inf: the grid is too coarse for the dynamics (CFL) or the
    #: candidate is not finite; check `candidate` and try `accuracy="low"`
    NON_FINITE = 2


class Refined(eqx.Module):
    """The result of :func:`refine`.

    - `table`: the refined value $V$ on the grid (a :class:`Table`); its zero superlevel
      set is the control invariant subset of the candidate's;
    - `status`: :class:`RefineStatus`; `change`: the last slice's max |Delta V|;
    - `time`: the horizon solved, `slices` of `slice_time` seconds;
    - `solve_s`: wall time of the solve (compilation included), `tolerance`.
    """

    table: Table
    status: RefineStatus = eqx.field(static=True)
    change: float = eqx.field(static=True)
    time: float = eqx.field(static=True)
    slices: int = eqx.field(static=True)
    solve_s: float = eqx.field(static=True)
    tolerance: float = eqx.field(static=True)

    @property
    def converged(self) -> bool:
        return self.status == RefineStatus.CONVERGED

    def summary(self) -> dict[str, Any]:
        """The numbers as plain JSON types."""
        return {
            "status": self.status.name,
            "change": None if not np.isfinite(self.change) else self.change,
            "tolerance": self.tolerance,
            "time_s": self.time,
            "slices": self.slices,
            "solve_s": self.solve_s,
        }


def _import_hj() -> Any:
    try:
        import hj_reachability as hj
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "fscbf.reachability.refine needs hj-reachability: pip install 'fscbf[hj]'"
        ) from e
    return hj


def _hj_grid(hj: Any, grid: Grid) -> Any:
    box = hj.sets.Box(np.array(grid.lo), np.array(grid.hi))
    bcs = tuple(
        hj.boundary_conditions.periodic if p else hj.boundary_conditions.extrapolate_away_from_zero
        for p in grid.periodic
    )
    return hj.Grid.from_lattice_parameters_and_boundary_conditions(box, grid.shape, bcs)


@functools.cache
def _advance(accuracy: str) -> Callable[..., Any]:
    """The compiled slice of :func:`refine` for one accuracy preset: `advance(dynamics,
    grid, v, l, lo, hi, held, bound, inner, hj_grid, t0, t1) -> (w, change, finite)`, one
    hj-reachability step from `t0` to `t1` (one jit per shape and model, across calls)."""
    hj = _import_hj()

    class _Model(hj.Dynamics):
        """hj-reachability's view of `dynamics` with the box `[lo, hi]` of inputs: `(m,)`
        everywhere, or `(*shape, m)` looked up at the node (the Hamiltonian is evaluated
        at nodes only); `|u| <= bound: (m,)` everywhere; the control maximises the value."""

        def __init__(
            self, dynamics: AbstractDynamics, grid: Grid, lo: Array, hi: Array, bound: Array
        ) -> None:
            super().__init__("max", "min", None, None)
            self.dyn, self.grid, self.lo, self.hi, self.bound = dynamics, grid, lo, hi, bound

        def __call__(self, state, control, disturbance, time):  # type: ignore[no-untyped-def]
            return self.dyn(state, control)

        def optimal_control_and_disturbance(self, state, time, grad_value):  # type: ignore[no-untyped-def]
            direction = grad_value @ self.dyn.g(state)
            if self.lo.ndim == 1:  # the input box
                lo, hi = self.lo, self.hi
            else:  # a box per node
                i = tuple(self.grid.index(state))
                lo, hi = self.lo[i], self.hi[i]
            return jnp.where(direction >= 0, hi, lo), jnp.zeros((0,), state.dtype)

        def partial_max_magnitudes(self, state, time, value, grad_value_box):  # type: ignore[no-untyped-def]
            return jnp.abs(self.dyn.f(state)) + jnp.abs(self.dyn.g(state)) @ self.bound

    # every array is an argument: closed over, XLA would fold the grid-sized constants at
    # compile time (seconds at 101 x 101 x 64)
    @eqx.filter_jit
    def advance(dynamics, grid, v, l, lo, hi, held, bound, inner, hj_grid, t0, t1):  # type: ignore[no-untyped-def]
        lmin = jnp.min(l)

        def post(t: Array, x: Array) -> Array:
            # V <= l (the clamp), V >= min l (no minimum of l along a path is below it),
            # and a node without inputs held at l, after every Runge-Kutta step
            return jnp.where(held, l, jnp.clip(x, lmin, l))

        settings = hj.SolverSettings.with_accuracy(accuracy, value_postprocessor=post)
        model = _Model(dynamics, grid, lo, hi, bound)
        w = hj.step(settings, model, hj_grid, t0, v, t1, progress_bar=False)
        return w, jnp.max(jnp.where(inner, jnp.abs(w - v), 0.0)), jnp.all(jnp.isfinite(w))

    return advance


#: ghost nodes each side that hj-reachability's upwind stencil reads, per accuracy
_STENCIL = {"low": 1, "medium": 2, "high": 2, "very_high": 3}


def _inner(grid: Grid, width: int) -> np.ndarray:
    """`(*shape)` bool: the nodes more than `width` from the ends of every non-periodic
    axis (all nodes of an axis too short to have any)."""
    mask = np.ones(grid.shape, bool)
    for i, (n, per) in enumerate(zip(grid.shape, grid.periodic, strict=True)):
        if per or n <= 2 * width:
            continue
        keep = np.zeros(n, bool)
        keep[width : n - width] = True
        shape = [1] * grid.ndim
        shape[i] = n
        mask &= keep.reshape(shape)
    return mask


def _slices(
    step: Callable[[Array, float, float], tuple[Array, Array, Array]],
    v: Array,
    max_time: float,
    slice_time: float,
    tolerance: float,
    on_slice: Callable[[float, float], None] | None,
) -> tuple[Array, float, int, float, RefineStatus]:
    """Advance slice by slice until the change is below `tolerance` or `max_time`."""
    t, slices, change = 0.0, 0, float("inf")
    while t < max_time - 1e-9:
        t1 = min(t + slice_time, max_time)
        w, delta, finite = step(v, t, t1)
        slices += 1
        if not bool(finite):
            # the last finite value, at the time it was reached
            return v, t, slices, float("nan"), RefineStatus.NON_FINITE
        v, t, change = w, t1, float(delta)
        if on_slice is not None:
            on_slice(t, change)
        if change < tolerance:
            return v, t, slices, change, RefineStatus.CONVERGED
    return v, t, slices, change, RefineStatus.NOT_CONVERGED


def refine(
    dynamics: AbstractDynamics,
    grid: Grid,
    candidate: Any,
    *,
    control_bounds: tuple[Any, Any] | None = None,
    tolerance: float = 1e-3,
    slice_time: float = 0.25,
    max_time: float = 50.0,
    accuracy: str = "high",
    on_slice: Callable[[float, float], None] | None = None,
) -> Refined:
    r"""The largest control invariant subset of $\{l \ge 0\}$: the viability value
    function of the candidate `l` by HJ reachability (module docstring).

    **Arguments:**

    - `dynamics`: a control-affine model whose `input_set` is a :class:`~fscbf.Box`.
    - `grid`: a :class:`Grid` of the model's state (`grid.ndim == dynamics.n`).
    - `candidate`: $l$ at the nodes, `(*grid.shape)`, finite.
    - `control_bounds`: `(lo, hi)`, each `(*grid.shape, m)`: a state-dependent box of
      inputs in place of `dynamics.input_set` (the feasible interval `U_c(x)` of some
      CBFs, for the FS-CBF); `lo > hi` at a node means no input, and the node's value is
      then held at the candidate's. Default the input box everywhere.
    - `tolerance`: stop when one slice changes the value by less than this (the
      candidate's units; the max over the grid but its outermost nodes on non-periodic
      axes, as many as the upwind stencil reads beyond an edge: those see
      hj-reachability's extrapolated ghost values, which can make them flip between two
      values, ~1e-2 apart, slice after slice, and never settle).
    - `slice_time`: the slice length (s); `max_time`: the longest horizon solved (s).
    - `accuracy`: hj-reachability's preset, one of :data:`ACCURACIES`.
    - `on_slice(time, change)`: called after each slice (a progress bar).

    **Returns:** :class:`Refined`; its table is <= `candidate` everywhere. Runs eagerly in
    JAX's default float (float32 unless x64 is on; the candidate is cast to it); each
    slice is one compiled hj-reachability step.
    """
    if not isinstance(dynamics, AbstractDynamics):
        raise TypeError(f"`dynamics` must be an fscbf model; got {type(dynamics).__name__}.")
    if grid.ndim != dynamics.n:
        raise ValueError(
            f"`grid` has {grid.ndim} axes but {type(dynamics).__name__} has n={dynamics.n} states."
        )
    if not isinstance(dynamics.input_set, Box):
        raise ValueError(
            f"refine needs a box input set; {type(dynamics).__name__}.input_set is a "
            f"{type(dynamics.input_set).__name__}."
        )
    l_np = grid.check_values("candidate", candidate)
    if not np.all(np.isfinite(l_np)):
        raise ValueError("`candidate` must be finite at every node.")
    for name, v in (("tolerance", tolerance), ("slice_time", slice_time), ("max_time", max_time)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"`{name}` must be a finite number > 0; got {v!r}.")
    if max_time < slice_time:
        raise ValueError(f"`max_time` ({max_time}) must be >= `slice_time` ({slice_time}).")
    if accuracy not in ACCURACIES:
        raise ValueError(f"`accuracy` must be one of {ACCURACIES}; got {accuracy!r}.")
    # JAX's default float: hj-reachability builds its grid in it, and its time loop
    # needs the value in the grid's dtype
    l = jnp.asarray(l_np, dtype=jnp.result_type(float))
    m = dynamics.m
    if control_bounds is None:
        box = dynamics.input_set
        # one box for every node: `(m,)`, no per-node lookup in the Hamiltonian
        lo, hi = jnp.asarray(box.lo, l.dtype), jnp.asarray(box.hi, l.dtype)
    else:
        lo_np, hi_np = (np.asarray(c) for c in control_bounds)
        box_lo, box_hi = np.asarray(dynamics.input_set.lo), np.asarray(dynamics.input_set.hi)
        slack = 1e-6 * (1.0 + np.abs(box_hi - box_lo))
        for name, c in (("control_bounds[0]", lo_np), ("control_bounds[1]", hi_np)):
            if c.shape != (*grid.shape, m):
                raise ValueError(f"`{name}` must have shape {(*grid.shape, m)}; got {c.shape}.")
            if not np.all(np.isfinite(c)):
                raise ValueError(f"`{name}` must be finite at every node.")
        empty = np.any(lo_np > hi_np, axis=-1)
        outside = ~empty[..., None] & ((lo_np < box_lo - slack) | (hi_np > box_hi + slack))
        if np.any(outside):
            raise ValueError(
                "`control_bounds` must lie inside the input box "
                f"[{box_lo.tolist()}, {box_hi.tolist()}] where not empty."
            )
        # a node without inputs is held at its candidate (below); the box keeps the
        # scheme's dissipation bounded there
        lo = jnp.asarray(np.where(empty[..., None], box_lo, np.maximum(lo_np, box_lo)), l.dtype)
        hi = jnp.asarray(np.where(empty[..., None], box_hi, np.minimum(hi_np, box_hi)), l.dtype)

    hj = _import_hj()
    with jax.numpy_rank_promotion("allow"):
        hj_grid = _hj_grid(hj, grid)
    held = jnp.zeros(grid.shape, bool) if control_bounds is None else jnp.asarray(empty)
    bound = jnp.maximum(
        jnp.abs(jnp.asarray(dynamics.input_set.lo, l.dtype)),
        jnp.abs(jnp.asarray(dynamics.input_set.hi, l.dtype)),
    )

    inner = jnp.asarray(_inner(grid, _STENCIL[accuracy]))
    advance = _advance(accuracy)

    def step(v: Array, t0: float, t1: float) -> tuple[Array, Array, Array]:
        t0_, t1_ = jnp.asarray(-t0, l.dtype), jnp.asarray(-t1, l.dtype)
        return advance(dynamics, grid, v, l, lo, hi, held, bound, inner, hj_grid, t0_, t1_)

    start = time.perf_counter()
    # hj-reachability broadcasts by rank (a caller's "raise" setting would break it)
    with jax.numpy_rank_promotion("allow"):
        v, t, slices, change, status = _slices(step, l, max_time, slice_time, tolerance, on_slice)
    v.block_until_ready()
    return Refined(
        table=Table(grid, v),
        status=status,
        change=change,
        time=t,
        slices=slices,
        solve_s=time.perf_counter() - start,
        tolerance=float(tolerance),
    )


# ---------------------------------------------------------------- the feasible space on a grid


class FeasibleSpaceTable(eqx.Module):
    """The feasible set `U_c(x)` of some CBFs at every node of a grid.

    - `volume: (*shape)` the interval's exact length for `m = 1`, else by the chosen
      estimator; 0 where empty;
    - `radius: (*shape)` the signed Chebyshev radius (< 0 where empty: half the gap
      between the conflicting rows, for unit rows), `center: (*shape, m)`;
    - `status: (*shape)` int32 :class:`~fscbf.GeometryStatus` of the volume;
    - `input_radius: ()` the Chebyshev radius of the input set alone (the largest any
      node can have).
    """

    grid: Grid
    volume: Array
    radius: Array
    center: Array
    status: Array
    input_radius: Array

    def bounds(self) -> tuple[Array, Array]:
        """For `m = 1`: the feasible interval `[lo, hi]` at each node, `(*shape, 1)` each
        (`lo > hi` where empty): the Chebyshev ball of a 1-D polytope is the interval."""
        if self.center.shape[-1] != 1:
            raise ValueError(
                f"bounds() is for one input (m = 1); this table has m = {self.center.shape[-1]}."
            )
        r = self.radius[..., None]
        return self.center - r, self.center + r


def feasible_space_table(
    dynamics: AbstractDynamics,
    cbfs: Sequence[HOCBF],
    grid: Grid,
    env: Any = None,
    *,
    t: float = 0.0,
    method: str = "exact",
    batch: int = 8192,
    **options: Any,
) -> FeasibleSpaceTable:
    """`U_c(t, x)` (:func:`~fscbf.feasible_polytope` of `cbfs` and the input bounds) at
    every node of `grid`, vmapped in batches of `batch` nodes.

    For one input (`m = 1`) the set is an interval, and its exact length and signed
    half-length come in closed form (:func:`interval`, the general answer without an LP;
    `method` and `options` are not used); for `m > 1`,
    `volume(P, method, **options)` and :func:`~fscbf.chebyshev_ball`. The model's input
    set must be bounded (a :class:`~fscbf.Box`, or a bounded polytope)."""
    if grid.ndim != dynamics.n:
        raise ValueError(
            f"`grid` has {grid.ndim} axes but {type(dynamics).__name__} has n={dynamics.n} states."
        )
    if isinstance(batch, bool) or int(batch) != batch or batch < 1:
        raise ValueError(f"`batch` must be an integer >= 1; got {batch!r}.")
    states = grid.states().reshape(-1, grid.ndim)
    tt = jnp.asarray(t, states.dtype)

    def one(x: Array) -> tuple[Array, Array, Array, Array]:
        P = feasible_polytope(dynamics, cbfs, tt, x, env)
        if dynamics.m == 1:
            return interval(P)
        vr = volume_result(P, method, **options)
        ball = chebyshev_ball(P)
        return vr.volume, ball.radius, ball.center, vr.status

    count = states.shape[0]
    pad = (-count) % batch
    padded = jnp.concatenate([states, jnp.repeat(states[:1], pad, axis=0)])
    chunks = padded.reshape(-1, batch, grid.ndim)
    vol, rad, cen, st = jax.lax.map(jax.jit(jax.vmap(one)), chunks)
    cut = lambda a: a.reshape(-1, *a.shape[2:])[:count]  # noqa: E731
    shape = grid.shape
    r_input = chebyshev_ball(input_polytope(dynamics.input_set)).radius
    return FeasibleSpaceTable(
        grid=grid,
        volume=cut(vol).reshape(shape),
        radius=cut(rad).reshape(shape),
        center=cut(cen).reshape(*shape, dynamics.m),
        status=cut(st).reshape(shape).astype(jnp.int32),
        input_radius=jnp.asarray(r_input, rad.dtype),
    )


def interval(P: Polytope) -> tuple[Array, Array, Array, Array]:
    r"""A 1-D polytope's interval `[lo, hi] = [max_j lo_j, min_j hi_j]` of its rows in closed
    form: `(length, radius, center: (1,), status)`, `radius = (hi - lo) / 2` (< 0 where
    empty), `length = max(hi - lo, 0)`, status `OK`, `EMPTY` or `BAD_INPUT`.

    The speed path of :func:`feasible_space_table` for one input: one min and one max per
    node where :func:`~fscbf.chebyshev_ball` solves an LP. It is the general answer
    (`exact` volume, Chebyshev radius and centre, status) wherever that is `OK` or
    `EMPTY`, far rows included (a gain at round-off, $L_g h \approx 10^{-6}$ where a table
    is flat in the heading; the test suite checks it on random rows in both dtypes); an
    interval thinner than :func:`~fscbf.geometry.flat_tol`, which those call
    `DEGENERATE` (volume 0), keeps its length here, status `OK`."""
    rows = clean_rows(P)
    a, b = rows.a[:, 0], rows.b
    hi = jnp.min(jnp.where(rows.live & (a > 0), b, jnp.inf))
    lo = jnp.max(jnp.where(rows.live & (a < 0), -b, -jnp.inf))
    empty = rows.empty_zero_row | (hi < lo)
    status = jnp.where(
        rows.bad,
        GeometryStatus.BAD_INPUT,
        jnp.where(empty, GeometryStatus.EMPTY, GeometryStatus.OK),
    ).astype(jnp.int32)
    # a zero row with b < 0 (no input can meet it) empties the whole interval: the
    # signed radius is then minus its half-length
    half = 0.5 * (hi - lo)
    radius = jnp.where(rows.empty_zero_row, -jnp.abs(half), half)
    radius = jnp.where(rows.bad, jnp.nan, radius)
    length = jnp.where(rows.bad, jnp.nan, jnp.where(empty, 0.0, hi - lo))
    return length, radius, (0.5 * (hi + lo))[None], status


def fs_candidate(space: FeasibleSpaceTable) -> Array:
    r"""The candidate FS-CBF for :func:`refine`: twice the signed Chebyshev radius of
    `U_c(x)`, `(*shape)` -- the interval's length where it is not empty (`m = 1`), minus
    the gap between the conflicting rows where it is, so that its zero superlevel set is
    the compatible set $\{x \mid U_c(x) \ne \emptyset\}$ and it changes sign across its
    boundary (the volume itself is 0 on the whole incompatible side).

    The negative side is saturated at minus the input set's diameter `2 input_radius`:
    a row whose input gain nearly vanishes ($L_g\psi \approx 0$) and whose offset is
    negative conflicts by `b / |a|`, unboundedly; only the sign matters to the refined set,
    and a bounded candidate keeps the solver's steps and its convergence test meaningful."""
    return jnp.maximum(2.0 * space.radius, -2.0 * space.input_radius)
