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

import dataclasses
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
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
from ..sim import Trajectory
from ._results import check_out
from ._scenario import DubinsScenario
from ._study import Result, optional

__all__ = [
    "CASES",
    "Batch",
    "DubinsCase",
    "DubinsResult",
    "Setup",
    "batch",
    "build",
    "build_grid",
    "closed_loop",
    "loop_filter",
    "measure",
    "model",
    "one_run",
    "run",
    "solve_case",
]

#: the cases of Fig. 4 by number: how the CBFs are made
CASES = {1: "valid", 2: "aggressive", 3: "conservative"}

#: a refinement's progress: `(label, time solved, last change)`
OnSlice = Callable[[str, float, float], None]


def model(sc: DubinsScenario) -> DubinsCar:
    """The Dubins car of the scenario."""
    w = sc.omega_max
    return DubinsCar(speed=sc.speed, input_set=Box(jnp.asarray([-w]), jnp.asarray([w])))


def build_grid(sc: DubinsScenario) -> Grid:
    """The scenario's grid, heading periodic over [-pi, pi)."""
    g = sc.grid
    return Grid(
        (g.x[0], g.y[0], -math.pi),
        (g.x[1], g.y[1], math.pi),
        g.shape,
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


class Setup(NamedTuple):
    """The car, the state grid and the scenario."""

    dynamics: DubinsCar
    grid: Grid
    sc: DubinsScenario


def build(sc: DubinsScenario | None = None) -> Setup:
    """The Dubins car and the grid of scenario `sc` (default the built-in one)."""
    sc = DubinsScenario.load() if sc is None else sc
    return Setup(model(sc), build_grid(sc), sc)


def loop_filter(setup: Setup, cbfs: list[HOCBF], fs_table: Table | None) -> CBFQP | FSCBFQP:
    """The CBF-QP with `cbfs`, or, when `fs_table` is given, the FS-CBF-QP with the
    refined FS-CBF as its `V_c` (paper eq. (12): the FS row with slack, gain
    `cases.alpha_v`)."""
    if fs_table is None:
        return CBFQP(setup.dynamics, cbfs)
    return FSCBFQP(
        setup.dynamics,
        cbfs,
        fs_cbf=TableBarrier.of([fs_table]),
        alpha_v=setup.sc.cases.alpha_v,
        epsilon=0.0,
        compute_radius=False,
    )


class Batch(eqx.Module):
    """One closed loop: the filter, the turn-to-goal nominal controller, the start, the
    grid (the tables' domain) and the discs."""

    ctrl: CBFQP | FSCBFQP
    nominal: HeadingToGoal
    x0: jax.Array
    goal: jax.Array
    centers: jax.Array
    radii: jax.Array
    fs_table: Table | None
    grid: Grid = eqx.field(static=True)
    goal_radius: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    steps: int = eqx.field(static=True)


def batch(setup: Setup, ctrl: CBFQP | FSCBFQP, start: Any, fs_table: Table | None = None) -> Batch:
    """The closed loop of filter `ctrl` (with the refined FS-CBF `fs_table` it was built
    with, if any) from `start` (`[p_x, p_y, theta]`, on the grid) towards the scenario's
    goal."""
    sc = setup.sc
    loop = sc.closed_loop
    if not bool(setup.grid.contains(jnp.asarray(start, dtype=float))):
        raise ValueError(f"`start` {list(start)} lies outside the scenario's grid.")
    goal = jnp.asarray(loop.goal, dtype=float)
    return Batch(
        ctrl,
        HeadingToGoal(goal, loop.gain, sc.omega_max),
        jnp.asarray(start, dtype=float),
        goal,
        jnp.asarray([o.center for o in sc.obstacles], dtype=float),
        jnp.asarray([o.radius for o in sc.obstacles], dtype=float),
        fs_table,
        setup.grid,
        loop.goal_radius,
        loop.dt,
        round(loop.horizon / loop.dt),
    )


def one_run(m: Batch, p: Mapping[str, jax.Array] | None = None) -> Trajectory:
    """The closed loop from `m.x0` (`p["px"]`, `p["py"]`, `p["theta"]` in its place where
    given)."""
    x0 = m.x0
    for i, name in enumerate(("px", "py", "theta")):
        if p and name in p:
            x0 = x0.at[i].set(p[name])
    with warnings.catch_warnings():
        # off the grid the FS-CBF is NaN and its row is dropped: past the judged window,
        # and within it counted by `measure` (`fs_row_dropped_steps`)
        warnings.filterwarnings("ignore", "FSCBFQP: .* without the feasible-space row")
        return rollout(m.ctrl, m.nominal, x0, dt=m.dt, steps=m.steps)


def measure(m: Batch, tr: Trajectory) -> dict[str, Any]:
    """A closed loop judged up to its `outcome`: the first state within `goal_radius` of
    the goal (`"goal"`), the step the filter failed at (`"failed"`, with
    `failure_status`), the last state on the tables' grid (`"left_grid"`) or the horizon:
    the feasible interval's length `V` of the CBFs alone (`min_volume`), the FS-CBF's
    value and slack (FS-CBF-QP), and the clearance to every disc (`min_clearance_m`,
    `collision`) along it; `path` the states judged. Eager (numpy): one loop at a time."""
    steps = m.steps
    x, status = np.asarray(tr.x), np.asarray(tr.status)
    # judged from state 0 to `last`: the goal reached, the step the filter failed at, the
    # last state on the tables' grid (their values are NaN off it), or the horizon
    inside = np.asarray(jax.vmap(m.grid.contains)(jnp.asarray(x)))
    near = np.flatnonzero(np.linalg.norm(x[:, :2] - np.asarray(m.goal), axis=1) <= m.goal_radius)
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
    t = np.asarray(tr.t)[: last + 1]
    dyn, cbfs = m.ctrl.dynamics, list(m.ctrl.cbfs)

    def length(ti: Any, xi: Any) -> Any:
        return interval(feasible_polytope(dyn, cbfs, ti, xi))[0]

    V = np.asarray(jax.vmap(length)(jnp.asarray(t), jnp.asarray(xs)))
    centers, radii = np.asarray(m.centers), np.asarray(m.radii)
    clearance = np.linalg.norm(xs[:, None, :2] - centers[None], axis=-1) - radii[None]
    fs_row = m.fs_table is not None
    out = {
        "start": [float(v) for v in np.asarray(x[0])],
        "fs_row": fs_row,
        "reached_goal": outcome == "goal",
        "outcome": outcome,
        "time_s": float(last * m.dt),
        "failure_status": StepStatus(int(status[last])).name if outcome == "failed" else None,
        "min_volume": float(V.min()),
        "min_clearance_m": float(clearance.min()),
        "collision": bool(clearance.min() < 0),
        "path": xs,
    }
    if fs_row:
        fs = m.fs_table
        out["min_fs_cbf"] = float(np.min(np.asarray(jax.vmap(fs)(jnp.asarray(xs)))))
        slack = np.asarray(tr.fs.slack)[:last]
        out["max_fs_slack"] = float(np.max(np.abs(slack))) if slack.size else 0.0
        # steps that solved as the plain CBF-QP (the QP with the FS row failed)
        dropped = np.asarray(tr.solved & ~tr.fs.fs_row)[:last]
        out["fs_row_dropped_steps"] = int(dropped.sum())
    return out


def closed_loop(
    sc: DubinsScenario, cbfs: list[HOCBF], fs_table: Table | None, start: Any
) -> dict[str, Any]:
    """The CBF-QP with `cbfs` (or the FS-CBF-QP with the refined `fs_table`, see
    :func:`loop_filter`) from `start` towards the goal, judged by :func:`measure`."""
    setup = build(sc)
    m = batch(setup, loop_filter(setup, cbfs, fs_table), start, fs_table)
    return measure(m, one_run(m))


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
    sc: DubinsScenario,
    out: str | os.PathLike,
    *,
    case: int | str = "all",
    progress: OnSlice | None = None,
    loop: bool = True,
) -> DubinsResult:
    """Run `case` (1, 2, 3 or `"all"`) of scenario `sc` on its grid; write `case<k>.png`,
    `case<k>_tables.npz`, `case<k>_paths.png` (with `loop`), `fig4.png` for all, and
    `summary.json` under `out` (all or none)."""
    from ..viz import plot_reach_panels, plot_reach_paths

    if case != "all" and str(case) not in {str(k) for k in CASES}:
        raise ValueError(f"`case` must be 1, 2, 3 or 'all'; got {case!r}.")
    cases = sorted(CASES) if case == "all" else [int(case)]
    out = check_out(out)
    grid = build_grid(sc)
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
    entries: dict[str, DubinsCase] = {}
    for k, res in results.items():
        files = [f"case{k}.png", f"case{k}_tables.npz"] + ([f"case{k}_paths.png"] if loop else [])
        runs = tuple({key: v for key, v in r.items() if key != "path"} for r in loops.get(k, ()))
        entries[str(k)] = DubinsCase(
            **res["summary"], closed_loop=runs if loop else None, files=tuple(files)
        )
    result = DubinsResult(
        scenario=sc.name,
        grid={
            "lo": list(grid.lo),
            "hi": list(grid.hi),
            "shape": list(grid.shape),
            "periodic": list(grid.periodic),
        },
        heading_deg=sc.heading_deg,
        refine={
            "tolerance": sc.refine.tolerance,
            "slice_time": sc.refine.slice_time,
            "max_time": sc.refine.max_time,
            "accuracy": sc.refine.accuracy,
        },
        cases=entries,
        solver_s=sum(r["summary"]["solver_s"] for r in results.values()),
        wall_s=wall,
        precision=str(jnp.result_type(float)),
    )

    def figures(stage: Path) -> None:
        for k, res in results.items():
            panels = _panels(sc, k, res)
            plot_reach_panels(
                str(stage / f"case{k}.png"),
                [panels],
                extent,
                discs,
                title=f"Dubins car, heading {sc.heading_deg:g} deg",
            )
            save_tables(stage / f"case{k}_tables.npz", res["tables"])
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
        if len(cases) == 3:
            rows = [_panels(sc, k, results[k]) for k in cases]
            plot_reach_panels(
                str(stage / "fig4.png"),
                rows,
                extent,
                discs,
                title=f"Fig. 4: compatible space vs refined FS-CBF, heading {sc.heading_deg:g} deg",
            )

    result.write(out, figures)
    return result


