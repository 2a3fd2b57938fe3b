r"""The authors' prototype's barrier rows for the crowd scene, as named switches.

**Reproduces the published prototype; not safe.** The library's HOCBF rows are exact
(:mod:`fscbf.barriers`); the prototype (github.com/hardikparwana/social-navigation, branch
`hardik_development_icra`, `feasible_space/polytope_barrier_statistics.py` with its
bicycle model) writes the rows of the dynamic unicycle by hand, with three approximations,
and steps the humans before the QP. Each is a switch here, so that an ablation can take
them one at a time.

For a disc of radius `r` around `c(t) = c + w (t - t_env)` (`w = 0` for a zone, the
human's velocity for a human), with `d = p - c`, the robot's velocity
`v_r = v (cos psi, sin psi)`, `e = (cos psi, sin psi)`, `e_perp = (-sin psi, cos psi)` and
linear class-K gains `alpha_1`, `alpha_2`:

$$h = \|d\|^2 - r^2,\quad \psi_1 = 2 d \cdot (v_r - w) + \alpha_1 h,$$

and the exact row (what :func:`fscbf.barriers.hocbf_rows` computes by autodiff) is
`A = -(2 d.e, 2 v d.e_perp)` (inputs `(a, omega)`), `b = D + alpha_2 psi_1` with the drift
derivative `D = 2 |v_r - w|^2 + 2 alpha_1 d.(v_r - w)`. The switches:

- `human_motion` (humans): differentiate `psi_1` with respect to the robot only, so the
  human-motion terms drop: `D = 2 (v_r - w).v_r + 2 alpha_1 d.v_r` (while `psi_1` keeps `w`);
- `half_term` (humans): the `2 (v_r - w).v_r` term of `D` without its factor 2;
- `frozen_zones` (zones): the input part at the robot position frozen at the start,
  `d_0 = (1, 1) - c` (the prototype's module-level robot), and `2 |v_r|^2` in `D` without
  its factor 2;
- `humans_first` (the loop): the humans step before the QP, and the rows see them there
  (see :func:`humans_first_scene`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from .. import HOCBF, Polytope
from ..barriers import Circle, GroupCircle, Linear
from ..dynamics import AbstractDynamics, DynamicUnicycle
from ..scene import Env, group_of

__all__ = ["SWITCHES", "PrototypeHOCBF", "RowChoices"]

#: the prototype's approximations, in the order the ablation adds them
SWITCHES = ("human_motion", "half_term", "frozen_zones", "humans_first")

#: the robot position the prototype's zone rows freeze their input part at (m)
FROZEN_POSITION = (1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class RowChoices:
    """Which of the prototype's approximations are on (all off: the exact rows)."""

    human_motion: bool = False
    half_term: bool = False
    frozen_zones: bool = False
    humans_first: bool = False

    @classmethod
    def named(cls, name: str) -> RowChoices:
        """`"exact"` (all off), `"prototype"` (all on), a switch's name (that one on), or
        `"prototype-<switch>"` (all on but that one)."""
        if name == "exact":
            return cls()
        if name == "prototype":
            return cls(**dict.fromkeys(SWITCHES, True))
        if name in SWITCHES:
            return cls(**{name: True})
        if name.startswith("prototype-") and name[len("prototype-") :] in SWITCHES:
            off = name[len("prototype-") :]
            return cls(**{s: s != off for s in SWITCHES})
        raise ValueError(
            f"`rows` must be 'exact', 'prototype', one of {SWITCHES} or 'prototype-<switch>'; "
            f"got {name!r}."
        )

    @property
    def any_row(self) -> bool:
        """Whether a row formula (not only the loop) differs from the exact rows."""
        return self.human_motion or self.half_term or self.frozen_zones


def _gains(cbf: HOCBF) -> tuple[Array, Array]:
    if len(cbf.alphas) != 2 or not all(isinstance(a, Linear) for a in cbf.alphas):
        raise ValueError("the prototype rows need two linear class-K gains (alpha_1, alpha_2).")
    return jnp.asarray(cbf.alphas[0].gain), jnp.asarray(cbf.alphas[1].gain)


