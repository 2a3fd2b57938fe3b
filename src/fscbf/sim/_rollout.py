r"""Closed-loop simulation: nominal controller -> safety filter -> dynamics, as a `lax.scan`.

Each step at time $t_k = t_0 + k\,\Delta t$:

1. `u_ref = nominal(t_k, x_k, env_k)`;
2. `res, state = controller.step(state, t_k, x_k, env_k, u_ref)` (the filter protocol of
   :mod:`fscbf.controllers`; the filter state rides in the scan's carry);
3. the command: `res.u` when the step solved, else the `on_infeasible` policy's;
4. explicit Euler: $x_{k+1} = x_k + \Delta t\,(f(x_k) + g(x_k) u_k)$;
5. `env_{k+1} = env_step(t_k, env_k, x_k, u_k, dt)` (humans move; default: unchanged).

Infeasible-step policies (a step whose filter does not return `SOLVED`), defined once by
:class:`Fallback` (the ROS filter node applies the same one):

- `"stop"` (default): freeze at the first failed step: its status is recorded, the state
  and scene are held, later steps read `StepStatus.NOT_RUN`;
- `"brake"`: apply `dynamics.brake(x, dt)` (rest for velocity inputs, full deceleration
  for acceleration inputs) and go on;
- `"hold"`: re-apply the last command the filter solved for (the authors' prototype);
  before the filter has solved once, brake. A rollout holds for as long as it takes
  (`Fallback.hold_timeout = inf`);
- `"relax"`: apply the least-violating command (:func:`relaxed_command`): the QP over
  the step's `U_c` with one shared, penalised slack on its barrier rows and the input
  bounds kept, so the rollout goes on through infeasible steps, differentiably (gain
  tuning, :mod:`fscbf.tune`). The step's status still says it failed. Simulation only:
  the ROS 2 node and the studies' scenarios offer `"brake"` and `"hold"`.

A non-finite robot state always stops the rollout (status `BAD_INPUT`); a `BAD_INPUT` step
from the scene or the nominal controller follows the policy like any failed step. What was
applied is recorded per step (`Trajectory.applied`, an :class:`Applied`). The paper's metric, the
time at which the filter first fails, is :attr:`Trajectory.run_time`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._leaves import leaf
from ..controllers import NOT_COMPUTED, FSInfo, MPCInfo, StepStatus
from ..polytope import Polytope, input_polytope
from ..qp import QPStatus, solve_qp

__all__ = [
    "POLICIES",
    "RELAX_PENALTY",
    "Applied",
    "Fallback",
    "Trajectory",
    "relaxed_command",
    "rollout",
]

#: the infeasible-step policies of :func:`rollout`
POLICIES = ("stop", "brake", "hold", "relax")
#: the default weight of the shared slack in `"relax"`'s QP (:func:`relaxed_command`), the
#: FS-CBF-QP's default penalty on its own slack
RELAX_PENALTY = 1000.0

EnvStep = Callable[[Array, Any, Array, Array, Array], Any]
Nominal = Callable[[Array, Array, Any], Array]


class Applied(enum.IntEnum):
    """Which command moved the robot at a step (stored as `int32`)."""

    #: the filter's `u` (the step solved)
    FILTER = 0
    #: the brake command (policy `"brake"`, or `"hold"` before any command)
    BRAKE = 1
    #: the last applied command again (policy `"hold"`)
    HOLD = 2
    #: nothing: the rollout was stopped (policy `"stop"`, or a non-finite state)
    NONE = 3
    #: the least-violating command of the relaxed QP (policy `"relax"`)
    RELAXED = 4


def relaxed_command(
    P: Polytope, u_ref: Array, num_barrier_rows: int, penalty: float | Array = RELAX_PENALTY
) -> tuple[Array, Array, Array]:
    r"""The least-violating command of an infeasible step (policy `"relax"`):

    $$\min_{u, s}\ \lVert u - u_{ref} \rVert^2 + \rho s^2 \quad\text{s.t.}\quad
    a_i u \le b_i + s\ (\text{barrier rows}),\ a_j u \le b_j\ (\text{input bounds}),
    \ s \ge 0,$$

    one slack shared by the barrier rows, so that the worst violation is what is paid for.
    It is feasible whenever the input bounds are. `P: A (N, m)` is the step's `U_c`,
    barrier rows first (its first `num_barrier_rows`, static), then the input bounds;
    `u_ref: (m,)`; `penalty` $\rho > 0$.

    **Returns:** `(u: (m,), s: (), ok: ())`: the command, the slack (how far the barrier
    rows are violated, in their own units) and whether the relaxed QP solved.
    Differentiable through its final active set (:func:`fscbf.solve_qp`)."""
    A, b, mask = P.A, P.b, P.mask
    n, m = A.shape
    dtype = A.dtype
    col = jnp.where(jnp.arange(n) < num_barrier_rows, -1.0, 0.0).astype(dtype)
    lifted = Polytope(
        jnp.concatenate(
            [jnp.concatenate([A, col[:, None]], 1), -jnp.eye(1, m + 1, m, dtype=dtype)]
        ),
        jnp.concatenate([b, jnp.zeros(1, dtype)]),
        jnp.concatenate([mask, jnp.ones(1, bool)]),
    )
    H = jnp.diag(jnp.concatenate([jnp.ones(m, dtype), jnp.full(1, penalty, dtype)]))
    c = jnp.concatenate([-u_ref.astype(dtype), jnp.zeros(1, dtype)])
    qp = solve_qp(H, c, lifted)
    return qp.u[:m], qp.u[m], qp.status == QPStatus.SOLVED


@dataclasses.dataclass(frozen=True)
class Fallback:
    """What a step whose filter did not solve applies: the `on_infeasible` policies, the
    one definition for :func:`rollout` and the ROS 2 filter node
    (:class:`fscbf.ros2.CommandFilter`).

    - `"stop"`: nothing (:attr:`Applied.NONE`; the host stops the robot);
    - `"brake"`: the brake command (:attr:`Applied.BRAKE`), the dynamics'
      `brake(x, dt)` (:meth:`fscbf.dynamics.AbstractDynamics.brake`; the dynamic
      unicycle's is `a = -v / dt` within the input bounds, no turning);
    - `"hold"`: the last command the filter solved (:attr:`Applied.HOLD`) while it is at
      most `hold_timeout` seconds old; before the filter has solved once, and after
      `hold_timeout`, the brake command;
    - `"relax"`: the relaxed QP's command (:attr:`Applied.RELAXED`,
      :func:`relaxed_command`), or the brake command where that QP did not solve.

    **Arguments:**

    - `policy`: one of :data:`POLICIES`.
    - `hold_timeout`: how long (s) `"hold"` may re-apply a solved command (default `inf`:
      a rollout holds for ever; the ROS node holds for `cmd_timeout`, as long as it would
      follow a nominal command, then brakes).

    The methods take arrays or Python scalars, traced (under `jit`) or not; `xp` is the
    array namespace of the selection (`jax.numpy`, or `numpy` for a host's own float64
    arithmetic).
    """

    policy: str = "stop"
    hold_timeout: float = math.inf

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"`on_infeasible` must be one of {POLICIES}; got {self.policy!r}.")
        if not self.hold_timeout > 0:
            raise ValueError(f"`hold_timeout` must be > 0 (s); got {self.hold_timeout!r}.")

    def _can_hold(self, has_held: Any, age: Any, xp: Any) -> Any:
        if self.policy != "hold":
            return False
        if math.isinf(self.hold_timeout):
            return has_held
        return xp.logical_and(has_held, xp.asarray(age) <= self.hold_timeout)

    def choose(
        self, ok: Any, has_held: Any, age: Any = 0.0, *, relaxed_ok: Any = None, xp: Any = jnp
    ) -> Any:
        """Which command a step applies, an :class:`Applied` code: `FILTER` where `ok`
        (the step solved), else by the policy. `has_held`: whether a solved command is
        remembered; `age`: how long ago it was solved (s); `relaxed_ok` (policy `"relax"`,
        required there): whether the relaxed QP solved."""
        if self.policy == "stop":
            return xp.where(ok, Applied.FILTER, Applied.NONE)
        if self.policy == "relax":
            if relaxed_ok is None:
                raise ValueError(
                    "policy 'relax' needs the relaxed QP's outcome (`relaxed_ok`); it is a "
                    "rollout's policy (fscbf.rollout), not a host's."
                )
            return xp.where(
                ok, Applied.FILTER, xp.where(relaxed_ok, Applied.RELAXED, Applied.BRAKE)
            )
        why = xp.where(self._can_hold(has_held, age, xp), Applied.HOLD, Applied.BRAKE)
        return xp.where(ok, Applied.FILTER, why)

    def command(
        self,
        ok: Any,
        u: Any,
        brake: Any,
        held: Any,
        has_held: Any,
        age: Any = 0.0,
        *,
        relaxed: Any = None,
        relaxed_ok: Any = None,
        xp: Any = jnp,
    ) -> tuple[Any, Any]:
        """`(u_cmd, applied)`: the filter's `u: (m,)` where `ok`, else the policy's
        command, `brake: (m,)` or the `held: (m,)` solved command (see :meth:`choose`);
        under `"stop"` the command is `u` (the host applies nothing). Under `"relax"`, the
        relaxed QP's command `relaxed: (m,)` where it solved (`relaxed_ok`), else `brake`
        (both required there)."""
        how = self.choose(ok, has_held, age, relaxed_ok=relaxed_ok, xp=xp)
        if self.policy == "stop":
            return u, how
        if self.policy == "relax":
            return xp.where(ok, u, xp.where(relaxed_ok, relaxed, brake)), how
        can_hold = self._can_hold(has_held, age, xp)
        fallback = brake if can_hold is False else xp.where(can_hold, held, brake)
        return xp.where(ok, u, fallback), how


class Trajectory(eqx.Module):
    """A recorded rollout of `T` steps (unbatched shapes; a vmapped rollout adds a leading
    axis). Its leaves have the same shapes whichever filter ran, so trajectories of
    different controllers stack and compare leaf by leaf.

    - `t: (T+1,)`, `x: (T+1, n)` times and states (held after a stop);
    - `u: (T, m)` the filter's controls (NaN after a stop), `u_applied: (T, m)` the
      commands that moved the robot (NaN where nothing was applied), `u_ref: (T, m)` the
      nominal controls;
    - `status: (T,)` int32 :class:`~fscbf.StepStatus` per step (`NOT_RUN` after a stop);
    - `applied: (T,)` int32 :class:`Applied` per step;
    - `h: (T+1, K)` barrier values, `h_mask: (T+1, K)` which were active (all `False` after
      a stop);
    - `num_rows: (T,)` live rows of the polytope, `num_active: (T,)` rows active in the QP
      (0 after a stop);
    - `min_slack: (T,)` `min_i (b_i - a_i u)` over live rows (>= 0 when `u` is feasible;
      NaN after a stop);
    - `fs`: the :class:`~fscbf.FSInfo` per step (every field `(T,)`; NaN / `False` /
      `NOT_COMPUTED` for a filter without an FS row and after a stop);
    - `mpc`: the :class:`~fscbf.MPCInfo` per step (every field `(T,)`; NaN /
      `NOT_COMPUTED` for a filter without a horizon and after a stop);
    - `A: (T, N, m)`, `b: (T, N)`, `mask: (T, N)` the polytopes, when recorded, else `None`;
    - `env`: the scene at every step (leaves stacked `(T+1, ...)`) when recorded, else `None`;
    - `dt: ()` the step.
    """

    t: Array
    x: Array
    u: Array
    u_applied: Array
    u_ref: Array
    status: Array
    applied: Array
    h: Array
    h_mask: Array
    num_rows: Array
    num_active: Array
    min_slack: Array
    fs: FSInfo
    mpc: MPCInfo
    dt: Array
    A: Array | None = None
    b: Array | None = None
    mask: Array | None = None
    env: Any = None

    @property
    def solved(self) -> Array:
        """`(T,)` bool, steps whose filter solved."""
        return self.status == StepStatus.SOLVED

    @property
    def steps_run(self) -> Array:
        """Number of leading solved steps (int)."""
        return jnp.sum(jnp.cumprod(self.solved, axis=-1), axis=-1)

    @property
    def fs_dropped(self) -> Array:
        """Steps that solved *without* their feasible-space row: the FS-CBF-QP could not
        measure `U_c` (volume status not OK, e.g. `NOT_CONVERGED`), so the step was a
        plain CBF-QP step (int; 0 for a filter without an FS row). :func:`rollout` warns
        once when an eager rollout has any."""
        has_fs = self.fs.volume_status != NOT_COMPUTED
        return jnp.sum(self.solved & has_fs & ~self.fs.fs_row, axis=-1)

    @property
    def run_time(self) -> Array:
        """`steps_run * dt`: the time of the first failed step, or the simulated time when
        none failed (paper Table 1's T, clipped to the horizon by the caller), seconds."""
        return self.steps_run * self.dt


def _check_args(
    dt: Any, steps: Any, on_infeasible: Any, checkpoint: Any = None, relax_penalty: Any = 1.0
) -> None:
    if not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"`steps` must be a positive int; got {steps!r}.")
    if checkpoint is not None and (
        isinstance(checkpoint, bool)
        or not isinstance(checkpoint, int | np.integer)
        or not 1 <= checkpoint <= steps
    ):
        raise ValueError(
            f"`checkpoint` must be None or an int of steps per rematerialised block, "
            f"1 <= checkpoint <= steps ({steps}); got {checkpoint!r}."
        )
    if not isinstance(dt, jax.core.Tracer):
        dt_np = np.asarray(dt)
        if dt_np.shape != () or not np.isfinite(dt_np) or dt_np <= 0:
            raise ValueError(f"`dt` must be a positive finite scalar; got {dt!r}.")
    if on_infeasible not in POLICIES:
        raise ValueError(f"`on_infeasible` must be one of {POLICIES}; got {on_infeasible!r}.")
    if not isinstance(relax_penalty, jax.core.Tracer) and not np.all(np.asarray(relax_penalty) > 0):
        raise ValueError(f"`relax_penalty` must be > 0; got {relax_penalty!r}.")


