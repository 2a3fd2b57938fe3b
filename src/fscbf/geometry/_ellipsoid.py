r"""The maximum-volume inscribed ellipsoid (paper eq. (16)) and its implicit gradient.

$$\max_{B \succ 0,\ d}\ \log\det B \quad\text{s.t.}\quad \|B a_i\| + a_i d \le b_i,$$

$E = \{B v + d : \|v\| \le 1\}$, $\mathrm{vol}(E) = \kappa_m \det B$. Solved by
path-following Newton on $z = (\mathrm{vech}\,B, d)$ with the self-concordant barrier
of each second-order-cone row (Boyd & Vandenberghe, *Convex Optimization*, 8.4.2, 11.5),

$$\phi_t(z) = -\log\det B - \tfrac1t \sum_i
  \log\big((b_i - a_i d)^2 - \|B a_i\|^2\big),$$

from the Chebyshev ball up to a duality gap $\nu / t \le 10^{-9}$ in $\log\det B$
($\nu = m + 2N$): Newton steps that try the full step first, then the damped step
$1 / (1 + \lambda)$ (feasible by self-concordance) with a few halvings against round-off,
and loose centring except at the last `t`. (Fraction-to-the-boundary steps with a
central-path predictor took fewer Newton steps but ran slower under `vmap`.)

The gradient with respect to `A`, `b` is implicit differentiation of the optimality
condition $\nabla_z \phi_t(z^\star; A, b) = 0$ at the final `t` (a `jax.custom_vjp`):
$\bar\theta = -(\partial_\theta \nabla_z\phi_t)^\top H^{-1} \bar z$ with the Newton Hessian
$H = \nabla_z^2\phi_t$, never an unrolled iteration.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..polytope import Polytope
from ._chebyshev import bounding_box, chebyshev_ball, unit_ball_volume
from ._status import GeometryStatus, clean_rows

GAP = 1e-9  # final duality gap in log det B
T0 = 1.0  # initial barrier parameter
MU = 20.0  # barrier parameter growth per centring
MAX_NEWTON = 200
CENTRED = 1.0  # Newton decrement^2 that ends an intermediate centring (loose)
CENTRED_FINAL = 1e-8  # ... and the last one (t phi_t within 1e-8 of its minimum)
SAFEGUARD = 8  # halvings tried if a damped step still leaves the domain (round-off)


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


def _logdet(B: Array) -> Array:
    """`log det B`, `-inf` unless `B` is positive definite; closed forms for m <= 3."""
    m = B.shape[0]
    if m == 1:
        det, pd = B[0, 0], B[0, 0] > 0
    elif m == 2:
        det = B[0, 0] * B[1, 1] - B[0, 1] ** 2
        pd = (B[0, 0] > 0) & (det > 0)
    elif m == 3:
        m2 = B[0, 0] * B[1, 1] - B[0, 1] ** 2
        det = (
            B[0, 0] * (B[1, 1] * B[2, 2] - B[1, 2] ** 2)
            - B[0, 1] * (B[0, 1] * B[2, 2] - B[1, 2] * B[0, 2])
            + B[0, 2] * (B[0, 1] * B[1, 2] - B[1, 1] * B[0, 2])
        )
        pd = (B[0, 0] > 0) & (m2 > 0) & (det > 0)
    else:
        L = jnp.linalg.cholesky(B)
        return jnp.where(jnp.all(jnp.isfinite(L)), 2.0 * jnp.sum(jnp.log(jnp.diag(L))), -jnp.inf)
    return jnp.where(pd, jnp.log(jnp.where(pd, det, 1.0)), -jnp.inf)


def _soc_slack(z: Array, a_i: Array, b_i: Array, m: int) -> Array:
    B, d = _unpack(z, m)
    Ba = B @ a_i
    return (b_i - a_i @ d) ** 2 - Ba @ Ba


def _phi(z: Array, a: Array, b: Array, live: Array, t: Array, m: int) -> Array:
    """`phi_t(z)`, the objective `_solve` minimises (it expands the same `_soc_slack`
    into precomputed quadratics); used by the implicit VJP."""
    B, d = _unpack(z, m)
    q = jax.vmap(lambda ai, bi: _soc_slack(z, ai, bi, m))(a, b)
    inside = jnp.where(live, (q > 0) & (b - a @ d > 0), True)
    barrier = jnp.sum(jnp.where(live, jnp.log(jnp.where(live & (q > 0), q, 1.0)), 0.0))
    val = -_logdet(B) - barrier / t
    return jnp.where(jnp.all(inside), val, jnp.inf)


class _N(eqx.Module):
    z: Array
    t: Array
    it: Array
    done: Array


def _solve(a: Array, b: Array, live: Array, z0: Array, m: int) -> tuple[Array, Array, Array]:
    """Barrier path following from a strictly feasible `z0`; returns `(z, t, iterations)`.

    Each SOC slack `q_i(z)` is quadratic in `z`, so its gradient and Hessian come from
    constants computed once (`q_i = q0_i + g0_i z + z^T Q_i z / 2`): a Newton step costs
    a few `(N, n_z, n_z)` contractions, not an automatic Hessian.
    """
    nz = z0.shape[0]
    zero = jnp.zeros(nz, a.dtype)
    q0 = jax.vmap(lambda ai, bi: _soc_slack(zero, ai, bi, m))(a, b)
    g0 = jax.vmap(lambda ai, bi: jax.grad(_soc_slack)(zero, ai, bi, m))(a, b)
    Q = jax.vmap(lambda ai, bi: jax.hessian(_soc_slack)(zero, ai, bi, m))(a, b)  # (N, nz, nz)
    da = jnp.zeros((a.shape[0], nz), a.dtype).at[:, nz - m :].set(-a)  # lin_i = b_i + da_i z
    nu = m + 2.0 * jnp.sum(live)
    t_max = jnp.asarray(nu / GAP, a.dtype)
    halvings = 0.5 ** jnp.arange(SAFEGUARD, dtype=a.dtype)
    logdet = lambda z: _logdet(_unpack(z, m)[0])  # noqa: E731

    def phi_line(z: Array, step: Array, q: Array, lin: Array, t: Array) -> Callable:
        """`h -> phi_t(z + h step)`: the slacks are quadratic (SOC) and linear in `h`, so
        every candidate step costs O(N), not a fresh contraction with `Q`."""
        dq = (g0 + jnp.einsum("nij,j->ni", Q, z)) @ step
        qq = jnp.einsum("nij,i,j->n", Q, step, step)
        dl = da @ step

        def at(h: Array) -> Array:
            qh = q + h * dq + 0.5 * h * h * qq
            inside = jnp.where(live, (qh > 0) & (lin + h * dl > 0), True)
            bar = jnp.sum(jnp.where(live, jnp.log(jnp.where(live & (qh > 0), qh, 1.0)), 0.0))
            return jnp.where(jnp.all(inside), -logdet(z + h * step) - bar / t, jnp.inf)

        return at

    def body(s: _N) -> _N:
        Qz = jnp.einsum("nij,j->ni", Q, s.z)
        q = q0 + g0 @ s.z + 0.5 * (Qz @ s.z)
        lin = b + da @ s.z
        gq = g0 + Qz  # (N, nz)
        w = jnp.where(live, 1.0 / jnp.where(live, q, 1.0), 0.0)
        g = -jax.grad(logdet)(s.z) - (w @ gq) / s.t
        H = (
            -jax.hessian(logdet)(s.z)
            + (jnp.einsum("n,ni,nj->ij", w**2, gq, gq) - jnp.einsum("n,nij->ij", w, Q)) / s.t
        )
        step = -jnp.linalg.solve(H, g)
        line = phi_line(s.z, step, q, lin, s.t)
        val = line(jnp.zeros((), a.dtype))
        dec = s.t * -(g @ step)  # Newton decrement^2 of the self-concordant t * phi_t
        tau = jnp.where(dec > 0.0625, 1.0 / (1.0 + jnp.sqrt(jnp.maximum(dec, 0.0))), 1.0)
        # a full step first when it is feasible and decreasing: faster than the damped one
        cand = jnp.concatenate([jnp.ones(1, a.dtype), tau * halvings])
        trial = jax.vmap(line)(cand)
        good = jnp.isfinite(trial) & (trial <= val + 0.25 * cand * (g @ step))
        good = good.at[1:].set(good[1:] | (jnp.isfinite(trial[1:]) & (trial[1:] <= val)))
        k = jnp.argmax(good)
        moved = jnp.any(good) & jnp.isfinite(dec)
        z = jnp.where(moved, s.z + cand[k] * step, s.z)
        last = s.t >= t_max
        centred = (dec < jnp.where(last, CENTRED_FINAL, CENTRED)) | ~moved
        t = jnp.where(centred & ~last, jnp.minimum(s.t * MU, t_max), s.t)
        it = s.it + 1
        return _N(z=z, t=t, it=it, done=(centred & last) | (it >= MAX_NEWTON))

    init = _N(
        z=z0, t=jnp.asarray(T0, a.dtype), it=jnp.asarray(0, jnp.int32), done=jnp.asarray(False)
    )
    out = jax.lax.while_loop(lambda s: ~s.done, body, init)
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


@eqx.filter_jit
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
