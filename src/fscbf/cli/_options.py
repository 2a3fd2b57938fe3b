"""The options several commands take: the output folder, the filter, the FS volume
estimator (choices from the registries), batches and where they run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer

from ..controllers import CONTROLLERS, PAPER_FILTERS, controller_names
from ..studies import FSParams, check_out
from ._common import fail


def _out(value: Path) -> Path:
    """`--out`: a folder that can be created and written, checked before any computing."""
    try:
        return check_out(value, create=False)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None


def kinds(controller: str) -> tuple[str, ...]:
    """The registry names `--controller` selects (`both`: the CBF-QP and the FS-CBF-QP;
    `all`: every registered filter, the MPC filters too)."""
    if controller == "both":
        return PAPER_FILTERS
    return tuple(CONTROLLERS) if controller == "all" else (controller,)


Out = Annotated[Path, typer.Option(callback=_out, help="Output folder (created).")]

Controllers = Annotated[
    Literal[(*CONTROLLERS, "both", "all")],  # type: ignore[valid-type]
    typer.Option(
        help="Which filter: one of the registry's, `both` (the CBF-QP and the FS-CBF-QP) or"
        " `all` (also the CBF-MPC and the FS-CBF-MPC)."
    ),
]


def _controller_list(value: str) -> str:
    """`--controllers`: registry names, comma-separated, checked before any computing."""
    try:
        controller_names(value)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    return value


ControllerList = Annotated[
    str,
    typer.Option(
        callback=_controller_list,
        help="Comma-separated filters of the registry, e.g. cbf-qp,fs-cbf-qp,cbf-mpc,fs-cbf-mpc"
        " (the MPC filters with the scenario's \\[mpc] settings).",
    ),
]
FSMethod = Literal[FSParams.METHODS]  # type: ignore[valid-type]
Method = Annotated[
    FSMethod | None,
    typer.Option(show_default="the scenario's", help="The FS-CBF-QP's volume estimator."),
]
Chunk = Annotated[
    int, typer.Option(min=1, help="Samples per vmapped batch (Ctrl-C stops between batches).")
]


def _backend(value: str) -> str:
    from ..sim import check_backend

    try:
        check_backend(value)
    except (ValueError, ImportError) as err:
        raise fail("--backend", str(err)) from None
    return value


Backend = Annotated[
    Literal["local", "ray"],
    typer.Option(
        callback=_backend,
        help="Where the batches run: `local` (this process) or `ray` (one Ray task per batch;"
        " pip install 'fscbf\\[ray]').",
    ),
]
Address = Annotated[
    str | None,
    typer.Option(
        help="With --backend ray: the Ray cluster to join (ray.init(address=...)); default a"
        " local Ray instance."
    ),
]
Resume = Annotated[
    bool,
    typer.Option(
        help="Take the batches an interrupted run left in OUT/.chunks/ (same settings) and run"
        " only the missing ones."
    ),
]
