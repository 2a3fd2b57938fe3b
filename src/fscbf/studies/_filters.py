"""The filters of a study: a registry name and the scenario's `[fs]` section -> a filter;
the hospital scenario -> its robot's :class:`~fscbf.navigation.SafetyFilterSpec`."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax.numpy as jnp

from ..barriers import HOCBF
from ..controllers import AbstractFilter
from ..dynamics import AbstractDynamics
from ..navigation import SafetyFilterSpec, safety_filter
from ._scenario import FSParams, HospitalScenario, MPCParams


def make_filter(
    name: str,
    fs: FSParams,
    dynamics: AbstractDynamics,
    cbfs: Sequence[HOCBF],
    *,
    env_rate: Callable[..., Any] | None,
    method: str | None = None,
    alpha_v: float | None = None,
    compute_radius: bool = True,
    warm_start: bool = True,
    mpc: MPCParams | None = None,
    env_step: Callable[..., Any] | None = None,
    nominal: Callable[..., Any] | None = None,
) -> AbstractFilter:
    """The filter registered as `name` (`"cbf-qp"`, `"fs-cbf-qp"`, `"cbf-mpc"`,
    `"fs-cbf-mpc"`; :func:`fscbf.navigation.safety_filter`); the FS filters with the `fs`
    settings (`method`, `alpha_v` override them) and the scene's `env_rate`; the MPC
    filters with the `mpc` settings (default :class:`MPCParams`'), the scene's `env_step`
    (dropped where `mpc.humans` is `"constant-velocity"`) and the `nominal` controller for
    the knots' references. The gains are stored as arrays so that one compiled rollout
    serves every value; `warm_start` as for the filters."""
    mpc = MPCParams() if mpc is None else mpc
    return safety_filter(
        name,
        dynamics,
        cbfs,
        method=method or fs.method,
        alpha_v=jnp.asarray(fs.alpha_v if alpha_v is None else alpha_v, dtype=float),
        epsilon=jnp.asarray(fs.epsilon, dtype=float),
        penalty=jnp.asarray(fs.penalty, dtype=float),
        barrier=fs.barrier,
        env_rate=env_rate,
        compute_radius=compute_radius,
        warm_start=warm_start,
        horizon=mpc.horizon,
        dt_mpc=jnp.asarray(mpc.dt_mpc, dtype=float),
        cbf_rows=mpc.cbf_rows,
        gamma=jnp.asarray(mpc.gamma, dtype=float),
        iterations=mpc.iterations,
        slack_weight=jnp.asarray(mpc.slack_weight, dtype=float),
        slack_penalty=jnp.asarray(mpc.slack_penalty, dtype=float),
        env_step=env_step if mpc.humans == "scene" else None,
        nominal=nominal,
    )


def hospital_spec(
    sc: HospitalScenario,
    controller: str = "fs-cbf-qp",
    *,
    method: str | None = None,
    alpha_v: float | None = None,
) -> SafetyFilterSpec:
    """The hospital robot's safety filter (paper V-C): the scenario's `[robot]` (speed
    limits `-max_speed <= v <= max_speed`), `[walls]` and `[humans]` barriers, its `[fs]`
    settings (`method`, `alpha_v` override them) and `on_infeasible` policy."""
    r, w, h, fs = sc.robot, sc.walls, sc.humans, sc.fs
    return SafetyFilterSpec(
        robot_radius=r.radius,
        input_lo=tuple(r.input_lo),
        input_hi=tuple(r.input_hi),
        max_speed=r.max_speed,
        min_speed=-r.max_speed,
        speed_alpha=r.speed_alpha,
        wall_margin=w.margin,
        wall_alphas=tuple(w.alphas),
        human_radius=h.radius,
        human_margin=h.margin,
        human_alphas=tuple(h.alphas),
        controller=controller,
        method=method or fs.method,
        alpha_v=fs.alpha_v if alpha_v is None else alpha_v,
        epsilon=fs.epsilon,
        penalty=fs.penalty,
        barrier=fs.barrier,
        on_infeasible=sc.on_infeasible,
    )