class PrototypeHOCBF(HOCBF):
    """An HOCBF family of discs (a :class:`~fscbf.barriers.Circle` of zones or a
    :class:`~fscbf.barriers.GroupCircle` of humans) whose rows are the prototype's hand
    formulas with the chosen approximations (the module docstring); everything else (its
    barrier values, degree checks) is the wrapped HOCBF's. For the dynamic unicycle only.
    Reproduces the published prototype; not safe."""

    human_motion: bool = eqx.field(static=True)
    half_term: bool = eqx.field(static=True)
    frozen_zones: bool = eqx.field(static=True)

    def __init__(self, cbf: HOCBF, choices: RowChoices):
        if not isinstance(cbf.barrier, Circle | GroupCircle):
            raise TypeError(f"prototype rows are for discs; got {type(cbf.barrier).__name__}.")
        _gains(cbf)
        self.barrier = cbf.barrier
        self.alphas = cbf.alphas
        self.human_motion = choices.human_motion
        self.half_term = choices.half_term
        self.frozen_zones = choices.frozen_zones

    def rows(self, dynamics: AbstractDynamics, t: Array, x: Array, env: Any) -> Polytope:
        if not isinstance(dynamics, DynamicUnicycle):
            raise TypeError("prototype rows are written for the DynamicUnicycle.")
        a1, a2 = _gains(self)
        bar = self.barrier
        t = jnp.asarray(t, x.dtype)
        if isinstance(bar, GroupCircle):
            g = group_of(env, bar.group)
            w = g.velocities
            c = g.positions + w * (t - env.time)
            r = jnp.broadcast_to(jnp.asarray(bar.radius, x.dtype), c.shape[:1])
            mask = jnp.asarray(g.active, bool)
            humans = True
        else:
            w = jnp.zeros_like(bar.center) if bar.velocity is None else bar.velocity
            c = bar.center + w * (t - bar.t0)
            r = bar.radius
            mask = jnp.ones(c.shape[0], bool)
            humans = False
        p, psi, v = x[:2], x[2], x[3]
        e = jnp.stack([jnp.cos(psi), jnp.sin(psi)])
        e_perp = jnp.stack([-jnp.sin(psi), jnp.cos(psi)])
        v_r = (v * e)[None, :]  # (1, 2)
        d = p[None, :] - c  # (K, 2)
        rel = v_r - w  # (K, 2)
        h = jnp.sum(d * d, axis=1) - r**2
        psi1 = 2.0 * jnp.sum(d * rel, axis=1) + a1 * h
        along = jnp.sum(rel * v_r, axis=1)  # (v_r - w).v_r
        # the exact drift derivative: the robot's part plus the discs' motion
        drift = 2.0 * along + 2.0 * a1 * jnp.sum(d * v_r, axis=1)
        motion = -2.0 * jnp.sum(rel * w, axis=1) - 2.0 * a1 * jnp.sum(d * w, axis=1)
        d_in = d
        if humans:
            if self.half_term:
                drift = drift - along
            if not self.human_motion:
                drift = drift + motion
        else:
            drift = drift + motion
            if self.frozen_zones:
                drift = drift - along
                d_in = jnp.asarray(FROZEN_POSITION, x.dtype)[None, :] - c
        A = -jnp.stack([2.0 * (d_in @ e), 2.0 * v * (d_in @ e_perp)], axis=1)
        return Polytope(A, drift + a2 * psi1, mask)


def prototype_cbfs(cbfs: tuple[HOCBF, ...], choices: RowChoices) -> tuple[HOCBF, ...]:
    """The crowd's HOCBF families with the chosen rows (unchanged when no row switch is
    on, so the exact variant is the library's own rows)."""
    if not choices.any_row:
        return cbfs
    return tuple(PrototypeHOCBF(c, choices) for c in cbfs)


def humans_first_scene(env: Env, stepped: Env) -> Env:
    """The scene the rows see when the humans step before the QP: the stepped humans,
    labelled with the current time (so that nothing extrapolates them back)."""
    return stepped.replace(time=env.time)
