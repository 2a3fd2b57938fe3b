r"""Safety filters over a robot and its HOCBFs: the CBF-QP (paper eq. (5)) and the
FS-CBF-QP (paper eq. (12)) that also keeps the volume of the feasible polytope from
collapsing.

A controller is a pytree with `__call__(t, x, env, u_ref) -> FilterResult`; the
simulation core needs nothing more from it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .barriers import HOCBF, barrier_values
from .constraints import feasible_polytope
from .dynamics import AbstractDynamics
from .geometry import METHODS, GeometryStatus, chebyshev_ball, volume_result
from .polytope import Polytope
from .qp import QPResult, cbf_qp

__all__ = ["CBFQP", "FSCBFQP", "FSInfo", "FilterResult"]


class FSInfo(eqx.Module):
    r"""The feasible-space part of an FS-CBF-QP step (unbatched: every field `()`):

    - `volume`: $\mathcal V(t, x)$ by the controller's estimator;
    - `h_v`: the volume barrier $h_V$ (`V - epsilon` or `log(V / epsilon)`);
    - `dh_v`: $\dot h_V$ at the chosen `u` (>= `-alpha_v h_v + slack` when the row was live);
    - `slack`: the QP's $\delta$;
    - `volume_status`: int32 :class:`~fscbf.GeometryStatus` of the estimate; when not
      `OK` (or `V <= 0`, or a non-finite gradient) the FS row is left out of the QP and
      the step is a plain CBF-QP;
    - `fs_row`: bool, whether the FS row was in the QP;
    - `margin`: the signed Chebyshev radius of `U_c` (< 0: empty; NaN when not computed).
    """

    volume: Array
    h_v: Array
    dh_v: Array
    slack: Array
    volume_status: Array
    fs_row: Array
    margin: Array


class FilterResult(eqx.Module):
    """One safety-filter step. Unbatched shapes:

    - `u: (m,)` the filtered control (meaningful when `status == QPStatus.SOLVED`);
    - `u_ref: (m,)` the nominal control it was asked to track;
    - `status: ()` int32 :class:`~fscbf.QPStatus`;
    - `qp`: the full :class:`~fscbf.QPResult` (active set, multipliers, conflict rows);
      for the FS-CBF-QP it is the QP in `(u, sqrt(M) delta)` whose last row is the FS row;
    - `polytope`: the feasible polytope `U_c(t, x)`: `A: (N, m)`;
    - `fs`: the :class:`FSInfo` of an FS-CBF-QP step, else `None`.
    """

    u: Array
    u_ref: Array
    status: Array
    qp: QPResult
    polytope: Polytope
    fs: FSInfo | None = None


def _checked(dynamics: Any, cbfs: Sequence[Any]) -> tuple[AbstractDynamics, tuple[HOCBF, ...]]:
    if not isinstance(dynamics, AbstractDynamics):
        raise TypeError(
            f"`dynamics` must be a fscbf dynamics model; got {type(dynamics).__name__}."
        )
    cbfs = tuple(cbfs)
    for k, c in enumerate(cbfs):
        if not isinstance(c, HOCBF):
            raise TypeError(f"`cbfs[{k}]` must be a fscbf.HOCBF; got {type(c).__name__}.")
    return dynamics, cbfs


class AbstractFilter(eqx.Module):
    """A safety filter over `dynamics` and its HOCBFs `cbfs`."""

    dynamics: eqx.AbstractVar[AbstractDynamics]
    cbfs: eqx.AbstractVar[tuple[HOCBF, ...]]

    def constraints(self, t: Array, x: Array, env: Any = None) -> Polytope:
        """The feasible polytope `U_c(t, x)`: `A: (K + N_u, m)`."""
        return feasible_polytope(self.dynamics, self.cbfs, t, x, env)

    def barrier_values(self, t: Array, x: Array, env: Any = None) -> Array:
        """`h_i(t, x, env)`: `(K,)`."""
        return barrier_values(self.cbfs, t, x, env)

    def barrier_mask(self, env: Any = None) -> Array:
        """Which barriers are active: `(K,)` bool."""
        return jnp.stack([jnp.asarray(c.barrier.active(env), dtype=bool) for c in self.cbfs])

    def check(self, t: float | Array, x: Array, env: Any = None) -> None:
        """Eager checks before a rollout: `x` finite and of shape `(n,)`, and each HOCBF's
        degree equal to its barrier's relative degree. Raises `ValueError`."""
        x_np = np.asarray(x)
        if x_np.shape != (self.dynamics.n,):
            raise ValueError(
                f"`x0` must have shape ({self.dynamics.n},) for "
                f"{type(self.dynamics).__name__}; got {x_np.shape}."
            )
        if not np.all(np.isfinite(x_np)):
            raise ValueError(f"`x0` must be finite; got {x_np}.")
        for c in self.cbfs:
            c.check(self.dynamics, t, x, env)


