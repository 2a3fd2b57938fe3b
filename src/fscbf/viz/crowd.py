"""The crowd study's figures: paths with the humans, the k_v sweep, the polygon grid of
Fig. 5 c-f and the animation."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from . import _common
from ._common import (
    _atomic,
    _conflict,
    _label,
    _plt,
    _steps_run,
    plot_feasible_polygon,
    polygon_legend,
    polygon_vertices,
)
from ._style import SYMBOL, controller_style, draw_zones, label_axes, proxies, time_marks

__all__ = ["animate_crowd", "plot_crowd_paths", "plot_kv_sweep", "plot_polygon_grid"]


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
    _common._save(fig, path, dpi=120)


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
    _common._save(fig, path, dpi=120)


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
    _common._save(fig, path, dpi=110)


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
