"""Paper Fig. 3's setting: a single integrator crossing three circles under the CBF-QP."""

from __future__ import annotations

import json
import os
import time
from typing import Any

import jax.numpy as jnp
import numpy as np

from .. import CBFQP, HOCBF, Box, StepStatus, rollout
from ..barriers import Circle
from ..dynamics import SingleIntegrator2D
from ..nominal import GoToGoal
from ..sim import Trajectory
from ._results import check_out, result_set, write_text
from ._scenario import ThreeCirclesScenario

__all__ = ["build", "run", "simulate"]


def build(sc: ThreeCirclesScenario) -> tuple[CBFQP, GoToGoal]:
    """The CBF-QP filter and nominal controller of a scenario."""
    box = Box(jnp.asarray(sc.input_lo), jnp.asarray(sc.input_hi))
    dyn = SingleIntegrator2D(input_set=box)
    obstacles = sc.obstacles
    discs = Circle(
        jnp.asarray([o.center for o in obstacles]), jnp.asarray([o.radius for o in obstacles])
    )
    nominal = GoToGoal(jnp.asarray(sc.goal), sc.nominal_gain, sc.nominal_max_speed)
    return CBFQP(dyn, [HOCBF(discs, (sc.alpha,))]), nominal


def simulate(sc: ThreeCirclesScenario) -> Trajectory:
    ctrl, nominal = build(sc)
    x0 = jnp.asarray(sc.start, dtype=float)
    return rollout(ctrl, nominal, x0, dt=sc.dt, steps=sc.steps, record_polytope=True)


def run(out: str | os.PathLike, scenario: str | os.PathLike | None = None) -> dict[str, Any]:
    """Run the scenario (default the built-in one), write `trajectory.png` and
    `summary.json` under `out`, return the summary."""
    from ..viz import plot_trajectory_figure

    sc = ThreeCirclesScenario.load(scenario)
    out = check_out(out)
    t_start = time.perf_counter()
    traj = simulate(sc)
    traj.x.block_until_ready()
    wall = time.perf_counter() - t_start
    x, status = np.asarray(traj.x), np.asarray(traj.status)
    h = np.asarray(traj.h)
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
    summary = {
        "scenario": sc.name,
        "steps": sc.steps,
        "dt": sc.dt,
        "steps_solved": int(solved.sum()),
        "run_time_s": float(traj.run_time),
        "first_failure_status": None if solved.all() else StepStatus(int(status[~solved][0])).name,
        "final_distance_to_goal": float(np.linalg.norm(x[-1, :2] - np.asarray(sc.goal))),
        "min_barrier_value": float(h.min()),
        "max_active_rows": int(np.asarray(traj.num_active).max()),
        "rollout_wall_s_incl_compile": wall,
        "figure": str(out / "trajectory.png"),
    }
    with result_set(out) as stage:
        plot_trajectory_figure(
            str(stage / "trajectory.png"),
            x,
            [(o.center, o.radius) for o in sc.obstacles],
            sc.goal,
            snaps,
            title="CBF-QP: single integrator, three circles",
        )
        write_text(stage / "summary.json", json.dumps(summary, indent=2))
    return summary
