"""The Dubins study's figures: value-function panels (Fig. 4) and closed-loop paths."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from . import _common
from ._common import _plt
from ._style import SYMBOL, proxies

__all__ = ["plot_reach_panels", "plot_reach_paths"]


def _reach_panel(ax: Any, panel: dict[str, Any], extent: Sequence[float], obstacles: Any) -> Any:
    """One (x, y) panel of a value at a heading: colour clipped to [0, 1], the zero level
    set of `panel["level"]` outlined, the discs drawn."""
    plt = _plt()
    values = np.asarray(panel["values"], dtype=float)
    # `extent` spans the nodes; imshow's spans pixel edges, half a cell beyond them
    hx = 0.5 * (extent[1] - extent[0]) / max(values.shape[0] - 1, 1)
    hy = 0.5 * (extent[3] - extent[2]) / max(values.shape[1] - 1, 1)
    im = ax.imshow(
        np.clip(values, 0.0, 1.0).T,
        origin="lower",
        extent=(extent[0] - hx, extent[1] + hx, extent[2] - hy, extent[3] + hy),
        vmin=0.0,
        vmax=1.0,
        cmap="viridis",
        interpolation="nearest",
    )
    level = np.asarray(panel["level"], dtype=float)
    if np.nanmin(level) < 0 < np.nanmax(level):
        xs = np.linspace(extent[0], extent[1], level.shape[0])
        ys = np.linspace(extent[2], extent[3], level.shape[1])
        ax.contour(xs, ys, level.T, levels=[0.0], colors="w", linewidths=1.2)
    for c, r in obstacles:
        ax.add_patch(plt.Circle(c, r, fill=False, ec="r", lw=1.5))
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$ [m]")
    ax.set_ylabel("$p_y$ [m]")
    ax.set_title(panel["title"], fontsize=9)
    return im


def plot_reach_panels(
    path: str,
    rows: Sequence[Sequence[dict[str, Any]]],
    extent: Sequence[float],
    obstacles: Sequence[tuple[Sequence[float], float]],
    title: str = "",
) -> None:
    """Paper Fig. 4: a grid of (x, y) panels at one heading, `rows[i][j]` a dict with
    `values` `(NX, NY)` (drawn clipped to [0, 1]), `level` `(NX, NY)` (its zero level set
    outlined in white) and `title`; `extent = (x0, x1, y0, y1)` (m); the discs (red)."""
    plt = _plt()
    nr, nc = len(rows), max(len(r) for r in rows)
    fig, axes = plt.subplots(
        nr, nc, figsize=(3.6 * nc + 1.0, 3.5 * nr + 0.4), squeeze=False, layout="constrained"
    )
    im = None
    for i, row in enumerate(rows):
        for j in range(nc):
            ax = axes[i][j]
            if j < len(row):
                im = _reach_panel(ax, row[j], extent, obstacles)
            else:
                ax.set_axis_off()
    if im is not None:
        cb = fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.85)
        cb.set_label("value, clipped to [0, 1]")
    if title:
        fig.suptitle(title, fontsize=10)
    _common._save(fig, path, dpi=120)


def plot_reach_paths(
    path: str,
    panel: dict[str, Any],
    extent: Sequence[float],
    obstacles: Sequence[tuple[Sequence[float], float]],
    paths: dict[str, Sequence[tuple[np.ndarray, str]]],
    goal: Sequence[float],
    title: str = "",
) -> None:
    """Closed-loop paths (`{label: [(x: (T, 3), outcome), ...]}`: a dot at each start, a
    cross where the outcome is `"failed"`) over one panel (as in
    :func:`plot_reach_panels`) with the goal."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.6, 4.8), layout="constrained")
    im = _reach_panel(ax, panel, extent, obstacles)
    styles = ["-", "--", ":", "-."]
    for k, (label, runs) in enumerate(paths.items()):
        col = f"C{k + 1}"
        for i, (x, outcome) in enumerate(runs):
            x = np.asarray(x)
            ax.plot(
                x[:, 0], x[:, 1], styles[k % 4], color=col, lw=1.6, label=label if i == 0 else None
            )
            ax.plot(*x[0, :2], **{**SYMBOL["start"], "ms": 6})
            if outcome == "failed":
                ax.plot(*x[-1, :2], color=col, **SYMBOL["failure"])
    ax.plot(*goal, label="goal", **SYMBOL["goal"])
    handles = [*ax.get_legend_handles_labels()[0], *proxies("start", "failure")]
    ax.legend(handles=handles, fontsize=7, loc="lower right")
    fig.colorbar(im, ax=ax, shrink=0.85).set_label("value, clipped to [0, 1]")
    if title:
        ax.set_title(title, fontsize=9)
    _common._save(fig, path, dpi=120)
