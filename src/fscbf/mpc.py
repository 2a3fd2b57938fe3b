r"""Model predictive safety filters: the CBF-MPC and the FS-CBF-MPC, which monitors the
feasible space along its horizon (the paper's closing question, section VI).

Both are real-time-iteration MPCs (Diehl et al. 2005): each control step linearises the
horizon around the previous plan, shifted to the new time, and solves a fixed number
(`iterations`, default 1) of condensed QPs in the inputs $U = (u_0, \dots, u_{H-1})$:

$$\min_{U,\ \sigma \ge 0}\ \sum_{k<H} \lVert u_k - r_k \rVert^2
  + \sum_{k<H} (w_1 \sigma_k + w_2 \sigma_k^2)
  \quad\text{s.t.}\quad u_k \in U,\quad
  \bar g_{k,i} + \nabla_U g_{k,i} \cdot (U - \bar U) + \sigma_k \ge 0,$$

with the states $x_{k+1} = x_k + \Delta t\,(f(x_k) + g(x_k) u_k)$ (`dt_mpc`), the scene
$e_{k+1}$ = `env_step(t_k, e_k, x_k, u_k, dt_mpc)` (the scene's own step: humans that
react to the predicted robot; None: the scene's explicit time dependence alone, e.g.
constant-velocity humans), the reference $r_0 = u_{ref}$ and $r_k$ = `nominal(t_k, x_k,
e_k)` at the linearisation's predicted states (without `nominal`: $r_k = u_{ref}$), and
per knot the barrier rows $g_{k,i}(U) \ge 0$ (`cbf_rows`):

- `"hocbf"` (default): the HOCBF rows of $U_c$ at the predicted state,
  $g_{k,i} = b_i(t_k, x_k, e_k) - a_i(t_k, x_k, e_k)\, u_k$ (paper eq. (5) at every knot;
  with `horizon=1` the CBF-MPC is the CBF-QP);
- `"dcbf"`: discrete-time CBFs (Zeng et al. 2021), $g_{k,i} = h_i(x_{k+1}) - (1 - \gamma)
  h_i(x_k)$, `gamma` in (0, 1].

Each knot's barrier rows share one slack $\sigma_k$ (Zeng et al.'s relaxation, in its
additive form: the multiplicative decay-rate variable is bilinear in $h(x_k)$ and does
not make every QP feasible), with an exact penalty: $w_1$ (`slack_weight`) above the
rows' multipliers keeps $\sigma_k = 0$ wherever the knot's rows can hold, so the QP is
never infeasible (the input bounds are a box) and $\max_k \sigma_k$
(:attr:`fscbf.MPCInfo.relaxation`) says how close the plan came.

The FS-CBF-MPC adds one feasible-space row per knot, the discrete form of paper eq. (12),

$$V_{k+1} - \epsilon \ge (1 - \alpha_V \Delta t)(V_k - \epsilon) + \delta,$$

$V_k = \mathcal V(t_k, x_k, e_k)$ by an estimator of the registry (or `method="margin"`:
the signed Chebyshev radius of $U_c$, defined where $U_c$ is empty), linearised through
its gradient at the predicted states (one reverse pass per knot through the estimator's
implicit derivative), with one shared slack $\delta$ (penalty $M$ `penalty`, free sign);
a knot whose volume is not `OK` (or `<= 0`, for a volume) drops its row.

**The first knot.** The MPC proposes $u_0$; the step's answer is the CBF-QP over
$U_c(t, x)$ with $u_0$ as its reference, $\arg\min_{u \in U_c(t, x)} \lVert u - u_0 \rVert$
(:attr:`FilterResult.qp`, `polytope`, `status`): every controller of the library then
answers to the same rows at the current state, a relaxed or linearised plan never moves
the robot outside $U_c$, and a step is `INFEASIBLE` exactly when $U_c(t, x)$ is empty
(the run time $T$ of Table 1, for every controller alike). Where the plan satisfies the
first knot's rows (always, for `"hocbf"` with no relaxation at knot 0) this QP returns
$u_0$ unchanged.

The MPC QP has $Hm + H\,(+1)$ variables and $H (K + N_u + 1\,(+1))$ rows (the crowd at
$H = 8$: 25 and 120) and is solved by :func:`fscbf.cbf_qp` (the dual active-set method,
warm-started on the previous plan's working set); the step is not differentiated.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._leaves import leaf_field
from .barriers import HOCBF, barrier_mask, barrier_values
from .constraints import cbf_polytope, feasible_polytope
from .controllers import (
    CONTROLLERS,
    NOT_COMPUTED,
    AbstractFilter,
    FilterResult,
    FSInfo,
    MPCInfo,
    StepStatus,
    _checked,
)
from .dynamics import AbstractDynamics
from .geometry import METHODS, GeometryStatus, estimator
from .polytope import Polytope, input_polytope
from .qp import QPStatus, cbf_qp
from .volume_source import AbstractVolumeSource, At, ChebyshevMargin, EstimatedVolume

__all__ = ["CBFMPC", "FSCBFMPC", "AbstractMPC", "MPCState"]

EnvStep = Callable[[Array, Any, Array, Array, Array], Any]
Nominal = Callable[[Array, Array, Any], Array]
#: the barrier rows at the predicted knots
CBF_ROWS = ("hocbf", "dcbf")


class MPCState(eqx.Module):
    """What an MPC filter carries from step to step (unbatched shapes): the fields of
    :class:`fscbf.FilterState` (`u`, `active` over the `N` rows of `U_c`, `fs_active`,
    `basis`, `status`, `steps`) and its warm start:

    - `plan: (H, m)` the previous step's planned inputs;
    - `plan_t: ()` the time of its first knot;
    - `plan_active: (R,)` bool, the working set of its MPC QP (`R` rows).
    """

    u: Array
    active: Array
    fs_active: Array
    basis: Array
    status: Array
    steps: Array
    plan: Array
    plan_t: Array
    plan_active: Array


def _positive(name: str, value: Any, *, upper: float | None = None) -> None:
    if isinstance(value, jax.core.Tracer):
        return
    v = np.asarray(value, dtype=float)
    if not (np.all(np.isfinite(v)) and np.all(v > 0)) or (upper is not None and np.any(v > upper)):
        bound = "> 0" if upper is None else f"in (0, {upper}]"
        raise ValueError(f"`{name}` must be {bound}; got {value!r}.")


class AbstractMPC(AbstractFilter):
    """The shared real-time iteration of :class:`CBFMPC` and :class:`FSCBFMPC` (see the
    module docstring)."""

    horizon: eqx.AbstractVar[int]
    dt_mpc: eqx.AbstractVar[Any]
    env_step: eqx.AbstractVar[EnvStep | None]
    nominal: eqx.AbstractVar[Nominal | None]
    cbf_rows: eqx.AbstractVar[str]
    gamma: eqx.AbstractVar[Any]
    slack_weight: eqx.AbstractVar[Any]
    slack_penalty: eqx.AbstractVar[Any]
    iterations: eqx.AbstractVar[int]
    warm_start: eqx.AbstractVar[bool]

    # ------------------------------------------------------------------ sizes

    def _sizes(self, t: Array, x: Array, env: Any) -> tuple[int, int, int]:
        """`(K, N_u, R)`: barrier rows per knot, input-bound rows, rows of the MPC QP."""
        P = jax.eval_shape(self.constraints, t, x, env)
        n_u = input_polytope(self.dynamics.input_set).A.shape[0]
        K = P.A.shape[0] - n_u
        H = self.horizon
        return K, n_u, H * (K + n_u + 1) + (H if self._has_fs else 0)

    @property
    def _has_fs(self) -> bool:
        return False

    def init(self, t: Array, x: Array, env: Any = None) -> MPCState:  # type: ignore[override]
        """The state before the first step (shapes only; no plan yet)."""
        x = jnp.asarray(x)
        dtype = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.result_type(float)
        t = jnp.asarray(t, dtype)
        K, n_u, R = self._sizes(t, x.astype(dtype), env)
        m = self.dynamics.m
        return MPCState(
            u=jnp.zeros(m, dtype),
            active=jnp.zeros(K + n_u, dtype=bool),
            fs_active=jnp.asarray(False),
            basis=jnp.full(m + 1, -1, jnp.int32),
            status=jnp.asarray(StepStatus.NOT_RUN, jnp.int32),
            steps=jnp.asarray(0, jnp.int32),
            plan=jnp.zeros((self.horizon, m), dtype),
            plan_t=t,
            plan_active=jnp.zeros(R, dtype=bool),
        )

    # ------------------------------------------------------------ prediction

    def predict(self, t: Array, x: Array, env: Any, U: Array) -> tuple[Array, Array, Any]:
        """The horizon under the inputs `U: (H, m)`: times `(H + 1,)`, states `(H + 1, n)`
        (Euler steps of `dt_mpc`) and the scene at each knot (leaves stacked `(H + 1,
        ...)`; advanced by `env_step`, or held where it is None)."""
        dt = jnp.asarray(self.dt_mpc, x.dtype)
        dyn, env_step = self.dynamics, self.env_step

        def body(carry: tuple, u: Array) -> tuple[tuple, tuple]:
            xk, ek, tk = carry
            x_next = (xk + dt * dyn(xk, u)).astype(xk.dtype)
            e_next = ek
            if env_step is not None and ek is not None:
                e_next = jax.tree_util.tree_map(
                    lambda a, b: jnp.asarray(a).astype(b.dtype), env_step(tk, ek, xk, u, dt), ek
                )
            return (x_next, e_next, tk + dt), (xk, ek)

        (x_H, e_H, _), (xs, es) = jax.lax.scan(body, (x, env, t), U)
        ts = t + dt * jnp.arange(self.horizon + 1, dtype=x.dtype)
        xs = jnp.concatenate([xs, x_H[None]])
        es = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), es, e_H)
        return ts, xs, es

    def _barrier_rows(
        self, t: Array, x: Array, env: Any, Uf: Array
    ) -> tuple[Array, tuple[Array, Array, Array, Any]]:
        """Every knot's barrier rows `g(U) >= 0` flattened `(H K,)`, with `(mask, ts, xs,
        es)` of the prediction."""
        H, m = self.horizon, self.dynamics.m
        U = Uf.reshape(H, m)
        ts, xs, es = self.predict(t, x, env, U)
        dyn, cbfs = self.dynamics, self.cbfs
        if self.cbf_rows == "hocbf":
            P = jax.vmap(lambda tk, xk, ek: cbf_polytope(dyn, cbfs, tk, xk, ek))(
                ts[:H], xs[:H], _head(es, H)
            )
            g = P.b - jnp.sum(P.A * U[:, None, :], axis=-1)
            mask = P.mask
        else:
            h = jax.vmap(lambda tk, xk, ek: barrier_values(cbfs, dyn, tk, xk, ek))(ts, xs, es)
            live = jax.vmap(lambda ek: barrier_mask(cbfs, ek))(es)
            gamma = jnp.asarray(self.gamma, x.dtype)
            g = h[1:] - (1.0 - gamma) * h[:-1]
            mask = live[1:] & live[:-1]
        return g.reshape(-1), (mask.reshape(-1), ts, xs, es)

    def _fs_rows(
        self, t: Array, x: Array, env: Any, Uf: Array
    ) -> tuple[Array, Array, Array, Array, Array] | None:
        """`(phi: (H,), dphi: (H, H m), ok: (H,), V: (H + 1,), status: (H + 1,))` of the
        feasible-space rows `phi_k(U) >= delta`, or None without them."""
        return None

    # ------------------------------------------------------------------ step

    def _reference(self, u_ref: Array, ts: Array, xs: Array, es: Any) -> Array:
        H = self.horizon
        if self.nominal is None or H == 1:
            return jnp.broadcast_to(u_ref, (H, u_ref.shape[0]))
        later = jax.vmap(self.nominal)(ts[1:H], xs[1:H], _slice(es, 1, H))
        return jnp.concatenate([u_ref[None], later.astype(u_ref.dtype)])

    def linearised_qp(
        self, t: Array, x: Array, env: Any, u_ref: Array, plan: Array
    ) -> tuple[Polytope, Array]:
        r"""The MPC QP linearised around `plan: (H, m)`: `(Q, z_ref)` of
        $\min_z \lVert z - z_{ref} \rVert^2$ s.t. `Q.A z <= Q.b` (live rows), in
        $z = (U, \sqrt{w_2}\,\sigma\ (, \sqrt M \delta))$: `Q.A: (R, H m + H (+1))`,
        rows in the order barrier rows (knot by knot), input bounds, slacks `>= 0` (and the
        FS rows). What one real-time iteration solves (:func:`fscbf.cbf_qp`)."""
        x = jnp.asarray(x)
        dtype = x.dtype
        t = jnp.asarray(t, dtype)
        Q, z_ref, _, _ = self._problem(t, x, env, jnp.asarray(u_ref, dtype), plan.astype(dtype))
        return Q, z_ref

    def _problem(
        self, t: Array, x: Array, env: Any, u_ref: Array, Ubar: Array
    ) -> tuple[Polytope, Array, Array, Any]:
        """`(Q, z_ref, sqrt(w2), fs rows)` of the QP linearised around `Ubar: (H, m)`."""
        H, m = self.horizon, self.dynamics.m
        dtype = x.dtype
        Uf = Ubar.reshape(-1)
        J, (g, (mask, ts, xs, es)) = _jacfwd_with_value(
            lambda U_: self._barrier_rows(t, x, env, U_), Uf
        )
        K = g.shape[0] // H
        fs = self._fs_rows(t, x, env, Uf)
        nf = 0 if fs is None else 1
        Z = H * m + H + nf
        sw = jnp.sqrt(jnp.asarray(self.slack_penalty, dtype))
        knot = jnp.repeat(jnp.arange(H), K)
        # -J U - sigma_k <= g - J Ubar, with sigma = s / sqrt(w2)
        A_rel = jnp.concatenate(
            [-J, -(jax.nn.one_hot(knot, H, dtype=dtype) / sw), jnp.zeros((H * K, nf), dtype)],
            axis=1,
        )
        b_rel = g - J @ Uf
        box = input_polytope(self.dynamics.input_set)
        Ab, bb = box.A.astype(dtype), box.b.astype(dtype)
        n_u = Ab.shape[0]
        # the input box on every u_k: block diagonal (one op, whatever the horizon)
        A_box = jnp.concatenate(
            [jnp.kron(jnp.eye(H, dtype=dtype), Ab), jnp.zeros((H * n_u, Z - H * m), dtype)], axis=1
        )
        A_s = jnp.concatenate(
            [jnp.zeros((H, H * m), dtype), -jnp.eye(H, dtype=dtype), jnp.zeros((H, nf), dtype)],
            axis=1,
        )
        blocks_A = [A_rel, A_box, A_s]
        blocks_b = [b_rel, jnp.tile(bb, H), jnp.zeros(H, dtype)]
        blocks_m = [mask, jnp.tile(box.mask, H), jnp.ones(H, bool)]
        if fs is not None:
            phi, dphi, ok, _, _ = fs
            root_m = jnp.sqrt(jnp.asarray(self.penalty, dtype))
            A_fs = jnp.concatenate(
                [-dphi, jnp.zeros((H, H), dtype), jnp.full((H, 1), 1.0, dtype) / root_m], axis=1
            )
            blocks_A.append(jnp.where(ok[:, None], A_fs, 0.0))
            blocks_b.append(jnp.where(ok, phi - dphi @ Uf, 0.0))
            blocks_m.append(ok)
        Q = Polytope(
            jnp.concatenate(blocks_A), jnp.concatenate(blocks_b), jnp.concatenate(blocks_m)
        )
        R = self._reference(u_ref, ts, xs, es)
        s_ref = -jnp.asarray(self.slack_weight, dtype) / (2.0 * sw)
        z_ref = jnp.concatenate([R.reshape(-1), jnp.full(H, s_ref, dtype), jnp.zeros(nf, dtype)])
        return Q, z_ref, sw, fs

    def _shifted(self, state: MPCState, t: Array, u_ref: Array, cold: Array) -> Array:
        """The previous plan moved to start at `t` (linear interpolation between its
        knots, the last one held), or `cold: (m,)` at every knot where there is none."""
        H = self.horizon
        plan = state.plan.astype(u_ref.dtype)
        shift = (t - state.plan_t) / jnp.asarray(self.dt_mpc, u_ref.dtype)
        pos = jnp.clip(jnp.arange(H, dtype=u_ref.dtype) + shift, 0.0, H - 1)
        i0 = jnp.floor(pos).astype(jnp.int32)
        i1 = jnp.minimum(i0 + 1, H - 1)
        w = (pos - i0)[:, None]
        moved = (1.0 - w) * plan[i0] + w * plan[i1]
        valid = (state.steps > 0) & jnp.all(jnp.isfinite(moved)) & jnp.isfinite(shift)
        valid = valid & (shift >= 0)
        return jnp.where(valid, moved, jnp.broadcast_to(cold, (H, cold.shape[0])))

    def step(  # type: ignore[override]
        self, state: MPCState, t: Array, x: Array, env: Any, u_ref: Array
    ) -> tuple[FilterResult, MPCState]:
        """One MPC step: `(FilterResult of the first knot, next MPCState)`."""
        x = jnp.asarray(x)
        dtype = x.dtype
        t = jnp.asarray(t, dtype)
        u_ref = jnp.asarray(u_ref, dtype)
        H, m = self.horizon, self.dynamics.m
        P = self.constraints(t, x, env)
        # a cold start's plan: the CBF-QP's command at x held (inside U_c and the box, not
        # the nominal's, which may lie far outside both), or u_ref where U_c is empty
        first = cbf_qp(P, u_ref, warm=state.active if self.warm_start else None)
        cold = jnp.where(first.status == QPStatus.SOLVED, first.u, u_ref)
        Ubar0 = self._shifted(state, t, u_ref, cold)
        warm0 = state.plan_active & (state.steps > 0) if self.warm_start else None

        def iterate(_: Any, carry: tuple) -> tuple:
            Ubar, warm, its, _, s, d, fs_act, fs_mult, v0, st0 = carry
            Q, z_ref, sw, fs = self._problem(t, x, env, u_ref, Ubar)
            qp = cbf_qp(Q, z_ref, warm=warm if self.warm_start else None)
            solved = qp.status == QPStatus.SOLVED
            U = jnp.where(solved, qp.u[: H * m].reshape(H, m), Ubar)
            nf = 0 if fs is None else 1
            s_new = qp.u[H * m : H * m + H] / sw
            d_new = qp.u[H * m + H] / jnp.sqrt(jnp.asarray(self.penalty, dtype)) if nf else d
            R = qp.active.shape[0]
            act0 = qp.active[R - H] if nf else fs_act
            mul0 = qp.multipliers[R - H] if nf else fs_mult
            # the volume at x (knot 0 does not depend on the plan): the step's record
            v0, st0 = (fs[3][0], fs[4][0].astype(jnp.int32)) if nf else (v0, st0)
            return (
                U,
                jnp.where(solved, qp.active, warm),
                its + qp.iterations,
                qp.status.astype(jnp.int32),
                jnp.where(solved, s_new, s),
                jnp.where(solved, d_new, d),
                act0 & solved,
                jnp.where(solved, mul0, 0.0),
                v0,
                st0,
            )

        nan = jnp.asarray(jnp.nan, dtype)
        carry0 = (
            Ubar0,
            state.plan_active if warm0 is None else warm0,
            jnp.asarray(0, jnp.int32),
            jnp.asarray(QPStatus.NOT_CONVERGED, jnp.int32),
            jnp.full(H, nan),
            nan,
            jnp.asarray(False),
            jnp.asarray(0.0, dtype),
            nan,
            jnp.asarray(NOT_COMPUTED, jnp.int32),
        )
        U, active, its, mstatus, sig, delta, fs_act, fs_mult, v0, st0 = jax.lax.fori_loop(
            0, self.iterations, iterate, carry0
        )
        planned = mstatus == QPStatus.SOLVED
        u0 = jnp.where(planned & jnp.all(jnp.isfinite(U[0])), U[0], u_ref)
        qp0 = cbf_qp(P, u0, warm=first.active if self.warm_start else None)
        fs = self._fs_info(v0, st0, delta, fs_act, fs_mult, planned)
        info = MPCInfo(
            relaxation=jnp.where(planned, jnp.max(jnp.maximum(sig, 0.0)), nan),
            fs_slack=delta if self._has_fs else nan,
            iterations=its,
            status=mstatus,
        )
        res = self._result(t, x, env, u_ref, qp0, P, fs, info)
        # the result's reference is the nominal's, not the plan's (the trajectories' u_ref)
        nxt = MPCState(
            u=res.u,
            active=res.qp.active,
            fs_active=fs.fs_active,
            basis=state.basis,
            status=res.status,
            steps=state.steps + 1,
            plan=U,
            plan_t=t,
            plan_active=active,
        )
        return res, nxt

    def _fs_info(
        self,
        volume: Array,
        status: Array,
        delta: Array,
        fs_act: Array,
        fs_mult: Array,
        planned: Array,
    ) -> FSInfo:
        """The step's :class:`FSInfo` from the volume at `x` (knot 0 of the FS rows)."""
        return FSInfo.none(delta.dtype)

    def __call__(self, t: Array, x: Array, env: Any, u_ref: Array) -> FilterResult:
        """A stateless step (a cold start: the plan holds the CBF-QP's command at `x`)."""
        return self.step(self.init(t, x, env), t, x, env, u_ref)[0]


def _head(tree: Any, n: int) -> Any:
    return jax.tree_util.tree_map(lambda a: a[:n], tree)


def _slice(tree: Any, lo: int, hi: int) -> Any:
    return jax.tree_util.tree_map(lambda a: a[lo:hi], tree)


def _jacfwd_with_value(fun: Callable[[Array], tuple[Array, Any]], x: Array) -> tuple[Array, Any]:
    """`(d fun / dx: (R, n), (fun(x), aux))` by forward mode (`n` small: the plan)."""

    def value_and_aux(x_: Array) -> tuple[Array, tuple[Array, Any]]:
        v, aux = fun(x_)
        return v, (v, aux)

    return jax.jacfwd(value_and_aux, has_aux=True)(x)


def _configure(
    mpc: AbstractMPC,
    dynamics: Any,
    cbfs: Any,
    horizon: Any,
    dt_mpc: Any,
    cbf_rows: str,
    gamma: Any,
    slack_weight: Any,
    slack_penalty: Any,
    iterations: Any,
    warm_start: Any,
    env_step: Any,
    nominal: Any,
) -> None:
    """Check the MPC's arguments before anything is traced (`ValueError`/`TypeError`
    naming the argument) and set them on `mpc` (in its `__init__`)."""
    mpc.dynamics, mpc.cbfs = _checked(dynamics, cbfs)
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise ValueError(f"`horizon` must be a positive int (knots); got {horizon!r}.")
    if isinstance(iterations, bool) or not isinstance(iterations, int | np.integer):
        raise ValueError(f"`iterations` must be an int from 1 to 10; got {iterations!r}.")
    if not 1 <= iterations <= 10:
        raise ValueError(f"`iterations` must be an int from 1 to 10; got {iterations!r}.")
    if cbf_rows not in CBF_ROWS:
        raise ValueError(f"`cbf_rows` must be one of {CBF_ROWS}; got {cbf_rows!r}.")
    _positive("dt_mpc", dt_mpc)
    _positive("gamma", gamma, upper=1.0)
    _positive("slack_weight", slack_weight)
    _positive("slack_penalty", slack_penalty)
    for name, f in (("env_step", env_step), ("nominal", nominal)):
        if f is not None and not callable(f):
            raise TypeError(f"`{name}` must be callable or None; got {type(f).__name__}.")
    mpc.horizon, mpc.dt_mpc, mpc.cbf_rows, mpc.gamma = int(horizon), dt_mpc, cbf_rows, gamma
    mpc.env_step, mpc.nominal = env_step, nominal
    mpc.slack_weight, mpc.slack_penalty = slack_weight, slack_penalty
    mpc.iterations, mpc.warm_start = int(iterations), bool(warm_start)


class CBFMPC(AbstractMPC):
    r"""The CBF-MPC: a real-time-iteration MPC with the barrier rows at every knot of its
    horizon (see the module docstring for the QP).

    **Arguments:**

    - `dynamics`, `cbfs`: as :class:`fscbf.CBFQP`.
    - `horizon`: knots `H >= 1` (static); `dt_mpc > 0`: their spacing (s).
    - `env_step`: `env_step(t, env, x, u, dt) -> env`, the scene's prediction (the
      rollout's own, e.g. :meth:`fscbf.humans.Crowd.step`); None: the scene's explicit time
      dependence alone (constant-velocity humans).
    - `nominal`: `nominal(t, x, env) -> u_ref`, the reference at the predicted knots
      (None: the step's `u_ref` at every knot).
    - `cbf_rows`: `"hocbf"` (the HOCBF rows at each predicted state, default) or `"dcbf"`
      (discrete-time CBFs with decay `gamma` in (0, 1], default 0.1).
    - `slack_weight` $w_1 > 0$ (default 1e3) and `slack_penalty` $w_2 > 0$ (default 1e3):
      the exact penalty of the knots' slacks.
    - `iterations`: linearised QPs per control step (static, 1 to 10, default 1: the
      real-time iteration; more converge the plan towards the nonlinear MPC's optimum).
    - `warm_start`: start from the previous plan's working set and the first knot's QP on
      the previous active rows (default True).
    """

    dynamics: AbstractDynamics
    cbfs: tuple[HOCBF, ...]
    horizon: int = eqx.field(static=True)
    dt_mpc: float | Array = leaf_field()
    env_step: EnvStep | None
    nominal: Nominal | None
    cbf_rows: str = eqx.field(static=True)
    gamma: float | Array = leaf_field()
    slack_weight: float | Array = leaf_field()
    slack_penalty: float | Array = leaf_field()
    iterations: int = eqx.field(static=True)
    warm_start: bool = eqx.field(static=True)
    name: ClassVar[str] = "cbf-mpc"
    label: ClassVar[str] = "CBF-MPC"

    def __init__(
        self,
        dynamics: AbstractDynamics,
        cbfs: Sequence[HOCBF],
        *,
        horizon: int = 8,
        dt_mpc: float | Array = 0.1,
        env_step: EnvStep | None = None,
        nominal: Nominal | None = None,
        cbf_rows: str = "hocbf",
        gamma: float | Array = 0.1,
        slack_weight: float | Array = 1e3,
        slack_penalty: float | Array = 1e3,
        iterations: int = 1,
        warm_start: bool = True,
    ):
        _configure(
            self,
            dynamics,
            cbfs,
            horizon,
            dt_mpc,
            cbf_rows,
            gamma,
            slack_weight,
            slack_penalty,
            iterations,
            warm_start,
            env_step,
            nominal,
        )


class FSCBFMPC(AbstractMPC):
    r"""The FS-CBF-MPC: the :class:`CBFMPC` plus a feasible-space row at every knot,
    $V_{k+1} - \epsilon \ge (1 - \alpha_V \Delta t)(V_k - \epsilon) + \delta$ (the
    discrete form of paper eq. (12); see the module docstring).

    **Arguments:** those of :class:`CBFMPC`, and

    - `method`: the volume, an estimator of the registry with a gradient (`"ellipsoid"`,
      default; `"chebyshev"`, `"exact"`, `"smooth"`), or `"margin"`: the signed Chebyshev
      radius of `U_c` (:class:`fscbf.volume_source.ChebyshevMargin`, defined where `U_c`
      is empty);
    - `alpha_v > 0` with `alpha_v * dt_mpc < 1`; `epsilon >= 0`; `penalty` $M > 0$ of the
      shared slack $\delta$ (as :class:`fscbf.FSCBFQP`'s);
    - `volume_options`: the estimator's keyword options.
    """

    dynamics: AbstractDynamics
    cbfs: tuple[HOCBF, ...]
    horizon: int = eqx.field(static=True)
    dt_mpc: float | Array = leaf_field()
    env_step: EnvStep | None
    nominal: Nominal | None
    cbf_rows: str = eqx.field(static=True)
    gamma: float | Array = leaf_field()
    slack_weight: float | Array = leaf_field()
    slack_penalty: float | Array = leaf_field()
    iterations: int = eqx.field(static=True)
    warm_start: bool = eqx.field(static=True)
    alpha_v: float | Array = leaf_field()
    epsilon: float | Array = leaf_field()
    penalty: float | Array = leaf_field()
    volume_source: AbstractVolumeSource
    name: ClassVar[str] = "fs-cbf-mpc"
    label: ClassVar[str] = "FS-CBF-MPC"

    def __init__(
        self,
        dynamics: AbstractDynamics,
        cbfs: Sequence[HOCBF],
        *,
        horizon: int = 8,
        dt_mpc: float | Array = 0.1,
        env_step: EnvStep | None = None,
        nominal: Nominal | None = None,
        cbf_rows: str = "hocbf",
        gamma: float | Array = 0.1,
        slack_weight: float | Array = 1e3,
        slack_penalty: float | Array = 1e3,
        iterations: int = 1,
        warm_start: bool = True,
        method: str = "ellipsoid",
        alpha_v: float | Array = 1.0,
        epsilon: float | Array = 1e-2,
        penalty: float | Array = 1e3,
        volume_options: dict[str, Any] | None = None,
    ):
        _configure(
            self,
            dynamics,
            cbfs,
            horizon,
            dt_mpc,
            cbf_rows,
            gamma,
            slack_weight,
            slack_penalty,
            iterations,
            warm_start,
            env_step,
            nominal,
        )
        if method == "margin":
            source: AbstractVolumeSource = ChebyshevMargin()
        else:
            source = EstimatedVolume(method, volume_options)
            if not source.differentiable:
                usable = [n for n in METHODS if estimator(n).differentiable] + ["margin"]
                raise ValueError(
                    f"`method={method!r}` has a zero gradient, so the FS rows would be blind; "
                    f"use one of {usable}."
                )
        source.check(self.dynamics)
        _positive("alpha_v", alpha_v)
        _positive("penalty", penalty)
        if not isinstance(dt_mpc, jax.core.Tracer) and not isinstance(alpha_v, jax.core.Tracer):
            if not np.all(np.asarray(alpha_v) * np.asarray(dt_mpc) < 1.0):
                raise ValueError(
                    f"`alpha_v * dt_mpc` must be < 1 (the volume's discrete decay); got "
                    f"alpha_v={alpha_v!r}, dt_mpc={dt_mpc!r}."
                )
        if not isinstance(epsilon, jax.core.Tracer) and not np.all(np.asarray(epsilon) >= 0):
            raise ValueError(f"`epsilon` must be >= 0; got {epsilon!r}.")
        self.alpha_v, self.epsilon, self.penalty = alpha_v, epsilon, penalty
        self.volume_source = source

    @property
    def method(self) -> str:
        """The volume's name (`"margin"` for the signed Chebyshev radius)."""
        return self.volume_source.name

    @property
    def _has_fs(self) -> bool:
        return True

    def _volumes(self, t: Array, x: Array, env: Any, Uf: Array) -> tuple[Array, Array]:
        """`V_k` and their statuses at the knots `0..H` of the prediction under `Uf`."""
        H, m = self.horizon, self.dynamics.m
        ts, xs, es = self.predict(t, x, env, Uf.reshape(H, m))
        dyn, cbfs, source = self.dynamics, self.cbfs, self.volume_source

        def one(tk: Array, xk: Array, ek: Any) -> tuple[Array, Array]:
            r = source(feasible_polytope(dyn, cbfs, tk, xk, ek), At(dyn, tk, xk, ek), None)
            return r.volume, r.status

        return jax.vmap(one)(ts, xs, es)

    def _fs_rows(
        self, t: Array, x: Array, env: Any, Uf: Array
    ) -> tuple[Array, Array, Array, Array, Array]:
        H = self.horizon
        dtype = x.dtype
        V, pull, status = jax.vjp(lambda U_: self._volumes(t, x, env, U_), Uf, has_aux=True)
        (JV,) = jax.vmap(pull)(jnp.eye(H + 1, dtype=dtype))  # (H + 1, H m)
        eps = jnp.asarray(self.epsilon, dtype)
        decay = 1.0 - jnp.asarray(self.alpha_v, dtype) * jnp.asarray(self.dt_mpc, dtype)
        good = status == GeometryStatus.OK
        if not self.volume_source.signed:
            good = good & (V > 0)
        good = good & jnp.isfinite(V) & jnp.all(jnp.isfinite(JV), axis=1)
        ok = good[1:] & good[:-1]
        Vs = jnp.where(good, V, 0.0)
        JVs = jnp.where(good[:, None], JV, 0.0)
        phi = (Vs[1:] - eps) - decay * (Vs[:-1] - eps)
        dphi = JVs[1:] - decay * JVs[:-1]
        return jnp.where(ok, phi, 0.0), jnp.where(ok[:, None], dphi, 0.0), ok, V, status

    def _fs_info(
        self,
        volume: Array,
        status: Array,
        delta: Array,
        fs_act: Array,
        fs_mult: Array,
        planned: Array,
    ) -> FSInfo:
        dtype = delta.dtype
        nan = jnp.asarray(jnp.nan, dtype)
        eps = jnp.asarray(self.epsilon, dtype)
        ok = (status == GeometryStatus.OK) & jnp.isfinite(volume) & planned
        if not self.volume_source.signed:
            ok = ok & (volume > 0)
        return FSInfo(
            volume=volume,
            h_v=jnp.where(ok, volume - eps, nan),
            dh_v=nan,
            slack=jnp.where(ok, delta, 0.0),
            volume_status=status.astype(jnp.int32),
            fs_row=ok,
            fs_active=fs_act & ok,
            fs_multiplier=jnp.where(ok, fs_mult, 0.0),
            chebyshev_radius=nan,
        )


for _cls in (CBFMPC, FSCBFMPC):
    CONTROLLERS[_cls.name] = _cls
