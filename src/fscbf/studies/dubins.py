"""Paper case study 1 (section V-A, Fig. 4): valid CBFs and a valid FS-CBF for a Dubins
car among three discs, by Hamilton-Jacobi reachability (:mod:`fscbf.reachability`).

- case 1: refine each candidate `c_i = d_i^2 - r_i^2` into a valid CBF `h_i`; the
  compatible space of the `h_i` (Fig. 4a); refine the FS candidate into the FS-CBF (4b);
- cases 2 and 3: the candidates `c_i` as second-order HOCBFs with aggressive and with
  conservative class-K gains; their compatible spaces (4c, 4e) and FS-CBFs (4d, 4f).

The compatible space is `U_c(x) != {}` (an interval: one input); the FS candidate is its
signed length (:func:`~fscbf.reachability.fs_candidate`), refined with the input confined
to `U_c(x)` at each state, so that the refined set is one from which the CBF rows can be
met together forever. Fractions count the obstacle-free nodes (every `c_i >= 0`).
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import CBFQP, FSCBFQP, HOCBF, Box, StepStatus, rollout
from ..barriers import Circle
from ..constraints import feasible_polytope
from ..dynamics import DubinsCar
from ..nominal import HeadingToGoal
from ..reachability import (
    Grid,
    Refined,
    Table,
    TableBarrier,
    feasible_space_table,
    fs_candidate,
    interval,
    refine,
    save_tables,
)
from ._results import check_out, result_set, write_text
from ._scenario import DubinsScenario

__all__ = ["CASES", "build_grid", "closed_loop", "model", "run", "solve_case"]

#: the cases of Fig. 4 by number: how the CBFs are made
CASES = {1: "valid", 2: "aggressive", 3: "conservative"}

#: a refinement's progress: `(label, time solved, last change)`
OnSlice = Callable[[str, float, float], None]


def model(sc: DubinsScenario) -> DubinsCar:
    """The Dubins car of the scenario."""
    w = sc.omega_max
    return DubinsCar(speed=sc.speed, input_set=Box(jnp.asarray([-w]), jnp.asarray([w])))


def build_grid(sc: DubinsScenario, shape: tuple[int, int, int] | None = None) -> Grid:
    """The scenario's grid (or `shape` in its place), heading periodic over [-pi, pi)."""
    g = sc.grid
    return Grid(
        (g.x[0], g.y[0], -math.pi),
        (g.x[1], g.y[1], math.pi),
        shape or g.shape,
        (False, False, True),
    )


def _discs(sc: DubinsScenario) -> Circle:
    return Circle(
        jnp.asarray([o.center for o in sc.obstacles], dtype=float),
        jnp.asarray([o.radius for o in sc.obstacles], dtype=float),
    )


def _candidates(sc: DubinsScenario, grid: Grid) -> np.ndarray:
    """`c_i` at every node: `(K, *shape)`."""
    p = np.asarray(grid.states())[..., :2]
    return np.stack(
        [np.sum((p - np.asarray(o.center)) ** 2, axis=-1) - o.radius**2 for o in sc.obstacles]
    )


def _refine(
    sc: DubinsScenario, grid: Grid, l: Any, label: str, progress: OnSlice | None, **kw: Any
) -> Refined:
    r = sc.refine
    on = None if progress is None else (lambda t, c: progress(label, t, c))
    return refine(
        model(sc),
        grid,
        l,
        tolerance=r.tolerance,
        slice_time=r.slice_time,
        max_time=r.max_time,
        accuracy=r.accuracy,
        on_slice=on,
        **kw,
    )


