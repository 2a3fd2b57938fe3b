r"""Safety filters over a robot and its HOCBFs: the CBF-QP (paper eq. (5)) and the
FS-CBF-QP (paper eq. (12)) that also keeps the volume of the feasible polytope from
collapsing.

**The filter protocol.** Every filter is a pytree (an `equinox.Module`) with

- `dynamics`: the robot model (the rollout integrates it);
- `init(t, x, env) -> FilterState`: the state carried from step to step (as a diffrax
  solver carries its `solver_state`);
- `step(state, t, x, env, u_ref) -> (FilterResult, FilterState)`: one filtered step,
  warm-started from `state` (the filters' `warm_start=False` turns that off);
- `__call__(t, x, env, u_ref) -> FilterResult`: the stateless convenience, a `step` from
  a fresh `init` (so always a cold start);
- `barrier_values(t, x, env) -> (K,)` and `barrier_mask(env) -> (K,)`: the barriers at
  any state (the rollout records them at the final state, where no step is taken);
- `check(t, x, env)`: eager argument checks before a rollout.

A :class:`FilterResult` has one shape for every filter: `qp` always describes the `N`
rows of $U_c$ and `fs` is always present (NaN for the CBF-QP), so trajectories of
different controllers stack, vmap and compare leaf by leaf. The filters are registered
by name in :data:`CONTROLLERS` (`"cbf-qp"`, `"fs-cbf-qp"`), the one spelling used by the
studies, the CLI and the figures.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._leaves import leaf_field
from .barriers import HOCBF, AbstractBarrier, barrier_mask, barrier_values
from .constraints import feasible_polytope
from .dynamics import AbstractDynamics
from .geometry import (
    METHODS,
    ChebyshevBall,
    GeometryStatus,
    chebyshev_ball,
    estimator,
)
from .polytope import Polytope
from .qp import QPResult, QPStatus, cbf_qp
from .volume_source import AbstractVolumeSource, At, EstimatedVolume, GivenVolume

__all__ = [
    "CBFQP",
    "CONTROLLERS",
    "FSCBFQP",
    "NOT_COMPUTED",
    "PAPER_FILTERS",
    "AbstractFilter",
    "AbstractVolumeSource",
    "EstimatedVolume",
    "FSInfo",
    "FilterResult",
    "FilterState",
    "GivenVolume",
    "MPCInfo",
    "StepStatus",
    "controller_class",
    "controller_names",
]

#: `FSInfo.volume_status` of a step that computed no volume (the CBF-QP)
NOT_COMPUTED = -1


class StepStatus(enum.IntEnum):
    """Outcome of one filter step in a rollout (stored as `int32`). The first four are the
    :class:`~fscbf.QPStatus` values of the step's QP; `NOT_RUN` marks the steps after a
    rollout stopped."""

    #: the QP solved; `u` satisfies every live row of `U_c`
    SOLVED = int(QPStatus.SOLVED)
    #: `U_c` is empty: the live rows admit no common `u` (`qp.conflict` names rows that prove it)
    INFEASIBLE = int(QPStatus.INFEASIBLE)
    #: the QP hit its iteration cap (degenerate cycling)
    NOT_CONVERGED = int(QPStatus.NOT_CONVERGED)
    #: NaN/inf in the state, a live row or `u_ref`: check the scene and the nominal controller
    BAD_INPUT = int(QPStatus.BAD_INPUT)
    #: not simulated: the rollout stopped at an earlier step (policy `"stop"`)
    NOT_RUN = -1


class FSInfo(eqx.Module):
    r"""The feasible-space part of a step (unbatched: every field `()`), NaN / `False` /
    :data:`NOT_COMPUTED` for a filter without an FS row (the CBF-QP):

    - `volume`: $\mathcal V(t, x)$ by the controller's estimator;
    - `h_v`: the volume barrier $h_V$ (`V - epsilon` or `log(V / epsilon)`);
    - `dh_v`: $\dot h_V$ at the chosen `u` (>= `-alpha_v h_v + slack` when the row was live);
    - `slack`: the QP's $\delta$;
    - `volume_status`: int32 :class:`~fscbf.GeometryStatus` of the estimate; when not `OK`
      (or `V <= 0`, or a non-finite gradient) the FS row is left out of the QP and the step
      is a plain CBF-QP;
    - `fs_row`: bool, whether the FS row was in the QP whose answer this is (when the
      QP with it fails, the step is re-solved as the plain CBF-QP, `fs_row = False`:
      the slack makes the FS row always satisfiable, so only round-off or conflicting CBF
      rows make it fail);
    - `fs_active`: bool, whether the FS row was active at the solution;
    - `fs_multiplier`: its Lagrange multiplier (0 when inactive);
    - `chebyshev_radius`: the signed Chebyshev radius of `U_c` (< 0: empty, by how much the
      rows conflict, in units of `u`; NaN when not computed).
    """

    volume: Array
    h_v: Array
    dh_v: Array
    slack: Array
    volume_status: Array
    fs_row: Array
    fs_active: Array
    fs_multiplier: Array
    chebyshev_radius: Array

    @classmethod
    def none(cls, dtype: Any) -> FSInfo:
        """The record of a step without an FS row."""
        nan = jnp.asarray(jnp.nan, dtype)
        no = jnp.asarray(False)
        return cls(nan, nan, nan, nan, jnp.asarray(NOT_COMPUTED, jnp.int32), no, no, nan, nan)


class MPCInfo(eqx.Module):
    r"""The predictive part of a step (unbatched: every field `()`), NaN /
    :data:`NOT_COMPUTED` for a filter without a horizon (the QP filters):

    - `relaxation`: the largest slack $\sigma_k \ge 0$ the MPC's QP gave a knot's barrier
      rows (their own units; 0 where every predicted knot's rows could hold): how close
      the plan came to infeasible;
    - `fs_slack`: the shared slack $\delta$ of the feasible-space rows (FS-CBF-MPC; NaN
      without them), < 0 where the plan could not keep the volume's decay;
    - `iterations`: int32, the dual active-set iterations of the step's MPC QPs together;
    - `status`: int32 :class:`~fscbf.QPStatus` of the last MPC QP (not `SOLVED`: the plan
      was not updated and the first knot tracked `u_ref` instead).
    """

    relaxation: Array
    fs_slack: Array
    iterations: Array
    status: Array

    @classmethod
    def none(cls, dtype: Any) -> MPCInfo:
        """The record of a step without a horizon."""
        nan = jnp.asarray(jnp.nan, dtype)
        nc = jnp.asarray(NOT_COMPUTED, jnp.int32)
        return cls(nan, nan, nc, nc)


class FilterState(eqx.Module):
    """What a filter carries from one step to the next (unbatched shapes):

    - `u: (m,)` the previous step's filtered control (zero before the first);
    - `active: (N,)` bool, the previous QP's active rows of `U_c` (none before the first);
    - `fs_active: ()` bool, whether the previous step's FS row was active;
    - `basis: (m + 1,)` int32, the previous Chebyshev LP's optimal basis (`-1`: none);
    - `status: ()` int32, the previous step's :class:`StepStatus` (`NOT_RUN` before the first);
    - `steps: ()` int32, steps taken.

    The warm starts of the next step (with `warm_start=True`, the default): the QP starts
    on the working set `active` (+ the FS row), the Chebyshev LP on `basis`. Each is used
    only where it is a valid start for the new problem; the minimiser, the optimal value
    and the status are the cold start's (away from tolerance thresholds), reached in fewer
    iterations, while a non-unique part (a degenerate active set, an infeasibility
    certificate, a Chebyshev centre of a strip) may differ.
    """

    u: Array
    active: Array
    fs_active: Array
    basis: Array
    status: Array
    steps: Array


class FilterResult(eqx.Module):
    """One safety-filter step, the same shape for every filter. Unbatched shapes:

    - `u: (m,)` the filtered control (meaningful when `status == StepStatus.SOLVED`);
    - `u_ref: (m,)` the nominal control it was asked to track;
    - `status: ()` int32 :class:`StepStatus`;
    - `qp`: a :class:`~fscbf.QPResult` over the `N` rows of `U_c` (active set,
      multipliers, conflict rows); for the FS-CBF-QP the lifted QP in `(u, delta)`
      projected back (its FS row is described in `fs`);
    - `polytope`: the feasible polytope `U_c(t, x)`: `A: (N, m)`;
    - `fs`: the :class:`FSInfo` (NaN for a filter without an FS row);
    - `h: (K,)` the barrier values at `(t, x, env)`, `h_mask: (K,)` which are active;
    - `mpc`: the :class:`MPCInfo` (NaN for a filter without a horizon).
    """

    u: Array
    u_ref: Array
    status: Array
    qp: QPResult
    polytope: Polytope
    fs: FSInfo
    h: Array
    h_mask: Array
    mpc: MPCInfo

    @property
    def num_rows(self) -> Array:
        """Live rows of `U_c`: `()` int32."""
        return jnp.sum(self.polytope.mask).astype(jnp.int32)

    @property
    def num_active(self) -> Array:
        """Rows of `U_c` active at the solution: `()` int32."""
        return jnp.sum(self.qp.active).astype(jnp.int32)

    @property
    def min_slack(self) -> Array:
        """`min_i (b_i - a_i u)` over the live rows of `U_c`: `()` (>= 0 when `u` is
        feasible, `inf` with no live row)."""
        P = self.polytope
        au = jnp.sum(P.A * self.u[None, :], axis=1)  # elementwise: no tiny dots on CPU
        return jnp.min(jnp.where(P.mask, P.b - au, jnp.inf))


def _checked(dynamics: Any, cbfs: Sequence[Any]) -> tuple[AbstractDynamics, tuple[HOCBF, ...]]:
    if not isinstance(dynamics, AbstractDynamics):
        raise TypeError(
            f"`dynamics` must be a fscbf dynamics model; got {type(dynamics).__name__}."
        )
    if isinstance(cbfs, HOCBF):
        cbfs = (cbfs,)
    cbfs = tuple(cbfs)
    for k, c in enumerate(cbfs):
        if not isinstance(c, HOCBF):
            raise TypeError(f"`cbfs[{k}]` must be a fscbf.HOCBF; got {type(c).__name__}.")
    return dynamics, cbfs


class AbstractFilter(eqx.Module):
    """A safety filter over `dynamics` and its HOCBF families `cbfs`; see the module
    docstring for the protocol. Subclasses implement `step`."""

    dynamics: eqx.AbstractVar[AbstractDynamics]
    cbfs: eqx.AbstractVar[tuple[HOCBF, ...]]
    #: the registry name (`"cbf-qp"`, `"fs-cbf-qp"`) and the label of figures and tables
    name: ClassVar[str]
    label: ClassVar[str]

    def constraints(self, t: Array, x: Array, env: Any = None) -> Polytope:
        """The feasible polytope `U_c(t, x)`: `A: (K + N_u, m)`."""
        return feasible_polytope(self.dynamics, self.cbfs, t, x, env)

    def barrier_values(self, t: Array, x: Array, env: Any = None) -> Array:
        """`h_k(t, x, env)` of every barrier member: `(K,)`."""
        return barrier_values(self.cbfs, self.dynamics, t, x, env)

    def barrier_mask(self, env: Any = None) -> Array:
        """Which barrier members are active: `(K,)` bool."""
        return barrier_mask(self.cbfs, env)

    def init(self, t: Array, x: Array, env: Any = None) -> FilterState:
        """The state before the first step (no computing: shapes only)."""
        x = jnp.asarray(x)
        dtype = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.result_type(float)
        P = jax.eval_shape(self.constraints, jnp.asarray(t, dtype), x.astype(dtype), env)
        return FilterState(
            u=jnp.zeros(self.dynamics.m, dtype),
            active=jnp.zeros(P.A.shape[0], dtype=bool),
            fs_active=jnp.asarray(False),
            basis=jnp.full(self.dynamics.m + 1, -1, jnp.int32),
            status=jnp.asarray(StepStatus.NOT_RUN, jnp.int32),
            steps=jnp.asarray(0, jnp.int32),
        )

    def step(
        self, state: FilterState, t: Array, x: Array, env: Any, u_ref: Array
    ) -> tuple[FilterResult, FilterState]:
        """One filtered step: `(FilterResult, next FilterState)`."""
        res, basis = self._solve(state, t, x, env, u_ref)
        nxt = FilterState(
            u=res.u,
            active=res.qp.active,
            fs_active=res.fs.fs_active,
            basis=basis,
            status=res.status,
            steps=state.steps + 1,
        )
        return res, nxt

    def __call__(self, t: Array, x: Array, env: Any, u_ref: Array) -> FilterResult:
        """A stateless step: `step(init(t, x, env), ...)`'s result."""
        return self.step(self.init(t, x, env), t, x, env, u_ref)[0]

    def _solve(
        self, state: FilterState, t: Array, x: Array, env: Any, u_ref: Array
    ) -> tuple[FilterResult, Array]:
        """The step's result and the LP basis to carry (`state.basis` when none is solved)."""
        raise NotImplementedError

    def _result(
        self,
        t: Array,
        x: Array,
        env: Any,
        u_ref: Array,
        qp: QPResult,
        P: Polytope,
        fs: FSInfo,
        mpc: MPCInfo | None = None,
    ) -> FilterResult:
        t = jnp.asarray(t, dtype=x.dtype)
        return FilterResult(
            u=qp.u,
            u_ref=u_ref,
            status=qp.status.astype(jnp.int32),
            qp=qp,
            polytope=P,
            fs=fs,
            h=self.barrier_values(t, x, env),
            h_mask=self.barrier_mask(env),
            mpc=MPCInfo.none(P.A.dtype) if mpc is None else mpc,
        )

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
    - `cbfs`: the HOCBF families, `K` rows each.
    - `warm_start`: start each step's QP on the previous step's active rows (default
      True; the same answers, fewer iterations; see :class:`FilterState`).
    """

    dynamics: AbstractDynamics
    cbfs: tuple[HOCBF, ...]
    warm_start: bool = eqx.field(static=True)
    name: ClassVar[str] = "cbf-qp"
    label: ClassVar[str] = "CBF-QP"

    def __init__(
        self, dynamics: AbstractDynamics, cbfs: Sequence[HOCBF], *, warm_start: bool = True
    ):
        self.dynamics, self.cbfs = _checked(dynamics, cbfs)
        self.warm_start = bool(warm_start)

    def _solve(
        self, state: FilterState, t: Array, x: Array, env: Any, u_ref: Array
    ) -> tuple[FilterResult, Array]:
        P = self.constraints(t, x, env)
        res = cbf_qp(P, u_ref, warm=state.active if self.warm_start else None)
        return self._result(t, x, env, u_ref, res, P, FSInfo.none(P.A.dtype)), state.basis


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
    `V`). The time derivative is the chain rule through everything `U_c` depends on,

    $$\dot V = \partial_t V + \nabla_x V \cdot (f(x) + g(x) u)
      + \langle \nabla_{\mathrm{env}} V, \dot{\mathrm{env}} \rangle,$$

    with $\nabla V$ from one reverse pass through the HOCBF rows and the estimator's own
    gradient (implicit differentiation for the ellipsoid, the optimal-basis system for the
    Chebyshev LP, the analytic facet formula for `exact`), and $\dot{\mathrm{env}}$ from
    `env_rate` (e.g. :meth:`fscbf.humans.Crowd.rate`: the humans' velocities and
    social-force accelerations). Without `env_rate` the scene is taken as frozen except for
    its explicit time dependence (constant-velocity agents).

    $\delta$ is free, so the FS row never makes the QP infeasible: the step is infeasible
    exactly when the HOCBF rows and the input bounds are. The QP is solved in
    $z = (u, \sqrt M \delta)$, whose objective $\|z - (u_{ref}, 0)\|^2$ takes the QP's
    identity path; its result is projected back onto the `N` rows of $U_c$
    (`FilterResult.qp`) and the FS row (`FilterResult.fs`).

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
    - `compute_radius`: also compute the signed Chebyshev radius of `U_c` each step (one
      LP; `FSInfo.chebyshev_radius`, NaN when off; default True; differentiable like
      :func:`~fscbf.chebyshev_ball`).
    - `fs_cbf`: a valid FS-CBF $\mathcal V_c(t, x, \mathrm{env})$ in place of the estimated
      volume (paper Theorem 1), e.g. the refined table of
      :func:`fscbf.reachability.refine` as a :class:`~fscbf.reachability.TableBarrier`: a
      one-member barrier, or a callable `V_c(t, x, env) -> ()`. Its row is
      $\dot{\mathcal V}_c \ge -\alpha_V (\mathcal V_c - \epsilon) + \delta$ (`barrier` must be
      `"linear"`), enforced whatever the sign of $\mathcal V_c$; the arguments `method` and
      `volume_options` are then unused and `FSInfo.volume` holds $\mathcal V_c$. Default
      None: the estimator's volume.

      Either way `V` comes from one :class:`AbstractVolumeSource`, `volume_source`
      (:class:`EstimatedVolume` or :class:`GivenVolume`); `method`, `volume_options` and
      `fs_cbf` read it back (`method` is `"fs_cbf"` for a given one).
    - `warm_start` (default True): start each step's QP on the previous step's active
      rows (+ the FS row) and, with `compute_radius`, the LP on its previous basis, and let
      that LP's ball replace the ellipsoid's phase I (one LP for both). `False` is the cold
      pipeline (phase I, a separate cold LP, cold QPs). Both give the same `u`, `V`,
      radius and statuses away from tolerance thresholds (tested to 1e-8 along crowd
      rollouts); active sets and certificates may differ on degenerate steps.
    """

    dynamics: AbstractDynamics
    cbfs: tuple[HOCBF, ...]
    alpha_v: float | Array = leaf_field()
    epsilon: float | Array = leaf_field()
    penalty: float | Array = leaf_field()
    env_rate: EnvRate | None
    barrier: str = eqx.field(static=True)
    compute_radius: bool = eqx.field(static=True)
    warm_start: bool = eqx.field(static=True)
    volume_source: AbstractVolumeSource
    name: ClassVar[str] = "fs-cbf-qp"
    label: ClassVar[str] = "FS-CBF-QP"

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
        compute_radius: bool = True,
        warm_start: bool = True,
        fs_cbf: AbstractBarrier | Callable[[Array, Array, Any], Array] | None = None,
    ):
        self.dynamics, self.cbfs = _checked(dynamics, cbfs)
        source = EstimatedVolume(method, volume_options) if fs_cbf is None else GivenVolume(fs_cbf)
        if not source.differentiable:
            usable = [n for n in METHODS if estimator(n).differentiable]
            raise ValueError(
                f"`method={source.name!r}` has a zero gradient, so the FS row would be blind; "
                f"use one of {usable}."
            )
        if source.signed and barrier != "linear":
            raise ValueError(
                f"`{source.name}` takes barrier='linear' (its values may be <= 0); got {barrier!r}."
            )
        source.check(self.dynamics)
        self.volume_source = source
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
        self.alpha_v = alpha_v
        self.epsilon = epsilon
        self.penalty = penalty
        self.barrier = barrier
        self.env_rate = env_rate
        self.compute_radius = compute_radius
        self.warm_start = bool(warm_start)

    @property
    def method(self) -> str:
        """The volume estimator's name (`"fs_cbf"` for a given FS-CBF)."""
        return self.volume_source.name

    @property
    def volume_options(self) -> tuple[tuple[str, Any], ...]:
        """The estimator's options as sorted `(name, value)` pairs (none for `fs_cbf`)."""
        src = self.volume_source
        return src.options if isinstance(src, EstimatedVolume) else ()

    @property
    def fs_cbf(self) -> AbstractBarrier | None:
        """The given FS-CBF, or None where the volume is estimated."""
        src = self.volume_source
        return src.barrier if isinstance(src, GivenVolume) else None

    def _volume(
        self, t: Array, x: Array, env: Any, basis: Array | None = None
    ) -> tuple[Array, tuple[Array, Polytope, ChebyshevBall | None]]:
        P = self.constraints(t, x, env)
        ball = None
        if basis is not None:  # one LP (warm-started on `basis`): the margin, and the
            # start of a source that takes it (the ellipsoid, in place of its phase I,
            # without gradient; the reported radius keeps its own)
            ball = chebyshev_ball(P, basis=basis)
        r = self.volume_source(P, At(self.dynamics, t, x, env), ball)
        return r.volume, (r.status, P, ball)

    def volume(self, t: Array, x: Array, env: Any = None) -> tuple[Array, Array]:
        """`V(t, x)` and its :class:`~fscbf.GeometryStatus`."""
        V, (status, _, _) = self._volume(t, x, env)
        return V, status

    def volume_rate(
        self, t: Array, x: Array, env: Any = None
    ) -> tuple[Array, Array, Array, Array, Polytope]:
        r"""The pieces of $\dot V = c + L_g V\, u$: returns `(V, status, c, L_gV: (m,), U_c)`
        with `c = dV/dt + grad_x V . f(x) + <grad_env V, env_rate>`."""
        return self._volume_rate(t, x, env)[:5]

    def _volume_rate(
        self, t: Array, x: Array, env: Any, basis: Array | None = None
    ) -> tuple[Array, Array, Array, Array, Polytope, ChebyshevBall | None]:
        t = jnp.asarray(t, dtype=x.dtype)
        V, pullback, (status, P, ball) = eqx.filter_vjp(
            lambda t_, x_, e_: self._volume(t_, x_, e_, basis), t, x, env, has_aux=True
        )
        gt, gx, genv = pullback(jnp.ones_like(V))
        drift = gt + jnp.sum(gx * self.dynamics.f(x))  # elementwise: no tiny dots on CPU
        if self.env_rate is not None and env is not None:
            drift = drift + _tree_dot(genv, self.env_rate(t, env, x))
        return V, status, drift, jnp.sum(gx[:, None] * self.dynamics.g(x), axis=0), P, ball

    def _solve(
        self, state: FilterState, t: Array, x: Array, env: Any, u_ref: Array
    ) -> tuple[FilterResult, Array]:
        # warm: one LP (from the previous basis) for the margin and the ellipsoid's start;
        # cold: the ellipsoid's own phase I and a separate cold LP for the margin
        basis = state.basis if (self.warm_start and self.compute_radius) else None
        V, vstatus, drift, lgv, P, ball = self._volume_rate(t, x, env, basis)
        if ball is None and self.compute_radius:
            ball = chebyshev_ball(P)
        dtype = P.A.dtype
        N, m = P.A.shape
        eps = jnp.asarray(self.epsilon, dtype=dtype)
        # a signed source's row (a given FS-CBF) acts at any sign; a volume's needs V > 0
        positive = True if self.volume_source.signed else V > 0
        ok = (vstatus == GeometryStatus.OK) & positive & jnp.isfinite(drift)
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
        warm = jnp.concatenate([state.active, state.fs_active[None]]) if self.warm_start else None
        lifted = cbf_qp(
            Q, jnp.concatenate([jnp.asarray(u_ref, dtype), jnp.zeros(1, dtype)]), warm=warm
        )
        u, delta = lifted.u[:m], lifted.u[m] / root_m
        qp = QPResult(
            u=u,
            status=lifted.status,
            active=lifted.active[:N],
            multipliers=lifted.multipliers[:N],
            conflict=lifted.conflict[:N],
            iterations=lifted.iterations,
        )
        # the slack makes the FS row always satisfiable, so the lifted QP can fail only by
        # round-off (float32: a steep FS row leaves the slack's column ~1e-4 of it, below
        # the QP's dependence threshold) or where the CBF rows conflict: then the step is
        # the CBF-QP's, without the FS row (counted by `Trajectory.fs_dropped`)
        retry = ok & (lifted.status != QPStatus.SOLVED)
        qp = jax.lax.cond(
            retry,
            lambda: cbf_qp(
                P, jnp.asarray(u_ref, dtype), warm=state.active if self.warm_start else None
            ),
            lambda: qp,
        )
        ok = ok & ~retry
        u, delta = qp.u, jnp.where(ok, delta, 0.0)
        nan = jnp.asarray(jnp.nan, dtype)
        fs = FSInfo(
            volume=V,
            h_v=jnp.where(ok, h, nan),
            dh_v=jnp.where(ok, scale * (drift + jnp.sum(lgv * u)), nan),
            slack=jnp.where(ok, delta, 0.0),
            volume_status=vstatus.astype(jnp.int32),
            fs_row=ok,
            fs_active=lifted.active[N] & ok,
            fs_multiplier=jnp.where(ok, lifted.multipliers[N], 0.0),
            chebyshev_radius=nan if ball is None else ball.radius,
        )
        basis = state.basis if ball is None else ball.basis
        return self._result(t, x, env, u_ref, qp, P, fs), basis


#: the filters by registry name; the one spelling used by studies, CLI and figures
CONTROLLERS: dict[str, type[AbstractFilter]] = {c.name: c for c in (CBFQP, FSCBFQP)}


#: the paper's two filters, the studies' default pair (`--controller both`)
PAPER_FILTERS = ("cbf-qp", "fs-cbf-qp")


def controller_names(names: str | Sequence[str]) -> tuple[str, ...]:
    """Registry names from a sequence or a comma-separated string (`"cbf-qp,cbf-mpc"`),
    each once: a `ValueError` names an unknown or repeated one, or an empty list."""
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    out = tuple(names)
    if not out:
        raise ValueError(f"name at least one filter of {sorted(CONTROLLERS)}.")
    for name in out:
        controller_class(name)
    if len(set(out)) != len(out):
        raise ValueError(f"a filter is named twice: {list(out)}.")
    return out


def controller_class(name: str) -> type[AbstractFilter]:
    """The filter class registered as `name` (`"cbf-qp"`, `"fs-cbf-qp"`)."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ValueError(
            f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}."
        ) from None
