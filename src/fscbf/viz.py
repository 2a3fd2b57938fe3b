"""Figures from results: trajectories in the plane and feasible control polygons.

Plotting only (numpy, scipy, matplotlib); no maths the library relies on lives here.
matplotlib is imported lazily with the non-interactive Agg backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

__all__ = ["plot_feasible_polygon", "plot_trajectory_figure", "polygon_vertices"]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def polygon_vertices(A: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Vertices `(V, 2)` of `{u | A u <= b}` in counter-clockwise order; `(0, 2)` if empty
    or of zero area."""
    A, b = np.asarray(A, float), np.asarray(b, float)
    if mask is not None:
        A, b = A[np.asarray(mask)], b[np.asarray(mask)]
    nrm = np.linalg.norm(A, axis=1)
    keep = nrm > 0
    if np.any(b[~keep] < 0):
        return np.zeros((0, 2))
    A, b, nrm = A[keep], b[keep], nrm[keep]
    # Chebyshev centre: an interior point for the halfspace intersection
    lp = linprog([0, 0, -1], A_ub=np.c_[A, nrm], b_ub=b, bounds=[(None, None)] * 2 + [(0, None)])
    if lp.status != 0 or lp.x[2] <= 1e-12:
        return np.zeros((0, 2))
    hs = HalfspaceIntersection(np.c_[A, -b], lp.x[:2])
    v = hs.intersections
    c = v.mean(axis=0)
    return v[np.argsort(np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0]))]


def plot_feasible_polygon(
    ax: Any,
    A: np.ndarray,
    b: np.ndarray,
    mask: np.ndarray | None = None,
    u_ref: np.ndarray | None = None,
    u: np.ndarray | None = None,
    lim: float | None = None,
    title: str | None = None,
) -> None:
    """Draw the feasible control polygon (green), its constraint lines (dotted), `u_ref`
    and the filtered `u` on `ax` (paper Fig. 3 b-d, Fig. 5 c-f)."""
    A, b = np.asarray(A, float), np.asarray(b, float)
    mask = np.ones(len(b), bool) if mask is None else np.asarray(mask)
    v = polygon_vertices(A, b, mask)
    pts = [v.reshape(-1, 2)] + [np.reshape(q, (1, 2)) for q in (u_ref, u) if q is not None]
    lim = lim or 1.15 * max(1.0, float(np.abs(np.concatenate(pts)).max()))
    s = np.linspace(-2 * lim, 2 * lim, 2)
    for a_i, b_i in zip(A[mask], b[mask], strict=True):
        if abs(a_i[1]) > abs(a_i[0]):
            ax.plot(s, (b_i - a_i[0] * s) / a_i[1], ":", color="0.5", lw=0.8)
        elif abs(a_i[0]) > 0:
            ax.plot((b_i - a_i[1] * s) / a_i[0], s, ":", color="0.5", lw=0.8)
    if len(v):
        ax.fill(v[:, 0], v[:, 1], color="tab:green", alpha=0.4, label="feasible $U_c$")
    else:
        ax.text(0.5, 0.5, "empty", transform=ax.transAxes, ha="center", color="tab:red")
    if u_ref is not None:
        ax.plot(*np.asarray(u_ref), "s", color="tab:orange", label="$u_{ref}$")
    if u is not None:
        ax.plot(*np.asarray(u), "o", color="tab:blue", label="$u$")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    if title:
        ax.set_title(title, fontsize=9)


def plot_trajectory_figure(
    path: str,
    xy: np.ndarray,
    circles: Sequence[tuple[Sequence[float], float]],
    goal: Sequence[float],
    snapshots: Sequence[dict[str, Any]] = (),
    title: str = "",
) -> None:
    """Save a figure: the path among circular obstacles, plus one feasible-polygon panel
    per snapshot (`{"t", "A", "b", "mask", "u_ref", "u", "xy"}`)."""
    plt = _plt()
    k = len(snapshots)
    fig = plt.figure(figsize=(5 + 2.6 * ((k + 1) // 2), 5))
    grid = fig.add_gridspec(2, 2 + (k + 1) // 2)
    ax = fig.add_subplot(grid[:, :2])
    for c, r in circles:
        ax.add_patch(plt.Circle(c, r, color="k", alpha=0.85))
    ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=1.5, label="robot")
    ax.plot(*xy[0], "o", color="tab:blue")
    ax.plot(*goal, "*", color="tab:red", ms=12, label="goal")
    for i, snap in enumerate(snapshots):
        ax.plot(*snap["xy"], "x", color="tab:purple")
        ax.annotate(
            f"t={snap['t']:.1f}", snap["xy"], fontsize=8, xytext=(3, 3), textcoords="offset points"
        )
        ncols = (k + 1) // 2
        sub = fig.add_subplot(grid[i // ncols, 2 + i % ncols])
        plot_feasible_polygon(
            sub,
            snap["A"],
            snap["b"],
            snap["mask"],
            snap["u_ref"],
            snap["u"],
            title=f"t = {snap['t']:.2f} s",
        )
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