def solve_case(
    sc: DubinsScenario, case: int, grid: Grid, progress: OnSlice | None = None
) -> dict[str, Any]:
    """One case: its CBFs, the compatible space, the refined FS-CBF and the fractions.

    **Returns:** a dict with `cbfs` (the HOCBFs whose rows make `U_c`), `tables` (name ->
    :class:`~fscbf.reachability.Table`: `volume`, `fs_candidate`, `fs_cbf`, and `h_i` for
    case 1), `refinements` (name -> :class:`~fscbf.reachability.Refined`) and `summary`."""
    if case not in CASES:
        raise ValueError(f"`case` must be one of {sorted(CASES)}; got {case!r}.")
    dyn = model(sc)
    c = _candidates(sc, grid)
    refinements: dict[str, Refined] = {}
    tables: dict[str, Table] = {}
    if case == 1:
        hs = []
        for i, ci in enumerate(c):
            ref = _refine(sc, grid, ci, f"case {case}: h_{i + 1}", progress)
            refinements[f"h_{i + 1}"] = ref
            tables[f"h_{i + 1}"] = ref.table
            hs.append(ref.table)
        cbfs = [HOCBF(TableBarrier.of(hs), (sc.cases.valid_alpha,))]
    else:
        gains = sc.cases.aggressive if case == 2 else sc.cases.conservative
        cbfs = [HOCBF(_discs(sc), gains)]
    space = feasible_space_table(dyn, cbfs, grid)
    cand = fs_candidate(space)
    fs = _refine(sc, grid, cand, f"case {case}: FS-CBF", progress, control_bounds=space.bounds())
    refinements["fs-cbf"] = fs
    tables.update(volume=Table(grid, space.volume), fs_candidate=Table(grid, cand), fs_cbf=fs.table)

    free = np.all(c >= 0, axis=0)
    compatible = free & (np.asarray(space.volume) > 0)
    safe = free & (np.asarray(fs.table.values) > 0)
    n_free, n_comp = int(free.sum()), int(compatible.sum())
    summary = {
        "case": case,
        "cbfs": CASES[case],
        "alphas": (
            [sc.cases.valid_alpha]
            if case == 1
            else list(sc.cases.aggressive if case == 2 else sc.cases.conservative)
        ),
        "obstacle_free_fraction": n_free / free.size,
        "compatible_fraction": n_comp / max(n_free, 1),
        "fs_safe_fraction": int(safe.sum()) / max(n_free, 1),
        "compatible_not_invariant_fraction": int((compatible & ~safe).sum()) / max(n_comp, 1),
        "refinements": {k: r.summary() for k, r in refinements.items()},
        "solver_s": sum(r.solve_s for r in refinements.values()),
        "converged": all(r.converged for r in refinements.values()),
    }
    return {"cbfs": cbfs, "tables": tables, "refinements": refinements, "summary": summary}