class CBFQP(AbstractFilter):
    r"""The CBF-QP safety filter $\arg\min_{u \in U} \|u - u_{ref}\|^2$ s.t. every HOCBF
    row (paper eq. (5)).

    **Arguments:**

    - `dynamics`: the robot model; its `input_set` adds the bound rows.
    - `cbfs`: the HOCBFs, one row each.
    """

    dynamics: AbstractDynamics
    cbfs: tuple[HOCBF, ...]

    def __init__(self, dynamics: AbstractDynamics, cbfs: Sequence[HOCBF]):
        self.dynamics, self.cbfs = _checked(dynamics, cbfs)

    def __call__(self, t: Array, x: Array, env: Any, u_ref: Array) -> FilterResult:
        P = self.constraints(t, x, env)
        res = cbf_qp(P, u_ref)
        return FilterResult(u=res.u, u_ref=u_ref, status=res.status, qp=res, polytope=P)


EnvRate = Callable[[Array, Any, Array], Any]


def _tree_dot(grads: Any, rate: Any) -> Array:
    """`sum <g, r>` over the differentiable leaves (`None` in `grads` elsewhere)."""
    terms = jax.tree_util.tree_map(
        lambda g, r: 0.0 if g is None else jnp.sum(g * r), grads, rate, is_leaf=lambda v: v is None
    )
    return sum(jax.tree_util.tree_leaves(terms), jnp.asarray(0.0))


