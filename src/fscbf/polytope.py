"""Sets in control space: the polytope ``{u | A u <= b}`` and the box ``lo <= u <= hi``.

The feasible control space of many CBFs plus input bounds (paper eq. (10)) is a
:class:`Polytope`; input bounds are a :class:`Box` or a :class:`Polytope`.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = [
    "INPUT",
    "Box",
    "Polytope",
    "RowLabel",
    "concatenate",
    "input_polytope",
    "input_row_labels",
]

#: the family name of the input set's rows in a :class:`RowLabel`
INPUT = "input"


@dataclasses.dataclass(frozen=True)
class RowLabel:
    """Which part of a problem produced one row of the feasible polytope `U_c`.

    - `family`: the name of the barrier family (:attr:`fscbf.HOCBF.label`, e.g. `"hits"`,
      `"humans"`, `"speed"`), or :data:`INPUT` for a row of the input set;
    - `member`: the member of the family (`0..K-1`), or the row's index in the input set;
    - `kind`: what the row bounds, where the family says (e.g. `"<= max"` of a speed
      limit, `"a <= max"` of the input box), else `""`.

    `str(label)` is the row's name: `"humans 3"`, `"speed <= max"`, and for an input row
    its `kind` alone (`"a <= max"`).
    """

    family: str
    member: int
    kind: str = ""

    @property
    def is_input(self) -> bool:
        """Whether the row is one of the input set's."""
        return self.family == INPUT

    def __str__(self) -> str:
        if self.is_input:
            return self.kind or f"{INPUT} {self.member}"
        return f"{self.family} {self.kind or self.member}"


def _is_concrete(*xs: object) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


@jax.jit
def normalize_rows(A: Array, b: Array) -> tuple[Array, Array, Array, Array]:
    """Rows `a_i u <= b_i` scaled to unit norm, the one place the library does it.

    **Arguments:** `A: (N, m)`, `b: (N,)`.

    **Returns:** `(A_hat: (N, m), b_hat: (N,), norm: (N,), nonzero: (N,) bool)` with
    `A_hat = A / norm`, `b_hat = b / norm` and `norm = ||a_i||`, except that zero rows
    (and NaN rows) keep `norm = 1` and so stay as they are. The norm never takes the
    square root of zero, so gradients stay finite at zero rows.
    """
    sq = jnp.sum(A * A, axis=1)
    nonzero = sq > 0
    norm = jnp.sqrt(jnp.where(nonzero, sq, 1.0))
    return A / norm[:, None], b / norm, norm, nonzero


class Polytope(eqx.Module):
    r"""The polytope $\{u \in \mathbb{R}^m \mid a_i u \le b_i \text{ for every row } i
    \text{ with } \mathrm{mask}_i\}$ (paper eq. (10)).

    **Arguments:**

    - `A`: `(N, m)` row normals $a_i$.
    - `b`: `(N,)` offsets $b_i$.
    - `mask`: `(N,)` bool; rows with `False` take no part anywhere (a fixed `N`
      with a varying number of live constraints, so nothing recompiles). Default
      all `True`.

    Unbatched; use `jax.vmap` for batches.
    """

    A: Array
    b: Array
    mask: Array

    def __init__(self, A: Array, b: Array, mask: Array | None = None):
        A = jnp.asarray(A)
        b = jnp.asarray(b)
        if A.ndim != 2:
            raise ValueError(f"`A` must be a 2-D array of shape (N, m); got shape {A.shape}.")
        if b.shape != (A.shape[0],):
            raise ValueError(
                f"`b` must have shape (N,) = ({A.shape[0]},) to match `A` {A.shape}; "
                f"got shape {b.shape}."
            )
        if not jnp.issubdtype(A.dtype, jnp.floating):
            A = A.astype(jnp.result_type(float))
        self.A = A
        self.b = b.astype(A.dtype)
        if mask is None:
            mask = jnp.ones(A.shape[0], dtype=bool)
        mask = jnp.asarray(mask)
        if mask.shape != (A.shape[0],) or mask.dtype != jnp.bool_:
            raise ValueError(
                f"`mask` must be a bool array of shape ({A.shape[0]},); "
                f"got {mask.dtype} of shape {mask.shape}."
            )
        self.mask = mask

    @property
    def num_rows(self) -> int:
        """`N`, the number of rows (live or masked)."""
        return self.A.shape[0]

    @property
    def dim(self) -> int:
        """`m`, the dimension of the control space."""
        return self.A.shape[1]

    def residual(self, u: Array) -> Array:
        """`A u - b` per row, `(N,)`; masked rows give `-inf` (never violated)."""
        return jnp.where(self.mask, self.A @ u - self.b, -jnp.inf)

    def contains(self, u: Array, tol: float = 0.0) -> Array:
        """Whether `u: (m,)` satisfies every live row to within `tol`; a bool scalar."""
        return jnp.all(self.residual(u) <= tol)

    def padded(self, rows: int) -> Polytope:
        """The same set with masked zero rows appended up to `rows` rows (unchanged when it
        has as many): a fixed shape for batching, and at least one row for the geometry
        routines (no rows at all is the whole space: unbounded)."""
        extra = rows - self.num_rows
        if extra <= 0:
            return self
        pad = jnp.zeros((extra, self.dim), self.A.dtype)
        return Polytope(
            jnp.concatenate([self.A, pad]),
            jnp.concatenate([self.b, jnp.zeros(extra, self.b.dtype)]),
            jnp.concatenate([self.mask, jnp.zeros(extra, bool)]),
        )

    def normalized(self) -> Polytope:
        """The same set with each row scaled to unit norm (zero rows kept as they are)."""
        A, b, _, _ = normalize_rows(self.A, self.b)
        return Polytope(A, b, self.mask)


