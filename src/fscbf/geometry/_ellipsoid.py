r"""The maximum-volume inscribed ellipsoid (paper eq. (16)) and its implicit gradient.

$$\max_{B \succ 0,\ d}\ \log\det B \quad\text{s.t.}\quad \|B a_i\| + a_i d \le b_i,$$

$E = \{B v + d : \|v\| \le 1\}$, $\mathrm{vol}(E) = \kappa_m \det B$. Solved by
path-following Newton on $z = (\mathrm{vech}\,B, d)$ with the self-concordant barrier
of each second-order-cone row (Boyd & Vandenberghe, *Convex Optimization*, 8.4.2, 11.5),

$$\phi_t(z) = -\log\det B - \tfrac1t \sum_i
  \log\big((b_i - a_i d)^2 - \|B a_i\|^2\big),$$

in two Newton loops (each a flat `while_loop`, no `lax.cond`, so `vmap` pays each
phase's own iteration count once). Rows are normalised, $\|a_i\| = 1$.

*Phase I* finds a strictly interior start: barrier Newton on $x = (d, s)$ for the
Chebyshev problem $\min s$ s.t. $\sigma_i = b_i - a_i d + s > 0$ (margin $r = -s$),
$F_I = t s - \sum_i \log\sigma_i$, strictly feasible from $d = 0$,
$s = \max_i(-b_i) + \beta$, $\beta = \max_i |b_i|$ (1 if all $b_i = 0$), with
$t_0 = \sum_i 1/\sigma_i$; the same fraction-to-boundary step (each $\sigma_i$ is linear
in the step), $t \leftarrow 30t$ once $\lambda^2 < 1$. At each such centred point, with
the central-path gap estimate $g = N_{\text{live}} / t$ (so $r \le r^\star \lesssim r + g$):
phase II starts once $r \ge \tfrac14 (r + g)$ (then $r > 0$); phase I stops without
one once $r + 2g \le \epsilon\,\beta$ ($\epsilon$ = `flat_tol(dtype)`: $10^{-9}$ in float64,
$10^{-5}$ in float32), i.e. when the Chebyshev radius is (up to the centring error) at
most $\epsilon$ times the largest normalised offset among the rows that bind there
(those with slack within 10x the smallest; at least $10^{-3}\beta$, $\beta = \max_i |b_i|$,
see `local_scale`, so a far redundant row changes nothing): the polytope is `EMPTY` when
even $r + g$ is below minus that tolerance, else `DEGENERATE` (near the threshold it may
go either way). The problem is solved in units
of $\beta$ (offsets in $[-1, 1]$, see `rescaled`), so $\beta = 1$ there. After 100
phase-I steps: `NOT_CONVERGED`. For $m = 2$ a closed-form test finds a recession
direction first (for other $m$, the bounding-box LPs decide `EMPTY` / `UNBOUNDED`);
with one, phase I adds $\tfrac{\rho}{2}\|d\|^2$ to the objective
($\rho = 10^{-6}/\beta$) so that it stays bounded, and decides only `EMPTY` (by the rule
above) versus `UNBOUNDED`.

*Phase II* is the path following above from $B = 0.7\,r I$ at the phase-I $d$ up to a
duality gap $\nu / t \le 10^{-9}$ in $\log\det B$ ($\nu = m + 2N$), in one flat loop of
Newton steps on $F = t\,\phi_t$. Gradient and Hessian are closed forms
(row $i$: $s_i = b_i - a_i d$, $y_i = B a_i$, slack
$q_i = s_i^2 - \|y_i\|^2$; the $\log\det$ terms through $B^{-1}$), solved by an unrolled
Cholesky. Step rule: along the Newton direction every slack is a quadratic in the step
length $h$ (and so is $\det B$ for $m = 2$; for $m \ge 3$ the Dikin bound
$h \le 1 / \|B^{-1/2}\Delta B\,B^{-1/2}\|_F$ keeps $B \succ 0$), so the largest feasible
$h$ is a smallest positive root in closed form; the step is
$\min(1, 0.75\,h_{\max})$, no line search. Stopping rule: $t \leftarrow 30t$ once the
Newton decrement $\lambda^2 < 1$, and the loop ends at the last $t$ once
$\lambda^2 < 10^{-8}$, or once $\lambda^2 < 10^{-4}$ and a step no longer halves it
(the round-off floor of float64 at $t \sim 10^{10}$, seen on thin polygons), or after
200 steps, or at a non-finite Newton step (in either phase): `NOT_CONVERGED`.

The gradient with respect to `A`, `b` is implicit differentiation of the optimality
condition $\nabla_z \phi_t(z^\star; A, b) = 0$ at the final `t` (a `jax.custom_jvp`):
$\dot z = -H^{-1} (\partial_\theta \nabla_z\phi_t)\,\dot\theta$ with the Newton Hessian
$H = \nabla_z^2\phi_t$ (the same closed form and small Cholesky), never an unrolled
iteration. It is linear in $\dot\theta$, so JAX transposes it for reverse mode
($\bar\theta = -(\partial_\theta \nabla_z\phi_t)^\top H^{-1} \bar z$), and it is plain JAX
on the solution, which is itself the custom rule again: the rule differentiates once
more, so the volume has second derivatives (the FS-CBF-QP's row holds $\nabla V$) in
forward and reverse mode.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .._linalg import cholesky_solve
from ..polytope import Polytope
from ._chebyshev import REFINE_BELOW, ChebyshevBall, bounding_box, unit_ball_volume
from ._status import GeometryStatus, Rows, clean_rows, finish, flat_tol, local_scale, rescaled

GAP = 1e-9  # final duality gap in log det B (float64; see _tolerances)
T0 = 10.0  # initial barrier parameter
MU = 30.0  # barrier parameter growth per centring
MAX_NEWTON = 200
CENTRED = 1.0  # Newton decrement^2 that ends an intermediate centring (loose)
CENTRED_FINAL = 1e-8  # ... and the last one (t phi_t within 1e-8 of its minimum)
FLOOR = 1e-4  # ... or below this if a step no longer halves it (round-off floor at large t:
# F = t phi_t within 1e-4, phi_t within 1e-4 / t ~ 1e-14 of its minimum)
FRAC = 0.75  # fraction of the step to the boundary of the domain
# float32 (eps 1.2e-7) cannot centre to 1e-8 at t ~ 1e10: its gap, final decrement and
# round-off floor, chosen so that the volume is still within ~1e-4 (relative) of float64's
GAP32, CENTRED_FINAL32, FLOOR32 = 1e-4, 1e-3, 1e-1


def _low(dtype: jnp.dtype) -> bool:
    """Whether `dtype` is float32 or coarser."""
    return bool(jnp.finfo(dtype).eps > 1e-10)


def _tolerances(dtype: jnp.dtype) -> tuple[float, float, float]:
    """`(gap, centred_final, floor)` for the dtype: float64's constants, float32's above."""
    if _low(dtype):
        return GAP32, CENTRED_FINAL32, FLOOR32
    return GAP, CENTRED_FINAL, FLOOR


MU_I = 30.0  # phase-I barrier parameter growth per centring
CENTRED_I = 1.0  # phase-I Newton decrement^2 that counts as centred
START_FRAC = 0.25  # phase II starts once the margin r >= this * (r + nu_I / t)
MAX_PHASE1 = 100
RIDGE_I = {False: 1e-14, True: 1e-6}  # phase-I Hessian ridge, relative (float64, float32)
START_B = 0.7  # phase II starts from B = START_B * r * I
RHO = 1e-6  # phase-I proximal weight (relative to 1 / max|b_i|), with a recession direction
RHO32 = 1e-3  # ... in float32 (1e-6 puts the proximal optimum ~1e6 out: round-off)
RECESSION_TOL = 1e-12  # |a_j . rot90(a_i)| below this counts as parallel (m = 2)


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


class _P1(eqx.Module):
    x: Array
    t: Array
    b: Array  # the offsets in the current units (`zoom` times the rescaled ones)
    rho: Array
    zoom: Array
    it: Array
    empty: Array
    stop: Array
    done: Array
    tol: Array  # the flatness tolerance at the current point (local_scale of its rows)


class _N(eqx.Module):
    z: Array
    t: Array
    it: Array
    done: Array
    dec: Array  # the previous Newton decrement^2
    conv: Array  # centred at the last t


def _pairs(m: int) -> list[list[tuple[int, int]]]:
    """`vech` coordinate `k` of `B` is `sum_{(p, q) in pairs[k]} B_pq` -- the symmetric
    unit matrix `E_k` as a list of its nonzero `(row, col)`, in `triu_indices` order."""
    return [[(p, q), (q, p)] if p != q else [(p, p)] for p in range(m) for q in range(p, m)]


def _mat(z: Array, m: int) -> list[list[Array]]:
    """`B` of `z` as nested lists of scalars (unrolled; `m` is tiny)."""
    k = {(p, q): i for i, (p, q) in enumerate((p, q) for p in range(m) for q in range(p, m))}
    return [[z[k[(min(p, q), max(p, q))]] for q in range(m)] for p in range(m)]


def _inv_det(B: list[list[Array]], m: int) -> tuple[list[list[Array]], Array]:
    """`(B^{-1}, det B)` by the adjugate for `m <= 3`, LAPACK otherwise."""
    if m == 1:
        return [[1.0 / B[0][0]]], B[0][0]
    if m == 2:
        det = B[0][0] * B[1][1] - B[0][1] * B[1][0]
        return [[B[1][1] / det, -B[0][1] / det], [-B[1][0] / det, B[0][0] / det]], det
    if m == 3:
        cof = [
            [
                B[(j + 1) % 3][(i + 1) % 3] * B[(j + 2) % 3][(i + 2) % 3]
                - B[(j + 1) % 3][(i + 2) % 3] * B[(j + 2) % 3][(i + 1) % 3]
                for j in range(3)
            ]
            for i in range(3)
        ]  # cof[i][j] = adj(B)_ij
        det = B[0][0] * cof[0][0] + B[0][1] * cof[1][0] + B[0][2] * cof[2][0]
        return [[cof[i][j] / det for j in range(3)] for i in range(3)], det
    Bm = jnp.stack([jnp.stack(r) for r in B])
    C = jnp.linalg.inv(Bm)
    return [[C[i, j] for j in range(m)] for i in range(m)], jnp.linalg.det(Bm)


def _first_root(c0: Array, c1: Array, c2: Array) -> Array:
    """The smallest `h > 0` with `c0 + c1 h + c2 h^2 = 0` for `c0 > 0` (`inf` if none),
    in the cancellation-free form."""
    disc = c1 * c1 - 4.0 * c2 * c0
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    lo = 2.0 * c0 / jnp.where(c1 < 0, sq - c1, 1.0)  # c1 < 0: the smaller positive root
    hi = (c1 + sq) / jnp.where(c2 < 0, -2.0 * c2, 1.0)  # c1 >= 0, c2 < 0: the one root
    h = jnp.where(c1 < 0, lo, jnp.where(c2 < 0, hi, jnp.inf))
    return jnp.where(disc >= 0, h, jnp.inf)


def _newton(  # type: ignore[no-untyped-def]
    z: Array, t: Array, ac: list[Array], b: Array, live: Array, m: int
):
    """Gradient and Hessian of `F = t phi_t = -t log det B - sum_i log q_i` at `z`, in
    closed form. Row `i`: `s_i = b_i - a_i d`, `y_i = B a_i`, `q_i = s_i^2 - |y_i|^2`;
    `dq_i/dB_k = -2 y_i^T E_k a_i`, `dq_i/dd = -2 s_i a_i`, and `sum_i w_i d^2 q_i` is
    `2 M` on `d` and `-2 tr(E_k E_l M)` on `B`, `M = sum_i w_i a_i a_i^T`."""
    S = _pairs(m)
    nb = len(S)
    B = _mat(z, m)
    d = [z[nb + j] for j in range(m)]
    y = [sum(B[p][q] * ac[q] for q in range(m)) for p in range(m)]
    s = b - sum(ac[j] * d[j] for j in range(m))
    q = s * s - sum(yp * yp for yp in y)
    w = jnp.where(live, 1.0 / jnp.where(live, q, 1.0), 0.0)
    G = [-2.0 * sum(y[al] * ac[be] for al, be in Sk) for Sk in S]
    G += [-2.0 * s * ac[j] for j in range(m)]
    M = [[jnp.sum(w * ac[i] * ac[j]) for j in range(m)] for i in range(m)]
    C, det = _inv_det(B, m)
    n = nb + m
    wG = [w * Gk for Gk in G]
    g = [-jnp.sum(wG[k]) for k in range(n)]
    for k in range(nb):
        g[k] = g[k] - t * sum(C[be][al] for al, be in S[k])
    Hld = [
        [sum(C[be][ga] * C[de][al] for al, be in S[k] for ga, de in S[l]) for l in range(nb)]
        for k in range(nb)
    ]
    H: list[list[Array]] = [[None] * n for _ in range(n)]  # type: ignore[list-item]
    for k in range(n):
        for l in range(k, n):
            h = jnp.sum(wG[k] * wG[l])
            if l < nb:
                h = (
                    h
                    + t * Hld[k][l]
                    + 2.0 * sum(M[de][al] for al, be in S[k] for ga, de in S[l] if be == ga)
                )
            elif k >= nb:
                h = h - 2.0 * M[k - nb][l - nb]
            H[k][l] = H[l][k] = h
    return g, H, (B, y, s, q, det, Hld)


def _solve(a: Array, b: Array, live: Array, z0: Array, m: int) -> tuple[Array, Array, Array, Array]:
    """Barrier path following from a strictly feasible `z0`; returns
    `(z, t, iterations, converged)`."""
    nz = z0.shape[0]
    nb = nz - m
    ac = [a[:, j] for j in range(m)]
    nu = m + 2.0 * jnp.sum(live)
    gap, centred_final, floor = _tolerances(a.dtype)
    t_max = jnp.asarray(nu / gap, a.dtype)

    def body(st: _N) -> _N:
        g, H, (B, y, s, q, det, Hld) = _newton(st.z, st.t, ac, b, live, m)
        dz = cholesky_solve(H, [-gk for gk in g])
        dec = -sum(gk * dk for gk, dk in zip(g, dz, strict=True))  # Newton decrement^2 of F
        dB = _mat(jnp.stack(dz), m)
        ds = -sum(ac[j] * dz[nb + j] for j in range(m))
        dy = [sum(dB[p][r] * ac[r] for r in range(m)) for p in range(m)]
        c1 = 2.0 * (s * ds - sum(yp * dp for yp, dp in zip(y, dy, strict=True)))
        c2 = ds * ds - sum(dp * dp for dp in dy)
        h_soc = jnp.min(jnp.where(live, _first_root(q, c1, c2), jnp.inf))
        if m == 2:
            h_pd = _first_root(
                det,
                B[0][0] * dB[1][1] + B[1][1] * dB[0][0] - 2.0 * B[0][1] * dB[0][1],
                dB[0][0] * dB[1][1] - dB[0][1] ** 2,
            )
        elif m == 1:
            h_pd = jnp.where(
                dB[0][0] < 0, -B[0][0] / jnp.where(dB[0][0] < 0, dB[0][0], -1.0), jnp.inf
            )
        else:
            quad = sum(dz[k] * dz[l] * Hld[k][l] for k in range(nb) for l in range(nb))
            h_pd = 1.0 / jnp.sqrt(jnp.maximum(quad, 0.0))
        h = jnp.minimum(1.0, FRAC * jnp.minimum(h_soc, h_pd))
        ok = jnp.isfinite(dec) & jnp.isfinite(h)
        z = jnp.where(ok, st.z + h * jnp.stack(dz), st.z)
        last = st.t >= t_max
        # Newton converges quadratically until round-off: at t ~ 1e10 the decrement can
        # stall just above CENTRED_FINAL, which is as centred as float64 gets
        stalled = last & (dec < floor) & (dec > 0.5 * st.dec)
        centred = (dec < jnp.where(last, centred_final, CENTRED)) | stalled
        t = jnp.where(centred & ~last, jnp.minimum(st.t * MU, t_max), st.t)
        it = st.it + 1
        conv = centred & last
        # a non-finite step ends the loop unconverged: NOT_CONVERGED, never a silent OK
        done = conv | ~ok | (it >= MAX_NEWTON)
        return _N(z=z, t=t, it=it, done=done, dec=jnp.where(last, dec, jnp.inf), conv=conv)

    init = _N(
        z=z0,
        t=jnp.asarray(T0, a.dtype),
        it=jnp.asarray(0, jnp.int32),
        done=jnp.asarray(False),
        dec=jnp.asarray(jnp.inf, a.dtype),
        conv=jnp.asarray(False),
    )
    out = jax.lax.while_loop(lambda s: ~s.done, body, init)
    return out.z, out.t, out.it, out.conv


@jax.custom_jvp
def _optimal_z(a: Array, b: Array, live: Array, z_star: Array, t_fin: Array) -> Array:
    """The identity on the solved `z_star`, whose JVP carries the implicit derivative
    of `z_star(a, b)` (the solve itself runs under `stop_gradient`)."""
    return z_star


def _barrier_derivatives(
    z: Array, t: Array, a: Array, b: Array, live: Array
) -> tuple[Array, list[list[Array]]]:
    """`(grad_z F, Hessian_z F)` at `z` for `F = t phi_t`: `(nz,)` and nested lists."""
    m = a.shape[1]
    g, H, _ = _newton(z, t, [a[:, j] for j in range(m)], b, live, m)
    return jnp.stack(g), H


@_optimal_z.defjvp
def _optimal_z_jvp(primals, tangents):  # type: ignore[no-untyped-def]
    """`dz = -H^{-1} (d_theta grad_z F) dtheta`, implicit differentiation of the
    centring condition `grad_z F(z*; a, b) = 0` at the final `t`, with the Newton Hessian
    `H` (the closed form and the small Cholesky of the solve): linear in `(da, db)`, so
    JAX transposes it for reverse mode. `z` is `_optimal_z` itself again, so that the rule
    differentiates once more (second derivatives of the volume)."""
    a, b, live, z_star, t = primals
    da, db = tangents[:2]
    z = _optimal_z(a, b, live, z_star, t)
    # one pass for the Hessian and the gradient's tangent (the Hessian's own is unused)
    (_, H), (dg, _) = jax.jvp(
        lambda a_, b_: _barrier_derivatives(z, t, a_, b_, live), (a, b), (da, db)
    )
    dz = cholesky_solve(H, [-dg[k] for k in range(z.shape[0])])
    return z, jnp.stack(dz)


def _phase1(  # type: ignore[no-untyped-def]
    a: Array, b: Array, live: Array, rho: Array, m: int
):
    """Phase I: barrier Newton on `x = (d, s)` for the Chebyshev problem in the form
    `min s + rho/2 |d|^2` s.t. `sigma_i = b_i - a_i d + s > 0` (unit rows; the margin is
    `r = -s`), from `d = 0`, `s = max_i(-b_i) + scale`, `t0 = sum_i 1/sigma_i`. Returns
    `(d, r, r_hi, empty, iterations, capped, tol)`, `r <= r* <= r_hi` at a centred point,
    `tol` the flatness tolerance there.

    At a centred point whose binding rows (`near`) have offsets below `REFINE_BELOW`
    (a far redundant row set the units, e.g. a gain at round-off), it goes on in units of
    theirs (`x / k`, `t k`, `rho k`: the same barrier problem), so that the flatness test
    and the round-off are those of the set, not of the far row."""
    ac = [a[:, j] for j in range(m)]
    n1 = jnp.sum(live).astype(a.dtype)
    scale = jnp.max(jnp.where(live, jnp.abs(b), 0.0))
    scale = jnp.where(scale > 0, scale, 1.0)
    tol = flat_tol(a.dtype) * scale
    s0 = jnp.max(jnp.where(live, -b, -jnp.inf)) + scale
    t0 = jnp.sum(jnp.where(live, 1.0 / jnp.where(live, b + s0, 1.0), 0.0))
    rho = rho / scale
    cs = [-c for c in ac] + [1.0]  # d sigma_i / d x
    k_min = jnp.sqrt(jnp.finfo(a.dtype).tiny)  # far rows stay finite in the new units

    def body(st: _P1) -> _P1:
        x, t, b, rho = st.x, st.t, st.b, st.rho
        sig = b - sum(ac[j] * x[j] for j in range(m)) + x[m]
        w = jnp.where(live, 1.0 / jnp.where(live, sig, 1.0), 0.0)
        w2 = w * w
        g = [jnp.sum(w * ac[j]) + t * rho * x[j] for j in range(m)] + [t - jnp.sum(w)]
        H: list[list[Array]] = [[None] * (m + 1) for _ in range(m + 1)]  # type: ignore[list-item]
        for k in range(m + 1):
            for l in range(k, m + 1):
                h = jnp.sum(w2 * cs[k] * cs[l])
                if k == l and k < m:
                    h = h + t * rho
                H[k][l] = H[l][k] = h
        # a thin set makes H ill-conditioned (curvature ~1/sigma^2 across it, ~1 along
        # it): a relative ridge keeps float32's Cholesky finite, still a descent step
        ridge = RIDGE_I[_low(a.dtype)] * functools.reduce(
            jnp.maximum, [H[k][k] for k in range(m + 1)]
        )
        for k in range(m + 1):
            H[k][k] = H[k][k] + ridge
        dx = cholesky_solve(H, [-gk for gk in g])
        dec = -sum(gk * dk for gk, dk in zip(g, dx, strict=True))
        dsig = sum(cs[k] * dx[k] for k in range(m + 1))
        neg = live & (dsig < 0)
        h_max = jnp.min(jnp.where(neg, sig / jnp.where(neg, -dsig, 1.0), jnp.inf))
        h = jnp.minimum(1.0, FRAC * h_max)
        ok = jnp.isfinite(dec) & jnp.isfinite(h)
        centred = dec < CENTRED_I  # False on a non-finite step: no verdict from junk
        r, gap = -x[m], n1 / t
        # relative to the tightest rows (not a far redundant one): see local_scale
        near = live & (sig <= 10.0 * jnp.min(jnp.where(live, sig, jnp.inf)))
        tol_here = tol * local_scale(b, near)
        empty = centred & (r + 2.0 * gap <= tol_here)  # 2x: a margin for inexact centring
        stop = empty | (centred & (r >= START_FRAC * (r + gap)))
        x = jnp.where(ok & ~stop, x + h * jnp.stack(dx), x)
        t = jnp.where(centred & ~stop, t * MU_I, t)
        # on in units of the rows that bind, where they are far inside the current ones
        k = jnp.max(jnp.where(near, jnp.abs(b), 0.0))
        k = jnp.where(centred & ~stop & (k > k_min) & (k < REFINE_BELOW), k, 1.0)
        it = st.it + 1
        # a non-finite step ends the loop unstopped: NOT_CONVERGED
        done = stop | ~ok | (it >= MAX_PHASE1)
        return _P1(
            x=x / k,
            t=t * k,
            b=b / k,
            rho=rho * k,
            zoom=st.zoom * k,
            it=it,
            empty=empty,
            stop=stop,
            done=done,
            tol=tol_here * st.zoom,
        )

    init = _P1(
        x=jnp.zeros(m + 1, a.dtype).at[m].set(s0),
        t=t0,
        b=b,
        rho=jnp.asarray(rho, a.dtype),
        zoom=jnp.asarray(1.0, a.dtype),
        it=jnp.asarray(0, jnp.int32),
        empty=jnp.asarray(False),
        stop=jnp.asarray(False),
        done=jnp.asarray(False),
        tol=jnp.asarray(tol, a.dtype),
    )
    out = jax.lax.while_loop(lambda s: ~s.done, body, init)
    x, z = out.x * out.zoom, out.zoom
    return x[:m], -x[m], z * (-out.x[m] + n1 / out.t), out.empty, out.it, ~out.stop, out.tol


def _recession(rows: Rows) -> Array:
    """Whether the `m = 2` polytope has a recession direction `v != 0` (`a_i v <= 0` on
    every live row), in closed form: the cone of such `v` is the plane (no live rows) or
    has its edges on lines `a_i v = 0`, so it is nonzero iff some `v = +-rot90(a_i)` is
    in it -- an `(N, N)` sign test, no LP."""
    a = jax.lax.stop_gradient(rows.a)
    cross = a[:, None, 0] * a[None, :, 1] - a[:, None, 1] * a[None, :, 0]  # a_j . rot90(a_i)
    dead = ~rows.live[None, :]
    fwd = jnp.all((cross <= RECESSION_TOL) | dead, axis=1)
    bwd = jnp.all((cross >= -RECESSION_TOL) | dead, axis=1)
    return ~jnp.any(rows.live) | jnp.any(rows.live & (fwd | bwd))


def _phase1_status(
    rows: Rows,
    substitute: Callable[[Array, Rows], tuple[Array, Array, Array]],
    run1: Array,
    rec: Array,
    pre: Array,
    m: int,
) -> tuple[Array, Array, Array, Array]:
    """Phase I on the rows and the status it decides: `(c0, r0, iterations, status)`."""
    a1, b1, live1 = substitute(run1, rows)
    c0, r0, r_hi, empty, it1, capped, tol1 = _phase1(
        a1, b1, live1, jnp.where(run1 & rec, RHO32 if _low(a1.dtype) else RHO, 0.0), m
    )
    status = jnp.where(
        ~run1,
        pre,
        jnp.where(
            empty,
            # r* <= flat_tol: EMPTY where even its upper bound is below -flat_tol
            jnp.where(r_hi < -tol1, GeometryStatus.EMPTY, GeometryStatus.DEGENERATE),
            jnp.where(
                capped, GeometryStatus.NOT_CONVERGED, jnp.where(rec, GeometryStatus.UNBOUNDED, pre)
            ),
        ),
    ).astype(jnp.int32)
    return c0, r0, it1, status


def _binding_units(rows: Rows, c: Array) -> Array:
    """The units phase II works in from the interior point `c: (m,)` (rescaled units):
    the largest `|b_i|` among the rows that bind there (slack within 10x the smallest),
    where that is below `REFINE_BELOW`, else 1; no gradient. Barrier and gap are the same
    in any units; in those of a far redundant row (a gain at round-off), float32's slacks
    `q_i ~ r^2` of a small set underflow its Hessian."""
    rows = jax.lax.stop_gradient(rows)
    sig = jnp.where(rows.live, rows.b - rows.a @ jax.lax.stop_gradient(c), jnp.inf)
    near = rows.live & (sig <= 10.0 * jnp.min(sig))
    k = jnp.max(jnp.where(near, jnp.abs(rows.b), 0.0))
    k_min = jnp.sqrt(jnp.finfo(rows.b.dtype).tiny)
    return jnp.where((k > k_min) & (k < REFINE_BELOW), k, 1.0)


@eqx.filter_jit
def inscribed_ellipsoid(P: Polytope, ball: ChebyshevBall | None = None) -> Ellipsoid:
    """The maximum-volume ellipsoid `{B v + d : ||v|| <= 1}` inside `P` (paper eq. (16)).

    **Arguments:** `P` with `A: (N, m)`, `b: (N,)`, `mask: (N,)`; `ball`, optionally, the
    :func:`~fscbf.geometry.chebyshev_ball` of the same `P`, computed anyway for the margin:
    it replaces phase I (its status decides `EMPTY` / `DEGENERATE` / `NOT_CONVERGED`, its
    centre and radius give phase II's start `B = 0.7 r I`), so the LP is solved once for
    both. The optimum is the same either way (the problem has one maximiser); the ball's
    verdict on thin sets is the LP's instead of phase I's (the two agree away from the
    `flat_tol` threshold).

    **Returns:** an :class:`Ellipsoid`; for an empty, unbounded or bad polytope, `status`
    says so and `B = 0`, `d` = the phase-I point or the ball's centre (for an empty
    polytope: an approximate least-violating centre; 0 for bad input). `iterations`
    counts the Newton steps of both phases (phase II only with a `ball`; the LP's pivots
    are the ball's own `iterations`). Differentiable in `P.A`, `P.b` by implicit differentiation.
    """
    P = P.padded(1)  # no rows: the whole space (unbounded), not a crash
    P, scale = rescaled(P)
    N, m = P.A.shape
    rows_d = clean_rows(P)  # differentiable: phase II and its VJP
    rows = jax.lax.stop_gradient(rows_d)
    eye = jnp.eye(m, dtype=rows.a.dtype)
    dummy_a = jnp.zeros_like(rows.a).at[: 2 * m].set(jnp.concatenate([eye, -eye])[: min(N, 2 * m)])
    dummy_live = jnp.arange(N) < 2 * m

    def substitute(use: Array, r: Rows) -> tuple[Array, Array, Array]:
        """The rows, or a harmless unit box where there is nothing to solve (vmap-safe)."""
        if N < 2 * m:
            return r.a, jnp.where(use, r.b, 1.0), r.live
        return (
            jnp.where(use, r.a, dummy_a),
            jnp.where(use, r.b, 1.0),
            jnp.where(use, r.live, dummy_live),
        )

    if m == 2:
        rec = _recession(rows)
        pre = jnp.where(~jnp.any(rows.live), GeometryStatus.UNBOUNDED, GeometryStatus.OK)
    else:  # exact bounding-box LPs: EMPTY / UNBOUNDED / NOT_CONVERGED as they say
        rec = jnp.asarray(False)
        pre = bounding_box(P)[2]
    pre = jnp.where(
        rows.bad,
        GeometryStatus.BAD_INPUT,
        jnp.where(rows.empty_zero_row, GeometryStatus.EMPTY, pre),
    )
    run1 = pre == GeometryStatus.OK
    if ball is not None:  # the LP's ball replaces phase I
        ball = jax.lax.stop_gradient(ball)
        c0, bs = ball.center / scale, ball.status
        # a ball of another P must not start phase II outside this one: never larger
        # than the centre's own slack (for the ball of this P a no-op up to round-off);
        # no slack left -> NOT_CONVERGED, never a wrong answer
        slack = jnp.min(jnp.where(rows.live, rows.b - jnp.sum(rows.a * c0[None], axis=1), jnp.inf))
        r0 = jnp.minimum(ball.radius / scale, slack)
        bs = jnp.where((bs == GeometryStatus.OK) & ~(r0 > 0), GeometryStatus.NOT_CONVERGED, bs)
        status = jnp.where(
            ~run1,
            pre,
            jnp.where(bs != GeometryStatus.OK, bs, jnp.where(rec, GeometryStatus.UNBOUNDED, pre)),
        ).astype(jnp.int32)
        it1 = jnp.asarray(0, jnp.int32)
    else:
        c0, r0, it1, status = _phase1_status(rows, substitute, run1, rec, pre, m)
    ok = status == GeometryStatus.OK
    a, b, live = substitute(ok, rows_d)
    # phase II in units of the rows that bind at the start (`_binding_units`)
    k = jnp.where(ok, _binding_units(rows, c0), 1.0)
    b = b / k
    z0 = _pack(START_B * jnp.where(ok, r0 / k, 1.0) * eye, jnp.where(ok, c0 / k, 0.0))
    z_star, t_fin, it2, conv = jax.lax.stop_gradient(_solve(a, b, live, z0, m))
    z = _optimal_z(a, b, live, z_star, t_fin)  # the problem solved: dummy where not ok
    B, d = _unpack(z * k, m)
    status = jnp.where(~conv & ok, GeometryStatus.NOT_CONVERGED, status)
    B = jnp.where(ok, B, 0.0)
    d = jnp.where(ok, d, jnp.where(status == GeometryStatus.BAD_INPUT, 0.0, c0))
    return Ellipsoid(
        B=B * scale, d=d * scale, status=status.astype(jnp.int32), iterations=it1 + it2
    )


def ellipsoid_volume(P: Polytope, ball: ChebyshevBall | None = None) -> tuple[Array, Array]:
    """`(kappa_m det B, status)`; 0 when empty, `inf` when unbounded; the last iterate's
    volume when `NOT_CONVERGED`. `ball`: see :func:`inscribed_ellipsoid`."""
    E = inscribed_ellipsoid(P, ball)
    m = P.A.shape[1]
    good = (E.status == GeometryStatus.OK) | (E.status == GeometryStatus.NOT_CONVERGED)
    Bs = jnp.where(good, E.B, jnp.eye(m, dtype=E.B.dtype))
    return finish(unit_ball_volume(m) * jnp.linalg.det(Bs), E.status, keep=good)
