"""Nominal (reference) controllers `u_ref = pi(t, x, env)` for the safety filter to track."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._leaves import leaf_field

__all__ = ["GoToGoal", "HeadingToGoal", "UnicycleToGoal", "WaypointFollower", "wrap_angle"]


class GoToGoal(eqx.Module):
    r"""Proportional go-to-goal for a single integrator: $u = k (g - p)$, its norm capped
    at `max_speed`.

    **Arguments:** `goal: (2,)`, `gain` $k > 0$, `max_speed > 0`.
    """

    goal: Array
    gain: float | Array = leaf_field(default=1.0)
    max_speed: float | Array = leaf_field(default=1.0)

    def __call__(self, t: Array, x: Array, env: Any = None) -> Array:
        u = self.gain * (jnp.asarray(self.goal, dtype=x.dtype) - x[:2])
        nrm = jnp.linalg.norm(u)
        return u * jnp.minimum(1.0, self.max_speed / jnp.maximum(nrm, 1e-12))


def wrap_angle(a: Array) -> Array:
    """`a` wrapped to `[-pi, pi)`."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


class HeadingToGoal(eqx.Module):
    r"""Turn towards the goal at a fixed speed (the Dubins car, state `(p_x, p_y, theta)`,
    input `(omega,)`): $\omega = k\,\mathrm{wrap}(\operatorname{atan2}(g_y - p_y, g_x - p_x)
    - \theta)$, capped at `max_rate`.

    **Arguments:** `goal: (2,)` (m), `gain` $k > 0$ (1/s), `max_rate > 0` (rad/s).
    """

    goal: Array
    gain: float | Array = leaf_field(default=1.0)
    max_rate: float | Array = leaf_field(default=0.5)

    def __check_init__(self) -> None:
        for name in ("gain", "max_rate"):
            v = getattr(self, name)
            if not isinstance(v, jax.core.Tracer) and not np.all(np.asarray(v) > 0):
                raise ValueError(f"HeadingToGoal: `{name}` must be > 0; got {v}.")

    def __call__(self, t: Array, x: Array, env: Any = None) -> Array:
        g = jnp.asarray(self.goal, dtype=x.dtype)
        err = wrap_angle(jnp.arctan2(g[1] - x[1], g[0] - x[0]) - x[2])
        return jnp.clip(self.gain * err, -self.max_rate, self.max_rate)[None]


class UnicycleToGoal(eqx.Module):
    r"""Go-to-goal for the dynamic unicycle, state `(p_x, p_y, psi, v)`, input `(a, omega)`
    (paper section V-B):

    $$\psi_{ref} = \operatorname{atan2}(g_y - p_y, g_x - p_x),\quad
      \psi_e = \mathrm{wrap}(\psi - \psi_{ref}),\quad \omega_{ref} = -k_\omega \psi_e,$$
    $$v_{ref} = k_x \|p - g\| \cos\psi_e,\quad a_{ref} = k_v (v_{ref} - v).$$

    The paper prints $\omega_{ref} = k_\omega \psi_e$ and $a_{ref} = k_v (v - v_{ref})$:
    with $k_\omega, k_v > 0$ both are positive feedback (the heading error and the speed
    error grow), so the signs here are flipped to the ones that converge.

    The authors' prototype uses a variant, both parts optional here: the distance floored,
    $d = \max(\|p - g\|, d_{min})$ in $v_{ref}$, and the turn tapered near the goal,
    $\omega_{ref} = -k_\omega \psi_e \tanh(d)$ (`taper`).

    **Arguments:** `goal: (2,)`, gains `k_omega`, `k_x`, `k_v` (> 0; may be traced, e.g.
    vmapped over a sweep); `min_distance` $d_{min} \ge 0$ (m), `taper` (static bool).
    """

    goal: Array
    k_omega: float | Array = leaf_field(default=2.0)
    k_x: float | Array = leaf_field(default=1.0)
    k_v: float | Array = leaf_field(default=1.5)
    min_distance: float | Array = leaf_field(default=0.0)
    taper: bool = eqx.field(static=True, default=False)

    def __call__(self, t: Array, x: Array, env: Any = None) -> Array:
        return _unicycle_law(
            self.goal,
            x,
            self.k_omega,
            self.k_x,
            self.k_v,
            min_distance=self.min_distance,
            taper=self.taper,
        )


def _unicycle_law(
    goal: Array,
    x: Array,
    k_omega: Any,
    k_x: Any,
    k_v: Any,
    max_speed: Any = None,
    min_distance: Any = 0.0,
    taper: bool = False,
) -> Array:
    """The law of :class:`UnicycleToGoal` towards `goal`, `v_ref` clipped to
    `[-max_speed, max_speed]` when given."""
    g = jnp.asarray(goal, dtype=x.dtype)
    d = g - x[:2]
    psi_e = wrap_angle(x[2] - jnp.arctan2(d[1], d[0]))
    dist = jnp.maximum(jnp.sqrt(jnp.sum(d**2)), min_distance)
    v_ref = k_x * dist * jnp.cos(psi_e)
    if max_speed is not None:
        v_ref = jnp.clip(v_ref, -max_speed, max_speed)
    omega = -k_omega * psi_e * (jnp.tanh(dist) if taper else 1.0)
    return jnp.stack([k_v * (v_ref - x[3]), omega])


class WaypointFollower(eqx.Module):
    r"""The :class:`UnicycleToGoal` law towards the current target waypoint of a route
    whose progress rides in the scene (a :class:`~fscbf.navigation.Route`'s group
    `group`, advanced by the scene step), with the speed reference clipped:
    $v_{ref} = \mathrm{clip}(k_x \|p - w\| \cos\psi_e, \pm v_{max})$ (a long leg would
    otherwise ask for many m/s).

    **Arguments:** `group` (the route's progress group, static), gains `k_omega`, `k_x`,
    `k_v` (1/s), `max_speed` $v_{max}$ (m/s).
    """

    k_omega: float | Array = leaf_field()
    k_x: float | Array = leaf_field()
    k_v: float | Array = leaf_field()
    max_speed: float | Array = leaf_field()
    group: str = eqx.field(static=True, default="route")

    def __call__(self, t: Array, x: Array, env: Any) -> Array:
        target = env[self.group].positions[0]
        return _unicycle_law(target, x, self.k_omega, self.k_x, self.k_v, self.max_speed)
