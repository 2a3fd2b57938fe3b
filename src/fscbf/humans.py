r"""Pedestrians: the social force model (Helbing & Molnár 1995) in JAX.

Agent $a$ at $r_a$ with velocity $v_a$, goal $g_a$, desired direction
$e_a = (g_a - r_a) / \|g_a - r_a\|$ and desired speed $v^0_a$ feels

$$F_a = \frac{1}{\tau}\,(v^0_a e_a - v_a) + \sum_{b \ne a} w(e_a, -f_{ab})\, f_{ab},\qquad
  f_{ab} = -\nabla_{r_{ab}} V_0\, e^{-b(r_{ab}) / \sigma},$$

with $r_{ab} = r_a - r_b$ and the semi-minor axis of the elliptic potential

$$2 b(r_{ab}) = \sqrt{(\|r_{ab}\| + \|r_{ab} - \Delta\, s_b e_b\|)^2 - (\Delta\, s_b)^2},$$

$s_b = \|v_b\|$, $\Delta$ the model's step width (in `socialforce` and `pysocialforce`
the integration step as well; here a parameter of its own, so that the ellipse keeps its
shape when the humans are integrated at a small `dt`). The field-of-view weight $w$ is 1 when
$e_a \cdot (-f_{ab}) > \|f_{ab}\| \cos\varphi$ ($2\varphi$ the field of view) and $c$
otherwise. A step of length `dt` is semi-implicit Euler, as in `socialforce` and
`pysocialforce`: $v^+ = \mathrm{cap}(v + \Delta t\, F)$ with $\|v^+\| \le$
`max_speed_factor` $\cdot v^0_a$, $r^+ = r + \Delta t\, v^+$; an agent closer than
`goal_radius` to its goal stops. The gradient $\nabla V$ is exact (autodiff), where the
reference implementations take forward differences.

The robot joins the crowd as one more agent: humans are repelled by it (through its
position, speed and direction to its goal) but it is moved by its own controller.
Everything here is pure and jit/vmap-compatible; :class:`Crowd` plugs the model into
:func:`fscbf.rollout` (`env_step`) and into the FS-CBF-QP (`env_rate`).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._leaves import leaf_field
from ._linalg import unit_and_norm
from .dynamics import AbstractDynamics
from .scene import Env, Group

__all__ = ["Crowd", "SocialForce", "desired_speeds"]


class SocialForce(eqx.Module):
    """Parameters of the social force model (defaults: Helbing & Molnár 1995 as in the
    `socialforce` package, and the paper's case study 2).

    - `tau`: relaxation time (s), 0.5;
    - `v0`: pedestrian potential strength (m^2/s^2), 2.1; `sigma`: its range (m), 0.3;
    - `step_width`: the $\\Delta$ (s) in the potential's semi-minor axis, 0.4;
    - `fov_deg`: the full field of view $2\\varphi$ (degrees), 200; `out_of_view`: $c$, 0.5;
    - `max_speed_factor`: speed cap relative to the desired speed, 1.3;
    - `goal_radius`: agents this close to their goal stop (m), 0.5.
    """

    tau: float | Array = leaf_field(default=0.5)
    v0: float | Array = leaf_field(default=2.1)
    sigma: float | Array = leaf_field(default=0.3)
    step_width: float | Array = leaf_field(default=0.4)
    fov_deg: float | Array = leaf_field(default=200.0)
    out_of_view: float | Array = leaf_field(default=0.5)
    max_speed_factor: float | Array = leaf_field(default=1.3)
    goal_radius: float | Array = leaf_field(default=0.5)

    def __check_init__(self) -> None:
        for name in ("tau", "sigma", "step_width", "max_speed_factor"):
            val = getattr(self, name)
            if not isinstance(val, jax.core.Tracer) and not np.asarray(val) > 0:
                raise ValueError(f"SocialForce `{name}` must be > 0; got {val}.")
        for name in ("v0", "goal_radius"):
            val = getattr(self, name)
            if not isinstance(val, jax.core.Tracer) and not np.asarray(val) >= 0:
                raise ValueError(f"SocialForce `{name}` must be >= 0; got {val}.")
        # numpy, not jnp: a comparison of arrays under an outer `jit` would be staged
        if (
            not isinstance(self.fov_deg, jax.core.Tracer)
            and not 0 < np.asarray(self.fov_deg) <= 360
        ):
            raise ValueError(f"SocialForce `fov_deg` must be in (0, 360]; got {self.fov_deg}.")

    def potential(self, r_ab: Array, speed_b: Array, e_b: Array) -> Array:
        r"""$V_0 e^{-b / \sigma}$ for one pair: `r_ab: (2,)`, `speed_b: ()`, `e_b: (2,)`."""
        s = self.step_width * speed_b
        n1 = jnp.sqrt(jnp.sum(r_ab**2))
        n2 = jnp.sqrt(jnp.sum((r_ab - s * e_b) ** 2))
        # >= 0 by the triangle inequality; 0 only on the segment [0, s e_b]
        inner = jnp.maximum((n1 + n2) ** 2 - s**2, 1e-18)
        return self.v0 * jnp.exp(-0.5 * jnp.sqrt(inner) / self.sigma)

    def repulsion(self, pos: Array, vel: Array, e: Array) -> Array:
        r"""Pairwise forces $w_{ab} f_{ab}$: `pos, vel, e: (K, 2)` -> `(K, K, 2)`
        (force on `a` from `b`; zero on the diagonal)."""
        k = pos.shape[0]
        _, speed = unit_and_norm(vel)  # no sqrt(0): a standing agent keeps forward mode finite
        r = pos[:, None, :] - pos[None, :, :]
        off = ~jnp.eye(k, dtype=bool)
        # a safe dummy on the diagonal keeps the gradient finite (and unused)
        r_safe = jnp.where(off[..., None], r, 1.0)
        grad = jax.vmap(
            jax.vmap(jax.grad(self.potential), in_axes=(0, 0, 0)), in_axes=(0, None, None)
        )(r_safe, speed, e)
        f = jnp.where(off[..., None], -grad, 0.0)
        cosphi = jnp.cos(jnp.deg2rad(self.fov_deg) / 2)
        seen = jnp.sum(e[:, None, :] * -f, axis=-1) > jnp.sqrt(jnp.sum(f**2, axis=-1)) * cosphi
        w = jnp.where(seen, 1.0, self.out_of_view)
        return w[..., None] * f

    def forces(self, pos: Array, vel: Array, goals: Array, desired_speed: Array) -> Array:
        """The social force on every agent: `pos, vel, goals: (K, 2)`,
        `desired_speed: (K,)` -> `(K, 2)` (m/s^2)."""
        e, _ = unit_and_norm(goals - pos)
        drive = (desired_speed[:, None] * e - vel) / self.tau
        return drive + jnp.sum(self.repulsion(pos, vel, e), axis=1)

    def step(
        self, pos: Array, vel: Array, goals: Array, desired_speed: Array, dt: Array
    ) -> tuple[Array, Array]:
        """One semi-implicit Euler step of every agent: returns `(pos+, vel+)`, `(K, 2)`."""
        w = vel + dt * self.forces(pos, vel, goals, desired_speed)
        cap = self.max_speed_factor * desired_speed
        _, speed = unit_and_norm(w)
        w = w * jnp.minimum(1.0, cap / jnp.maximum(speed, 1e-300))[:, None]
        arrived = jnp.sqrt(jnp.sum((goals - pos) ** 2, axis=-1)) < self.goal_radius
        v = jnp.where(arrived[:, None], 0.0, w)
        return pos + dt * v, v


def desired_speeds(desired_speed: float | Array, k: int, dtype: Any) -> Array:
    """`desired_speed` (m/s, one for all or one per agent) as `(k,)`, checked `> 0` where
    it is concrete (a traced speed is taken as it comes)."""
    speed = jnp.broadcast_to(jnp.asarray(desired_speed, dtype=dtype), (k,))
    if not isinstance(speed, jax.core.Tracer) and not np.all(np.asarray(speed) > 0):
        raise ValueError(f"`desired_speed` must be > 0; got {desired_speed}.")
    return speed


class Crowd(eqx.Module):
    """`K` social-force humans around one robot, as the scene dynamics of a rollout.

    The humans are the group `group` (default `"humans"`) of the scene, a
    :class:`~fscbf.Env` (`positions, velocities: (K, 2)`); other groups move on at their
    constant velocities. This module holds what does not change: the model, the humans'
    `goals: (K, 2)` and `desired_speed: (K,)`, the robot's `dynamics` and `robot_goal: (2,)`
    (the robot's desired direction, seen by the humans' potentials).

    - `step(t, env, x, u, dt) -> env` advances the humans (the `env_step` of
      :func:`fscbf.rollout`), with the robot at `x` moving at the velocity of `u`;
    - `rate(t, env, x) -> env` is the time derivative of the scene (`time: 1`,
      `positions: velocities`, `velocities: social force`), the `env_rate` that carries
      the humans' motion into the FS-CBF's $dV/dt$. The robot's velocity there is that of
      the drift `f(x)` (exact for models whose position has relative degree >= 2, like
      the dynamic unicycle), and the speed cap and the stop at the goal are not part of
      this rate (they are events of the discrete step).
    """

    model: SocialForce
    goals: Array
    desired_speed: Array
    dynamics: AbstractDynamics
    robot_goal: Array
    group: str = eqx.field(static=True)

    def __init__(
        self,
        goals: Array,
        dynamics: AbstractDynamics,
        robot_goal: Array,
        desired_speed: float | Array = 1.0,
        model: SocialForce | None = None,
        group: str = "humans",
    ):
        goals = jnp.asarray(goals, dtype=jnp.result_type(float))
        if goals.ndim != 2 or goals.shape[1] != 2:
            raise ValueError(f"`goals` must have shape (K, 2); got {goals.shape}.")
        k = goals.shape[0]
        speed = desired_speeds(desired_speed, k, goals.dtype)
        robot_goal = jnp.asarray(robot_goal, dtype=goals.dtype)
        if robot_goal.shape != (2,):
            raise ValueError(f"`robot_goal` must have shape (2,); got {robot_goal.shape}.")
        self.model = SocialForce() if model is None else model
        self.goals = goals
        self.desired_speed = speed
        self.dynamics = dynamics
        self.robot_goal = robot_goal
        self.group = group

    def initial_env(self, positions: Array, t0: float = 0.0, speed: float | None = None) -> Env:
        """A scene of one group, the humans at `positions: (K, 2)` walking towards their
        goals at `speed` (m/s; default their desired speed; 0: at rest)."""
        positions = jnp.asarray(positions, dtype=self.goals.dtype)
        if positions.shape != self.goals.shape:
            raise ValueError(
                f"`positions` must have shape {self.goals.shape} like `goals`; got "
                f"{positions.shape}."
            )
        e, _ = unit_and_norm(self.goals - positions)
        v = self.desired_speed if speed is None else jnp.full_like(self.desired_speed, speed)
        return Env(t0, **{self.group: Group(positions, v[:, None] * e)})

    def _agents(self, env: Env, x: Array, u: Array | None) -> tuple[Array, Array, Array, Array]:
        humans = env[self.group]
        p = self.dynamics.position(x)
        xdot = self.dynamics.f(x) if u is None else self.dynamics(x, u)
        v = jax.jvp(self.dynamics.position, (x,), (xdot,))[1]
        pos = jnp.concatenate([humans.positions, p[None]])
        vel = jnp.concatenate([humans.velocities, v[None]])
        goals = jnp.concatenate([self.goals, self.robot_goal[None]])
        speed = jnp.concatenate([self.desired_speed, jnp.ones((1,), dtype=pos.dtype)])
        return pos, vel, goals, speed

    def accelerations(self, env: Env, x: Array, u: Array | None = None) -> Array:
        """The social force on each human: `(K, 2)`."""
        pos, vel, goals, speed = self._agents(env, x, u)
        return self.model.forces(pos, vel, goals, speed)[:-1]

    def step(self, t: Array, env: Env, x: Array, u: Array, dt: Array) -> Env:
        pos, vel, goals, speed = self._agents(env, x, u)
        p, v = self.model.step(pos, vel, goals, speed, dt)
        humans = Group(p[:-1], v[:-1], env[self.group].active)
        # every other group moves on at its constant velocity (as the barriers assume)
        others = {
            name: Group(g.positions + dt * g.velocities, g.velocities, g.active)
            for name, g in env.groups.items()
            if name != self.group
        }
        return env.replace(time=env.time + dt, **others, **{self.group: humans})

    def rate(self, t: Array, env: Env, x: Array) -> Env:
        """`d env / dt`: `time: 1`, the humans' `positions: velocities` and `velocities:
        social force`; every other group moves at its constant velocity (`positions:
        velocities`, `velocities: 0`), as in :meth:`step`."""
        acc = self.accelerations(env, x)
        humans = env[self.group]
        others = {
            name: Group(g.velocities, jnp.zeros_like(g.velocities), g.active)
            for name, g in env.groups.items()
            if name != self.group
        }
        rate = Group(humans.velocities, acc, humans.active)
        return Env(jnp.ones_like(env.time), **others, **{self.group: rate})
