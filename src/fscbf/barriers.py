r"""Barrier functions $h(t, x, \mathrm{env})$ and their (higher-order) CBF rows.

A barrier is any callable `h(t, x, env) -> scalar` whose 0-superlevel set is safe
(paper eq. (2)). `env` carries the time-varying scene (an :class:`Env` of agent
positions and velocities, or any pytree, or `None`). A moving obstacle is written as a
function of `t`, so its motion enters the CBF row through $\partial h / \partial t$,
found by automatic differentiation like every other term.

For relative degree $r$ the HOCBF chain is (paper Definition 1)

$$\psi_0 = h,\qquad \psi_k = \dot\psi_{k-1} + \alpha_k(\psi_{k-1}),\quad k = 1..r-1,$$

and the condition $\dot\psi_{r-1} + \alpha_r(\psi_{r-1}) \ge 0$ is affine in `u`:

$$-L_g\psi_{r-1}(x)\, u \;\le\; \partial_t\psi_{r-1} + L_f\psi_{r-1}(x) + \alpha_r(\psi_{r-1}),$$

one row `a(x) u <= b(x)` of the feasible polytope (paper eqs. (5), (8)). The drift
derivative of each $\psi_k$ (for $k < r-1$, where $L_g\psi_k \equiv 0$) is
$\partial_t\psi_k + L_f\psi_k$.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .dynamics import AbstractDynamics

__all__ = [
    "HOCBF",
    "AbstractBarrier",
    "AbstractClassK",
    "Barrier",
    "Circle",
    "ClassK",
    "Env",
    "EnvCircle",
    "Halfspace",
    "Linear",
    "barrier_values",
    "hocbf_row",
    "lie_derivatives",
    "relative_degree",
]


class Env(eqx.Module):
    """Time-varying scene data: `K` moving agents (humans, dynamic obstacles).

    **Arguments:**

    - `time`: scalar time `t_env` at which `positions` were observed.
    - `positions`: `(K, 2)` agent positions at `time`.
    - `velocities`: `(K, 2)` agent velocities (held constant for the CBF's time
      derivatives).
    - `active`: `(K,)` bool, whether agent `k` is present (e.g. within sensing range);
      inactive agents' rows are masked out of the polytope. Default all `True`.
    """

    time: Array
    positions: Array
    velocities: Array
    active: Array

    def __init__(
        self,
        time: float | Array,
        positions: Array,
        velocities: Array | None = None,
        active: Array | None = None,
    ):
        positions = jnp.asarray(positions, dtype=jnp.result_type(float))
        if positions.ndim != 2 or positions.shape[-1] != 2:
            raise ValueError(f"`positions` must have shape (K, 2); got {positions.shape}.")
        velocities = jnp.zeros_like(positions) if velocities is None else jnp.asarray(velocities)
        if velocities.shape != positions.shape:
            raise ValueError(
                f"`velocities` must match `positions` {positions.shape}; got {velocities.shape}."
            )
        k = positions.shape[0]
        active = jnp.ones(k, dtype=bool) if active is None else jnp.asarray(active, dtype=bool)
        if active.shape != (k,):
            raise ValueError(f"`active` must have shape ({k},); got {active.shape}.")
        self.time = jnp.asarray(time, dtype=positions.dtype)
        self.positions = positions
        self.velocities = velocities.astype(positions.dtype)
        self.active = active

    @property
    def num_agents(self) -> int:
        return self.positions.shape[0]

    def position_at(self, k: int, t: Array) -> Array:
        """Agent `k`'s position at time `t`, extrapolated at constant velocity: `(2,)`."""
        return self.positions[k] + self.velocities[k] * (t - self.time)


# --------------------------------------------------------------------------- class-K


class AbstractClassK(eqx.Module):
    """An extended class-K function `alpha: R -> R` (strictly increasing, `alpha(0) = 0`)."""

    @abc.abstractmethod
    def __call__(self, h: Array) -> Array: ...


class Linear(AbstractClassK):
    r"""$\alpha(h) = \text{gain} \cdot h$, `gain > 0`."""

    gain: float | Array

    def __check_init__(self) -> None:
        if not isinstance(self.gain, jax.core.Tracer) and not np.all(np.asarray(self.gain) > 0):
            raise ValueError(f"class-K `gain` must be > 0; got {self.gain}.")

    def __call__(self, h: Array) -> Array:
        return self.gain * h


