r"""The scene a filter sees: named groups of moving points (humans, obstacles, ray hits).

An :class:`Env` is the time-varying part of the world at one instant: the time `time`
at which it was observed and any number of named :class:`Group`\ s, each `K` points
with positions, velocities and an `active` mask (a human out of sensing range, a ray that
hit nothing). A group's size `K` is part of the array shapes, so it is fixed for a
compiled rollout; what varies from step to step is which members are active. Barrier
families (:class:`fscbf.barriers.GroupCircle`) read one group each, by name.

```python
env = fscbf.Env(0.0, humans=fscbf.Group(xy, v), hits=fscbf.Group(rays_xy))
env["humans"].positions          # (K, 2)
env.replace(humans=...)          # a new Env with that group swapped
```

`Env` is a pytree (an `equinox.Module`); its groups are a dict, flattened in key order.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array

__all__ = ["Env", "Group"]


class Group(eqx.Module):
    """`K` points of one kind: positions, velocities and which are present.

    **Arguments:**

    - `positions`: `(K, 2)` positions (m) at the scene's `time`.
    - `velocities`: `(K, 2)` velocities (m/s), held constant by the barriers' time
      derivatives (constant-velocity extrapolation); default zero (static points).
    - `active`: `(K,)` bool, whether member `k` takes part (its rows are masked out of the
      polytope when not); default all `True`.
    """

    positions: Array
    velocities: Array
    active: Array

    def __init__(
        self, positions: Array, velocities: Array | None = None, active: Array | None = None
    ):
        positions = jnp.asarray(positions)
        if not jnp.issubdtype(positions.dtype, jnp.floating):
            positions = positions.astype(jnp.result_type(float))
        if positions.ndim != 2 or positions.shape[-1] != 2:
            raise ValueError(f"Group `positions` must have shape (K, 2); got {positions.shape}.")
        velocities = jnp.zeros_like(positions) if velocities is None else jnp.asarray(velocities)
        if velocities.shape != positions.shape:
            raise ValueError(
                f"Group `velocities` must match `positions` {positions.shape}; "
                f"got {velocities.shape}."
            )
        k = positions.shape[0]
        active = jnp.ones(k, dtype=bool) if active is None else jnp.asarray(active)
        if active.shape != (k,) or active.dtype != jnp.bool_:
            raise ValueError(
                f"Group `active` must be a bool array of shape ({k},); "
                f"got {active.dtype} of shape {active.shape}."
            )
        self.positions = positions
        self.velocities = velocities.astype(positions.dtype)
        self.active = active

    @property
    def size(self) -> int:
        """`K`, the number of members (active or not)."""
        return self.positions.shape[0]


class Env(eqx.Module):
    """The time-varying scene: the observation time and named :class:`Group`\\ s.

    **Arguments:**

    - `time`: scalar time (s) at which the groups were observed.
    - `**groups`: named groups, e.g. `humans=Group(...)`, `hits=Group(...)`.
    """

    time: Array
    groups: dict[str, Group]

    def __init__(self, time: float | Array = 0.0, **groups: Group):
        for name, g in groups.items():
            if not isinstance(g, Group):
                raise TypeError(
                    f"Env group `{name}` must be a fscbf.Group; got {type(g).__name__}."
                )
        dtypes = [g.positions.dtype for g in groups.values()]
        dtype = jnp.result_type(*dtypes) if dtypes else jnp.result_type(float)
        self.time = jnp.asarray(time, dtype=dtype)
        self.groups = dict(groups)

    def __getitem__(self, name: str) -> Group:
        try:
            return self.groups[name]
        except KeyError:
            raise KeyError(
                f"the Env has no group `{name}`; it has {sorted(self.groups)}."
            ) from None

    def __contains__(self, name: object) -> bool:
        return name in self.groups

    @property
    def names(self) -> tuple[str, ...]:
        """The group names, sorted."""
        return tuple(sorted(self.groups))

    def replace(self, time: Array | None = None, **groups: Group) -> Env:
        """A new `Env` with `time` and the named groups replaced (others kept)."""
        unknown = set(groups) - set(self.groups)
        if unknown:
            raise KeyError(
                f"`replace` got groups {sorted(unknown)} that the Env does not have "
                f"({sorted(self.groups)}); build a new Env to add groups."
            )
        return Env(self.time if time is None else time, **{**self.groups, **groups})


def group_of(env: object, name: str) -> Group:
    """`env[name]`, with an error naming the group when `env` holds no such group."""
    if not isinstance(env, Env):
        raise TypeError(
            f"a barrier reads the Env group `{name}`, but the scene passed is "
            f"{type(env).__name__}; pass `env=fscbf.Env(t, {name}=fscbf.Group(...))`."
        )
    return env[name]