@dataclasses.dataclass(frozen=True, kw_only=True)
class DubinsCase:
    """One case of a :class:`DubinsResult`: how its CBFs are made (`cbfs`, with their
    gains `alphas`), the fractions of the obstacle-free states that are compatible, in the
    refined FS-CBF's set, and compatible but not control invariant, the refinements'
    summaries, the solver time (s), whether every refinement converged, the closed loops
    (when run) and the files written."""

    case: int
    cbfs: str
    alphas: tuple[float, ...]
    obstacle_free_fraction: float
    compatible_fraction: float
    fs_safe_fraction: float
    compatible_not_invariant_fraction: float
    refinements: dict[str, Any]
    solver_s: float
    converged: bool
    closed_loop: tuple[dict[str, Any], ...] | None = optional()
    files: tuple[str, ...]


@dataclasses.dataclass(frozen=True, kw_only=True)
class DubinsResult(Result):
    """`fscbf reach dubins`: the grid, the panels' heading (degrees), the refinement's
    settings, per case a :class:`DubinsCase`, the solver and wall times (s) and the float
    precision."""

    JSON = "summary.json"

    scenario: str
    grid: dict[str, Any]
    heading_deg: float
    refine: dict[str, Any]
    cases: dict[str, DubinsCase]
    solver_s: float
    wall_s: float
    precision: str

    def to_markdown(self) -> str:
        lines = [
            f"# Dubins car (fscbf): grid {' x '.join(map(str, self.grid['shape']))}",
            "",
            "| case | compatible | in FS set | lost | converged | solve s |",
            "|---|---|---|---|---|---|",
        ]
        for k, c in self.cases.items():
            lines.append(
                f"| {k} {c.cbfs} | {100 * c.compatible_fraction:.1f} % | "
                f"{100 * c.fs_safe_fraction:.1f} % | "
                f"{100 * c.compatible_not_invariant_fraction:.1f} % | "
                f"{'yes' if c.converged else 'NO'} | {c.solver_s:.1f} |"
            )
        return "\n".join(lines) + "\n"