def closed_loop(
    sc: DubinsScenario, cbfs: list[HOCBF], fs_table: Table | None, start: Any
) -> dict[str, Any]:
    """The CBF-QP with `cbfs`, or, when `fs_table` is given, the FS-CBF-QP with the
    refined FS-CBF as its `V_c` (paper eq. (12): the FS row with slack, gain `alpha_v`),
    from `start` towards the goal. The run is judged up to its `outcome`: the first state
    within `goal_radius` of the goal (`"goal"`), the step the filter failed at
    (`"failed"`, with `failure_status`), the last state on the tables' grid
    (`"left_grid"`) or the horizon: the feasible interval's length `V` of the `cbfs`
    alone (`min_volume`), the FS-CBF's value and slack, and the clearance to every
    disc (`min_clearance_m`, `collision`) along it."""
    loop = sc.closed_loop
    if not bool(build_grid(sc).contains(jnp.asarray(start, dtype=float))):
        raise ValueError(f"`start` {list(start)} lies outside the scenario's grid.")
    dyn = model(sc)
    if fs_table is None:
        filt: CBFQP | FSCBFQP = CBFQP(dyn, cbfs)
    else:
        filt = FSCBFQP(
            dyn,
            cbfs,
            fs_cbf=TableBarrier.of([fs_table]),
            alpha_v=sc.cases.alpha_v,
            epsilon=0.0,
            compute_radius=False,
        )
    nominal = HeadingToGoal(jnp.asarray(loop.goal, dtype=float), loop.gain, sc.omega_max)
    steps = round(loop.horizon / loop.dt)
    x0 = jnp.asarray(start, dtype=float)
    with warnings.catch_warnings():
        # off the grid the FS-CBF is NaN and its row is dropped: past the judged window,
        # and within it counted below (`fs_row_dropped_steps`)
        warnings.filterwarnings("ignore", "FSCBFQP: .* without the feasible-space row")
        traj = rollout(filt, nominal, x0, dt=loop.dt, steps=steps)
    x, status = np.asarray(traj.x), np.asarray(traj.status)
    # judged from state 0 to `last`: the goal reached, the step the filter failed at, the
    # last state on the tables' grid (their values are NaN off it), or the horizon
    inside = np.asarray(jax.vmap(build_grid(sc).contains)(jnp.asarray(x)))
    near = np.flatnonzero(
        np.linalg.norm(x[:, :2] - np.asarray(loop.goal), axis=1) <= loop.goal_radius
    )
    failed = np.flatnonzero(status != StepStatus.SOLVED)
    left = np.flatnonzero(~inside)
    ends = {
        "goal": int(near[0]) if near.size else steps + 1,
        "failed": int(failed[0]) if failed.size else steps + 1,
        "left_grid": int(left[0]) - 1 if left.size else steps + 1,
    }
    last = min(steps, *ends.values())
    outcome = next((k for k, v in ends.items() if v == last), "horizon")
    xs = x[: last + 1]
    t = np.asarray(traj.t)[: last + 1]

    def length(ti: Any, xi: Any) -> Any:
        return interval(feasible_polytope(dyn, cbfs, ti, xi))[0]

    V = np.asarray(jax.vmap(length)(jnp.asarray(t), jnp.asarray(xs)))
    centers = np.asarray([o.center for o in sc.obstacles])
    radii = np.asarray([o.radius for o in sc.obstacles])
    clearance = np.linalg.norm(xs[:, None, :2] - centers[None], axis=-1) - radii[None]
    out = {
        "start": [float(v) for v in start],
        "fs_row": fs_table is not None,
        "reached_goal": outcome == "goal",
        "outcome": outcome,
        "time_s": float(last * loop.dt),
        "failure_status": StepStatus(int(status[last])).name if outcome == "failed" else None,
        "min_volume": float(V.min()),
        "min_clearance_m": float(clearance.min()),
        "collision": bool(clearance.min() < 0),
        "path": xs,
    }
    if fs_table is not None:
        out["min_fs_cbf"] = float(np.min(np.asarray(jax.vmap(fs_table)(jnp.asarray(xs)))))
        slack = np.asarray(traj.fs.slack)[:last]
        out["max_fs_slack"] = float(np.max(np.abs(slack))) if slack.size else 0.0
        # steps that solved as the plain CBF-QP (the QP with the FS row failed)
        dropped = np.asarray(traj.solved & ~traj.fs.fs_row)[:last]
        out["fs_row_dropped_steps"] = int(dropped.sum())
    return out


def _panel(table: Table, level: Table, heading: float, title: str) -> dict[str, Any]:
    return {
        "values": np.asarray(table.slice_at(2, heading)),
        "level": np.asarray(level.slice_at(2, heading)),
        "title": title,
    }


def _panels(sc: DubinsScenario, case: int, res: dict[str, Any]) -> list[dict[str, Any]]:
    h = math.radians(sc.heading_deg)
    t = res["tables"]
    s = res["summary"]
    letters = {1: "ab", 2: "cd", 3: "ef"}[case]
    name = {1: "valid CBFs", 2: "aggressive HOCBFs", 3: "conservative HOCBFs"}[case]
    return [
        _panel(
            t["volume"],
            t["fs_candidate"],
            h,
            f"({letters[0]}) case {case}, {name}: compatible space\n"
            f"{100 * s['compatible_fraction']:.1f} % of free states",
        ),
        _panel(
            t["fs_cbf"],
            t["fs_cbf"],
            h,
            f"({letters[1]}) case {case}: refined FS-CBF\n"
            f"{100 * s['fs_safe_fraction']:.1f} % of free states",
        ),
    ]