class ClassK(AbstractClassK):
    """A user-given extended class-K function, e.g. `ClassK(lambda h: h ** 3)`."""

    fn: Callable[[Array], Array] = eqx.field(static=True)

    def __call__(self, h: Array) -> Array:
        return self.fn(h)


def _as_class_k(alpha: Any, k: int) -> AbstractClassK:
    if isinstance(alpha, AbstractClassK):
        return alpha
    if callable(alpha):
        return ClassK(alpha)
    try:
        gain = float(alpha)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"`alphas[{k}]` must be a positive number (linear gain), a callable or an "
            f"AbstractClassK; got {alpha!r}."
        ) from e
    return Linear(gain)


# --------------------------------------------------------------------------- barriers


class AbstractBarrier(eqx.Module):
    """A barrier `h(t, x, env) -> scalar`; the safe set is `h >= 0`."""

    @abc.abstractmethod
    def __call__(self, t: Array, x: Array, env: Any) -> Array: ...

    def active(self, env: Any) -> Array:
        """Whether this barrier's row takes part (bool scalar); default always."""
        return jnp.asarray(True)


class Barrier(AbstractBarrier):
    """Wrap a user function `fn(t, x, env) -> scalar` as a barrier."""

    fn: Callable[[Array, Array, Any], Array] = eqx.field(static=True)

    def __call__(self, t: Array, x: Array, env: Any) -> Array:
        return self.fn(t, x, env)


def _pos(x: Array, index: tuple[int, int]) -> Array:
    # static slices, not a gather: small ops XLA fuses
    return jnp.stack([x[index[0]], x[index[1]]])


def _sq(d: Array) -> Array:
    # not `d @ d`: a dot is a separate kernel on XLA:CPU, and under vmap a batched GEMM
    return jnp.sum(d * d)


class Circle(AbstractBarrier):
    r"""Distance squared to a disc: $h = \|p - c(t)\|^2 - r^2$, $c(t) = c_0 + v_c (t - t_0)$.

    **Arguments:**

    - `center`: `(2,)` centre $c_0$ at time `t0`.
    - `radius`: safe distance `r` from the centre (obstacle plus robot radius).
    - `velocity`: `(2,)` known constant velocity $v_c$ of the centre; default static.
    - `t0`: reference time of `center`.
    - `position_index`: where `(p_x, p_y)` sits in the robot state.
    """

    center: Array
    radius: float | Array
    velocity: Array | None = None
    t0: float | Array = 0.0
    position_index: tuple[int, int] = eqx.field(static=True, default=(0, 1))

    def __check_init__(self) -> None:
        if jnp.shape(self.center) != (2,):
            raise ValueError(f"`center` must have shape (2,); got {jnp.shape(self.center)}.")
        if self.velocity is not None and jnp.shape(self.velocity) != (2,):
            raise ValueError(f"`velocity` must have shape (2,); got {jnp.shape(self.velocity)}.")

    def center_at(self, t: Array) -> Array:
        c = jnp.asarray(self.center)
        if self.velocity is None:
            return c
        return c + jnp.asarray(self.velocity) * (t - self.t0)

    def __call__(self, t: Array, x: Array, env: Any) -> Array:
        d = _pos(x, self.position_index) - self.center_at(t)
        return _sq(d) - jnp.asarray(self.radius) ** 2


class EnvCircle(AbstractBarrier):
    r"""Distance squared to agent `slot` of an :class:`Env`: $h = \|p - c_k(t)\|^2 - r^2$,
    $c_k(t) = \text{env.positions}[k] + \text{env.velocities}[k]\,(t - \text{env.time})$.

    Its row is masked out when `env.active[slot]` is `False`.
    """

    slot: int = eqx.field(static=True)
    radius: float | Array = 0.5
    position_index: tuple[int, int] = eqx.field(static=True, default=(0, 1))

    def __call__(self, t: Array, x: Array, env: Env) -> Array:
        d = _pos(x, self.position_index) - env.position_at(self.slot, t)
        return _sq(d) - jnp.asarray(self.radius) ** 2

    def active(self, env: Env) -> Array:
        return env.active[self.slot]


