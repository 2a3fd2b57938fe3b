"""Paper Fig. 3's setting: a single integrator crossing three circles under the CBF-QP.

A :class:`~fscbf.studies.Study`: :func:`build` the filter and nominal controller,
:func:`batch` / :func:`one_run` the rollout, :func:`measure` its summary numbers;
:func:`run` writes the figure and :class:`ThreeCirclesRun`."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import CBFQP, HOCBF, Box, StepStatus, rollout
from ..barriers import Circle
from ..dynamics import SingleIntegrator2D
from ..nominal import GoToGoal
from ..sim import Trajectory
from ._results import check_out
from ._scenario import ThreeCirclesScenario
from ._study import Result

__all__ = ["Batch", "Setup", "ThreeCirclesRun", "batch", "build", "measure", "one_run", "run"]


class Setup(NamedTuple):
    """The CBF-QP filter and the nominal controller of a scenario."""

    ctrl: CBFQP
    nominal: GoToGoal
    sc: ThreeCirclesScenario


def build(sc: ThreeCirclesScenario | None = None) -> Setup:
    """The CBF-QP filter and nominal controller of scenario `sc` (default the built-in)."""
    sc = ThreeCirclesScenario.load() if sc is None else sc
    box = Box(jnp.asarray(sc.input_lo), jnp.asarray(sc.input_hi))
    dyn = SingleIntegrator2D(input_set=box)
    obstacles = sc.obstacles
    discs = Circle(
        jnp.asarray([o.center for o in obstacles]), jnp.asarray([o.radius for o in obstacles])
    )
    nominal = GoToGoal(jnp.asarray(sc.goal), sc.nominal_gain, sc.nominal_max_speed)
    return Setup(CBFQP(dyn, [HOCBF(discs, (sc.alpha,))]), nominal, sc)


class Batch(eqx.Module):
    """One run's pytree: the filter, the nominal controller, start, goal and step."""

    ctrl: CBFQP
    nominal: GoToGoal
    x0: jax.Array
    goal: jax.Array
    dt: float = eqx.field(static=True)
    steps: int = eqx.field(static=True)


def batch(setup: Setup, ctrl: CBFQP | None = None) -> Batch:
    """The run of `setup` (with filter `ctrl` in place of its own, if given)."""
    sc = setup.sc
    return Batch(
        setup.ctrl if ctrl is None else ctrl,
        setup.nominal,
        jnp.asarray(sc.start, dtype=float),
        jnp.asarray(sc.goal, dtype=float),
        sc.dt,
        sc.steps,
    )


def one_run(m: Batch, p: Mapping[str, jax.Array] | None = None) -> Trajectory:
    """The rollout from the scenario's start (`p["px"]`, `p["py"]` in its place where
    given), recording the polytopes."""
    x0 = m.x0
    for i, name in enumerate(("px", "py")):
        if p and name in p:
            x0 = x0.at[i].set(p[name])
    return rollout(m.ctrl, m.nominal, x0, dt=m.dt, steps=m.steps, record_polytope=True)


def measure(m: Batch, tr: Trajectory) -> dict[str, jax.Array]:
    """Steps solved, the final distance to the goal (m), the smallest barrier value and
    the most active rows of a step."""
    return {
        "steps_solved": jnp.sum(tr.status == StepStatus.SOLVED),
        "final_distance_to_goal": jnp.linalg.norm(tr.x[-1, :2] - m.goal),
        "min_barrier_value": jnp.min(tr.h),
        "max_active_rows": jnp.max(tr.num_active),
    }


@dataclasses.dataclass(frozen=True, kw_only=True)
class ThreeCirclesRun(Result):
    """`fscbf three-circles`: the rollout's `steps` of `dt` (s), how many solved, the run
    time (s), the first failure's status (None when all solved), the final distance to the
    goal (m), the smallest barrier value, the most active rows, the wall time with
    compilation (s) and the figure's path."""

    JSON = "summary.json"

    scenario: str
    steps: int
    dt: float
    steps_solved: int
    run_time_s: float
    first_failure_status: str | None
    final_distance_to_goal: float
    min_barrier_value: float
    max_active_rows: int
    rollout_wall_s_incl_compile: float
    figure: str


def run(sc: ThreeCirclesScenario, out: str | Path) -> ThreeCirclesRun:
    """Run scenario `sc`, write `trajectory.png` and `summary.json` under `out`."""
    from ..viz import plot_trajectory_figure

    out = check_out(out)
    setup = build(sc)
    m = batch(setup)
    t_start = time.perf_counter()
    traj = one_run(m)
    traj.x.block_until_ready()
    wall = time.perf_counter() - t_start
    x, status = np.asarray(traj.x), np.asarray(traj.status)
    snaps = []
    for ts in sc.snapshot_times:
        k = min(round(ts / sc.dt), sc.steps - 1)
        snaps.append(
            {
                "t": k * sc.dt,
                "xy": x[k, :2],
                "A": np.asarray(traj.A[k]),
                "b": np.asarray(traj.b[k]),
                "mask": np.asarray(traj.mask[k]),
                "u_ref": np.asarray(traj.u_ref[k]),
                "u": np.asarray(traj.u[k]),
            }
        )
    solved = status == StepStatus.SOLVED
    result = ThreeCirclesRun(
        scenario=sc.name,
        steps=sc.steps,
        dt=sc.dt,
        steps_solved=int(solved.sum()),
        run_time_s=float(traj.run_time),
        first_failure_status=None if solved.all() else StepStatus(int(status[~solved][0])).name,
        final_distance_to_goal=float(np.linalg.norm(x[-1, :2] - np.asarray(sc.goal))),
        min_barrier_value=float(np.asarray(traj.h).min()),
        max_active_rows=int(np.asarray(traj.num_active).max()),
        rollout_wall_s_incl_compile=wall,
        figure=str(out / "trajectory.png"),
    )

    def figure(stage: Path) -> None:
        plot_trajectory_figure(
            str(stage / "trajectory.png"),
            x,
            [(o.center, o.radius) for o in sc.obstacles],
            sc.goal,
            snaps,
            title="CBF-QP: single integrator, three circles",
        )

    result.write(out, figure)
    return result