#: the sides of a box in its row order: upper bounds (`u_j <= hi_j`) first, then lower
_BOX_SIDES = ("max", "min")


class Box(eqx.Module):
    """The box `lo <= u <= hi` (asymmetric bounds allowed).

    **Arguments:**

    - `lo`: `(m,)` lower bounds.
    - `hi`: `(m,)` upper bounds, `hi > lo` elementwise.
    - `names`: the inputs' names for the rows' labels (static), e.g. `("a", "omega")`;
      default `("u[0]", ..., "u[m-1]")`.
    """

    lo: Array
    hi: Array
    names: tuple[str, ...] | None = eqx.field(static=True)

    def __init__(self, lo: Array, hi: Array, names: tuple[str, ...] | None = None):
        lo = jnp.asarray(lo, dtype=jnp.result_type(float))
        hi = jnp.asarray(hi, dtype=jnp.result_type(float))
        if lo.ndim != 1 or lo.shape != hi.shape:
            raise ValueError(
                f"`lo` and `hi` must be 1-D arrays of the same shape (m,); "
                f"got {lo.shape} and {hi.shape}."
            )
        if _is_concrete(lo, hi):
            lo_np, hi_np = np.asarray(lo), np.asarray(hi)
            if not (np.all(np.isfinite(lo_np)) and np.all(np.isfinite(hi_np))):
                raise ValueError(f"`lo` and `hi` must be finite; got lo={lo_np}, hi={hi_np}.")
            if np.any(lo_np >= hi_np):
                raise ValueError(
                    f"Box bounds are inverted or empty: need `lo < hi` elementwise; "
                    f"got lo={lo_np}, hi={hi_np}."
                )
        if names is not None:
            names = tuple(names)
            if len(names) != lo.shape[0] or not all(isinstance(n, str) for n in names):
                raise ValueError(
                    f"`names` must be {lo.shape[0]} strings, one per input; got {names!r}."
                )
        self.lo = lo
        self.hi = hi
        self.names = names

    @property
    def dim(self) -> int:
        return self.lo.shape[0]

    def _sides(self) -> dict[str, tuple[Array, Array]]:
        eye = jnp.eye(self.dim, dtype=self.lo.dtype)
        return {"max": (eye, self.hi), "min": (-eye, -self.lo)}

    def as_polytope(self) -> Polytope:
        """Rows `[I; -I] u <= [hi; -lo]`: `2m` rows, upper bounds first (the order of
        :meth:`row_labels`)."""
        sides = self._sides()
        A = jnp.concatenate([sides[s][0] for s in _BOX_SIDES])
        b = jnp.concatenate([sides[s][1] for s in _BOX_SIDES])
        return Polytope(A, b)

    def row_labels(self) -> tuple[RowLabel, ...]:
        """The labels of :meth:`as_polytope`'s `2m` rows, in its order:
        `RowLabel("input", i, "a <= max")`, ..., then the `">= min"` rows."""
        names = self.names or tuple(f"u[{j}]" for j in range(self.dim))
        signs = {"max": "<=", "min": ">="}
        kinds = [f"{n} {signs[s]} {s}" for s in _BOX_SIDES for n in names]
        return tuple(RowLabel(INPUT, i, k) for i, k in enumerate(kinds))

    def contains(self, u: Array, tol: float = 0.0) -> Array:
        return jnp.all((u >= self.lo - tol) & (u <= self.hi + tol))

    def volume(self) -> Array:
        return jnp.prod(self.hi - self.lo)

    def center(self) -> Array:
        return 0.5 * (self.lo + self.hi)


def input_polytope(input_set: Box | Polytope) -> Polytope:
    """The input set `U` as a :class:`Polytope` (`A_u u <= b_u`)."""
    if isinstance(input_set, Box):
        return input_set.as_polytope()
    if isinstance(input_set, Polytope):
        return input_set
    raise TypeError(
        f"`input_set` must be a fscbf.Box or fscbf.Polytope; got {type(input_set).__name__}."
    )


def input_row_labels(input_set: Box | Polytope) -> tuple[RowLabel, ...]:
    """The labels of :func:`input_polytope`'s rows, in its order: a box's own
    (:meth:`Box.row_labels`), or `RowLabel("input", i)` per row of a polytope."""
    if isinstance(input_set, Box):
        return input_set.row_labels()
    return tuple(RowLabel(INPUT, i) for i in range(input_polytope(input_set).num_rows))


def concatenate(*polytopes: Polytope) -> Polytope:
    """Stack the rows of several polytopes in one dimension `m` (their intersection)."""
    if not polytopes:
        raise ValueError("`concatenate` needs at least one Polytope.")
    dims = {p.dim for p in polytopes}
    if len(dims) != 1:
        raise ValueError(f"All polytopes must share the control dimension m; got {sorted(dims)}.")
    return Polytope(
        jnp.concatenate([p.A for p in polytopes]),
        jnp.concatenate([p.b for p in polytopes]),
        jnp.concatenate([p.mask for p in polytopes]),
    )
