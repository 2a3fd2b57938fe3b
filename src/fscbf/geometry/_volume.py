"""`volume(P, method)`: one entry point for the five estimators."""

from __future__ import annotations

from typing import Any

import equinox as eqx
from jax import Array

from ..polytope import Polytope
from ._chebyshev import chebyshev_volume
from ._ellipsoid import ellipsoid_volume
from ._exact import exact_volume
from ._monte_carlo import monte_carlo_volume
from ._smooth import smooth_volume

METHODS = ("exact", "monte_carlo", "chebyshev", "ellipsoid", "smooth")


class VolumeResult(eqx.Module):
    """`volume: ()` and `status: ()` int32 :class:`GeometryStatus` (`stderr: ()` for
    Monte Carlo, else 0)."""

    volume: Array
    status: Array
    stderr: Array | float = 0.0


@eqx.filter_jit
def volume_result(P: Polytope, method: str = "exact", **options: Any) -> VolumeResult:
    """The volume of `P` with its status; see :func:`volume`."""
    if not isinstance(P, Polytope):
        raise TypeError(f"`P` must be a fscbf.Polytope; got {type(P).__name__}.")
    if method == "exact":
        return VolumeResult(*exact_volume(P, **options))
    if method == "chebyshev":
        return VolumeResult(*chebyshev_volume(P, **options))
    if method == "ellipsoid":
        return VolumeResult(*ellipsoid_volume(P, **options))
    if method == "smooth":
        return VolumeResult(*smooth_volume(P, **options))
    if method == "monte_carlo":
        v, se, st = monte_carlo_volume(P, **options)
        return VolumeResult(v, st, se)
    raise ValueError(f"`method` must be one of {METHODS}; got {method!r}.")


def volume(P: Polytope, method: str = "exact", **options: Any) -> Array:
    """The volume of the feasible polytope `P = {u | A u <= b}` (paper section IV-C/D).

    **Arguments:**

    - `P`: a :class:`~fscbf.Polytope`, `A: (N, m)`, `b: (N,)`, `mask: (N,)`.
    - `method`:
        - `"exact"` (m = 1, 2, 3): the Lebesgue measure, analytic gradient;
        - `"monte_carlo"`: eq. (14), options `key` (required), `samples`, `box`;
        - `"chebyshev"`: volume of the Chebyshev ball, eq. (15);
        - `"ellipsoid"`: volume of the maximum-volume inscribed ellipsoid, eq. (16);
        - `"smooth"`: Theorem 2's `V_s`, options `sharpness`, `resolution`, `box`, `step`.

    **Returns:** a scalar: 0 for an empty polytope, `inf` for an unbounded one, NaN for
    NaN/inf in a live row; :func:`volume_result` also gives the status. Every method is
    jit/vmap-compatible and differentiable in `P.A` and `P.b` (Monte Carlo's gradient
    is zero: use `"smooth"`).

    Ordering on bounded polytopes: chebyshev <= ellipsoid <= exact <= bounding box, and
    smooth <= exact.
    """
    return volume_result(P, method, **options).volume
