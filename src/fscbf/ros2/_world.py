"""The simulated world of `fscbf ros2 sim`, without ROS: the robot, the humans, the map.

:class:`World` plays one scene of a study (`hospital`: the floor, its planned route and
walking humans, :func:`fscbf.studies.hospital.build`) at a fixed step `dt`:

- the robot obeys a velocity command `(v, omega)` as the studies' rollout would: the
  dynamic unicycle's Euler step with `u = ((v - v_k) / dt, omega)`, so its speed is the
  command (an ideal speed controller) and its position moves at the previous speed;
- the humans walk (the study's scene step), the route advances;
- :meth:`scan` casts `beams` body-frame rays on the map (`LaserScan` ranges, inf for no
  return), :meth:`nominal` is the study's waypoint follower as a Twist
  `(v + a_ref / k_v, omega_ref)` (the place of nav2's controller);
- :attr:`clearance` and :attr:`human_distance` record the true geometry every step: the
  closest wall (robot centre to occupied cells) and the closest human (centre to centre).

One compiled function does a whole step, compiled when the world is built.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..navigation import cast_rays, clearance
from ..studies import HospitalScenario, hospital
from ._params import ParameterError, SimParams

__all__ = ["World"]


class World:
    """The scene of `params` (see the module docstring); `start`, `goal` (m) override the
    scenario's. The world runs until its owner stops stepping it."""

    def __init__(
        self,
        params: SimParams,
        *,
        start: Sequence[float] | None = None,
        goal: Sequence[float] | None = None,
    ):
        if params.scene != "hospital":
            raise ParameterError("<World>", "scene", f"{params.scene!r} is not simulated")
        self.params = params
        self.dt = 1.0 / params.rate
        # the node's parameters as overrides of the hospital scenario (one way to set it)
        base = HospitalScenario.load()
        sc = base.replace(
            "the fscbf_sim parameters",
            dt=base.dt if math.isclose(base.dt, self.dt) else self.dt,
            map={
                "source": params.map,
                "start": None if start is None else list(start),
                "goal": None if goal is None else list(goal),
            },
            humans={"count": params.humans},
        )
        self.setup = setup = hospital.build(sc, seed=params.seed)
        self.map = setup.map
        self.robot_radius = sc.robot.radius
        self.human_radius = sc.humans.radius
        self.k_v = sc.nominal.k_v
        self.goal = np.asarray(setup.goal, float)
        self.t = 0.0
        self.x = np.asarray(setup.x0, float)
        self.env = setup.env
        occ = jnp.asarray(self.map.occupied)
        res, org = float(self.map.resolution), jnp.asarray(self.map.origin[:2])
        beams = 2 * jnp.pi * jnp.arange(params.beams) / params.beams
        rng = params.scan_range
        dyn, scene, nominal = setup.dynamics, setup.scene, setup.nominal
        dtj = jnp.asarray(self.dt)

        def advance(t: Any, x: Any, env: Any, cmd: Any) -> tuple[Any, ...]:
            u = jnp.stack([(cmd[0] - x[3]) / dtj, cmd[1]])
            env2 = scene.step(t, env, x, u, dtj)
            x2 = x + dtj * dyn(x, u)
            x2 = x2.at[3].set(cmd[0])  # the speed is the command, exactly
            return x2, env2, *observe(t + dtj, x2, env2)

        def observe(t: Any, x: Any, env: Any) -> tuple[Any, ...]:
            rays = cast_rays(occ, res, org, x[:2], beams + x[2], rng)
            ranges = jnp.where(rays.hit, rays.distance, jnp.inf)
            a_ref, omega = nominal(t, x, env)
            h = env[hospital.HUMANS]
            wall = clearance(occ, res, self.map.origin, x[None, :2], max_distance=2.0)[0]
            d = jnp.min(jnp.linalg.norm(h.positions - x[None, :2], axis=1))
            return ranges, jnp.stack([x[3] + a_ref / self.k_v, omega]), wall, d

        self._advance = eqx.filter_jit(advance)
        self._observe = eqx.filter_jit(observe)
        out = self._observe(jnp.asarray(0.0), jnp.asarray(self.x), self.env)
        self._set(out)
        jax.block_until_ready(  # compile the step now
            self._advance(jnp.asarray(0.0), jnp.asarray(self.x), self.env, jnp.zeros(2))
        )
        self.min_clearance = float(self.clearance)
        self.min_human_distance = float(self.human_distance)
        self.steps = 0

    def _set(self, out: tuple[Any, ...]) -> None:
        ranges, nom, wall, d = out
        self.ranges = np.asarray(ranges, float)
        self.nominal_cmd = (float(nom[0]), float(nom[1]))
        self.clearance = float(wall)
        self.human_distance = float(d)

    def step(self, v: float, omega: float) -> None:
        """Advance by `dt` under the command `(v, omega)` (m/s, rad/s)."""
        cmd = jnp.asarray([v, omega], float)
        x, env, *obs = self._advance(jnp.asarray(self.t), jnp.asarray(self.x), self.env, cmd)
        self.t += self.dt
        self.x, self.env = np.asarray(x, float), env
        self._set(tuple(obs))
        self.min_clearance = min(self.min_clearance, self.clearance)
        self.min_human_distance = min(self.min_human_distance, self.human_distance)
        self.steps += 1

    @property
    def humans(self) -> tuple[np.ndarray, np.ndarray]:
        """The humans' positions and velocities: `(M, 2)` each (world frame)."""
        h = self.env[hospital.HUMANS]
        return np.asarray(h.positions, float), np.asarray(h.velocities, float)

    @property
    def collided(self) -> bool:
        """Whether the robot's disc ever touched a wall cell or a human's disc."""
        return self.min_clearance < self.robot_radius or (
            self.min_human_distance < self.robot_radius + self.human_radius
        )

    @property
    def at_goal(self) -> bool:
        return float(np.linalg.norm(self.x[:2] - self.goal)) <= self.setup.sc.goal_tolerance

    def occupancy_grid(self) -> np.ndarray:
        """The map as `OccupancyGrid` data: `(H, W)` int8, row 0 at the bottom."""
        return np.asarray(self.map.values, np.int8)