def rollout(
    controller: Any,
    nominal: Nominal,
    x0: Array,
    *,
    dt: float | Array,
    steps: int,
    env: Any = None,
    env_step: EnvStep | None = None,
    t0: float | Array = 0.0,
    on_infeasible: str = "stop",
    record_polytope: bool = False,
    record_env: bool = False,
    checkpoint: int | None = None,
    relax_penalty: float | Array = RELAX_PENALTY,
) -> Trajectory:
    """Simulate `steps` closed-loop Euler steps from `x0`.

    **Arguments:**

    - `controller`: a filter (:class:`~fscbf.CBFQP`, :class:`~fscbf.FSCBFQP`, or anything
      with the filter protocol of :mod:`fscbf.controllers`). Its `dynamics` integrates the
      state; its `init`/`step` state is carried through the scan.
    - `nominal`: `nominal(t, x, env) -> u_ref: (m,)`.
    - `x0: (n,)` initial state; `dt > 0` step (s); `steps` (static int).
    - `env`: the scene pytree (or `None`); `env_step(t, env, x, u, dt) -> env` advances it.
    - `on_infeasible`: `"stop"` (default), `"brake"`, `"hold"` or `"relax"` (module
      docstring); `relax_penalty`: the slack's weight of `"relax"` (:func:`relaxed_command`).
    - `record_polytope`: also return every step's `A, b, mask` (memory `T * N * m`).
    - `record_env`: also return the scene at every step (e.g. the humans' positions).
    - `checkpoint`: rematerialisation for reverse mode (`jax.grad` of a function of the
      trajectory), which otherwise keeps every step's intermediates (memory ~ `T` times
      one step's residuals). `1`: `jax.checkpoint` per step, only the carry (state, scene,
      filter state) is stored per step and each step is recomputed once on the way back;
      `k > 1`: blocks of `k` steps, carries stored at block boundaries (`T / k`) and one
      block's residuals at a time (`k ~ sqrt(T)` balances the two). Either costs about
      one more forward pass; values and gradients are the same up to round-off (XLA
      fuses the recomputed steps differently). Default None.

    **Returns:** a :class:`Trajectory`. jit-compiled; `jax.vmap` it over `x0`, gains, ...
    for sweeps. Eager inputs are checked first (`dt`, `steps`, `on_infeasible`, `x0` shape
    and finiteness, each HOCBF's relative degree; the last two only where `x0`, the scene
    and the barriers' parameters are concrete, not traced by an outer `jit`, `grad` or
    `vmap`).

    **Gradients:** differentiable in forward and reverse mode with respect to `x0`, `dt`,
    `t0`, the scene and every array leaf of the controller and the nominal controller
    (gains, radii, positions, bounds): the QPs and volumes differentiate through their
    final active sets (see :func:`fscbf.solve_qp`); a step that did not solve contributes
    no gradient through its `u` (under `"stop"` the held state then depends on the
    earlier steps only).
    """
    _check_args(dt, steps, on_infeasible, checkpoint, relax_penalty)
    # a Python `dt` or `t0` would be static to the compiled rollout: one program per value
    dt, t0 = leaf(dt), leaf(t0)
    x0 = jnp.asarray(x0)
    if not (_has_tracer(x0) or _has_tracer(env)):
        # the eager checks, even inside an outer `jit` (whose constants are traced unless
        # evaluated now); skipped where they would need a traced value of the controller
        # (a traced radius: checked wherever it is concrete), never for traced gains
        try:
            with jax.ensure_compile_time_eval():
                controller.check(t0, x0, env)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            pass
    tr = _rollout(
        controller,
        nominal,
        x0,
        dt,
        env,
        env_step,
        t0,
        steps,
        on_infeasible,
        record_polytope,
        record_env,
        checkpoint,
        leaf(relax_penalty),
    )
    if not _has_tracer(tr.fs.fs_row):
        _warn_dropped(controller, tr)
    return tr


