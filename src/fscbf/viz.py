"""Figures from results: trajectories in the plane and feasible control polygons.

Plotting only (numpy, scipy, matplotlib); no maths the library relies on lives here.
matplotlib is imported lazily with the non-interactive Agg backend.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.spatial import HalfspaceIntersection

from ._figstyle import (
    SYMBOL,
    controller_style,
    draw_zones,
    label_axes,
    proxies,
    time_marks,
)

__all__ = [
    "animate_crowd",
    "plot_crowd_paths",
    "plot_feasible_polygon",
    "plot_kv_sweep",
    "plot_polygon_grid",
    "plot_reach_panels",
    "plot_reach_paths",
    "plot_trajectory_figure",
    "plot_volume_series",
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
    from .geometry import GeometryStatus, chebyshev_ball
    from .polytope import Polytope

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
    plt.close(fig)


def _color(name: str, index: int = 0) -> str:
    return controller_style(name, index)["color"]


def _label(name: str) -> str:
    """The display label of a controller registry name (`"cbf-qp"` -> `"CBF-QP"`)."""
    from .controllers import CONTROLLERS

    return CONTROLLERS[name].label if name in CONTROLLERS else name


def _status_name(status: Any) -> str:
    from .controllers import StepStatus

    return StepStatus(int(status)).name


def _conflict(A: np.ndarray, b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The rows that prove `{u | A u <= b}` empty (:func:`fscbf.diagnose`): `(N,)` bool."""
    from .geometry import diagnose
    from .polytope import Polytope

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
    _atomic(lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight"), path)


def plot_crowd_paths(
    path: str,
    trajs: dict[str, Any],
    zones: Sequence[tuple[Sequence[float], float]],
    goal: Sequence[float],
    title: str = "",
) -> None:
    """Robot paths of several controllers (`{registry name: Trajectory}` with `env`
    recorded, the humans in its group `"humans"`) with the humans' paths, prohibited zones,
    the start and the goal (paper Fig. 5 a-b). Dots every second along each path show
    where the robot braked, reversed or turned; a cross marks where a controller became
    infeasible."""
    plt = _plt()
    fig, (ax, axv) = plt.subplots(
        2, 1, figsize=(8.5, 6.2), gridspec_kw={"height_ratios": [3, 1.1]}, layout="constrained"
    )
    draw_zones(ax, zones)
    longest = max(trajs.values(), key=_steps_run)
    if longest.env is not None:
        hp = np.asarray(longest.env["humans"].positions)[: _steps_run(longest) + 1]
        for j in range(hp.shape[1]):
            ax.plot(hp[:, j, 0], hp[:, j, 1], "-", **SYMBOL["human_path"])
            ax.plot(*hp[0, j], **SYMBOL["human"])
    handles = []
    for i, (name, tr) in enumerate(trajs.items()):
        k = _steps_run(tr)
        x = np.asarray(tr.x)[: k + 1]
        style = controller_style(name, i)
        (line,) = ax.plot(x[:, 0], x[:, 1], label=f"{_label(name)}: {k * float(tr.dt):.2f} s",
                          **style)  # fmt: skip
        handles.append(line)
        t = np.asarray(tr.t)[: k + 1]
        time_marks(ax, t, x[:, :2], style["color"])
        axv.plot(t, x[:, 3] if x.shape[1] > 3 else np.hypot(*np.gradient(x[:, :2], axis=0).T)
                 / float(tr.dt), **style)  # fmt: skip
        if k < len(tr.status):
            ax.plot(*x[-1, :2], color=style["color"], **SYMBOL["failure"])
            axv.plot(t[-1], x[-1, 3] if x.shape[1] > 3 else 0.0, color=style["color"],
                     **SYMBOL["failure"])  # fmt: skip
    x0 = np.asarray(next(iter(trajs.values())).x)[0]
    ax.plot(*x0[:2], **SYMBOL["start"])
    ax.plot(*goal, **SYMBOL["goal"])
    ax.set_aspect("equal")
    label_axes(ax, "x", "y")
    handles += proxies("start", "goal", "failure", "human", "zone", "time")
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(title or "robot paths", fontsize=10)
    axv.axhline(0.0, color="0.6", lw=0.6)
    label_axes(axv, "t", "speed v [m/s]")
    axv.set_title("speed along the path (< 0: reversing)", fontsize=8)
    axv.grid(True, alpha=0.3)
    _save(fig, path, dpi=120)
    plt.close(fig)


def _gain_paths(ax: Any, by_gain: dict[str, tuple[np.ndarray, float, str]], text: bool) -> None:
    lines, marks = ["-", "--", ":", "-."], ["o", "s", "^", "D", "v"]
    n = len(by_gain)
    for i, (label, (x, T, end)) in enumerate(by_gain.items()):
        x = np.asarray(x)
        every = max(1, len(x) // 8)
        tail = "" if end == "horizon" else f" ({end})"
        ax.plot(
            x[:, 0],
            x[:, 1],
            lines[i % 4],
            color=f"C{i}",
            marker=marks[i % 5],
            ms=5,
            markevery=(i * every // max(n, 1), every),
            lw=1.5,
            label=f"{label}: {T:.2f} s{tail}" if text else None,
        )
        if end != "horizon":
            ax.plot(*x[-1, :2], color=f"C{i}", **SYMBOL["failure"])
    ax.plot(*np.asarray(next(iter(by_gain.values()))[0])[0, :2], **SYMBOL["start"])


def plot_kv_sweep(
    path: str,
    runs: dict[str, dict[str, tuple[np.ndarray, float, str]]],
    zones: Sequence[tuple[Sequence[float], float]],
    goal: Sequence[float],
) -> None:
    """One panel per controller (`{registry name: {label: (path (k+1, n), T, end)}}`), one
    path per gain (paper Fig. 5 a-b), each gain in its own colour, line style and marker
    (staggered along the path, so coinciding paths stay apart); a cross marks where a run
    became infeasible. Paths that stay in a small part of the scene (runs that fail soon)
    are also drawn enlarged in an inset."""
    plt = _plt()
    fig, axes = plt.subplots(
        1, len(runs), figsize=(6.0 * len(runs), 5.4), squeeze=False, layout="constrained"
    )
    for ax, (ctrl, by_gain) in zip(axes[0], runs.items(), strict=True):
        draw_zones(ax, zones)
        _gain_paths(ax, by_gain, text=True)
        ax.plot(*goal, **SYMBOL["goal"])
        ax.set_aspect("equal")
        label_axes(ax, "x", "y")
        ax.set_title(_label(ctrl))
        pts = np.concatenate([np.asarray(x)[:, :2] for x, _, _ in by_gain.values()])
        lo, hi = pts.min(0), pts.max(0)
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        if np.hypot(*(hi - lo)) < 0.3 * np.hypot(x1 - x0, y1 - y0):
            c, half = (lo + hi) / 2, max(float(np.max(hi - lo)) * 0.6, 0.05)
            ins = ax.inset_axes((0.03, 0.3, 0.36, 0.4))
            draw_zones(ins, zones)
            _gain_paths(ins, by_gain, text=False)
            ins.set_xlim(c[0] - half, c[0] + half)
            ins.set_ylim(c[1] - half, c[1] + half)
            ins.set_aspect("equal")
            ins.tick_params(labelsize=6)
            ax.indicate_inset_zoom(ins, edgecolor="0.4")
        handles = [*ax.get_legend_handles_labels()[0], *proxies("start", "goal", "failure")]
        ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13),
                  ncol=3, frameon=False)  # fmt: skip
    _save(fig, path, dpi=120)
    plt.close(fig)


def plot_polygon_grid(path: str, trajs: dict[str, Any], times: Sequence[float]) -> None:
    """Feasible polygon with `u_ref` and the chosen `u` at each of `times`, one row per
    controller (paper Fig. 5 c-f), every panel on the same `(a, omega)` window, one legend
    for the figure. A time after a controller became infeasible shows the infeasible step
    itself, its conflicting rows highlighted. Trajectories need `A, b, mask` recorded."""
    plt = _plt()
    picks: dict[str, list[tuple[int, bool]]] = {}
    extent = [1.0]
    for name, tr in trajs.items():
        k_run = _steps_run(tr)
        picks[name] = []
        for ts in times:
            k = min(round(ts / float(tr.dt)), len(tr.status) - 1)
            failed = k > k_run or (k == k_run and k_run < len(tr.status))
            k = min(k, k_run, len(tr.status) - 1)
            picks[name].append((k, failed))
            v = polygon_vertices(tr.A[k], tr.b[k], tr.mask[k])
            for q in (v.reshape(-1, 2), np.asarray(tr.u_ref[k]).reshape(1, 2)):
                if q.size and np.all(np.isfinite(q)):
                    extent.append(float(np.abs(q).max()))
    lim = 1.15 * max(extent)
    fig, axes = plt.subplots(
        len(trajs), len(times), figsize=(2.9 * len(times), 3.0 * len(trajs) + 0.8),
        squeeze=False, sharex=True, sharey=True,
    )  # fmt: skip
    for row, (name, tr) in zip(axes, trajs.items(), strict=True):
        for ax, (k, failed) in zip(row, picks[name], strict=True):
            t_k = k * float(tr.dt)
            conflict = _conflict(tr.A[k], tr.b[k], tr.mask[k]) if failed else None
            plot_feasible_polygon(
                ax, tr.A[k], tr.b[k], tr.mask[k], tr.u_ref[k], None if failed else tr.u[k],
                lim=lim, conflict=conflict,
                title=f"{_label(name)}, t = {t_k:.2f} s" + (" (infeasible)" if failed else ""),
                inputs=4,
            )  # fmt: skip
            if failed:
                ax.title.set_color("tab:red")
    for ax in axes[:, 1:].ravel():
        ax.set_ylabel("")
    for ax in axes[:-1, :].ravel():
        ax.set_xlabel("")
    fig.legend(handles=polygon_legend(), loc="lower center", ncol=6, fontsize=7,
               frameon=False)  # fmt: skip
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    _save(fig, path, dpi=110)
    plt.close(fig)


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
    plt.close(fig)


def animate_crowd(
    path: str,
    tr: Any,
    zones: Sequence[tuple[Sequence[float], float]],
    goal: Sequence[float],
    *,
    controller: str = "",
    title: str = "",
    safe_distance: float = 0.5,
    fps: int = 10,
    hold: float = 2.0,
) -> None:
    """A GIF: robot, humans (with safety circles), zones, start and goal on the left (the
    symbols of :func:`plot_crowd_paths`), the feasible polygon with `u_ref` and `u` on the
    right (those of :func:`plot_polygon_grid`), one frame per `1 / fps` s until the end
    or the first infeasible step. That step is shown, the robot crossed out and the
    conflicting rows highlighted, and the last frame is held for `hold` s."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    dt = float(tr.dt)
    k_run = _steps_run(tr)
    failed = k_run < len(tr.status)
    last = min(k_run, len(tr.status) - 1)
    frames = list(range(0, last + 1, max(1, round(1 / (fps * dt)))))
    if frames[-1] != last:
        frames.append(last)
    frames += [last] * max(0, round(hold * fps))
    x = np.asarray(tr.x)
    hp = np.asarray(tr.env["humans"].positions)
    fig, (ax, axu) = plt.subplots(1, 2, figsize=(10, 4.4))
    lo = np.minimum(np.minimum(x[:, :2].min(0), hp.reshape(-1, 2).min(0)), goal) - 0.7
    hi = np.maximum(np.maximum(x[:, :2].max(0), hp.reshape(-1, 2).max(0)), goal) + 0.7
    for c, r in zones:  # the zones whole in the window
        lo, hi = np.minimum(lo, np.asarray(c) - r - 0.1), np.maximum(hi, np.asarray(c) + r + 0.1)
    # one control-space window for every frame, wide enough for u_ref
    ulim = max(4.0, 1.15 * float(np.nanmax(np.abs(np.asarray(tr.u_ref)[frames]))))
    style = controller_style(controller)
    title = title or _label(controller)
    conflict = _conflict(tr.A[last], tr.b[last], tr.mask[last]) if failed else None

    def draw(k: int) -> None:
        ax.clear()
        axu.clear()
        draw_zones(ax, zones)
        ax.plot(x[: k + 1, 0], x[: k + 1, 1], **style)
        ax.plot(*x[0, :2], **SYMBOL["start"])
        ax.arrow(*x[k, :2], 0.3 * np.cos(x[k, 2]), 0.3 * np.sin(x[k, 2]), width=0.02,
                 color=style["color"])  # fmt: skip
        for j in range(hp.shape[1]):
            ax.add_patch(plt.Circle(hp[k, j], safe_distance, color="tab:green", alpha=0.2))
            ax.plot(*hp[k, j], **SYMBOL["human"])
        ax.plot(*goal, **SYMBOL["goal"])
        end = failed and k == last
        if end:
            ax.plot(*x[k, :2], color=style["color"], **SYMBOL["failure"])
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        label_axes(ax, "x", "y")
        head = f"{title}  t = {k * dt:.2f} s"
        ax.set_title(head + ("  INFEASIBLE: the filter stops" if end else ""), fontsize=9,
                     color="tab:red" if end else "k")  # fmt: skip
        plot_feasible_polygon(
            axu, tr.A[k], tr.b[k], tr.mask[k], tr.u_ref[k], None if end else tr.u[k],
            lim=ulim, conflict=conflict if end else None, title="feasible space $U_c$",
        )  # fmt: skip
        axu.legend(handles=polygon_legend(), fontsize=6, loc="lower left")

    anim = FuncAnimation(fig, draw, frames=frames)
    _atomic(lambda tmp: anim.save(tmp, writer=PillowWriter(fps=fps)), path)
    plt.close(fig)


def _map_image(ax: Any, grid: Any) -> None:
    """An occupancy map as the background: free white, occupied black, unknown grey."""
    occ, free = np.asarray(grid.occupied), np.asarray(grid.free)
    img = np.where(occ, 0.0, np.where(free, 1.0, 0.75))
    h, w = occ.shape
    ox, oy = grid.origin[0], grid.origin[1]
    res = grid.resolution
    ax.imshow(
        img,
        cmap="gray",
        vmin=0,
        vmax=1,
        origin="lower",
        extent=(ox, ox + w * res, oy, oy + h * res),
        interpolation="nearest",
    )


def plot_hospital(
    path: str,
    grid: Any,
    planned: np.ndarray,
    trajs: dict[str, Any],
    snapshots: dict[str, Sequence[int]],
    goal: Sequence[float],
    *,
    robot_radius: float = 0.18,
) -> None:
    """Paper Fig. 2b-like: one panel per controller (`{registry name: Trajectory}` with
    `env` recorded: groups `"humans"` and `"hits"`), each with the map, the planned path
    (green), the driven path, the humans' tracks (blue) and, at the step indices
    `snapshots[name]`, the robot and its active ray hits, the nearest obstacle points (red).
    Orange crosses mark steps where the filter was infeasible."""
    plt = _plt()
    n = len(trajs)
    occ = np.asarray(grid.occupied)
    aspect = occ.shape[0] / occ.shape[1]
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, min(4.2 * aspect, 9) + 0.6), squeeze=False)
    for ax, (name, tr) in zip(axes[0], trajs.items(), strict=True):
        _map_image(ax, grid)
        ax.plot(planned[:, 0], planned[:, 1], "-", color="tab:green", lw=1.2, label="planned")
        hp = np.asarray(tr.env["humans"].positions)
        for j in range(hp.shape[1]):
            ax.plot(hp[:, j, 0], hp[:, j, 1], "-", color="tab:blue", alpha=0.35, lw=0.6)
        x = np.asarray(tr.x)
        col = _color(name)
        ax.plot(x[:, 0], x[:, 1], "-", color=col, lw=1.6, label="driven")
        bad = np.nonzero(np.asarray(tr.status) != 0)[0]
        if len(bad):
            ax.plot(x[bad, 0], x[bad, 1], "x", color="tab:orange", ms=4, label="infeasible steps")
            ax.plot(*x[bad[0], :2], color=col, **SYMBOL["failure"])
        hits = np.asarray(tr.env["hits"].positions)
        act = np.asarray(tr.env["hits"].active)
        for i, k in enumerate(snapshots[name]):
            k = min(int(k), len(x) - 1)
            pts = hits[k][act[k]]
            ax.plot(
                pts[:, 0],
                pts[:, 1],
                ".",
                color="red",
                ms=4,
                label="wall points" if i == 0 else None,
            )
            ax.add_patch(plt.Circle(x[k, :2], robot_radius, fill=False, color=col, lw=1))
        ax.plot(*x[0, :2], label="start", **SYMBOL["start"])
        ax.plot(*goal, label="goal", **SYMBOL["goal"])
        ax.set_aspect("equal")
        label_axes(ax, "x", "y")
        ax.set_title(_label(name), fontsize=10)
    from matplotlib.lines import Line2D

    humans = Line2D([], [], color="tab:blue", alpha=0.5, lw=0.8, label="humans' tracks")
    seen: dict[str, Any] = {}
    for a in axes[0]:  # every panel's entries, once each ("driven" in each controller's colour)
        for h, lab in zip(*a.get_legend_handles_labels(), strict=True):
            key = f"{lab} ({a.get_title()})" if lab == "driven" else lab
            seen.setdefault(key, h)
    for key, h in seen.items():
        h.set_label(key)
    handles = [*seen.values(), humans, *proxies("failure")]
    fig.legend(handles=handles, fontsize=7, loc="lower center", ncol=4, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    _save(fig, path, dpi=130)
    plt.close(fig)


def animate_hospital(
    path: str,
    grid: Any,
    planned: np.ndarray,
    tr: Any,
    goal: Sequence[float],
    *,
    title: str = "",
    robot_radius: float = 0.18,
    human_radius: float = 0.25,
    view: float = 4.0,
    max_frames: int = 150,
    fps: int = 10,
    hold: float = 2.0,
    controller: str = "",
) -> None:
    """A GIF following the robot (a `2 view` m square window): the map, planned path, the
    robot disc and heading, the humans' discs (active rows dark), the ray hits (red) and,
    on the right, the feasible polygon with `u_ref` and `u` (the symbols of
    :func:`plot_hospital` and :func:`plot_polygon_grid`). At most `max_frames` frames,
    evenly spaced, the last held `hold` s; an infeasible step is titled so, the robot
    crossed out and the conflicting rows highlighted."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    dt = float(tr.dt)
    steps = len(tr.status)
    # at most max_frames, evenly spaced, the last step and the first infeasible one always
    frames = sorted({int(k) for k in np.linspace(0, steps - 1, max(max_frames, 2)).round()})
    bad_steps = np.flatnonzero(np.asarray(tr.status) != 0)
    if len(bad_steps) and int(bad_steps[0]) not in frames:
        near = min(frames[:-1] or frames, key=lambda k: abs(k - int(bad_steps[0])))
        frames = sorted({*frames, int(bad_steps[0])} - {near} if len(frames) >= max_frames
                        else {*frames, int(bad_steps[0])})  # fmt: skip
    frames += [frames[-1]] * max(0, round(hold * fps))  # hold the last frame
    x = np.asarray(tr.x)
    hp = np.asarray(tr.env["humans"].positions)
    ha = np.asarray(tr.env["humans"].active)
    hits = np.asarray(tr.env["hits"].positions)
    act = np.asarray(tr.env["hits"].active)
    status = np.asarray(tr.status)
    fig, (ax, axu) = plt.subplots(1, 2, figsize=(9, 4.3))
    ulim = max(4.0, 1.15 * float(np.nanmax(np.abs(np.asarray(tr.u_ref)[frames]))))

    def draw(k: int) -> None:
        ax.clear()
        axu.clear()
        _map_image(ax, grid)
        ax.plot(planned[:, 0], planned[:, 1], "-", color="tab:green", lw=1)
        ax.plot(x[: k + 1, 0], x[: k + 1, 1], "-", color="tab:blue", lw=1.2)
        for j in range(hp.shape[1]):
            ax.add_patch(
                plt.Circle(
                    hp[k, j], human_radius, color="tab:blue", alpha=0.7 if ha[k, j] else 0.25
                )
            )
        pts = hits[k][act[k]]
        ax.plot(pts[:, 0], pts[:, 1], "o", color="red", ms=3)
        robot = controller_style(controller)["color"]
        ax.add_patch(plt.Circle(x[k, :2], robot_radius, color=robot))
        ax.arrow(*x[k, :2], 0.4 * np.cos(x[k, 2]), 0.4 * np.sin(x[k, 2]), width=0.03, color="k")
        ax.plot(*goal, **SYMBOL["goal"])
        bad = status[k] != 0
        if bad:
            ax.plot(*x[k, :2], color=controller_style(controller)["color"], **SYMBOL["failure"])
        ax.set_xlim(x[k, 0] - view, x[k, 0] + view)
        ax.set_ylim(x[k, 1] - view, x[k, 1] + view)
        ax.set_aspect("equal")
        label_axes(ax, "x", "y")
        flag = f"  {_status_name(status[k])}: fallback" if bad else ""
        ax.set_title(f"{title}  t = {k * dt:.1f} s  v = {x[k, 3]:.2f} m/s{flag}", fontsize=9,
                     color="tab:red" if bad else "k")  # fmt: skip
        conflict = _conflict(tr.A[k], tr.b[k], tr.mask[k]) if bad else None
        plot_feasible_polygon(
            axu, tr.A[k], tr.b[k], tr.mask[k], tr.u_ref[k], None if bad else tr.u[k],
            lim=ulim, conflict=conflict, title="feasible space $U_c$",
        )  # fmt: skip
        axu.legend(handles=polygon_legend(), fontsize=6, loc="lower left")

    anim = FuncAnimation(fig, draw, frames=frames)
    _atomic(lambda tmp: anim.save(tmp, writer=PillowWriter(fps=fps)), path)
    plt.close(fig)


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
    _save(fig, path, dpi=120)
    plt.close(fig)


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
    _save(fig, path, dpi=120)
    plt.close(fig)
