"""Figures and animations from results, in one style (:mod:`._style`: the colours, line
styles and symbols of every figure): feasible polygons and what every study shares
(:mod:`._common`), and one module per study (:mod:`.crowd`, :mod:`.hospital`,
:mod:`.reach`).

Plotting only (numpy, scipy, matplotlib); no maths the library relies on lives here.
matplotlib is imported lazily with the non-interactive Agg backend.
"""

from ._common import plot_feasible_polygon as plot_feasible_polygon
from ._common import plot_trajectory_figure as plot_trajectory_figure
from ._common import plot_volume_series as plot_volume_series
from ._common import polygon_legend as polygon_legend
from ._common import polygon_vertices as polygon_vertices
from .crowd import animate_crowd as animate_crowd
from .crowd import plot_crowd_paths as plot_crowd_paths
from .crowd import plot_kv_sweep as plot_kv_sweep
from .crowd import plot_polygon_grid as plot_polygon_grid
from .hospital import animate_hospital as animate_hospital
from .hospital import plot_hospital as plot_hospital
from .reach import plot_reach_panels as plot_reach_panels
from .reach import plot_reach_paths as plot_reach_paths

__all__ = [
    "animate_crowd",
    "animate_hospital",
    "plot_crowd_paths",
    "plot_feasible_polygon",
    "plot_hospital",
    "plot_kv_sweep",
    "plot_polygon_grid",
    "plot_reach_panels",
    "plot_reach_paths",
    "plot_trajectory_figure",
    "plot_volume_series",
    "polygon_legend",
    "polygon_vertices",
]
