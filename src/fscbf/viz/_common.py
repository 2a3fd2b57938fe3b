"""What every figure shares: feasible polygons (vertices, drawing, legend), the volume
over time, the three-circles trajectory figure, controller labels and colours, and saving
a figure whole or not at all."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.spatial import HalfspaceIntersection

from ._style import SYMBOL, controller_style, draw_zones, label_axes, proxies

__all__ = [
    "plot_feasible_polygon",
    "plot_trajectory_figure",
    "plot_volume_series",
    "polygon_legend",
    "polygon_vertices",
]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def polygon_vertices(A: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Vertices `(V, 2)` of `{u | A u <= b}` in counter-clockwise order; `(0, 2)` if empty,
    unbounded or of zero area (Chebyshev radius <= 1e-12); `A: (N, 2)`, `b: (N,)`,
    `mask: (N,)` bool (default all rows).

    The interior point is the library's Chebyshev centre (:func:`fscbf.chebyshev_ball`);
    scipy's `HalfspaceIntersection` only enumerates the vertices.
    """
    from ..geometry import GeometryStatus, chebyshev_ball
    from ..polytope import Polytope

    A, b = np.asarray(A, float), np.asarray(b, float)
    mask = np.ones(len(b), bool) if mask is None else np.asarray(mask, bool)
    ball = chebyshev_ball(Polytope(A, b, mask))
    if int(ball.status) != GeometryStatus.OK:
        return np.zeros((0, 2))
    nrm = np.linalg.norm(A, axis=1)
    live = mask & (nrm > 0)
    A, b, nrm = A[live], b[live], nrm[live]
    c = np.asarray(ball.center, float)
    # the margin of the centre in float64 (the ball may have been solved in float32)
    if np.min((b - A @ c) / nrm, initial=np.inf) <= 1e-12:
        return np.zeros((0, 2))
    with np.errstate(divide="ignore", invalid="ignore"):  # unbounded: vertices at infinity
        v = HalfspaceIntersection(np.c_[A, -b], c).intersections
    if not np.all(np.isfinite(v)):
        return np.zeros((0, 2))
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
    inputs: int = 4,
    conflict: np.ndarray | None = None,
    labels: tuple[str, str] = ("a", "omega"),
) -> None:
    """Draw the feasible control polygon (green) on `ax` with its rows: the CBF rows
    dotted, the last `inputs` rows (the input box) solid, the rows of `conflict: (N,)`
    (those that prove an empty `U_c`) thick red; `u_ref` and the filtered `u` (paper Fig.
    3 b-d, Fig. 5 c-f). The axes are labelled `labels` (default the unicycle's
    `(a, omega)`, with units); `lim` (default: fitted) is the half-width of the square
    window."""
    A, b = np.asarray(A, float), np.asarray(b, float)
    mask = np.ones(len(b), bool) if mask is None else np.asarray(mask, bool)
    conflict = np.zeros(len(b), bool) if conflict is None else np.asarray(conflict, bool)
    v = polygon_vertices(A, b, mask)
    pts = [v.reshape(-1, 2)] + [np.reshape(q, (1, 2)) for q in (u_ref, u) if q is not None]
    finite = [q for q in pts if np.all(np.isfinite(q))]
    lim = lim or 1.15 * max(1.0, float(np.abs(np.concatenate(finite)).max(initial=0.0)))
    s = np.linspace(-2 * lim, 2 * lim, 2)
    n_cbf = len(b) - inputs
    for i in np.flatnonzero(mask):
        a_i, b_i = A[i], b[i]
        style = "conflict_row" if conflict[i] else "input_row" if i >= n_cbf else "cbf_row"
        if abs(a_i[1]) > abs(a_i[0]):
            ax.plot(s, (b_i - a_i[0] * s) / a_i[1], **SYMBOL[style])
        elif abs(a_i[0]) > 0:
            ax.plot((b_i - a_i[1] * s) / a_i[0], s, **SYMBOL[style])
    if len(v):
        ax.fill(v[:, 0], v[:, 1], **SYMBOL["polygon"])
    else:
        ax.text(0.03, 0.95, "$U_c$ empty", transform=ax.transAxes, ha="left", va="top",
                color="tab:red", fontsize=8, weight="bold",
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8})  # fmt: skip
    if u_ref is not None and np.all(np.isfinite(u_ref)):
        ax.plot(*np.asarray(u_ref), **SYMBOL["u_ref"])
    if u is not None and len(v) and np.all(np.isfinite(u)):
        ax.plot(*np.asarray(u), **SYMBOL["u"])
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    label_axes(ax, *labels)
    if title:
        ax.set_title(title, fontsize=9)