class FSCBFQP(AbstractFilter):
    r"""The FS-CBF-QP (paper eq. (12)) with $\mathcal V_c = \mathcal V$ (paper IV-B):

    $$\min_{u \in U,\ \delta}\ \|u - u_{ref}\|^2 + M\delta^2 \quad\text{s.t.}\quad
      \dot h_V(t, x, u) \ge -\alpha_V h_V(t, x) + \delta,\quad \text{every HOCBF row},$$

    where $V(t, x) = \mathrm{vol}\,U_c(t, x)$ by the chosen estimator and
    $h_V = V - \epsilon$ (`barrier="linear"`: the barrier of Theorem 1's compatible set
    $\{V \ge \epsilon\}$; the paper's experiments take $\mathcal V_c = \mathcal V$, i.e.
    `epsilon=0`, and the two rows differ by $\alpha_V \epsilon$) or
    $h_V = \log(V / \epsilon)$ (`barrier="log"`, whose row is the linear one divided by
    `V`). The time derivative is the chain rule through
    everything `U_c` depends on,

    $$\dot V = \partial_t V + \nabla_x V \cdot (f(x) + g(x) u)
      + \langle \nabla_{\mathrm{env}} V, \dot{\mathrm{env}} \rangle,$$

    with $\nabla V$ from one reverse pass through the HOCBF rows and the estimator's own
    gradient (implicit differentiation for the ellipsoid, the optimal-basis system for the
    Chebyshev LP, the analytic facet formula for `exact`), and
    $\dot{\mathrm{env}}$ from `env_rate` (e.g. :meth:`fscbf.humans.Crowd.rate`: the humans'
    velocities and social-force accelerations). Without `env_rate` the scene is taken as
    frozen except for its explicit time dependence (constant-velocity agents).

    $\delta$ is free, so the FS row never makes the QP infeasible: the step is infeasible
    exactly when the HOCBF rows and the input bounds are.

    **Arguments:**

    - `dynamics`, `cbfs`: as :class:`CBFQP`.
    - `method`: volume estimator, one of `"ellipsoid"` (default), `"chebyshev"`, `"exact"`
      (m <= 3), `"smooth"` (Monte Carlo has no gradient and is refused).
    - `alpha_v > 0`: the FS barrier's linear class-K gain; `epsilon >= 0` (> 0 for `"log"`);
      `penalty` $M > 0$.
    - `barrier`: `"linear"` (default) or `"log"`.
    - `env_rate`: `env_rate(t, env, x) -> d env / dt`, a pytree like `env`.
    - `volume_options`: keyword options of the estimator (see :func:`fscbf.volume`); kept
      as static (hashable) configuration.
    - The QP's `conflict` (in `FilterResult.qp`) names the rows of an infeasible step; the
      FS row never appears there (its free slack cannot be part of a certificate).
    - `margin`: also compute the signed Chebyshev radius each step (one LP; default True).
    """

    dynamics: AbstractDynamics
    cbfs: tuple[HOCBF, ...]
    alpha_v: float | Array
    epsilon: float | Array
    penalty: float | Array
    env_rate: EnvRate | None
    method: str = eqx.field(static=True)
    barrier: str = eqx.field(static=True)
    volume_options: tuple[tuple[str, Any], ...] = eqx.field(static=True)
    margin: bool = eqx.field(static=True)

    def __init__(
        self,
        dynamics: AbstractDynamics,
        cbfs: Sequence[HOCBF],
        *,
        method: str = "ellipsoid",
        alpha_v: float | Array = 1.0,
        epsilon: float | Array = 1e-2,
        penalty: float | Array = 1e3,
        barrier: str = "linear",
        env_rate: EnvRate | None = None,
        volume_options: dict[str, Any] | None = None,
        margin: bool = True,
    ):
        self.dynamics, self.cbfs = _checked(dynamics, cbfs)
        if method == "monte_carlo":
            raise ValueError(
                "`method='monte_carlo'` has a zero gradient, so the FS row would be blind; "
                "use 'smooth', 'exact', 'chebyshev' or 'ellipsoid'."
            )
        if method not in METHODS:
            raise ValueError(f"`method` must be one of {METHODS}; got {method!r}.")
        if barrier not in ("linear", "log"):
            raise ValueError(f"`barrier` must be 'linear' or 'log'; got {barrier!r}.")
        for name, val in (("alpha_v", alpha_v), ("penalty", penalty)):
            if not isinstance(val, jax.core.Tracer) and not np.all(np.asarray(val) > 0):
                raise ValueError(f"`{name}` must be > 0; got {val}.")
        if not isinstance(epsilon, jax.core.Tracer):
            eps = np.asarray(epsilon)
            if not (np.all(eps > 0) if barrier == "log" else np.all(eps >= 0)):
                bound = "> 0 for barrier='log'" if barrier == "log" else ">= 0"
                raise ValueError(f"`epsilon` must be {bound}; got {epsilon}.")
        if env_rate is not None and not callable(env_rate):
            raise TypeError(f"`env_rate` must be callable; got {type(env_rate).__name__}.")
        self.method = method
        self.alpha_v = alpha_v
        self.epsilon = epsilon
        self.penalty = penalty
        self.barrier = barrier
        self.env_rate = env_rate
        self.volume_options = tuple(sorted((volume_options or {}).items()))
        self.margin = margin

    def _volume(self, t: Array, x: Array, env: Any) -> tuple[Array, tuple[Array, Polytope]]:
        P = self.constraints(t, x, env)
        r = volume_result(P, self.method, **dict(self.volume_options))
        return r.volume, (r.status, P)

    def volume(self, t: Array, x: Array, env: Any = None) -> tuple[Array, Array]:
        """`V(t, x)` and its :class:`~fscbf.GeometryStatus`."""
        V, (status, _) = self._volume(t, x, env)
        return V, status

    def volume_rate(
        self, t: Array, x: Array, env: Any = None
    ) -> tuple[Array, Array, Array, Array, Polytope]:
        r"""The pieces of $\dot V = c + L_g V\, u$: returns `(V, status, c, L_gV: (m,), U_c)`
        with `c = dV/dt + grad_x V . f(x) + <grad_env V, env_rate>`."""
        t = jnp.asarray(t, dtype=x.dtype)
        V, pullback, (status, P) = eqx.filter_vjp(self._volume, t, x, env, has_aux=True)
        gt, gx, genv = pullback(jnp.ones_like(V))
        drift = gt + jnp.sum(gx * self.dynamics.f(x))  # elementwise: no tiny dots on CPU
        if self.env_rate is not None and env is not None:
            drift = drift + _tree_dot(genv, self.env_rate(t, env, x))
        return V, status, drift, jnp.sum(gx[:, None] * self.dynamics.g(x), axis=0), P

    def __call__(self, t: Array, x: Array, env: Any, u_ref: Array) -> FilterResult:
        V, vstatus, drift, lgv, P = self.volume_rate(t, x, env)
        dtype = P.A.dtype
        N, m = P.A.shape
        eps = jnp.asarray(self.epsilon, dtype=dtype)
        ok = (vstatus == GeometryStatus.OK) & (V > 0) & jnp.isfinite(drift)
        ok = ok & jnp.all(jnp.isfinite(lgv))
        V_safe = jnp.where(ok, V, 1.0)
        if self.barrier == "linear":
            h, scale = V_safe - eps, 1.0
        else:
            h, scale = jnp.log(V_safe / eps), 1.0 / V_safe
        # -(dh/dx g) u + delta <= dh/dt|_drift + alpha_v h, solved in z = (u, sqrt(M) delta)
        # so that the objective is ||z - (u_ref, 0)||^2 and the QP takes its identity path
        root_m = jnp.sqrt(jnp.asarray(self.penalty, dtype))
        a_fs = jnp.concatenate([-scale * lgv, (1.0 / root_m)[None]])
        a_fs = jnp.where(ok, a_fs, 0.0)
        b_fs = jnp.where(ok, scale * drift + jnp.asarray(self.alpha_v, dtype) * h, 0.0)
        Q = Polytope(
            jnp.concatenate([jnp.concatenate([P.A, jnp.zeros((N, 1), dtype)], axis=1), a_fs[None]]),
            jnp.concatenate([P.b, b_fs[None]]),
            jnp.concatenate([P.mask, ok[None]]),
        )
        res = cbf_qp(Q, jnp.concatenate([jnp.asarray(u_ref, dtype), jnp.zeros(1, dtype)]))
        u, delta = res.u[:m], res.u[m] / root_m
        nan = jnp.asarray(jnp.nan, dtype)
        margin = chebyshev_ball(P).radius if self.margin else nan
        fs = FSInfo(
            volume=V,
            h_v=jnp.where(ok, h, nan),
            dh_v=jnp.where(ok, scale * (drift + jnp.sum(lgv * u)), nan),
            slack=jnp.where(ok, delta, 0.0),
            volume_status=vstatus.astype(jnp.int32),
            fs_row=ok,
            margin=margin,
        )
        return FilterResult(u=u, u_ref=u_ref, status=res.status, qp=res, polytope=P, fs=fs)