def run(
    out: str | os.PathLike,
    case: int | str = "all",
    scenario: str | os.PathLike | None = None,
    shape: tuple[int, int, int] | None = None,
    progress: OnSlice | None = None,
    loop: bool = True,
) -> dict[str, Any]:
    """Run `case` (1, 2, 3 or `"all"`) of the scenario on its grid (or `shape`); write
    `case<k>.png`, `case<k>_tables.npz`, `case<k>_paths.png` (with `loop`), `fig4.png` for
    all, and `summary.json` under `out`; return the summary."""
    from ..viz import plot_reach_panels, plot_reach_paths

    sc = DubinsScenario.load(scenario)
    if case != "all" and str(case) not in {str(k) for k in CASES}:
        raise ValueError(f"`case` must be 1, 2, 3 or 'all'; got {case!r}.")
    cases = sorted(CASES) if case == "all" else [int(case)]
    out = check_out(out)
    grid = build_grid(sc, shape)
    t0 = time.perf_counter()
    results = {k: solve_case(sc, k, grid, progress) for k in cases}
    for k, res in results.items():
        for name, r in res["refinements"].items():
            if not r.converged:
                warnings.warn(
                    f"case {k}: the refinement of {name} ended {r.status.name} after "
                    f"{r.time:g} s (last change {r.change:.3g}, tolerance {r.tolerance:g}); "
                    f"raise refine.max_time or loosen refine.tolerance",
                    RuntimeWarning,
                    stacklevel=2,
                )
    loops: dict[int, list[dict[str, Any]]] = {}
    if loop:
        for k, res in results.items():
            runs = []
            for s0 in sc.closed_loop.starts:
                runs.append(closed_loop(sc, res["cbfs"], res["tables"]["fs_cbf"], s0))
                runs.append(closed_loop(sc, res["cbfs"], None, s0))
            loops[k] = runs
    wall = time.perf_counter() - t0
    extent = (sc.grid.x[0], sc.grid.x[1], sc.grid.y[0], sc.grid.y[1])
    discs = [(o.center, o.radius) for o in sc.obstacles]
    summary: dict[str, Any] = {
        "scenario": sc.name,
        "grid": {
            "lo": list(grid.lo),
            "hi": list(grid.hi),
            "shape": list(grid.shape),
            "periodic": list(grid.periodic),
        },
        "heading_deg": sc.heading_deg,
        "refine": {
            "tolerance": sc.refine.tolerance,
            "slice_time": sc.refine.slice_time,
            "max_time": sc.refine.max_time,
            "accuracy": sc.refine.accuracy,
        },
        "cases": {},
        "solver_s": sum(r["summary"]["solver_s"] for r in results.values()),
        "wall_s": wall,
        "precision": str(jnp.result_type(float)),
    }
    with result_set(out) as stage:
        for k, res in results.items():
            entry = dict(res["summary"])
            panels = _panels(sc, k, res)
            plot_reach_panels(
                str(stage / f"case{k}.png"),
                [panels],
                extent,
                discs,
                title=f"Dubins car, heading {sc.heading_deg:g} deg",
            )
            save_tables(stage / f"case{k}_tables.npz", res["tables"])
            files = [f"case{k}.png", f"case{k}_tables.npz"]
            if loop:
                runs = loops[k]
                paths = {
                    "FS-CBF-QP (refined V_c)": [
                        (r["path"], r["outcome"]) for r in runs if r["fs_row"]
                    ],
                    "CBF-QP": [(r["path"], r["outcome"]) for r in runs if not r["fs_row"]],
                }
                plot_reach_paths(
                    str(stage / f"case{k}_paths.png"),
                    panels[1],
                    extent,
                    discs,
                    paths,
                    sc.closed_loop.goal,
                    title=f"case {k}: closed loop (background: FS-CBF at {sc.heading_deg:g} deg)",
                )
                entry["closed_loop"] = [
                    {key: v for key, v in r.items() if key != "path"} for r in runs
                ]
                files.append(f"case{k}_paths.png")
            entry["files"] = files
            summary["cases"][str(k)] = entry
        if len(cases) == 3:
            rows = [_panels(sc, k, results[k]) for k in cases]
            plot_reach_panels(
                str(stage / "fig4.png"),
                rows,
                extent,
                discs,
                title=f"Fig. 4: compatible space vs refined FS-CBF, heading {sc.heading_deg:g} deg",
            )
        write_text(stage / "summary.json", json.dumps(summary, indent=2))
    return summary
