r"""The smooth under-approximation of the volume (paper Theorem 2).

$$V_s = \int_{\mathbb R^m} \prod_i H_s(b_i - a_i u)\, du \;\le\; V,$$

for any smooth step $H_s \le H$ (the Heaviside step). With unit-norm rows the argument
$y_i = b_i - a_i u$ is the signed distance to facet `i`, and we offer

- `"tanh"` (default): $H_s(y) = \tanh(k y)^2$ for $y > 0$, else 0 ($C^1$);
- `"sigmoid"`: $H_s(y) = 2\sigma(k y) - 1 = \tanh(k y / 2)$ for $y > 0$, else 0,

with sharpness `k` (1 / units of `u`). Both vanish outside `P`, so the integral over
any box containing `P` is the integral over $\mathbb R^m$. It is evaluated by the
midpoint rule on a fixed `resolution^m` grid of that box, so the value and its gradient
with respect to `A`, `b` (plain autodiff through the fixed nodes) are deterministic and
smooth. The box (default: the bounding box by LPs) is held fixed for differentiation,
which is exact because the integrand is zero on its boundary.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from ..polytope import Box, Polytope
from ._chebyshev import sampling_region
from ._status import finish

DEFAULT_RESOLUTION = {1: 512, 2: 96, 3: 32}


def _step(y: Array, k: Array, kind: str) -> Array:
    ys = jnp.maximum(y, 0.0)
    if kind == "tanh":
        return jnp.tanh(k * ys) ** 2
    if kind == "sigmoid":
        return jnp.tanh(0.5 * k * ys)
    raise ValueError(f'`step` must be "tanh" or "sigmoid"; got {kind!r}.')


def smooth_volume(
    P: Polytope,
    sharpness: float | None = None,
    resolution: int | None = None,
    box: Box | None = None,
    step: str = "tanh",
) -> tuple[Array, Array]:
    """`(V_s, status)`. `sharpness` default: `50 / (largest side of the box)`;
    `resolution` default 512 / 96 / 32 nodes per axis for m = 1 / 2 / 3 (8 beyond).

    With the default box (the bounding box by LPs), the Chebyshev ball decides `EMPTY` and
    `DEGENERATE` (a radius within `flat_tol`), and `V_s = 0` (no node inside) also gives
    `DEGENERATE`: nonempty, no interior at this resolution. With a given `box`, `V_s = 0`
    is all there is to go on, and gives `EMPTY`."""
    region = sampling_region(P, box)
    rows, s, ok = region.rows, region.s, region.ok
    m = rows.a.shape[1]
    G = resolution or DEFAULT_RESOLUTION.get(m, 8)
    lo = jax.lax.stop_gradient(jnp.where(ok, region.lo, 0.0))
    hi = jax.lax.stop_gradient(jnp.where(ok, region.hi, 1.0))
    k = 50.0 / jnp.max(hi - lo) if sharpness is None else s * jnp.asarray(sharpness, rows.a.dtype)
    # midpoint nodes, one axis at a time
    frac = (jnp.arange(G, dtype=rows.a.dtype) + 0.5) / G
    axes = [lo[j] + (hi[j] - lo[j]) * frac for j in range(m)]
    nodes = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, m)
    y = rows.b[None, :] - nodes @ rows.a.T  # (G^m, N)
    Hs = jnp.where(rows.live[None, :], _step(y, k, step), 1.0)
    cell = jnp.prod(hi - lo) / G**m
    v = cell * jnp.sum(jnp.prod(Hs, axis=1)) * s**m
    return finish(v, region.verdict(v <= 0), keep=ok)