_WARNED: set[tuple[str, str]] = set()


def _warn_dropped(controller: Any, tr: Trajectory) -> None:
    """Warn once per (method, dtype) when steps solved without their FS row."""
    n = int(np.max(np.asarray(tr.fs_dropped)))
    given = getattr(controller, "fs_cbf", None) is not None
    key = ("fs_cbf" if given else str(getattr(controller, "method", "")), str(tr.x.dtype))
    if n and key not in _WARNED:
        _WARNED.add(key)
        if given:
            why = (
                "the given `fs_cbf` was not finite there, or the QP with its row failed where "
                "the CBF rows conflict"
            )
            advice = "."
        else:
            why = f"the `{key[0]}` volume in {key[1]} was not OK, see Trajectory.fs.volume_status"
            # advice names the other methods only, and float64 only where it is not on
            others = " or ".join(f"'{m}'" for m in ("chebyshev", "exact") if m != key[0])
            advice = (
                f"; in float32 prefer {others}, or enable float64." if key[1] == "float32" else "."
            )
        warnings.warn(
            f"{type(controller).__name__}: {n} step(s) solved without the feasible-space "
            f"row ({why}); those steps were plain CBF-QP steps. Count them with "
            f"Trajectory.fs_dropped{advice}",
            RuntimeWarning,
            stacklevel=3,
        )


