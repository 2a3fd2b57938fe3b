r"""Higher-order CBF rows of a barrier family (paper Definition 1, eqs. (5), (8)).

For relative degree $r$ the HOCBF chain of member $k$ is

$$\psi_0 = h_k,\qquad \psi_j = \dot\psi_{j-1} + \alpha_j(\psi_{j-1}),\quad j = 1..r-1,$$

and the condition $\dot\psi_{r-1} + \alpha_r(\psi_{r-1}) \ge 0$ is affine in `u`:

$$-L_g\psi_{r-1}(x)\, u \;\le\; \partial_t\psi_{r-1} + L_f\psi_{r-1}(x) + \alpha_r(\psi_{r-1}),$$

one row `a(x) u <= b(x)` of the feasible polytope. The drift derivative of each
$\psi_j$ (for $j < r-1$, where $L_g\psi_j \equiv 0$) is $\partial_t\psi_j + L_f\psi_j$.
All derivatives are forward-mode automatic differentiation; a moving obstacle's motion
enters through $\partial_t$. The `K` members of a family share one trace: their rows come
from one `jax.vmap` over the members' parameters.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._leaves import eval_shape
from ..dynamics import AbstractDynamics
from ..polytope import Polytope, RowLabel
from ._base import AbstractBarrier, Barrier, _members
from ._class_k import AbstractClassK, Linear, as_class_k

__all__ = [
    "HOCBF",
    "barrier_mask",
    "barrier_values",
    "hocbf_rows",
    "lie_derivatives",
    "relative_degree",
]

PsiFn = Callable[[Array, Array], Array]


def _as_barrier(barrier: Any) -> AbstractBarrier:
    if isinstance(barrier, AbstractBarrier):
        return barrier
    if not callable(barrier):
        raise TypeError(f"`barrier` must be callable h(t, x, env) or a barrier; got {barrier!r}.")
    return Barrier(barrier)


def _member_value(
    barrier: AbstractBarrier, theta: Any, t: Any, x: Any, env: Any, dyn: AbstractDynamics
) -> Array:
    return barrier.value(theta, t, x, env, dyn)


def _check_scalar(barrier: AbstractBarrier, dyn: AbstractDynamics, t: Any, x: Any, env: Any):
    theta = eval_shape(_members, barrier, env)
    first = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), theta)
    out = eval_shape(_member_value, barrier, first, t, x, env, dyn)
    if out.shape != ():
        raise TypeError(
            f"barrier {type(barrier).__name__} must return a scalar h(t, x, env) per member; "
            f"got shape {out.shape}."
        )


def _drift_derivative(psi: PsiFn, dynamics: AbstractDynamics, t: Array, x: Array) -> Array:
    """`d psi/dt + L_f psi(x)`, by one forward-mode pass."""
    return jax.jvp(psi, (t, x), (jnp.ones_like(t), dynamics.f(x)))[1]


def _psi_chain(h: PsiFn, alphas: Sequence[AbstractClassK], dynamics: AbstractDynamics):
    """`[psi_0, ..., psi_{len(alphas)}]` with `psi_j = psi_{j-1}' + alpha_j(psi_{j-1})`."""
    chain: list[PsiFn] = [h]
    for alpha in alphas:
        prev = chain[-1]

        def psi(t: Array, x: Array, prev: PsiFn = prev, alpha: AbstractClassK = alpha) -> Array:
            return _drift_derivative(prev, dynamics, t, x) + alpha(prev(t, x))

        chain.append(psi)
    return chain


def lie_derivatives(
    psi: PsiFn, dynamics: AbstractDynamics, t: Array, x: Array
) -> tuple[Array, Array, Array]:
    r"""Value and Lie derivatives of `psi(t, x)`.

    **Returns:** `(psi, dpsi, Lg_psi)` with `psi: ()`, `dpsi = \partial_t psi + L_f psi: ()`
    and `Lg_psi: (m,)`, all from one batched forward-mode pass over `m + 1` tangents.
    """
    g = dynamics.g(x)
    m = g.shape[1]
    dts = jnp.zeros(m + 1, dtype=x.dtype).at[0].set(1.0)
    dxs = jnp.concatenate([dynamics.f(x)[None], g.T])

    def along(dt: Array, dx: Array) -> tuple[Array, Array]:
        return jax.jvp(psi, (t, x), (dt, dx))

    vals, ders = jax.vmap(along)(dts, dxs)
    return vals[0], ders[0], ders[1:]


class HOCBF(eqx.Module):
    r"""A barrier family with its class-K functions: `K` rows of the feasible polytope.

    **Arguments:**

    - `barrier`: an :class:`~fscbf.barriers.AbstractBarrier` (e.g. `Circle`, `GroupCircle`),
      or a callable `h(t, x, env) -> scalar` (one member).
    - `alphas`: one extended class-K function per order, `len(alphas) = r`, the relative
      degree, shared by every member. A number means the linear function `gain * h`; a
      callable is used as is. `HOCBF(h, (2.0, 6.0))` is the paper's $\alpha_1(h) = 2h$,
      $\alpha_2(h) = 6h$.
    - `name`: the family's name in the rows' labels (static; :meth:`row_labels`, the
      conflicts a filter names); default the barrier's own (:meth:`AbstractBarrier.label`:
      a scene group's name, e.g. `"humans"`).

    Use :meth:`HOCBF.detect` to take `r` from the dynamics, and :meth:`check` to verify a
    given `r` before a rollout.
    """

    barrier: AbstractBarrier
    alphas: tuple[AbstractClassK, ...]
    name: str | None = eqx.field(default=None, static=True)

    def __init__(
        self,
        barrier: AbstractBarrier | Callable,
        alphas: Sequence[Any] | float,
        name: str | None = None,
    ):
        barrier = _as_barrier(barrier)
        if not isinstance(alphas, Sequence):
            alphas = (alphas,)
        if len(alphas) < 1:
            raise ValueError("`alphas` must hold at least one class-K function (degree >= 1).")
        if name is not None and not (isinstance(name, str) and name):
            raise ValueError(f"`name` must be a non-empty string or None; got {name!r}.")
        self.barrier = barrier
        self.alphas = tuple(as_class_k(a, k) for k, a in enumerate(alphas))
        self.name = name

    @property
    def degree(self) -> int:
        """The relative degree `r` this HOCBF is built for."""
        return len(self.alphas)

    @property
    def label(self) -> str:
        """The family's name in row labels: `name`, else the barrier's `label()`."""
        return self.name if self.name is not None else self.barrier.label()

    def row_labels(self, env: Any) -> tuple[RowLabel, ...]:
        """The labels of :meth:`rows`' `K` rows, member by member (`K` as `rows` takes
        it, the barrier's `size(env)`): `RowLabel(self.label, k, barrier.member_kind(k))`.
        A subclass that writes its rows another way writes its labels beside them."""
        bar = self.barrier
        return tuple(RowLabel(self.label, k, bar.member_kind(k)) for k in range(bar.size(env)))

    @classmethod
    def detect(
        cls,
        barrier: AbstractBarrier | Callable,
        dynamics: AbstractDynamics,
        t: float | Array,
        x: Array,
        env: Any = None,
        alpha: Any = 1.0,
        **kwargs: Any,
    ) -> HOCBF:
        """An HOCBF whose degree is :func:`relative_degree` at `(t, x, env)`, each order
        using the class-K function `alpha`."""
        barrier = _as_barrier(barrier)
        r = relative_degree(barrier, dynamics, t, x, env, **kwargs)
        return cls(barrier, (alpha,) * r)

    def rows(self, dynamics: AbstractDynamics, t: Array, x: Array, env: Any) -> Polytope:
        """The `K` rows `a_k u <= b_k` as a :class:`~fscbf.Polytope` (`A: (K, m)`, masked by
        the members' `active`); see :func:`hocbf_rows`."""
        return hocbf_rows(self, dynamics, t, x, env)

    def check(
        self,
        dynamics: AbstractDynamics,
        t: float | Array,
        x: Array,
        env: Any = None,
        **kwargs: Any,
    ) -> None:
        """Raise `ValueError` unless every member has relative degree `self.degree` for
        `dynamics` near `x` (see :func:`relative_degree` for the probe)."""
        name, dyn = type(self.barrier).__name__, type(dynamics).__name__
        if not np.any(_probed(self.barrier, env)):
            return  # no member to check here (an empty or all-inactive group): no rows
        try:
            r = relative_degree(
                self.barrier, dynamics, t, x, env, max_degree=self.degree + 2, **kwargs
            )
        except ValueError as err:
            raise ValueError(
                f"{err} The HOCBF of degree {self.degree} (len(`alphas`)) of {name} for {dyn} "
                f"would give a row with no input in it."
            ) from err
        if r != self.degree:
            raise ValueError(
                f"{name} has relative degree {r} for {dyn}, but the HOCBF was built with "
                f"{self.degree} class-K functions (`alphas`); pass {r} of them, "
                f"or use HOCBF.detect(...)."
            )


def hocbf_rows(cbf: HOCBF, dynamics: AbstractDynamics, t: Array, x: Array, env: Any) -> Polytope:
    r"""The HOCBF conditions $\dot\psi_{r-1} + \alpha_r(\psi_{r-1}) \ge 0$ of every member
    as `a_k u <= b_k`.

    **Arguments:** `cbf`, `dynamics`, time `t: ()`, state `x: (n,)`, scene `env`.

    **Returns:** a :class:`~fscbf.Polytope` with `A: (K, m)` $= -L_g\psi_{r-1}(x)$,
    `b: (K,)` $= \partial_t\psi_{r-1} + L_f\psi_{r-1}(x) + \alpha_r(\psi_{r-1})$ and
    `mask: (K,)` the members' `active`.
    """
    t = jnp.asarray(t, dtype=x.dtype)
    bar = cbf.barrier
    _check_scalar(bar, dynamics, t, x, env)
    K = bar.size(env)
    mask = jnp.asarray(bar.active(env), dtype=bool)
    if mask.shape != (K,):
        raise ValueError(
            f"{type(bar).__name__}.active(env) must have shape ({K},); got {mask.shape}."
        )
    if K == 0:
        z = jnp.zeros((0, dynamics.m), dtype=x.dtype)
        return Polytope(z, jnp.zeros((0,), dtype=x.dtype), mask)

    def one(theta: Any) -> tuple[Array, Array]:
        h = lambda t, x: bar.value(theta, t, x, env, dynamics)  # noqa: E731
        chain = _psi_chain(h, cbf.alphas[:-1], dynamics)
        psi, dpsi, lg = lie_derivatives(chain[-1], dynamics, t, x)
        return -lg, dpsi + cbf.alphas[-1](psi)

    A, b = jax.vmap(one)(bar.members(env))
    return Polytope(A, b, mask)


def barrier_values(
    cbfs: Sequence[HOCBF], dynamics: AbstractDynamics, t: Array, x: Array, env: Any
) -> Array:
    """`h_k(t, x, env)` of every member of every HOCBF, in row order: `(K,)`."""
    vals = [c.barrier.values(dynamics, t, x, env) for c in cbfs]
    return jnp.concatenate(vals) if vals else jnp.zeros((0,), dtype=x.dtype)


def barrier_mask(cbfs: Sequence[HOCBF], env: Any) -> Array:
    """Which members are active, in row order: `(K,)` bool."""
    masks = [jnp.asarray(c.barrier.active(env), dtype=bool) for c in cbfs]
    return jnp.concatenate(masks) if masks else jnp.zeros((0,), dtype=bool)


def _probed(barrier: AbstractBarrier, env: Any) -> np.ndarray:
    """`(K,)` bool: the members a degree probe looks at (active, finite parameters)."""
    K = barrier.size(env)
    if K == 0:
        return np.zeros(0, dtype=bool)
    use = np.asarray(barrier.active(env), dtype=bool)
    for leaf in jax.tree_util.tree_leaves(barrier.members(env)):
        a = np.asarray(leaf)
        if np.issubdtype(a.dtype, np.floating):
            use = use & np.all(np.isfinite(a.reshape(K, -1)), axis=1)
    return use


@eqx.filter_jit
def _probe(
    barrier: AbstractBarrier,
    dynamics: AbstractDynamics,
    t: Array,
    x: Array,
    env: Any,
    scale: Array,
    j: int,
    samples: int,
    seed: int,
) -> tuple[Array, Array]:
    """`(|d psi_j / dt + L_f psi_j|, max |L_g psi_j|)`, `(K, S)` each, of every member at
    `x: (n,)` and the `S - 1 = samples` states `x + scale * N(0, I)` (from
    `jax.random.key(seed)`), with `psi_j` the chain of unit gains. Compiled: one program
    per barrier type, shapes, `j`, `samples` and `seed`, whatever the values (run op by op
    it cost ~70 ms per filter, on every new filter a process builds)."""
    noise = jax.random.normal(jax.random.key(seed), (samples, x.shape[0]), dtype=x.dtype)
    xs = jnp.concatenate([x[None], x[None] + scale * noise])

    def lg(th: Any, xi: Array) -> tuple[Array, Array]:
        h = lambda t, x: barrier.value(th, t, x, env, dynamics)  # noqa: E731
        psi = _psi_chain(h, (Linear(1.0),) * j, dynamics)[-1]
        _, dpsi, lg_ = lie_derivatives(psi, dynamics, t, xi)
        return jnp.abs(dpsi), jnp.max(jnp.abs(lg_))

    theta = barrier.members(env)
    return jax.vmap(lambda th: jax.vmap(lambda xi: lg(th, xi))(xs))(theta)


def relative_degree(
    barrier: AbstractBarrier | Callable,
    dynamics: AbstractDynamics,
    t: float | Array,
    x: Array,
    env: Any = None,
    *,
    max_degree: int = 4,
    samples: int = 8,
    scale: float = 1.0,
    seed: int = 0,
    rtol: float = 1e-9,
) -> int:
    r"""The relative degree of a barrier family for `dynamics`: the least `r` with
    $L_g\psi_{r-1} \not\equiv 0$, the same for every member.

    "Identically zero" is decided on a probe: `x` and `samples` states drawn around it
    (`x + scale * N(0, I)`, from `jax.random.key(seed)`), since $L_g\psi$ may vanish at
    single states (a unicycle heading straight at an obstacle) without being zero. Runs
    eagerly; call it outside `jit`.

    Only active members with finite parameters are probed. Raises `ValueError` naming the
    barrier when $L_g\psi_j$ is zero on the whole probe for every `j < max_degree`, when no
    member can be probed, or naming the members whose degrees differ.
    """
    barrier = _as_barrier(barrier)
    x = jnp.asarray(x, dtype=jnp.result_type(float))
    if x.shape != (dynamics.n,):
        raise ValueError(f"`x` must have shape ({dynamics.n},) for the dynamics; got {x.shape}.")
    t = jnp.asarray(t, dtype=x.dtype)
    _check_scalar(barrier, dynamics, t, x, env)
    use = _probed(barrier, env)
    if not np.any(use):
        raise ValueError(
            f"barrier {type(barrier).__name__} has no active member with finite parameters "
            f"in this scene, so it has no relative degree to find; probe it with a scene "
            f"that holds at least one."
        )
    scale_ = jnp.asarray(scale, dtype=x.dtype)
    degree = np.zeros(int(use.sum()), dtype=int)  # 0: not found yet
    for j in range(max_degree):
        drift, gmag = _probe(barrier, dynamics, t, x, env, scale_, j, int(samples), int(seed))
        # inactive members (a ray that hit nothing, NaN) take no part: their rows dropped
        drift, gmag = np.asarray(drift)[use], np.asarray(gmag)[use]
        moved = np.any(gmag > rtol * (1.0 + drift), axis=1)
        degree = np.where((degree == 0) & moved, j + 1, degree)
        if np.all(degree > 0):
            break
    if np.all(degree == 0):
        raise ValueError(
            f"L_g psi_k of barrier {type(barrier).__name__} is identically zero for "
            f"{type(dynamics).__name__} for every order k < {max_degree} near "
            f"x={np.asarray(x)}: the input cannot act on this barrier up to relative degree "
            f"{max_degree}. Check which state components the barrier reads (the dynamics' "
            f"`position_index`), or raise `max_degree`."
        )
    if np.any(degree != degree[0]):
        raise ValueError(
            f"the members of barrier {type(barrier).__name__} have different relative degrees "
            f"for {type(dynamics).__name__} ({degree.tolist()}; 0 = none below {max_degree}): "
            f"split them into families of one degree each."
        )
    return int(degree[0])
