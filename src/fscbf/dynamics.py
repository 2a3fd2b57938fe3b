r"""Control-affine robot models $\dot x = f(x) + g(x) u$ (paper eq. (1)) with input bounds.

Every model is an `equinox.Module` (a pytree): parameters such as the Dubins speed are
leaves, so a batch of robots is a `jax.vmap` away. A model gives `f(x): (n,)`,
`g(x): (n, m)`, its input set `U` and where its planar position sits in the state.
Write your own by subclassing :class:`AbstractDynamics` or by passing two functions to
:class:`ControlAffine`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ._leaves import leaf_field
from .polytope import Box, Polytope
from .qp import cbf_qp

__all__ = [
    "AbstractDynamics",
    "ControlAffine",
    "DoubleIntegrator2D",
    "DubinsCar",
    "DynamicUnicycle",
    "SingleIntegrator2D",
    "Unicycle",
]


def _clip(input_set: Box | Polytope, u: Array) -> Array:
    """`u` clipped to a box input set, or projected onto a polytope input set."""
    if isinstance(input_set, Box):
        return jnp.clip(u, input_set.lo.astype(u.dtype), input_set.hi.astype(u.dtype))
    # the projection argmin ||v - u|| over the input polytope
    P = Polytope(input_set.A.astype(u.dtype), input_set.b.astype(u.dtype), input_set.mask)
    return cbf_qp(P, u).u


def _box(lo: tuple[float, ...], hi: tuple[float, ...]) -> Callable[[], Box]:
    return lambda: Box(jnp.asarray(lo), jnp.asarray(hi))


class AbstractDynamics(eqx.Module):
    r"""A control-affine model $\dot x = f(x) + g(x) u$, $u \in U$.

    Subclasses define `f`, `g`, the sizes `n` (state) and `m` (control), and an
    `input_set` field. The base supplies `__call__(x, u)` and `position(x)`.
    """

    input_set: eqx.AbstractVar[Box | Polytope]
    n: ClassVar[int]
    m: ClassVar[int]
    #: indices of the planar position (p_x, p_y) in the state, used by distance barriers
    position_index: ClassVar[tuple[int, int]] = (0, 1)

    @abc.abstractmethod
    def f(self, x: Array) -> Array:
        """Drift `f(x)`: `x: (n,)` -> `(n,)`."""

    @abc.abstractmethod
    def g(self, x: Array) -> Array:
        """Input matrix `g(x)`: `x: (n,)` -> `(n, m)`."""

    def __call__(self, x: Array, u: Array) -> Array:
        """State derivative `f(x) + g(x) u`: `x: (n,)`, `u: (m,)` -> `(n,)`."""
        # elementwise, not `g @ u`: tiny dots are separate kernels on XLA:CPU
        return self.f(x) + jnp.sum(self.g(x) * u[None, :], axis=-1)

    def position(self, x: Array) -> Array:
        """Planar position `(2,)` of the robot in state `x: (n,)` (read by every distance
        barrier)."""
        i, j = self.position_index
        # static slices, not a gather: small ops XLA fuses
        return jnp.stack([x[i], x[j]])

    def brake(self, x: Array, dt: Array) -> Array:
        """The fallback command of a rollout's `"brake"` policy: `(m,)`.

        Default: the input closest to zero inside the input set, which stops a robot whose
        inputs are velocities (single integrator, unicycle). Models whose inputs are
        accelerations override it to decelerate."""
        return _clip(self.input_set, jnp.zeros(self.m, dtype=x.dtype))

    def __check_init__(self) -> None:
        dim = self.input_set.dim
        if dim != self.m:
            raise ValueError(
                f"`input_set` of {type(self).__name__} must be {self.m}-dimensional "
                f"(m={self.m}); got a {type(self.input_set).__name__} of dimension {dim}."
            )


class SingleIntegrator2D(AbstractDynamics):
    r"""$\dot p = u$; state `(p_x, p_y)`, input `(v_x, v_y)`, default $|u_j| \le 1$."""

    input_set: Box | Polytope = eqx.field(default_factory=_box((-1.0, -1.0), (1.0, 1.0)))
    n: ClassVar[int] = 2
    m: ClassVar[int] = 2

    def f(self, x: Array) -> Array:
        return jnp.zeros_like(x)

    def g(self, x: Array) -> Array:
        return jnp.eye(2, dtype=x.dtype)


class DoubleIntegrator2D(AbstractDynamics):
    r"""$\ddot p = u$; state `(p_x, p_y, v_x, v_y)`, input `(a_x, a_y)`, default $|u_j| \le 1$."""

    input_set: Box | Polytope = eqx.field(default_factory=_box((-1.0, -1.0), (1.0, 1.0)))
    n: ClassVar[int] = 4
    m: ClassVar[int] = 2

    def f(self, x: Array) -> Array:
        return jnp.concatenate([x[2:4], jnp.zeros(2, dtype=x.dtype)])

    def g(self, x: Array) -> Array:
        return jnp.concatenate([jnp.zeros((2, 2), dtype=x.dtype), jnp.eye(2, dtype=x.dtype)])

    def brake(self, x: Array, dt: Array) -> Array:
        """Decelerate: `a = -v / dt` (rest in one step), clipped to the input set."""
        return _clip(self.input_set, -x[2:4] / dt)


class Unicycle(AbstractDynamics):
    r"""Kinematic unicycle (turtlebot):
    $\dot p = v (\cos\theta, \sin\theta)$, $\dot\theta = \omega$.

    State `(p_x, p_y, theta)`, input `(v, omega)`. Default bounds are the TurtleBot3
    Burger's: $|v| \le 0.22$ m/s, $|\omega| \le 2.84$ rad/s.
    """

    input_set: Box | Polytope = eqx.field(default_factory=_box((-0.22, -2.84), (0.22, 2.84)))
    n: ClassVar[int] = 3
    m: ClassVar[int] = 2

    def f(self, x: Array) -> Array:
        return jnp.zeros_like(x)

    def g(self, x: Array) -> Array:
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([c, z]), jnp.stack([s, z]), jnp.stack([z, o])])


class DubinsCar(AbstractDynamics):
    r"""Dubins car at fixed speed (paper case study 1): $\dot p = v (\cos\theta, \sin\theta)$,
    $\dot\theta = u$.

    State `(p_x, p_y, theta)`, input `(omega,)`, default $|\omega| \le 0.5$ (paper).

    **Arguments:**

    - `speed`: the fixed forward speed `v` (m/s), default 1.
    """

    speed: float | Array = leaf_field(default=1.0)
    input_set: Box | Polytope = eqx.field(default_factory=_box((-0.5,), (0.5,)))
    n: ClassVar[int] = 3
    m: ClassVar[int] = 1

    def f(self, x: Array) -> Array:
        v = jnp.asarray(self.speed, dtype=x.dtype)
        return jnp.stack([v * jnp.cos(x[2]), v * jnp.sin(x[2]), jnp.zeros_like(v)])

    def g(self, x: Array) -> Array:
        return jnp.array([[0.0], [0.0], [1.0]], dtype=x.dtype)


class DynamicUnicycle(AbstractDynamics):
    r"""Dynamic (extended) unicycle (paper case study 2):
    $\dot p = v (\cos\psi, \sin\psi)$, $\dot\psi = \omega$, $\dot v = a$.

    State `(p_x, p_y, psi, v)`, input `(a, omega)`, default $|a| \le 2$, $|\omega| \le 2$.
    """

    input_set: Box | Polytope = eqx.field(default_factory=_box((-2.0, -2.0), (2.0, 2.0)))
    n: ClassVar[int] = 4
    m: ClassVar[int] = 2

    def f(self, x: Array) -> Array:
        psi, v = x[2], x[3]
        z = jnp.zeros_like(v)
        return jnp.stack([v * jnp.cos(psi), v * jnp.sin(psi), z, z])

    def g(self, x: Array) -> Array:
        return jnp.array([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0]], dtype=x.dtype)

    def brake(self, x: Array, dt: Array) -> Array:
        """Decelerate without turning: `a = -v / dt` (rest in one step), `omega = 0`,
        clipped to the input set."""
        return _clip(self.input_set, jnp.stack([-x[3] / dt, jnp.zeros_like(x[3])]))


class ControlAffine(AbstractDynamics):
    r"""A user model from two functions: $\dot x = f(x) + g(x) u$.

    **Arguments:**

    - `f`: `x: (n,) -> (n,)`, jax-traceable.
    - `g`: `x: (n,) -> (n, m)`, jax-traceable.
    - `state_dim`, `control_dim`: `n` and `m`.
    - `input_set`: a :class:`~fscbf.Box` or :class:`~fscbf.Polytope` in `R^m`.
    - `position_index`: where `(p_x, p_y)` sits in the state (for distance barriers).

    The shapes of `f` and `g` are checked once, at construction, by tracing them.
    """

    f_fn: Callable[[Array], Array] = eqx.field(static=True)
    g_fn: Callable[[Array], Array] = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)
    control_dim: int = eqx.field(static=True)
    input_set: Box | Polytope
    pos_index: tuple[int, int] = eqx.field(static=True, default=(0, 1))

    def __init__(
        self,
        f: Callable[[Array], Array],
        g: Callable[[Array], Array],
        state_dim: int,
        control_dim: int,
        input_set: Box | Polytope,
        position_index: tuple[int, int] = (0, 1),
    ):
        if state_dim < 1 or control_dim < 1:
            raise ValueError(
                f"`state_dim` and `control_dim` must be >= 1; got {state_dim}, {control_dim}."
            )
        x = jax.ShapeDtypeStruct((state_dim,), jnp.result_type(float))
        fs, gs = jax.eval_shape(f, x), jax.eval_shape(g, x)
        if fs.shape != (state_dim,):
            raise ValueError(f"`f` must map x: ({state_dim},) to ({state_dim},); got {fs.shape}.")
        if gs.shape != (state_dim, control_dim):
            raise ValueError(
                f"`g` must map x: ({state_dim},) to ({state_dim}, {control_dim}); got {gs.shape}."
            )
        self.f_fn, self.g_fn = f, g
        self.state_dim, self.control_dim = state_dim, control_dim
        self.input_set = input_set
        self.pos_index = tuple(position_index)

    # Instance-level sizes shadow the ClassVars of the base.
    @property
    def n(self) -> int:  # type: ignore[override]
        return self.state_dim

    @property
    def m(self) -> int:  # type: ignore[override]
        return self.control_dim

    @property
    def position_index(self) -> tuple[int, int]:  # type: ignore[override]
        return self.pos_index

    def f(self, x: Array) -> Array:
        return self.f_fn(x)

    def g(self, x: Array) -> Array:
        return self.g_fn(x)
