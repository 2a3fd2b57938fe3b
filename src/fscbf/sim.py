r"""Closed-loop simulation: nominal controller -> safety filter -> dynamics, as a `lax.scan`.

Each step at time $t_k = t_0 + k\,\Delta t$:

1. `u_ref = nominal(t_k, x_k, env_k)`;
2. `res = controller(t_k, x_k, env_k, u_ref)` (e.g. the CBF-QP);
3. explicit Euler: $x_{k+1} = x_k + \Delta t\,(f(x_k) + g(x_k) u_k)$;
4. `env_{k+1} = env_step(t_k, env_k, x_k, u_k, dt)` (humans move; default: unchanged).

With `stop_on_infeasible=True` the rollout freezes at the first step whose filter does
not return `SOLVED` (infeasible, not converged, bad input or a non-finite state): that
step's status is recorded, the state is held, and later steps are marked not run
(`status == NOT_RUN`). The paper's metric, the time at which the CBF-QP first fails,
is :attr:`Trajectory.run_time`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .qp import QPStatus

__all__ = ["NOT_RUN", "Trajectory", "rollout"]

#: status recorded for steps after the rollout stopped
NOT_RUN = -1

EnvStep = Callable[[Array, Any, Array, Array, Array], Any]
Nominal = Callable[[Array, Array, Any], Array]


class Trajectory(eqx.Module):
    """A recorded rollout of `T` steps (unbatched shapes; a vmapped rollout adds a leading axis).

    - `t: (T+1,)`, `x: (T+1, n)` times and states (held after a stop);
    - `u: (T, m)`, `u_ref: (T, m)` filtered and nominal controls;
    - `status: (T,)` int32 :class:`~fscbf.QPStatus` per step, `NOT_RUN` after a stop;
    - `h: (T+1, K)` barrier values, `h_mask: (T+1, K)` which were active (all `False`
      after a stop);
    - `num_rows: (T,)` live rows of the polytope, `num_active: (T,)` rows active in the QP;
    - `margin: (T,)` `min_i (b_i - a_i u)` over live rows (>= 0 when `u` is feasible);
    - `A: (T, N, m)`, `b: (T, N)`, `mask: (T, N)` the polytopes, when recorded, else `None`;
    - `env`: the scene at every step (leaves stacked `(T+1, ...)`) when recorded, else `None`;
    - `fs`: the FS-CBF-QP's :class:`~fscbf.FSInfo` per step (every field `(T,)`: volume,
      `h_v`, slack, ...; NaN after a stop) when the controller returns one, else `None`;
    - `dt: ()` the step.
    """

    t: Array
    x: Array
    u: Array
    u_ref: Array
    status: Array
    h: Array
    h_mask: Array
    num_rows: Array
    num_active: Array
    margin: Array
    dt: Array
    A: Array | None = None
    b: Array | None = None
    mask: Array | None = None
    fs: Any = None
    env: Any = None

    @property
    def solved(self) -> Array:
        """`(T,)` bool, steps whose filter solved and were applied."""
        return self.status == QPStatus.SOLVED

    @property
    def steps_run(self) -> Array:
        """Number of leading solved steps (int)."""
        return jnp.sum(jnp.cumprod(self.solved, axis=-1), axis=-1)

    @property
    def run_time(self) -> Array:
        """`min(horizon, time of the first failed step)` (paper Table 1's T), seconds."""
        return self.steps_run * self.dt


def _check_args(dt: Any, steps: Any) -> None:
    if not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"`steps` must be a positive int; got {steps!r}.")
    if not isinstance(dt, jax.core.Tracer):
        dt_np = np.asarray(dt)
        if dt_np.shape != () or not np.isfinite(dt_np) or dt_np <= 0:
            raise ValueError(f"`dt` must be a positive finite scalar; got {dt!r}.")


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
    stop_on_infeasible: bool = True,
    record_polytope: bool = False,
    record_env: bool = False,
) -> Trajectory:
    """Simulate `steps` closed-loop Euler steps from `x0`.

    **Arguments:**

    - `controller`: e.g. :class:`~fscbf.CBFQP`; `controller(t, x, env, u_ref)` returns a
      :class:`~fscbf.FilterResult`. Its `dynamics` integrates the state.
    - `nominal`: `nominal(t, x, env) -> u_ref: (m,)`.
    - `x0: (n,)` initial state; `dt > 0` step (s); `steps` (static int).
    - `env`: the scene pytree (or `None`); `env_step(t, env, x, u, dt) -> env` advances it.
    - `stop_on_infeasible`: freeze at the first failed step (default), else apply `u` anyway.
    - `record_polytope`: also return every step's `A, b, mask` (memory `T * N * m`).
    - `record_env`: also return the scene at every step (e.g. the humans' positions).

    **Returns:** a :class:`Trajectory`. jit-compiled; `jax.vmap` it over `x0`, gains, ...
    for sweeps. Eager inputs are checked first (`dt`, `steps`, `x0` shape and finiteness,
    each HOCBF's relative degree).
    """
    _check_args(dt, steps)
    x0 = jnp.asarray(x0)
    if not isinstance(x0, jax.core.Tracer) and not _has_tracer(env):
        controller.check(t0, x0, env)
    return _rollout(
        controller,
        nominal,
        x0,
        dt,
        env,
        env_step,
        t0,
        steps,
        stop_on_infeasible,
        record_polytope,
        record_env,
    )


