"""`fscbf reach dubins` and `fscbf three-circles`: paper case study 1 and Fig. 3."""

from __future__ import annotations

import enum
import importlib.util
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from ..studies import DubinsScenario, ThreeCirclesScenario
from ._common import USAGE, console, error, guarded, scenario, x64
from ._options import Out

app = typer.Typer(
    help="Paper case study 1: valid CBFs and FS-CBFs by HJ reachability (needs fscbf\\[hj]).",
    no_args_is_help=True,
)


class ReachCase(enum.StrEnum):
    one = "1"
    two = "2"
    three = "3"
    all = "all"


class Precision(enum.StrEnum):
    float64 = "float64"
    float32 = "float32"


@guarded
def three_circles(
    out: Out = Path("results/three_circles"),
    scenario_file: Annotated[
        Path | None,
        typer.Option("--scenario", help="Scenario TOML (default: built-in three circles)."),
    ] = None,
) -> None:
    """Single integrator crossing three circles under the CBF-QP (paper Fig. 3); writes a
    figure and a summary."""
    from ..studies import three_circles as study

    sc = scenario(ThreeCirclesScenario, scenario_file, {})
    res = study.run(sc, out)
    table = Table(title="three circles: CBF-QP, single integrator")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for k, v in res.to_json().items():
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    console.print(table)


@app.command("dubins")
@guarded
def reach_dubins(
    case: Annotated[
        ReachCase,
        typer.Option(
            help="1: refined (valid) CBFs; 2: candidates as HOCBFs, aggressive gains; "
            "3: conservative gains; all: the three and the six-panel Fig. 4."
        ),
    ] = ReachCase.all,
    grid: Annotated[
        tuple[int, int, int] | None,
        typer.Option(
            metavar="NX NY NTHETA",
            help="Grid nodes in x, y, theta; default the scenario's 101 101 64.",
        ),
    ] = None,
    out: Out = Path("results/reach"),
    scenario_file: Annotated[
        Path | None,
        typer.Option("--scenario", help="Scenario TOML (default: built-in dubins)."),
    ] = None,
    precision: Annotated[
        Precision, typer.Option(help="float32 (hj-reachability's usual) or float64.")
    ] = Precision.float32,
    closed_loop: Annotated[
        bool, typer.Option(help="Also drive the car from the scenario's starts.")
    ] = True,
) -> None:
    """The Dubins car among three discs (paper V-A, Fig. 4): refine CBFs and the FS-CBF by
    HJ reachability; write case<k>.png (panels at the scenario's heading, 45 deg),
    case<k>_tables.npz, case<k>_paths.png, fig4.png (all cases) and summary.json."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from ..studies import dubins

    if importlib.util.find_spec("hj_reachability") is None:
        raise error("needs hj-reachability: pip install 'fscbf[hj]'", USAGE)
    shape = None if grid is None else list(grid)
    sc = scenario(DubinsScenario, scenario_file, {"grid.shape": "--grid"}, grid={"shape": shape})
    x64(precision == Precision.float64)
    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("t = {task.completed:.2f} s  change {task.fields[change]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )
    tasks: dict[str, Any] = {}

    def tick(label: str, t: float, change: float) -> None:
        if label not in tasks:
            tasks[label] = bar.add_task(f"refine {label}", total=sc.refine.max_time, change="")
        bar.update(tasks[label], completed=t, change=f"{change:.2e} / {sc.refine.tolerance:g}")

    with bar:
        res = dubins.run(sc, out, case=case.value, progress=tick, loop=closed_loop)
    table = Table(title=f"Dubins car, grid {' x '.join(map(str, res.grid['shape']))}")
    for col in ("case", "compatible", "in FS set", "lost", "converged", "solve s"):
        table.add_column(col, justify="right", no_wrap=True)
    for k, c in res.cases.items():
        table.add_row(
            f"{k} {c.cbfs}",
            f"{100 * c.compatible_fraction:.1f} %",
            f"{100 * c.fs_safe_fraction:.1f} %",
            f"{100 * c.compatible_not_invariant_fraction:.1f} %",
            "yes" if c.converged else "NO",
            f"{c.solver_s:.1f}",
        )
    console.print(table)
    console.print(
        "fractions of the obstacle-free grid states; lost: the share of the compatible "
        "states outside the refined FS-CBF's set (not control invariant)"
    )
    console.print(f"wall time {res.wall_s:.1f} s; written to {out}")