def polygon_legend() -> list[Any]:
    """The legend handles of :func:`plot_feasible_polygon`'s symbols."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [
        Patch(facecolor=SYMBOL["polygon"]["color"], alpha=0.35, label="feasible $U_c$"),
        Line2D([], [], label="$u_{ref}$ (nominal)", **SYMBOL["u_ref"]),
        Line2D([], [], label="$u$ (filtered)", **SYMBOL["u"]),
        Line2D([], [], label="CBF row", **SYMBOL["cbf_row"]),
        Line2D([], [], label="input bound", **SYMBOL["input_row"]),
        Line2D([], [], label="conflicting rows (infeasible)", **SYMBOL["conflict_row"]),
    ]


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
    fig = plt.figure(figsize=(5 + 2.6 * ((k + 1) // 2), 5.4))
    grid = fig.add_gridspec(2, 2 + (k + 1) // 2)
    ax = fig.add_subplot(grid[:, :2])
    draw_zones(ax, circles)
    ax.plot(xy[:, 0], xy[:, 1], label="robot (CBF-QP)", **controller_style("cbf-qp"))
    ax.plot(*xy[0], label="start", **SYMBOL["start"])
    ax.plot(*goal, label="goal", **SYMBOL["goal"])
    # one window for every polygon panel
    extent = [1.0]
    for snap in snapshots:
        for q in (polygon_vertices(snap["A"], snap["b"], snap["mask"]), snap["u_ref"], snap["u"]):
            q = np.asarray(q, float).reshape(-1, 2)
            if q.size and np.all(np.isfinite(q)):
                extent.append(float(np.abs(q).max()))
    lim = 1.15 * max(extent)
    for i, snap in enumerate(snapshots):
        ax.plot(*snap["xy"], "x", color="tab:purple", label="snapshot" if i == 0 else None)
        ax.annotate(
            f"t={snap['t']:.1f} s", snap["xy"], fontsize=8, xytext=(3, 3),
            textcoords="offset points",
        )  # fmt: skip
        ncols = (k + 1) // 2
        sub = fig.add_subplot(grid[i // ncols, 2 + i % ncols])
        plot_feasible_polygon(
            sub,
            snap["A"],
            snap["b"],
            snap["mask"],
            snap["u_ref"],
            snap["u"],
            lim=lim,
            title=f"t = {snap['t']:.2f} s",
            labels=(r"$u_x$ [m/s]", r"$u_y$ [m/s]"),
        )
    ax.set_aspect("equal")
    ax.legend(handles=[*ax.get_legend_handles_labels()[0], *proxies("zone")], loc="best",
              fontsize=8)  # fmt: skip
    ax.set_title(title)
    label_axes(ax, "x", "y")
    if snapshots:
        fig.legend(handles=polygon_legend()[:5], loc="lower center", ncol=5, fontsize=7,
                   frameon=False)  # fmt: skip
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    _save(fig, path, dpi=120)


def _color(name: str, index: int = 0) -> str:
    return controller_style(name, index)["color"]


def _label(name: str) -> str:
    """The display label of a controller registry name (`"cbf-qp"` -> `"CBF-QP"`)."""
    from ..controllers import CONTROLLERS

    return CONTROLLERS[name].label if name in CONTROLLERS else name


def _status_name(status: Any) -> str:
    from ..controllers import StepStatus

    return StepStatus(int(status)).name


def _conflict(A: np.ndarray, b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The rows that prove `{u | A u <= b}` empty (:func:`fscbf.diagnose`): `(N,)` bool."""
    from ..geometry import diagnose
    from ..polytope import Polytope

    return np.asarray(diagnose(Polytope(np.asarray(A), np.asarray(b), np.asarray(mask))).conflict)


def _steps_run(tr: Any) -> int:
    return int(tr.steps_run)


def _atomic(write: Callable[[str], None], path: str) -> None:
    """`write(tmp)` to a temporary beside `path`, then rename: whole or not at all."""
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{ext}"
    try:
        write(tmp)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    os.replace(tmp, path)


def _save(fig: Any, path: str, dpi: int) -> None:
    """Save `fig` to `path` whole or not at all, and close it (the last thing a figure
    function does)."""
    _atomic(lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight"), path)
    _plt().close(fig)


def plot_volume_series(
    path: str,
    series: Sequence[tuple[str, str, np.ndarray, np.ndarray]],
    epsilon: float | None = None,
    failures: dict[str, float] | None = None,
) -> None:
    """Volume of `U_c` over time: `[(controller registry name, quantity, t, V), ...]` with
    `quantity` `"exact"` (solid) or an estimator's name (dotted), one colour per
    controller, on a log axis (an empty `U_c`, V = 0, drawn at the axis floor and marked
    by a cross at `failures[name]`, the time the controller became infeasible); `epsilon`:
    the FS barrier's level, a horizontal line."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 3.8))
    positive = [np.asarray(v)[np.asarray(v) > 0] for _, _, _, v in series]
    positive = [p for p in positive if p.size]
    top = max(max((float(p.max()) for p in positive), default=1.0), epsilon or 0.0)
    low = min((float(p.min()) for p in positive), default=top * 1e-3)
    floor = 10 ** np.floor(np.log10(min(low, (epsilon or low) / 10, top * 1e-3)))
    for i, (name, quantity, t, v) in enumerate(series):
        style = controller_style(name, i)
        if quantity != "exact":
            style.update(ls=":", lw=1.4)
        v = np.asarray(v, float)
        label = f"{_label(name)}: {'exact area' if quantity == 'exact' else quantity}"
        # an empty U_c (V = 0) at the floor; a missing estimate (NaN) left out
        ax.plot(t, np.where(v == 0, floor, v), label=label, **style)
    for i, (name, t_fail) in enumerate((failures or {}).items()):
        ax.plot(t_fail, floor, color=controller_style(name, i)["color"], clip_on=False,
                **SYMBOL["failure"])  # fmt: skip
    ax.annotate(r"$U_c = \emptyset$ (V = 0)", (0.005, floor), xycoords=("axes fraction", "data"),
                ha="left", va="bottom", fontsize=7, color="0.3")  # fmt: skip
    if epsilon:
        ax.axhline(epsilon, color="0.4", lw=0.8, ls="-.")
        ax.annotate(rf"$\epsilon$ = {epsilon:g}", (0.995, epsilon), xycoords=("axes fraction",
                    "data"), ha="right", va="bottom", fontsize=7, color="0.3")  # fmt: skip
    ax.set_yscale("log")
    ax.set_ylim(floor * 0.8, top * 2)
    label_axes(ax, "t", "volume")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(handles=[*ax.get_legend_handles_labels()[0], *proxies("failure")], fontsize=7,
              loc="center right")  # fmt: skip
    fig.tight_layout()
    _save(fig, path, dpi=120)
