"""The filters of a study: a registry name and the scenario's `[fs]` section -> a filter."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax.numpy as jnp

from ..barriers import HOCBF
from ..controllers import CBFQP, FSCBFQP, controller_class
from ..dynamics import AbstractDynamics
from ._scenario import FSParams


def make_filter(
    name: str,
    fs: FSParams,
    dynamics: AbstractDynamics,
    cbfs: Sequence[HOCBF],
    *,
    env_rate: Callable[..., Any] | None,
    method: str | None = None,
    alpha_v: float | None = None,
    compute_radius: bool = True,
    warm_start: bool = True,
) -> CBFQP | FSCBFQP:
    """The filter registered as `name` (`"cbf-qp"`, `"fs-cbf-qp"`); the FS-CBF-QP with the
    `fs` settings (`method`, `alpha_v` override them) and the scene's `env_rate`. The
    gains are stored as arrays so that one compiled rollout serves every value;
    `warm_start` as for the filters."""
    if controller_class(name) is CBFQP:
        return CBFQP(dynamics, tuple(cbfs), warm_start=warm_start)
    return FSCBFQP(
        dynamics,
        tuple(cbfs),
        method=method or fs.method,
        alpha_v=jnp.asarray(fs.alpha_v if alpha_v is None else alpha_v, dtype=float),
        epsilon=jnp.asarray(fs.epsilon, dtype=float),
        penalty=jnp.asarray(fs.penalty, dtype=float),
        barrier=fs.barrier,
        env_rate=env_rate,
        compute_radius=compute_radius,
        warm_start=warm_start,
    )
