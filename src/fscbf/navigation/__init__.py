"""Navigation for the hospital case study: occupancy maps and range sensing.

:class:`OccupancyMap` is a 2-D occupancy grid in the ROS convention (row 0 is the BOTTOM
row of the map, world `y` grows with the row index, `origin = (x, y, yaw)` is the pose of
the lower-left corner of cell `(0, 0)`). :func:`load_map` reads a ROS `map_server` YAML +
PGM/PNG map with Nav2 `map_io` semantics (plus one documented safety deviation: the
exact ROS unknown grey 205 stays unknown), or a built-in map by name (:data:`MAPS`:
``"aws-hospital"``, the AWS RoboMaker hospital shipped with the package, MIT-0, and
``"floor-plan"``, a hospital-like plan drawn by :func:`floor_plan`). Unknown space is
never free.
:func:`cast_rays` casts rays by exact grid traversal, returning :class:`RayHits`;
:class:`RangeSensor` observes the walls into a scene group of hit points, one barrier row
per ray (`GroupCircle("hits", r)`).
:func:`costmap` inflates a map into a nav2-style planning :class:`Costmap` (unknown is an
obstacle) and :func:`plan` finds a collision-free A* :class:`Path` (`pyastar2d`) with
simplified waypoints, raising :class:`PlanningError` for an unusable start or goal.
:class:`Walkers` moves robot-agnostic social-force humans along planned routes with
:class:`WallField` wall repulsion (:func:`wall_field`); both advance along routes by one
rule (:func:`advance`; :class:`Route` is one follower's route, progress in the scene).
:func:`clearance` measures the exact distance from points to occupied cells (metrics).
:class:`SafetyFilterSpec` is the robot's safety filter as data (the dynamic unicycle, the
walls', humans' and speed limits' barrier families, the registered filter, the
:class:`fscbf.sim.Fallback` policy), from which the hospital study and the ROS 2 node both build
theirs; :func:`safety_filter` makes a registered filter from its options.
"""

from ._clearance import clearance as clearance
from ._map import FLOOR_PLAN_POINTS as FLOOR_PLAN_POINTS
from ._map import MAPS as MAPS
from ._map import ROS_UNKNOWN_GREY as ROS_UNKNOWN_GREY
from ._map import BuiltinMap as BuiltinMap
from ._map import MapError as MapError
from ._map import OccupancyMap as OccupancyMap
from ._map import floor_plan as floor_plan
from ._map import load_map as load_map
from ._planner import Costmap as Costmap
from ._planner import Path as Path
from ._planner import PlanningError as PlanningError
from ._planner import costmap as costmap
from ._planner import plan as plan
from ._raycast import RayHits as RayHits
from ._raycast import cast_rays as cast_rays
from ._route import Route as Route
from ._route import advance as advance
from ._safety_filter import FILTER_OPTIONS as FILTER_OPTIONS
from ._safety_filter import HITS as HITS
from ._safety_filter import HUMANS as HUMANS
from ._safety_filter import SafetyFilterSpec as SafetyFilterSpec
from ._safety_filter import safety_filter as safety_filter
from ._sensor import RangeSensor as RangeSensor
from ._walkers import Walkers as Walkers
from ._walkers import WallField as WallField
from ._walkers import wall_field as wall_field

__all__ = [
    "FILTER_OPTIONS",
    "FLOOR_PLAN_POINTS",
    "HITS",
    "HUMANS",
    "MAPS",
    "ROS_UNKNOWN_GREY",
    "BuiltinMap",
    "Costmap",
    "MapError",
    "OccupancyMap",
    "Path",
    "PlanningError",
    "RangeSensor",
    "RayHits",
    "Route",
    "SafetyFilterSpec",
    "Walkers",
    "WallField",
    "advance",
    "cast_rays",
    "clearance",
    "costmap",
    "floor_plan",
    "load_map",
    "plan",
    "safety_filter",
    "wall_field",
]