class Halfspace(AbstractBarrier):
    r"""A wall: $h = n \cdot p - o$, safe on the side `n . p >= offset`.

    **Arguments:**

    - `normal`: `(2,)` normal pointing into the safe side (need not be unit).
    - `offset`: scalar `o`.
    """

    normal: Array
    offset: float | Array
    position_index: tuple[int, int] = eqx.field(static=True, default=(0, 1))

    def __check_init__(self) -> None:
        if jnp.shape(self.normal) != (2,):
            raise ValueError(f"`normal` must have shape (2,); got {jnp.shape(self.normal)}.")

    def __call__(self, t: Array, x: Array, env: Any) -> Array:
        return jnp.sum(jnp.asarray(self.normal) * _pos(x, self.position_index)) - self.offset


# --------------------------------------------------------------------------- HOCBF rows

PsiFn = Callable[[Array, Array], Array]


def _check_scalar(barrier: Any, t: Array, x: Array, env: Any) -> None:
    out = jax.eval_shape(barrier, t, x, env)
    if out.shape != ():
        raise TypeError(
            f"barrier {type(barrier).__name__} must return a scalar h(t, x, env); "
            f"got shape {out.shape}."
        )


def _drift_derivative(psi: PsiFn, dynamics: AbstractDynamics, t: Array, x: Array) -> Array:
    """`d psi/dt + L_f psi(x)`, by one forward-mode pass."""
    return jax.jvp(psi, (t, x), (jnp.ones_like(t), dynamics.f(x)))[1]


def _psi_chain(
    barrier: Any, alphas: Sequence[AbstractClassK], dynamics: AbstractDynamics, env: Any
) -> list[PsiFn]:
    """`[psi_0, ..., psi_{len(alphas)}]` with `psi_k = psi_{k-1}' + alpha_k(psi_{k-1})`."""
    chain: list[PsiFn] = [lambda t, x: barrier(t, x, env)]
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
    r"""A barrier with its class-K functions: one row of the feasible polytope.

    **Arguments:**

    - `barrier`: `h(t, x, env) -> scalar`.
    - `alphas`: one extended class-K function per order, `len(alphas) = r`, the relative
      degree. A number means the linear function `gain * h`; a callable is used as is.
      `HOCBF(h, (2.0, 6.0))` is the paper's $\alpha_1(h) = 2h$, $\alpha_2(h) = 6h$.

    Use :meth:`HOCBF.detect` to take `r` from the dynamics, and :meth:`check` to verify
    a given `r` before a rollout.
    """

    barrier: AbstractBarrier
    alphas: tuple[AbstractClassK, ...]

    def __init__(self, barrier: AbstractBarrier | Callable, alphas: Sequence[Any] | float):
        if not isinstance(barrier, AbstractBarrier):
            if not callable(barrier):
                raise TypeError(f"`barrier` must be callable h(t, x, env); got {barrier!r}.")
            barrier = Barrier(barrier)
        if not isinstance(alphas, Sequence):
            alphas = (alphas,)
        if len(alphas) < 1:
            raise ValueError("`alphas` must hold at least one class-K function (degree >= 1).")
        self.barrier = barrier
        self.alphas = tuple(_as_class_k(a, k) for k, a in enumerate(alphas))

    @property
    def degree(self) -> int:
        """The relative degree `r` this HOCBF is built for."""
        return len(self.alphas)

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
        """An HOCBF whose degree is :func:`relative_degree` at `(t, x, env)`, each
        order using the class-K function `alpha`."""
        probe = cls(barrier, (1.0,))
        r = relative_degree(probe.barrier, dynamics, t, x, env, **kwargs)
        return cls(probe.barrier, (alpha,) * r)

    def row(self, dynamics: AbstractDynamics, t: Array, x: Array, env: Any) -> tuple[Array, Array]:
        """The CBF row `a u <= b`: `a: (m,)`, `b: ()` (paper eq. (8) for `r = 1`, Definition 1)."""
        return hocbf_row(self, dynamics, t, x, env)

    def check(
        self,
        dynamics: AbstractDynamics,
        t: float | Array,
        x: Array,
        env: Any = None,
        **kwargs: Any,
    ) -> None:
        """Raise `ValueError` unless this barrier has relative degree `self.degree` for
        `dynamics` near `x` (see :func:`relative_degree` for the probe)."""
        name, dyn = type(self.barrier).__name__, type(dynamics).__name__
        try:
            r = relative_degree(
                self.barrier, dynamics, t, x, env, max_degree=self.degree + 2, **kwargs
            )
        except ValueError as err:
            raise ValueError(
                f"L_g psi_{self.degree - 1} of {name} is identically zero for {dyn}: the "
                f"HOCBF of degree {self.degree} (len(`alphas`)) gives a row with no input "
                f"in it, and so does every degree up to {self.degree + 2}."
            ) from err
        if r != self.degree:
            raise ValueError(
                f"{name} has relative degree {r} for {dyn}, but the HOCBF was built with "
                f"{self.degree} class-K functions (`alphas`); pass {r} of them, "
                f"or use HOCBF.detect(...)."
            )


