"""`fscbf bench`: the benchmark suite, each entry a ratio to a reference."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..bench import ENTRIES as BENCH_ENTRIES
from ._common import FAILED, console, error, guarded
from .reach import Precision


@guarded
def bench_cmd(
    quick: Annotated[
        bool,
        typer.Option(
            "--quick", help="Small sizes and few repetitions (under a minute; run by CI)."
        ),
    ] = False,
    json_path: Annotated[
        Path | None,
        typer.Option(
            "--json", help="Also write the report here as JSON (whole or nothing); default: none."
        ),
    ] = None,
    only: Annotated[
        list[str] | None,
        typer.Option(
            "--only",
            metavar="ENTRY",
            help="Run only this entry (repeatable; default: every entry): "
            + ", ".join(BENCH_ENTRIES)
            + ".",
        ),
    ] = None,
    precision: Annotated[
        Precision, typer.Option("--precision", help="Float precision of every entry.")
    ] = Precision.float64,
    seed: Annotated[int, typer.Option(help="Seed of the sampled states and polytopes.")] = 0,
) -> None:
    """Benchmarks, each a ratio to a reference measured in the same run (needs the
    references: pip install 'fscbf\\[bench]')."""
    from .. import bench

    def tick(name: str) -> None:
        console.print(f"[dim]running {name} ...[/dim]")

    try:
        report = bench.run(
            quick=quick,
            only=tuple(only or ()),
            precision=precision.value,
            seed=seed,
            progress=tick,
        )
    except RuntimeError as err:
        raise error(str(err), FAILED) from None
    import jax

    report["machine"]["compilation_cache"] = jax.config.jax_compilation_cache_dir or None
    mach = report["machine"]
    table = Table(
        title=f"fscbf bench ({mach['precision']}, {mach['cores']} cores, {mach['cpu']}, "
        f"jax {mach['jax']} on {mach['backend']})"
    )
    for col in ("entry", "ours", "reference", "reference time", "ratio"):
        table.add_column(col, justify="left" if col in ("entry", "reference") else "right")
    for r in report["results"]:
        table.add_row(
            r["name"],
            _us(r["ours_us"]),
            r["reference"],
            _us(r["reference_us"]),
            f"{r['ratio']:.1f}x",
        )
    console.print(table)
    console.print("ratio = reference time / ours (> 1: fscbf is faster)")
    if json_path is not None:
        bench.write_json(report, json_path)
        console.print(f"wrote {json_path}")


def _us(v: float) -> str:
    return f"{v:.1f} us" if v < 1e4 else f"{v / 1e3:.1f} ms"
