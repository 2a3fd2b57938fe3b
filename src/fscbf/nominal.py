"""Nominal (reference) controllers `u_ref = pi(t, x, env)` for the safety filter to track."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jax import Array

__all__ = ["GoToGoal"]


class GoToGoal(eqx.Module):
    r"""Proportional go-to-goal for a single integrator: $u = k (g - p)$, its norm capped
    at `max_speed`.

    **Arguments:** `goal: (2,)`, `gain` $k > 0$, `max_speed > 0`.
    """

    goal: Array
    gain: float | Array = 1.0
    max_speed: float | Array = 1.0

    def __call__(self, t: Array, x: Array, env: Any = None) -> Array:
        u = self.gain * (jnp.asarray(self.goal, dtype=x.dtype) - x[:2])
        nrm = jnp.linalg.norm(u)
        return u * jnp.minimum(1.0, self.max_speed / jnp.maximum(nrm, 1e-12))
