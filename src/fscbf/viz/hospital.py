"""The hospital study's figures: the floor with the paths and the animation."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from . import _common
from ._common import (
    _atomic,
    _color,
    _conflict,
    _label,
    _plt,
    _status_name,
    plot_feasible_polygon,
    polygon_legend,
)
from ._style import SYMBOL, controller_style, label_axes, proxies

__all__ = ["animate_hospital", "plot_hospital"]

#: the contact kinds of :attr:`fscbf.studies.hospital.Contacts.kind`
NO_CONTACT, PASSIVE, ACTIVE = 0, 1, 2


def _first_states(kind: np.ndarray) -> np.ndarray:
    """`kind: (T+1, N)` contact kinds -> the same, kept only at each contact's first state
    (a contact is a maximal run of states in contact with one human)."""
    kind = np.asarray(kind)
    prev = np.concatenate([np.zeros_like(kind[:1]), kind[:-1]], axis=0)
    return np.where(prev == NO_CONTACT, kind, NO_CONTACT)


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
    contacts: dict[str, np.ndarray] | None = None,
) -> None:
    """Paper Fig. 2b-like: one panel per controller (`{registry name: Trajectory}` with
    `env` recorded: groups `"humans"` and `"hits"`), each with the map, the planned path
    (green), the driven path, the humans' tracks (blue) and, at the step indices
    `snapshots[name]`, the robot and its active ray hits, the nearest obstacle points (red).
    Orange crosses mark steps where the filter was infeasible. `contacts[name]: (T+1, N)`
    int, the human contacts' kinds per state and human
    (:attr:`fscbf.studies.hospital.Contacts.kind`): the robot's position at each contact's
    first state is marked by kind (active: red triangle, passive: purple ring)."""
    plt = _plt()
    n = len(trajs)
    occ = np.asarray(grid.occupied)
    aspect = occ.shape[0] / occ.shape[1]
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, min(4.2 * aspect, 9) + 0.6), squeeze=False)
    marked: set[str] = set()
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
        if contacts is not None and name in contacts:
            for kind, label in ((ACTIVE, "contact_active"), (PASSIVE, "contact_passive")):
                k = np.unique(np.nonzero(_first_states(contacts[name]) == kind)[0])
                if len(k):
                    ax.plot(x[k, 0], x[k, 1], **SYMBOL[label])
                    marked.add(label)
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
    kinds = [k for k in ("contact_active", "contact_passive") if k in marked]
    handles = [*seen.values(), humans, *proxies("failure", *kinds)]
    fig.legend(handles=handles, fontsize=7, loc="lower center", ncol=4, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    _common._save(fig, path, dpi=130)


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
    contacts: np.ndarray | None = None,
) -> None:
    """A GIF following the robot (a `2 view` m square window): the map, planned path, the
    robot disc and heading, the humans' discs (active rows dark), the ray hits (red) and,
    on the right, the feasible polygon with `u_ref` and `u` (the symbols of
    :func:`plot_hospital` and :func:`plot_polygon_grid`). At most `max_frames` frames,
    evenly spaced, the last held `hold` s; an infeasible step is titled so, the robot
    crossed out and the conflicting rows highlighted. With `contacts: (T+1, N)` (the
    contacts' kinds, :attr:`fscbf.studies.hospital.Contacts.kind`) a human in contact is
    ringed by kind (active red, passive purple) and the title counts the contacts so far
    (frames are thinned: the count sees every state)."""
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
    kind = np.zeros(hp.shape[:2], dtype=int) if contacts is None else np.asarray(contacts)
    first = _first_states(kind)
    so_far = {c: np.cumsum(np.sum(first == c, axis=1)) for c in (ACTIVE, PASSIVE)}
    ring = {ACTIVE: SYMBOL["contact_active"]["color"], PASSIVE: SYMBOL["contact_passive"]["mec"]}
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
            if kind[k, j] != NO_CONTACT:
                ax.add_patch(
                    plt.Circle(hp[k, j], human_radius, fill=False, lw=2.2, ec=ring[kind[k, j]])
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
        touched = ""
        if contacts is not None:
            touched = f"\ncontacts so far: {so_far[ACTIVE][k]} active, {so_far[PASSIVE][k]} passive"
        ax.set_title(f"{title}  t = {k * dt:.1f} s  v = {x[k, 3]:.2f} m/s{flag}{touched}",
                     fontsize=9, color="tab:red" if bad else "k")  # fmt: skip
        conflict = _conflict(tr.A[k], tr.b[k], tr.mask[k]) if bad else None
        plot_feasible_polygon(
            axu, tr.A[k], tr.b[k], tr.mask[k], tr.u_ref[k], None if bad else tr.u[k],
            lim=ulim, conflict=conflict, title="feasible space $U_c$",
        )  # fmt: skip
        axu.legend(handles=polygon_legend(), fontsize=6, loc="lower left")

    anim = FuncAnimation(fig, draw, frames=frames)
    _atomic(lambda tmp: anim.save(tmp, writer=PillowWriter(fps=fps)), path)
    plt.close(fig)
