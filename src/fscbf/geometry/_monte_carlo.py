r"""Monte Carlo volume (paper eq. (14)): the fraction of `K` uniform samples of a box that
fall in the polytope, times the box's volume.

$$\hat V = \mathrm{vol}(\text{box}) \cdot \frac1K \sum_{k=1}^K \mathbb 1(p_k \in P),$$

(the paper's eq. (14) prints a division by $\mathrm{vol}(U)$; the estimator multiplies).
Its standard error is $\mathrm{vol}(\text{box})\sqrt{\hat q (1 - \hat q) / K}$. The
estimate is piecewise constant in `A`, `b`, so its gradient is zero almost everywhere:
use `"smooth"` or `"exact"` for gradients (the paper's own observation, section IV-D).
Differentiating it (`grad`, `jvp`, any order) raises a `ValueError` that says so, never
a silent zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from ..polytope import Box, Polytope
from ._chebyshev import sampling_region
from ._status import finish

MESSAGE = (
    'volume(..., method="monte_carlo") was differentiated: its estimate is piecewise '
    "constant in `A` and `b`, so its derivative is zero almost everywhere and says nothing. "
    'Use method="smooth" (a smooth under-approximation, paper Theorem 2), "exact" '
    '(m <= 3), "chebyshev" or "ellipsoid" for gradients, or wrap the polytope in '
    "jax.lax.stop_gradient if a zero derivative is what you want."
)


@jax.custom_jvp
def _refuse_derivative(a: Array, b: Array, v: Array) -> Array:
    """`v`; differentiating it with respect to `a` or `b` raises (never a silent zero)."""
    return v


@_refuse_derivative.defjvp
def _refuse_derivative_jvp(primals, tangents):  # type: ignore[no-untyped-def]
    raise ValueError(MESSAGE)


def monte_carlo_volume(
    P: Polytope, key: Array, samples: int = 4096, box: Box | None = None
) -> tuple[Array, Array, Array]:
    """`(volume, standard error, status)` from `samples` uniform draws in `box` (default:
    the bounding box of `P`, by LPs). `key` is a `jax.random` key (required, checked by
    the estimator registry); record it with results.

    With the default box, the Chebyshev ball decides `EMPTY` and `DEGENERATE` (a radius
    within `flat_tol`), and no sample inside also gives `DEGENERATE` (volume 0: nonempty,
    no interior the samples resolve). With a given `box`, no sample inside gives `EMPTY`."""
    region = sampling_region(P, box)
    rows, s, ok = region.rows, region.s, region.ok
    m = rows.a.shape[1]
    lo_s, hi_s = jnp.where(ok, region.lo, 0.0), jnp.where(ok, region.hi, 1.0)
    u = jax.random.uniform(key, (samples, m), dtype=rows.a.dtype)
    pts = lo_s[None, :] + (hi_s - lo_s)[None, :] * u
    inside = jnp.all((pts @ rows.a.T <= rows.b[None, :]) | ~rows.live[None, :], axis=1)
    q = jnp.mean(inside)
    box_vol = jnp.prod(hi_s - lo_s) * s**m
    v = box_vol * q
    se = box_vol * jnp.sqrt(q * (1 - q) / samples)
    v, status = finish(v, region.verdict(q == 0), keep=ok)
    v = _refuse_derivative(rows.a, rows.b, jax.lax.stop_gradient(v))
    return v, jax.lax.stop_gradient(jnp.where(ok, se, 0.0)), status
