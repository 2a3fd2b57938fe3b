r"""The maximum-volume inscribed ellipsoid (paper eq. (16)) and its implicit gradient.

$$\max_{B \succ 0,\ d}\ \log\det B \quad\text{s.t.}\quad \|B a_i\| + a_i d \le b_i,$$

$E = \{B v + d : \|v\| \le 1\}$, $\mathrm{vol}(E) = \kappa_m \det B$. Solved by a
log-barrier path-following Newton method on $z = (\mathrm{vech}\,B, d)$ (Boyd &
Vandenberghe, *Convex Optimization*, sections 8.4.2 and 11.3),

$$\phi_t(z) = -\log\det B - \tfrac1t \sum_i \log\big(b_i - a_i d - \|B a_i\|\big),$$

from the Chebyshev ball up to $t = 10^{10} N$ (a duality gap of $N/t = 10^{-10}$ in
$\log\det B$), with a backtracking line search that keeps $B \succ 0$ and every slack
positive.

The gradient with respect to `A`, `b` is implicit differentiation of the optimality
condition $\nabla_z \phi_t(z^\star; A, b) = 0$ at the final `t` (a `jax.custom_vjp`):
$\bar\theta = -(\partial_\theta \nabla_z\phi_t)^\top H^{-1} \bar z$ with the Newton Hessian
$H = \nabla_z^2\phi_t$, never an unrolled iteration.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..polytope import Polytope
from ._chebyshev import bounding_box, chebyshev_ball, unit_ball_volume
from ._status import GeometryStatus, clean_rows

GAP = 1e-10  # final duality gap in log det B
MU = 10.0  # barrier parameter growth per centring
MAX_NEWTON = 200
LINE_SEARCH = 40  # candidate step sizes 2^0 .. 2^-39


class Ellipsoid(eqx.Module):
    """`B: (m, m)` symmetric positive definite, `d: (m,)` centre,
    `status: ()` int32 :class:`GeometryStatus`, `iterations: ()` Newton steps."""

    B: Array
    d: Array
    status: Array
    iterations: Array


def _tri(m: int) -> tuple[Array, Array]:
    return jnp.triu_indices(m)


def _unpack(z: Array, m: int) -> tuple[Array, Array]:
    iu = _tri(m)
    k = iu[0].shape[0]
    B = jnp.zeros((m, m), z.dtype).at[iu].set(z[:k])
    B = B + B.T - jnp.diag(jnp.diag(B))
    return B, z[k:]


def _pack(B: Array, d: Array) -> Array:
    return jnp.concatenate([B[_tri(B.shape[0])], d])


def _slacks(z: Array, a: Array, b: Array, live: Array, m: int) -> Array:
    B, d = _unpack(z, m)
    Ba = a @ B  # rows B a_i (B symmetric)
    # dead rows are a_i = 0: keep sqrt away from 0 there, or its gradient is NaN
    sq = jnp.where(live, jnp.sum(Ba * Ba, axis=1), 1.0)
    return b - a @ d - jnp.sqrt(sq)


def _phi(z: Array, a: Array, b: Array, live: Array, t: Array, m: int) -> Array:
    B, _ = _unpack(z, m)
    s = _slacks(z, a, b, live, m)
    L = jnp.linalg.cholesky(B)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diag(L)))
    barrier = jnp.sum(jnp.where(live, jnp.log(jnp.where(live, s, 1.0)), 0.0))
    val = -logdet - barrier / t
    ok = jnp.all(jnp.isfinite(L)) & jnp.all(jnp.where(live, s > 0, True))
    return jnp.where(ok, val, jnp.inf)


class _N(eqx.Module):
    z: Array
    t: Array
    it: Array
    done: Array


def _solve(a: Array, b: Array, live: Array, z0: Array, m: int) -> tuple[Array, Array, Array]:
    """Barrier path following from a strictly feasible `z0`; returns `(z, t, iterations)`."""
    N = a.shape[0]
    t_max = jnp.asarray(jnp.sum(live) / GAP, a.dtype)
    taus = 0.5 ** jnp.arange(LINE_SEARCH, dtype=a.dtype)

    def body(s: _N) -> _N:
        f = lambda z: _phi(z, a, b, live, s.t, m)  # noqa: E731
        val, g = jax.value_and_grad(f)(s.z)
        H = jax.hessian(f)(s.z)
        step = -jnp.linalg.solve(H, g)
        dec = -(g @ step)  # Newton decrement squared
        trial = jax.vmap(lambda tau: f(s.z + tau * step))(taus)
        armijo = trial <= val + 0.25 * taus * (g @ step)
        k = jnp.argmax(armijo)
        moved = jnp.any(armijo) & jnp.isfinite(dec)
        z = jnp.where(moved, s.z + taus[k] * step, s.z)
        centred = (dec < 1e-9) | ~moved
        final = centred & (s.t >= t_max)
        t = jnp.where(centred & ~final, jnp.minimum(s.t * MU, t_max), s.t)
        it = s.it + 1
        return _N(z=z, t=t, it=it, done=final | (it >= MAX_NEWTON))

    init = _N(
        z=z0, t=jnp.asarray(1.0, a.dtype), it=jnp.asarray(0, jnp.int32), done=jnp.asarray(False)
    )
    out = jax.lax.while_loop(lambda s: ~s.done, body, init)
    del N
    return out.z, out.t, out.it


@jax.custom_vjp
def _optimal_z(a: Array, b: Array, live: Array, z_star: Array, t_fin: Array) -> Array:
    """The identity on the solved `z_star`, whose VJP carries the implicit derivative
    of `z_star(a, b)` (the solve itself runs under `stop_gradient`)."""
    return z_star


def _fwd(a, b, live, z0, t_fin):  # type: ignore[no-untyped-def]
    return z0, (a, b, live, z0, t_fin)


def _bwd(res, zbar):  # type: ignore[no-untyped-def]
    a, b, live, z, t = res
    m = a.shape[1]
    grad_z = lambda z_, a_, b_: jax.grad(_phi)(z_, a_, b_, live, t, m)  # noqa: E731
    H = jax.hessian(_phi)(z, a, b, live, t, m)
    w = jnp.linalg.solve(H, zbar)
    _, vjp = jax.vjp(lambda a_, b_: grad_z(z, a_, b_), a, b)
    abar, bbar = vjp(-w)
    return abar, bbar, None, jnp.zeros_like(z), jnp.zeros_like(t)


_optimal_z.defvjp(_fwd, _bwd)


def inscribed_ellipsoid(P: Polytope) -> Ellipsoid:
    """The maximum-volume ellipsoid `{B v + d : ||v|| <= 1}` inside `P` (paper eq. (16)).

    **Arguments:** `P` with `A: (N, m)`, `b: (N,)`, `mask: (N,)`.

    **Returns:** an :class:`Ellipsoid`; for an empty, unbounded or bad polytope, `status`
    says so and `B = 0`, `d` = the Chebyshev centre (or NaN for bad input).
    Differentiable in `P.A`, `P.b` by implicit differentiation.
    """
    N, m = P.A.shape
    rows = clean_rows(P)
    ball = chebyshev_ball(jax.lax.stop_gradient(P))
    _, _, box_status = bounding_box(P)
    status = jnp.where(
        ball.status != GeometryStatus.OK,
        ball.status,
        jnp.where(box_status == GeometryStatus.UNBOUNDED, GeometryStatus.UNBOUNDED, ball.status),
    ).astype(jnp.int32)
    ok = status == GeometryStatus.OK
    # solve on a harmless unit box where there is nothing to solve, so vmap stays finite
    eye = jnp.eye(m, dtype=rows.a.dtype)
    dummy_a = jnp.zeros_like(rows.a).at[: 2 * m].set(jnp.concatenate([eye, -eye])[: min(N, 2 * m)])
    a = jnp.where(ok, rows.a, dummy_a) if N >= 2 * m else rows.a
    b = jnp.where(ok, rows.b, 1.0)
    live = jnp.where(ok, rows.live, jnp.arange(N) < 2 * m)
    r0 = jnp.where(ok, ball.radius, 1.0)
    c0 = jnp.where(ok, ball.center, 0.0)
    z0 = _pack(0.5 * r0 * eye, c0)
    z_star, t_fin, iters = jax.lax.stop_gradient(_solve(a, b, live, z0, m))
    z = _optimal_z(a, b, live, z_star, t_fin)  # the problem solved: dummy where not ok
    B, d = _unpack(z, m)
    status = jnp.where((iters >= MAX_NEWTON) & ok, GeometryStatus.NOT_CONVERGED, status)
    B = jnp.where(ok, B, 0.0)
    d = jnp.where(ok, d, ball.center)
    return Ellipsoid(B=B, d=d, status=status.astype(jnp.int32), iterations=iters)


def ellipsoid_volume(P: Polytope) -> tuple[Array, Array]:
    """`(kappa_m det B, status)`; 0 when empty, `inf` when unbounded."""
    E = inscribed_ellipsoid(P)
    m = P.A.shape[1]
    good = (E.status == GeometryStatus.OK) | (E.status == GeometryStatus.NOT_CONVERGED)
    Bs = jnp.where(good, E.B, jnp.eye(m, dtype=E.B.dtype))
    v = jnp.where(good, unit_ball_volume(m) * jnp.linalg.det(Bs), 0.0)
    v = jnp.where(E.status == GeometryStatus.UNBOUNDED, jnp.inf, v)
    v = jnp.where(E.status == GeometryStatus.BAD_INPUT, jnp.nan, v)
    return v, E.status