def _has_tracer(tree: Any) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def _blank_unless(flag: Array, tree: Any) -> Any:
    """`tree` where `flag`, else blank: NaN floats, `False` bools, `NOT_COMPUTED` ints."""

    def blank(v: Array) -> Array:
        if jnp.issubdtype(v.dtype, jnp.floating):
            return jnp.where(flag, v, jnp.nan)
        if v.dtype == jnp.bool_:
            return v & flag
        return jnp.where(flag, v, NOT_COMPUTED).astype(v.dtype)

    return jax.tree_util.tree_map(blank, tree)


@eqx.filter_jit
def _rollout(
    controller: Any,
    nominal: Nominal,
    x0: Array,
    dt: Any,
    env: Any,
    env_step: EnvStep | None,
    t0: Any,
    steps: int,
    on_infeasible: str,
    record_polytope: bool,
    record_env: bool,
    checkpoint: int | None = None,
    relax_penalty: Any = RELAX_PENALTY,
) -> Trajectory:
    dyn = controller.dynamics
    dtype = x0.dtype if jnp.issubdtype(x0.dtype, jnp.floating) else jnp.result_type(float)
    x0 = x0.astype(dtype)
    dt = jnp.asarray(dt, dtype=dtype)
    t0 = jnp.asarray(t0, dtype=dtype)
    stop, relax = on_infeasible == "stop", on_infeasible == "relax"
    fallback = Fallback(on_infeasible)
    if relax:  # the barrier rows of U_c come first, then the input bounds'
        n_rows = controller.init(t0, x0, env).active.shape[0]
        k_rows = n_rows - input_polytope(dyn.input_set).A.shape[0]

    def step(carry: tuple, k: Array) -> tuple[tuple, dict]:
        x, env_k, state, u_last, has_last, running = carry
        t = t0 + k * dt
        u_ref = nominal(t, x, env_k)
        res, state_next = controller.step(state, t, x, env_k, u_ref)
        finite = jnp.all(jnp.isfinite(x))
        status = jnp.where(finite, res.status, StepStatus.BAD_INPUT).astype(jnp.int32)
        ok = status == StepStatus.SOLVED
        if stop:
            move, u_cmd, how = running & ok, res.u, jnp.asarray(Applied.FILTER)
        elif relax:
            brake = dyn.brake(x, dt).astype(dtype)
            move = running & finite
            u_rel, _, solved = relaxed_command(res.polytope, u_ref, k_rows, relax_penalty)
            u_cmd, how = fallback.command(
                ok, res.u, brake, u_last, has_last, relaxed=u_rel, relaxed_ok=solved
            )
        else:
            brake = dyn.brake(x, dt).astype(dtype)
            move = running & finite
            u_cmd, how = fallback.command(ok, res.u, brake, u_last, has_last)
        u_cmd = u_cmd.astype(dtype)
        x_next = jnp.where(move, x + dt * dyn(x, u_cmd), x).astype(dtype)
        env_next = env_k if env_step is None else env_step(t, env_k, x, u_cmd, dt)
        env_next = jax.tree_util.tree_map(
            lambda a, b: jnp.where(move, a, b).astype(b.dtype), env_next, env_k
        )
        # after a stop the held state meets a scene extrapolated in time: nothing of the
        # filter's is recorded (NaN, False, 0, NOT_COMPUTED)
        rec = {
            "u": jnp.where(running, res.u, jnp.nan),
            "u_applied": jnp.where(move, u_cmd, jnp.nan),
            "u_ref": u_ref,
            "status": jnp.where(running, status, StepStatus.NOT_RUN).astype(jnp.int32),
            "applied": jnp.where(move, how, Applied.NONE).astype(jnp.int32),
            "h": res.h,
            "h_mask": res.h_mask & running,
            "num_rows": jnp.where(running, res.num_rows, 0),
            "num_active": jnp.where(running, res.num_active, 0),
            "min_slack": jnp.where(running, res.min_slack, jnp.nan),
            "fs": _blank_unless(running, res.fs),
            "mpc": _blank_unless(running, res.mpc),
            "x_next": x_next,
        }
        if record_polytope:
            P = res.polytope
            rec.update(A=P.A, b=P.b, mask=P.mask)
        if record_env:
            rec["env"] = env_k
        # the state is always threaded (a fallback step is still a step of the filter), in
        # the carry's dtypes; "hold" remembers the filter's commands only, so it never
        # re-applies a brake computed at an earlier state
        state_next = jax.tree_util.tree_map(lambda n, o: n.astype(o.dtype), state_next, state)
        took = move & ok
        carry_next = (
            x_next,
            env_next,
            state_next,
            jnp.where(took, u_cmd, u_last),
            has_last | took,
            running & (ok if stop else finite),
        )
        return carry_next, rec

    state0 = controller.init(t0, x0, env)
    carry0 = (
        x0,
        env,
        state0,
        jnp.zeros(dyn.m, dtype),
        jnp.asarray(False),
        jnp.asarray(True),
    )
    (x_T, env_T, _, _, _, running_T), rec = _scan(
        step, carry0, jnp.arange(steps, dtype=dtype), checkpoint
    )
    t_T = t0 + steps * dt
    xs = jnp.concatenate([x0[None], rec["x_next"]])
    h_T = controller.barrier_values(t_T, x_T, env_T)[None]
    hm_T = (controller.barrier_mask(env_T) & running_T)[None]
    return Trajectory(
        t=t0 + dt * jnp.arange(steps + 1, dtype=dtype),
        x=xs,
        u=rec["u"],
        u_applied=rec["u_applied"],
        u_ref=rec["u_ref"],
        status=rec["status"],
        applied=rec["applied"],
        h=jnp.concatenate([rec["h"], h_T]),
        h_mask=jnp.concatenate([rec["h_mask"], hm_T]),
        num_rows=rec["num_rows"],
        num_active=rec["num_active"],
        min_slack=rec["min_slack"],
        fs=rec["fs"],
        mpc=rec["mpc"],
        dt=dt,
        A=rec.get("A"),
        b=rec.get("b"),
        mask=rec.get("mask"),
        env=None
        if not record_env
        else jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), rec["env"], env_T),
    )


def _scan(step: Callable, carry: Any, ks: Array, block: int | None) -> tuple[Any, Any]:
    """`lax.scan(step, carry, ks)`, rematerialised in blocks of `block` steps for reverse
    mode (see :func:`rollout`'s `checkpoint`)."""
    if block is None:
        return jax.lax.scan(step, carry, ks)
    if block == 1:
        return jax.lax.scan(jax.checkpoint(step, prevent_cse=False), carry, ks)
    nb, rem = divmod(ks.shape[0], block)

    def run(c: Any, kb: Array) -> tuple[Any, Any]:
        return jax.lax.scan(step, c, kb)

    carry, rec = jax.lax.scan(
        jax.checkpoint(run, prevent_cse=False), carry, ks[: nb * block].reshape(nb, block)
    )
    rec = jax.tree_util.tree_map(lambda a: a.reshape(nb * block, *a.shape[2:]), rec)
    if rem:
        carry, tail = jax.checkpoint(run, prevent_cse=False)(carry, ks[nb * block :])
        rec = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), rec, tail)
    return carry, rec