def _has_tracer(tree: Any) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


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
    stop_on_infeasible: bool,
    record_polytope: bool,
    record_env: bool,
) -> Trajectory:
    dyn = controller.dynamics
    dtype = x0.dtype if jnp.issubdtype(x0.dtype, jnp.floating) else jnp.result_type(float)
    x0 = x0.astype(dtype)
    dt = jnp.asarray(dt, dtype=dtype)
    t0 = jnp.asarray(t0, dtype=dtype)

    def step(carry: tuple, k: Array) -> tuple[tuple, dict]:
        x, env_k, running = carry
        t = t0 + k * dt
        u_ref = nominal(t, x, env_k)
        res = controller(t, x, env_k, u_ref)
        finite = jnp.all(jnp.isfinite(x))
        status = jnp.where(finite, res.status, QPStatus.BAD_INPUT).astype(jnp.int32)
        ok = status == QPStatus.SOLVED
        apply = running & (ok | (not stop_on_infeasible))
        x_next = jnp.where(apply, x + dt * dyn(x, res.u), x)
        env_next = env_k if env_step is None else env_step(t, env_k, x, res.u, dt)
        env_next = jax.tree_util.tree_map(lambda a, b: jnp.where(apply, a, b), env_next, env_k)
        P = res.polytope
        resid = jnp.where(P.mask, P.b - P.A @ res.u, jnp.inf)
        rec = {
            "u": res.u,
            "u_ref": u_ref,
            "status": jnp.where(running, status, NOT_RUN).astype(jnp.int32),
            "h": controller.barrier_values(t, x, env_k),
            # after a stop the held state meets a scene extrapolated in time: not recorded
            "h_mask": controller.barrier_mask(env_k) & running,
            "num_rows": jnp.sum(P.mask).astype(jnp.int32),
            "num_active": jnp.sum(res.qp.active).astype(jnp.int32),
            "margin": jnp.min(resid),
            "x_next": x_next,
        }
        if record_polytope:
            rec.update(A=P.A, b=P.b, mask=P.mask)
        if res.fs is not None:
            # like h: after a stop the held state meets an extrapolated scene -> NaN
            rec["fs"] = jax.tree_util.tree_map(
                lambda v: (
                    jnp.where(running, v, jnp.nan) if jnp.issubdtype(v.dtype, jnp.floating) else v
                ),
                res.fs,
            )
        if record_env:
            rec["env"] = env_k
        running_next = running & (ok | (not stop_on_infeasible))
        return (x_next, env_next, running_next), rec

    (x_T, env_T, running_T), rec = jax.lax.scan(
        step, (x0, env, jnp.asarray(True)), jnp.arange(steps, dtype=dtype)
    )
    t_T = t0 + steps * dt
    xs = jnp.concatenate([x0[None], rec["x_next"]])
    h_T = controller.barrier_values(t_T, x_T, env_T)[None]
    hm_T = (controller.barrier_mask(env_T) & running_T)[None]
    return Trajectory(
        t=t0 + dt * jnp.arange(steps + 1, dtype=dtype),
        x=xs,
        u=rec["u"],
        u_ref=rec["u_ref"],
        status=rec["status"],
        h=jnp.concatenate([rec["h"], h_T]),
        h_mask=jnp.concatenate([rec["h_mask"], hm_T]),
        num_rows=rec["num_rows"],
        num_active=rec["num_active"],
        margin=rec["margin"],
        dt=dt,
        A=rec.get("A"),
        b=rec.get("b"),
        mask=rec.get("mask"),
        fs=rec.get("fs"),
        env=None
        if not record_env
        else jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), rec["env"], env_T),
    )