def hocbf_row(
    cbf: HOCBF, dynamics: AbstractDynamics, t: Array, x: Array, env: Any
) -> tuple[Array, Array]:
    r"""The HOCBF condition $\dot\psi_{r-1} + \alpha_r(\psi_{r-1}) \ge 0$ as `a u <= b`.

    **Arguments:** `cbf`, `dynamics`, time `t: ()`, state `x: (n,)`, scene `env`.

    **Returns:** `a: (m,)` $= -L_g\psi_{r-1}(x)$ and
    `b: ()` $= \partial_t\psi_{r-1} + L_f\psi_{r-1}(x) + \alpha_r(\psi_{r-1})$.
    """
    t = jnp.asarray(t, dtype=x.dtype)
    _check_scalar(cbf.barrier, t, x, env)
    chain = _psi_chain(cbf.barrier, cbf.alphas[:-1], dynamics, env)
    psi, dpsi, lg = lie_derivatives(chain[-1], dynamics, t, x)
    return -lg, dpsi + cbf.alphas[-1](psi)


def barrier_values(cbfs: Sequence[HOCBF], t: Array, x: Array, env: Any) -> Array:
    """`h_i(t, x, env)` for every CBF: `(K,)`."""
    t = jnp.asarray(t, dtype=x.dtype)
    return jnp.stack([c.barrier(t, x, env) for c in cbfs])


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
    r"""The relative degree of `barrier` for `dynamics`: the least `r` with
    $L_g\psi_{r-1} \not\equiv 0$.

    "Identically zero" is decided on a probe: `x` and `samples` states drawn around it
    (`x + scale * N(0, I)`, from `jax.random.key(seed)`), since $L_g\psi$ may vanish at
    single states (a unicycle heading straight at an obstacle) without being zero.
    Runs eagerly; call it outside `jit`.

    Raises `ValueError` naming the barrier when $L_g\psi_k$ is zero on the whole probe
    for every `k < max_degree`.
    """
    if not isinstance(barrier, AbstractBarrier):
        barrier = Barrier(barrier)
    x = jnp.asarray(x, dtype=jnp.result_type(float))
    if x.shape != (dynamics.n,):
        raise ValueError(f"`x` must have shape ({dynamics.n},) for the dynamics; got {x.shape}.")
    t = jnp.asarray(t, dtype=x.dtype)
    _check_scalar(barrier, t, x, env)
    noise = jax.random.normal(jax.random.key(seed), (samples, x.shape[0]), dtype=x.dtype)
    xs = jnp.concatenate([x[None], x[None] + scale * noise])
    chain = _psi_chain(barrier, (Linear(1.0),) * (max_degree - 1), dynamics, env)
    for k, psi in enumerate(chain):

        def lg(xi: Array, psi: PsiFn = psi) -> tuple[Array, Array]:
            _, dpsi, lg_ = lie_derivatives(psi, dynamics, t, xi)
            return jnp.abs(dpsi), jnp.max(jnp.abs(lg_))

        drift, gmag = jax.vmap(lg)(xs)
        if np.any(np.asarray(gmag) > rtol * (1.0 + np.asarray(drift))):
            return k + 1
    raise ValueError(
        f"L_g psi_k of barrier {type(barrier).__name__} is identically zero for "
        f"{type(dynamics).__name__} for every order k < {max_degree} near x={np.asarray(x)}: "
        f"the input cannot act on this barrier up to relative degree {max_degree}. "
        f"Check which state components the barrier reads (`position_index`), or raise "
        f"`max_degree`."
    )
