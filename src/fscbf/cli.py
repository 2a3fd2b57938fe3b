"""The `fscbf` command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(
    help="fscbf: feasible-space control barrier functions. Case studies, demo and benchmarks.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()


def _version(value: bool) -> None:
    if value:
        from . import __version__

        console.print(f"fscbf {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show version.")
    ] = False,
) -> None:
    """fscbf command line."""


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("results/demo"),
    scenario: Annotated[
        Path | None, typer.Option(help="Scenario TOML (default: built-in three circles).")
    ] = None,
) -> None:
    """Single integrator crossing three circles under the CBF-QP; writes a figure and a
    summary."""
    from .studies import three_circles

    summary = three_circles.run(out, scenario or three_circles.SCENARIO)
    table = Table(title="fscbf demo: CBF-QP, three circles")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for k, v in summary.items():
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    console.print(table)
