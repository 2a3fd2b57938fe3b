"""One look for every figure of every study: the colours and line styles of the
controllers, the symbols of the scene (start, goal, failure, humans, zones), the rows of a
feasible polygon, axis labels with units, and time cues along paths.

`fscbf.viz` draws with these and nothing else, so a symbol means the same in every figure
and animation; a new study's figure takes them from here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: line style of each controller (registry name), in paths, series and polygons
CONTROLLER: dict[str, dict[str, Any]] = {
    "cbf-qp": {"color": "tab:red", "ls": "--", "lw": 1.8},
    "fs-cbf-qp": {"color": "tab:blue", "ls": "-", "lw": 1.8},
}

#: the scene's symbols (keyword arguments of `ax.plot`, or of patches for the discs)
SYMBOL: dict[str, dict[str, Any]] = {
    "start": {"marker": "o", "mfc": "white", "mec": "k", "ms": 8, "ls": "none", "zorder": 5},
    "goal": {"marker": "*", "color": "gold", "mec": "k", "ms": 15, "ls": "none", "zorder": 5},
    "failure": {"marker": "X", "mec": "k", "ms": 11, "ls": "none", "zorder": 6},
    "human": {"marker": "o", "color": "tab:green", "ms": 5, "ls": "none"},
    "human_path": {"color": "tab:green", "alpha": 0.5, "lw": 1.0},
    "zone": {"color": "0.2", "alpha": 0.85},
    "u": {"marker": "o", "color": "tab:blue", "ms": 7, "ls": "none", "zorder": 5},
    "u_ref": {"marker": "s", "color": "tab:orange", "ms": 7, "ls": "none", "zorder": 5},
    "polygon": {"color": "tab:green", "alpha": 0.35},
    "cbf_row": {"color": "0.45", "ls": ":", "lw": 0.9},
    "input_row": {"color": "0.15", "ls": "-", "lw": 0.7},
    "conflict_row": {"color": "tab:red", "ls": "-", "lw": 2.0},
    "time_mark": {"marker": "o", "ms": 3.5, "ls": "none"},
    # the first state of a human contact, by fault (fscbf.studies.hospital.human_contacts)
    "contact_active": {
        "marker": "^",
        "color": "tab:red",
        "mec": "k",
        "ms": 8,
        "ls": "none",
        "zorder": 7,
    },
    "contact_passive": {
        "marker": "o",
        "mfc": "none",
        "mec": "tab:purple",
        "mew": 1.8,
        "ms": 8,
        "ls": "none",
        "zorder": 7,
    },
}

#: axis labels, with units
LABEL = {
    "x": "x [m]",
    "y": "y [m]",
    "t": "t [s]",
    "a": r"$a$ [m/s$^2$]",
    "omega": r"$\omega$ [rad/s]",
    "volume": r"area of $U_c$ [(m/s$^2$)(rad/s)]",
}


def controller_style(name: str, index: int = 0) -> dict[str, Any]:
    """The line style of controller `name` (another name: the `index`-th default colour)."""
    return dict(CONTROLLER.get(name, {"color": f"C{index}", "ls": "-", "lw": 1.8}))


def label_axes(ax: Any, x: str, y: str) -> None:
    """Axis labels from :data:`LABEL` (or the given text)."""
    ax.set_xlabel(LABEL.get(x, x))
    ax.set_ylabel(LABEL.get(y, y))


def time_marks(
    ax: Any, t: np.ndarray, xy: np.ndarray, color: str, every: float = 1.0, text: bool = True
) -> None:
    """Dots along the path `xy: (T, 2)` (times `t: (T,)`, s) at every `every` s, each
    whole one labelled (`1 s`, `2 s`, ...): where the robot braked, the dots bunch."""
    t, xy = np.asarray(t, float), np.asarray(xy, float)
    if len(t) < 2:
        return
    marks = np.arange(every, t[-1] + 1e-9, every)
    idx = np.clip(np.searchsorted(t, marks - 1e-9), 0, len(t) - 1)
    ax.plot(xy[idx, 0], xy[idx, 1], color=color, **SYMBOL["time_mark"])
    # an arrowhead half-way between marks: the direction of travel (reversals show)
    half = np.clip(np.searchsorted(t, np.arange(every / 2, t[-1], every)), 1, len(t) - 1)
    for i in half:
        step = xy[i] - xy[i - 1]
        if np.hypot(*step) > 1e-9:
            ax.annotate("", xy[i] + 1e-3 * step / np.hypot(*step), xy[i],
                        arrowprops={"arrowstyle": "-|>", "color": color, "lw": 0,
                                    "mutation_scale": 9})  # fmt: skip
    if text:
        for n, (m, i) in enumerate(zip(marks, idx, strict=True)):
            dy = 4 if n % 2 == 0 else -9  # alternate sides: bunched marks stay readable
            ax.annotate(f"{m:g} s", xy[i], xytext=(3, dy), textcoords="offset points",
                        fontsize=6, color=color)  # fmt: skip


def proxies(*kinds: str) -> list[Any]:
    """Legend handles for the scene's symbols (`"start"`, `"goal"`, `"failure"`,
    `"human"`, `"zone"`, `"time"`, `"contact_active"`, `"contact_passive"`), so every
    legend names them the same way."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    names = {
        "start": "start",
        "goal": "goal",
        "failure": "infeasible step (first)",
        "human": "humans (start dot, path)",
        "zone": "prohibited zone",
        "time": "every 1 s along a path",
        "contact_active": "human contact, active (the robot moved in)",
        "contact_passive": "human contact, passive (the human walked in)",
    }
    out = []
    for k in kinds:
        if k == "zone":
            out.append(Patch(facecolor=SYMBOL["zone"]["color"], alpha=0.85, label=names[k]))
        elif k == "human":
            out.append(Line2D([], [], color="tab:green", marker="o", ms=4, alpha=0.8,
                              label=names[k]))  # fmt: skip
        elif k == "time":
            out.append(Line2D([], [], color="0.3", label=names[k], **SYMBOL["time_mark"]))
        elif k == "failure":
            out.append(Line2D([], [], color="0.6", label=names[k], **SYMBOL["failure"]))
        else:
            out.append(Line2D([], [], label=names[k], **SYMBOL[k]))
    return out


def draw_zones(ax: Any, zones: Sequence[tuple[Sequence[float], float]]) -> None:
    """Prohibited zones: filled discs `(centre, radius)`."""
    from matplotlib.patches import Circle

    for c, r in zones:
        ax.add_patch(Circle(c, r, **SYMBOL["zone"]))
