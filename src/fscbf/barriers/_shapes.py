r"""Distance shapes: discs (static, moving, or the members of a scene group) and walls.

All read the robot's planar position from the dynamics (`dynamics.position(x)`), and
all are families: one object stands for `K` discs or walls.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .._leaves import leaf_field
from ..dynamics import AbstractDynamics
from ..scene import group_of
from ._base import AbstractBarrier

__all__ = ["Circle", "GroupCircle", "Halfspace"]


def _sq(d: Array) -> Array:
    # not `d @ d`: a dot is a separate kernel on XLA:CPU, and under vmap a batched GEMM
    return jnp.sum(d * d)


def _rows(name: str, v: Any, k: int | None, width: int | None) -> Array:
    """`v` as `(K, width)` (or `(K,)` for `width=None`), broadcasting a single value."""
    a = jnp.asarray(v)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    single = () if width is None else (width,)
    if a.shape == single:
        return a[None] if k is None else jnp.broadcast_to(a, (k, *single))
    if a.ndim == len(single) + 1 and a.shape[1:] == single and (k is None or a.shape[0] == k):
        return a
    want = f"{single} or (K, {width})" if width else "() or (K,)"
    raise ValueError(
        f"`{name}` must have shape {want}" + (f" with K={k}" if k else "") + f"; got {a.shape}."
    )


class Circle(AbstractBarrier):
    r"""Discs to stay out of: $h_k = \|p - c_k(t)\|^2 - r_k^2$,
    $c_k(t) = c_k + v_k (t - t_0)$.

    **Arguments:**

    - `center`: `(2,)` one disc, or `(K, 2)` centres $c_k$ at time `t0` (m).
    - `radius`: safe distance `r` from the centre (obstacle plus robot radius), `()` or
      `(K,)` (m).
    - `velocity`: `(2,)` or `(K, 2)` known constant velocities $v_k$ (m/s); default static.
    - `t0`: reference time of `center` (s).
    """

    center: Array
    radius: Array
    velocity: Array | None
    t0: float | Array = leaf_field()

    def __init__(
        self,
        center: Array,
        radius: float | Array,
        velocity: Array | None = None,
        t0: float | Array = 0.0,
    ):
        c = jnp.asarray(center)
        if c.ndim not in (1, 2) or c.shape[-1] != 2:
            raise ValueError(f"`center` must have shape (2,) or (K, 2); got {c.shape}.")
        self.center = _rows("center", c, None, 2)
        k = self.center.shape[0]
        self.radius = _rows("radius", radius, k, None)
        self.velocity = None if velocity is None else _rows("velocity", velocity, k, 2)
        self.t0 = t0

    def members(self, env: Any) -> tuple[Array, Array, Array | None]:
        return self.center, self.radius, self.velocity

    def value(self, theta: Any, t: Array, x: Array, env: Any, dynamics: AbstractDynamics) -> Array:
        c, r, v = theta
        if v is not None:
            c = c + v * (t - self.t0)
        return _sq(dynamics.position(x) - c) - r**2


class GroupCircle(AbstractBarrier):
    r"""A disc around every member of the scene group `group`:
    $h_k = \|p - c_k(t)\|^2 - r^2$ with $c_k(t) = \text{positions}_k +
    \text{velocities}_k\,(t - \text{env.time})$ (constant-velocity extrapolation).

    Member `k`'s row is masked out when `env[group].active[k]` is `False`.

    **Arguments:**

    - `group`: the name of an :class:`~fscbf.Group` of the :class:`~fscbf.Env`
      (e.g. `"humans"`, `"hits"`).
    - `radius`: the safe distance `r` (m), shared by the group's members.
    """

    group: str = eqx.field(static=True)
    radius: float | Array = leaf_field(default=0.5)

    def members(self, env: Any) -> tuple[Array, Array]:
        g = group_of(env, self.group)
        return g.positions, g.velocities

    def value(self, theta: Any, t: Array, x: Array, env: Any, dynamics: AbstractDynamics) -> Array:
        pos, vel = theta
        d = dynamics.position(x) - (pos + vel * (t - env.time))
        return _sq(d) - jnp.asarray(self.radius) ** 2

    def active(self, env: Any) -> Array:
        return group_of(env, self.group).active

    def label(self) -> str:
        """The group's name (e.g. `"humans"`)."""
        return self.group


class Halfspace(AbstractBarrier):
    r"""Walls: $h_k = n_k \cdot p - o_k$, safe on the side `n_k . p >= o_k`.

    **Arguments:**

    - `normal`: `(2,)` or `(K, 2)` normals pointing into the safe side (need not be unit).
    - `offset`: `()` or `(K,)` offsets $o_k$ (m times the normal's norm).
    """

    normal: Array
    offset: Array

    def __init__(self, normal: Array, offset: float | Array):
        n = jnp.asarray(normal)
        if n.ndim not in (1, 2) or n.shape[-1] != 2:
            raise ValueError(f"`normal` must have shape (2,) or (K, 2); got {n.shape}.")
        self.normal = _rows("normal", n, None, 2)
        self.offset = _rows("offset", offset, self.normal.shape[0], None)

    def members(self, env: Any) -> tuple[Array, Array]:
        return self.normal, self.offset

    def value(self, theta: Any, t: Array, x: Array, env: Any, dynamics: AbstractDynamics) -> Array:
        n, o = theta
        return jnp.sum(n * dynamics.position(x)) - o


class StateBounds(AbstractBarrier):
    r"""Bounds on one state coordinate: $h_0 = x_i - \ell$, $h_1 = u_b - x_i$ (two
    members), e.g. a robot's speed limits (`index=3` of the dynamic unicycle; relative
    degree 1 there, as the acceleration input acts on `v` directly).

    **Arguments:** `index` (static, the state coordinate), `lower` $\ell$ < `upper` $u_b$
    (the coordinate's units).
    """

    lower: Array
    upper: Array
    index: int = eqx.field(static=True)

    def __init__(self, index: int, lower: float | Array, upper: float | Array):
        if not (isinstance(index, int) and index >= 0):
            raise ValueError(f"`index` must be an int >= 0; got {index!r}.")
        lo, hi = jnp.asarray(lower), jnp.asarray(upper)
        if lo.shape != () or hi.shape != ():
            raise ValueError(f"`lower`, `upper` must be scalars; got {lo.shape}, {hi.shape}.")
        traced = isinstance(lo, jax.core.Tracer) or isinstance(hi, jax.core.Tracer)
        if not traced and not float(lo) < float(hi):
            raise ValueError(f"need `lower` < `upper`; got {float(lo)}, {float(hi)}.")
        self.lower, self.upper, self.index = lo, hi, index

    def members(self, env: Any) -> tuple[Array, Array]:
        sign = jnp.array([1.0, -1.0], dtype=jnp.result_type(self.lower, float))
        return sign, jnp.stack([self.lower, self.upper]).astype(sign.dtype)

    def value(self, theta: Any, t: Array, x: Array, env: Any, dynamics: AbstractDynamics) -> Array:
        sign, bound = theta
        return sign * (x[self.index] - bound)

    def label(self) -> str:
        """`"x[i]"`, the bounded coordinate (name the HOCBF, e.g. `"speed"`, for more)."""
        return f"x[{self.index}]"

    def member_kind(self, k: int) -> str:
        """`">= min"` (member 0, the lower bound) or `"<= max"` (member 1)."""
        return (">= min", "<= max")[k]
