r"""Occupancy maps: a ROS `map_server` loader, the maps built in (:data:`MAPS`: the AWS
hospital shipped with the package, a hospital-like floor plan drawn by code).

**Grid convention (read this first).** An :class:`OccupancyMap` holds `(H, W)` grids
indexed `[row, col]` where **row 0 is the BOTTOM row of the map** and world `y` grows
with the row index, world `x` with the column index. This is the layout of a ROS
`nav_msgs/OccupancyGrid` (`data[row * W + col]`) and the *vertical flip* of the image
file, whose first (top) pixel row is the map's last row. `origin = (x0, y0, yaw)` is the
2-D pose of the lower-left corner of cell `(0, 0)` (the "lower-left pixel" of the ROS map
YAML); the grid is rotated by `yaw` (rad, counter-clockwise) about that point. Cell
`(r, c)` covers the local square `[c, c + 1) x [r, r + 1)` times `resolution`, so its
centre is

    xy = (x0, y0) + R(yaw) @ ((c + 0.5) * resolution, (r + 0.5) * resolution).

**Unknown is never free.** Each cell is *occupied*, *free* or *unknown* (neither flag
set). Anything that asks whether a robot may be somewhere (:meth:`OccupancyMap.is_free`,
a planner reading `free`) must treat unknown like an obstacle; only `free` cells are free.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "FLOOR_PLAN_POINTS",
    "MAPS",
    "ROS_UNKNOWN_GREY",
    "BuiltinMap",
    "MapError",
    "OccupancyMap",
    "floor_plan",
    "load_map",
]

#: The grey level (of 255) that ROS `map_saver` writes for unknown cells in trinary maps.
ROS_UNKNOWN_GREY = 205

_MODES = ("trinary", "scale", "raw")
_FREE, _OCCUPIED, _UNKNOWN = 0, 100, -1  # nav_msgs/OccupancyGrid values


class MapError(ValueError):
    """A map YAML or image that cannot be loaded; the message names the file and field."""


class OccupancyMap(eqx.Module):
    """A 2-D occupancy grid in the ROS convention (row 0 = bottom row; see the module doc).

    A pytree (`equinox.Module`): the grids are array leaves, `resolution` and `origin` are
    static (hashable Python floats), so step counts derived from them stay static under
    `jax.jit`.

    **Arguments:**

    - `occupied`: `(H, W)` bool, cells known to be occupied.
    - `free`: `(H, W)` bool, cells known to be free. A cell that is neither is *unknown*,
      which is never free; a cell given as both is occupied (`free` is masked by
      `~occupied`).
    - `resolution`: cell side length (m/cell), > 0.
    - `origin`: `(x, y, yaw)` pose (m, m, rad) of the lower-left corner of cell `(0, 0)`;
      the grid is rotated by `yaw` counter-clockwise about that point. Default `(0, 0, 0)`.
    - `values`: optional `(H, W)` int8 `nav_msgs/OccupancyGrid` data, same row order:
      `0` free, `100` occupied, `-1` unknown, `1..99` intermediate (the `scale` and `raw`
      modes of :func:`load_map`). Default: derived from `occupied`/`free` (100/0/-1).
    """

    occupied: Array
    free: Array
    values: Array
    resolution: float = eqx.field(static=True)
    origin: tuple[float, float, float] = eqx.field(static=True)

    def __init__(
        self,
        occupied: ArrayLike,
        free: ArrayLike,
        resolution: float,
        origin: Sequence[float] = (0.0, 0.0, 0.0),
        values: ArrayLike | None = None,
    ):
        occupied = jnp.asarray(occupied, dtype=bool)
        free = jnp.asarray(free, dtype=bool)
        if occupied.ndim != 2 or occupied.shape != free.shape:
            raise ValueError(
                f"occupied and free must be (H, W) grids of one shape, got {occupied.shape} "
                f"and {free.shape}"
            )
        resolution = float(resolution)
        if not (math.isfinite(resolution) and resolution > 0.0):
            raise ValueError(f"resolution must be a positive number (m/cell), got {resolution}")
        if len(origin) != 3:
            raise ValueError(f"origin must be (x, y, yaw), got {origin!r}")
        self.occupied = occupied
        self.free = free & ~occupied
        if values is None:
            values = jnp.where(occupied, _OCCUPIED, jnp.where(self.free, _FREE, _UNKNOWN))
        values = jnp.asarray(values, dtype=jnp.int8)
        if values.shape != occupied.shape:
            raise ValueError(f"values must have shape {occupied.shape}, got {values.shape}")
        self.values = values
        self.resolution = resolution
        self.origin = (float(origin[0]), float(origin[1]), float(origin[2]))

    @property
    def shape(self) -> tuple[int, int]:
        """`(H, W)`: rows (along local y) and columns (along local x)."""
        return tuple(self.occupied.shape)  # type: ignore[return-value]

    @property
    def unknown(self) -> Array:
        """`(H, W)` bool, cells that are neither occupied nor free."""
        return ~(self.occupied | self.free)

    def _rotation(self) -> tuple[float, float]:
        return math.cos(self.origin[2]), math.sin(self.origin[2])

    def world_to_local(self, xy: ArrayLike) -> Array:
        """World points `(..., 2)` (m) to the grid's local frame `(..., 2)` (m): origin at the
        lower-left corner of cell `(0, 0)`, axes along the columns (x) and rows (y)."""
        xy = jnp.asarray(xy)
        c, s = self._rotation()
        dx = xy[..., 0] - self.origin[0]
        dy = xy[..., 1] - self.origin[1]
        return jnp.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)

    def world_to_cell(self, xy: ArrayLike) -> Array:
        """The `(row, col)` cell `(..., 2)` int32 containing each world point `xy`
        `(..., 2)` (m). Not clipped: points outside the map give indices outside
        `[0, H) x [0, W)` (check :meth:`contains`). Jit-compatible."""
        local = self.world_to_local(xy)
        col = jnp.floor(local[..., 0] / self.resolution)
        row = jnp.floor(local[..., 1] / self.resolution)
        return jnp.stack([row, col], axis=-1).astype(jnp.int32)

    def cell_to_world(self, rc: ArrayLike) -> Array:
        """World coordinates `(..., 2)` (m) of the centres of cells `rc = (row, col)`
        `(..., 2)` (integers; fractional indices are accepted and interpolate linearly)."""
        rc = jnp.asarray(rc)
        lx = (rc[..., 1] + 0.5) * self.resolution
        ly = (rc[..., 0] + 0.5) * self.resolution
        c, s = self._rotation()
        x = self.origin[0] + c * lx - s * ly
        y = self.origin[1] + s * lx + c * ly
        return jnp.stack([x, y], axis=-1)

    def _in_bounds(self, rc: Array) -> Array:
        h, w = self.shape
        return (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)

    def _lookup(self, grid: Array, rc: Array) -> Array:
        h, w = self.shape
        return grid[jnp.clip(rc[..., 0], 0, h - 1), jnp.clip(rc[..., 1], 0, w - 1)]

    def contains(self, xy: ArrayLike) -> Array:
        """`(...)` bool: whether world points `xy` `(..., 2)` (m) lie inside the map."""
        return self._in_bounds(self.world_to_cell(xy))

    def is_free(self, xy: ArrayLike) -> Array:
        """`(...)` bool: whether world points `xy` `(..., 2)` (m) are inside the map **and**
        in a known-free cell (unknown and out-of-map are not free)."""
        rc = self.world_to_cell(xy)
        return self._in_bounds(rc) & self._lookup(self.free, rc)

    def is_occupied(self, xy: ArrayLike) -> Array:
        """`(...)` bool: whether world points `xy` `(..., 2)` (m) are inside the map in a
        known-occupied cell (unknown and out-of-map are not occupied; they are not free
        either)."""
        rc = self.world_to_cell(xy)
        return self._in_bounds(rc) & self._lookup(self.occupied, rc)


# --------------------------------------------------------------------------- loading


def _err(path: Path, field: str | None, message: str) -> MapError:
    where = f"{path}" if field is None else f"{path}: field '{field}'"
    return MapError(f"{where}: {message}")


def _number(path: Path, field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _err(path, field, f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise _err(path, field, f"expected a finite number, got {value!r}")
    return value


def _pick(doc: dict, path: Path, field: str, override: Any) -> tuple[Any, str]:
    """The override if given, else the YAML value (required); with the name to blame."""
    if override is not None:
        return override, f"{field} (keyword override)"
    if field not in doc:
        raise _err(path, field, "missing required field")
    return doc[field], field


def _read_image(path: Path, yaml_path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """`(rgb, alpha)`: `(H, W, 3)` float64 colour channels (0..255, grey images repeated
    into R = G = B as ImageMagick reports them) and `(H, W)` alpha (255 = opaque) or
    `None` when the image has no alpha channel. Rows in file order (top first)."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise _err(yaml_path, "image", f"image file {path} does not exist")
    try:
        with Image.open(path) as img:
            img.load()
            has_alpha = img.mode in ("LA", "RGBA", "PA", "La", "RGBa") or (
                "transparency" in img.info
            )
            if img.mode in ("I", "I;16", "I;16B", "I;16L", "F"):
                raise _err(yaml_path, "image", f"{path}: unsupported {img.mode} image (use 8-bit)")
            img = img.convert("RGBA" if has_alpha else "RGB")
            data = np.asarray(img, dtype=np.float64)
    except (OSError, UnidentifiedImageError) as e:
        raise _err(yaml_path, "image", f"cannot read image file {path}: {e}") from e
    rgb = data[..., :3]
    alpha = data[..., 3] if has_alpha else None
    return rgb, alpha


def load_map(
    source: str | Path,
    *,
    occupied_thresh: float | None = None,
    free_thresh: float | None = None,
    negate: bool | int | None = None,
    mode: str | None = None,
    unknown_grey: bool = True,
) -> OccupancyMap:
    r"""Load a map: a built-in one by name (:data:`MAPS`: ``"aws-hospital"``,
    ``"floor-plan"``), or a ROS `map_server` map, a YAML file naming a PGM/PNG image.

    A `str` that names a built-in map is that map (a file of that name is ``./name``); a
    `Path`, or any other `str`, is a YAML file. The keyword arguments apply to a map read
    from a file (``"aws-hospital"`` too); the floor plan, drawn by code, takes none.

    Follows Nav2's `nav2_map_server/src/map_io.cpp` (`loadMapYaml`, `loadMapFromFile`,
    ros-navigation/navigation2) cell for cell, except for the one deliberate deviation
    below.

    **YAML fields.** `image` (path; relative paths are relative to the YAML file's
    directory), `resolution` (m/pixel, > 0), `origin` (`[x, y, yaw]`, the pose of the
    lower-left pixel), `negate` (0/1 or bool; nonzero = true), `occupied_thresh` and
    `free_thresh` (in `[0, 1]`, `free_thresh < occupied_thresh`) are required (the
    keyword arguments, when given, override and stand in for the last four); `mode` is
    optional (`trinary` default, `scale`, `raw`; case-insensitive).

    **Pixel rule (map_io).** For each pixel, `shade = mean(R, G, B) / 255` (a grey pixel
    `v` has `R = G = B = v`, so `shade = v / 255`); in `trinary` mode an image *with* an
    alpha channel also averages the alpha `A` (255 = opaque) in:
    `shade = (R + G + B + A) / (4 * 255)`. Then `p = shade` if `negate` else `1 - shade`
    (so `p = (255 - v) / 255` for `negate = 0`), and

    - `trinary`: occupied (100) if `p > occupied_thresh`, free (0) if `p < free_thresh`,
      else unknown (-1).
    - `scale`: unknown if the pixel is not fully opaque (`A < 255`); else occupied if
      `p > occupied_thresh`, free if `p < free_thresh`, else the value
      `rint((p - free_thresh) / (occupied_thresh - free_thresh) * 100)` in `values`.
      Here such intermediate cells are neither occupied nor free (unknown to the robot);
      their cost stays in `OccupancyMap.values`.
    - `raw`: `values = round(mean(R, G, B))` (the pixel value itself, `negate` and alpha
      ignored as in Nav2) if it lies in `0..100`, else unknown (-1). The thresholds then
      read the values as occupancy percentages: occupied if
      `value > 100 * occupied_thresh`, free if `0 <= value < 100 * free_thresh`, else
      unknown.

    In every mode `occupied` is `values == 100` and `free` is `values == 0`, except `raw`
    as just said. Rows are flipped so that row 0 is the image's bottom row (map_io writes
    pixel `(x, y)` to `data[W * (H - y - 1) + x]`).

    **Deviation: the ROS unknown grey.** `map_saver` writes unknown cells as grey 205 with
    `negate: 0`, and `p = 50/255 = 0.196` for that grey; with a `free_thresh` above
    0.196 (the AWS hospital map uses 0.25) map_server itself classifies every unknown cell
    as *free*. Since unknown space must never count as free for the robot or a planner,
    with `unknown_grey=True` (default) a pixel that is exactly grey 205 (R = G = B = 205,
    fully opaque) is unknown in `trinary` mode with `negate = 0`, whatever the
    thresholds. `unknown_grey=False` restores map_server's rule exactly.

    **Raises** :class:`MapError` (a `ValueError`) naming the file and the field for a
    missing or malformed YAML, a missing required field, a bad value (non-positive
    resolution, an origin that is not 3 numbers, an unknown mode, a threshold outside
    `[0, 1]` or `free_thresh >= occupied_thresh`), and a missing or unreadable image.
    """
    import yaml

    if isinstance(source, str) and source in MAPS:
        builtin = MAPS[source]
        if builtin.yaml is None:
            given = {
                "occupied_thresh": occupied_thresh,
                "free_thresh": free_thresh,
                "negate": negate,
                "mode": mode,
            }
            given = [k for k, v in given.items() if v is not None]
            if given:
                raise MapError(
                    f"map {source!r} is drawn by code and takes no {', '.join(given)} "
                    "(a map read from a file does)"
                )
            return floor_plan()
        source = builtin.path()
    path = Path(source)
    if not path.is_file():
        close = difflib.get_close_matches(str(source), list(MAPS), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        names = ", ".join(MAPS)
        raise _err(path, None, f"map YAML file does not exist ({hint}built-in maps: {names})")
    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise _err(path, None, f"malformed YAML: {e}") from e
    if not isinstance(doc, dict):
        raise _err(path, None, f"expected a YAML mapping of map fields, got {type(doc).__name__}")

    # image
    if "image" not in doc:
        raise _err(path, "image", "missing required field")
    image = doc["image"]
    if not isinstance(image, str) or not image:
        raise _err(path, "image", f"expected a non-empty file name, got {image!r}")
    image_path = Path(image)
    if not image_path.is_absolute():
        image_path = path.parent / image_path

    # resolution, origin
    if "resolution" not in doc:
        raise _err(path, "resolution", "missing required field")
    resolution = _number(path, "resolution", doc["resolution"])
    if resolution <= 0.0:
        raise _err(path, "resolution", f"must be positive (m/pixel), got {resolution}")
    if "origin" not in doc:
        raise _err(path, "origin", "missing required field")
    origin = doc["origin"]
    if not isinstance(origin, list | tuple) or len(origin) != 3:
        raise _err(path, "origin", f"expected [x, y, yaw] (3 numbers), got {origin!r}")
    origin = tuple(_number(path, "origin", v) for v in origin)

    # negate
    neg, neg_field = _pick(doc, path, "negate", negate)
    if not isinstance(neg, int):  # bool is an int
        raise _err(path, neg_field, f"expected 0/1 or true/false, got {neg!r}")
    neg = bool(neg)

    # thresholds
    occ_raw, occ_field = _pick(doc, path, "occupied_thresh", occupied_thresh)
    free_raw, free_field = _pick(doc, path, "free_thresh", free_thresh)
    occ_th = _number(path, occ_field, occ_raw)
    free_th = _number(path, free_field, free_raw)
    for value, field in ((occ_th, occ_field), (free_th, free_field)):
        if not 0.0 <= value <= 1.0:
            raise _err(path, field, f"must lie in [0, 1], got {value}")
    if free_th >= occ_th:
        raise _err(
            path,
            f"{free_field}, {occ_field}",
            f"free_thresh ({free_th}) must be smaller than occupied_thresh ({occ_th})",
        )

    # mode
    if mode is not None:
        mode_raw, mode_field = mode, "mode (keyword override)"
    else:
        mode_raw, mode_field = doc.get("mode", "trinary"), "mode"
    if not isinstance(mode_raw, str) or mode_raw.lower() not in _MODES:
        raise _err(path, mode_field, f"unknown mode {mode_raw!r}; expected one of {_MODES}")
    map_mode = mode_raw.lower()

    rgb, alpha = _read_image(image_path, path)
    values, occupied, free = _classify(
        rgb, alpha, map_mode, neg, occ_th, free_th, unknown_grey=unknown_grey
    )
    # Image rows run top to bottom; the map's row 0 is the bottom row.
    return OccupancyMap(
        occupied[::-1].copy(),
        free[::-1].copy(),
        resolution,
        origin,
        values=values[::-1].copy(),
    )


def _classify(
    rgb: np.ndarray,
    alpha: np.ndarray | None,
    mode: str,
    negate: bool,
    occ_th: float,
    free_th: float,
    *,
    unknown_grey: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """map_io's per-pixel rule: `(values int8, occupied, free)`, each `(H, W)`, rows in
    image order. `rgb` `(H, W, 3)` and `alpha` `(H, W)` (or `None`) in 0..255."""
    colour_sum = rgb.sum(axis=-1)
    if mode == "raw":
        v = np.floor(colour_sum / 3.0 + 0.5)  # std::round(shade * 255), shade >= 0
        values = np.where((v >= 0) & (v <= 100), v, _UNKNOWN).astype(np.int8)
        known = values >= 0
        occupied = known & (values > 100.0 * occ_th)
        free = known & (values < 100.0 * free_th)
        return values, occupied, free

    if mode == "trinary" and alpha is not None:
        shade = (colour_sum + alpha) / (4.0 * 255.0)
    else:
        shade = colour_sum / (3.0 * 255.0)
    p = shade if negate else 1.0 - shade

    if mode == "trinary":
        values = np.where(p > occ_th, _OCCUPIED, np.where(p < free_th, _FREE, _UNKNOWN))
        if unknown_grey and not negate:
            grey = np.all(rgb == ROS_UNKNOWN_GREY, axis=-1)
            if alpha is not None:
                grey &= alpha == 255
            values = np.where(grey, _UNKNOWN, values)
    else:  # scale
        between = np.rint((p - free_th) / (occ_th - free_th) * 100.0)
        values = np.where(p > occ_th, _OCCUPIED, np.where(p < free_th, _FREE, between))
        if alpha is not None:
            values = np.where(alpha != 255, _UNKNOWN, values)
    values = values.astype(np.int8)
    return values, values == _OCCUPIED, values == _FREE


# --------------------------------------------------------------------------- floor plan

_W, _H, _T = 20.0, 40.0, 0.2  # floor plan width (x, m), height (y, m), wall thickness (m)

#: Named points (m) of :func:`floor_plan` in its own frame (origin `(0, 0, 0)`; add the
#: origin for a shifted plan). All are free except `unmapped_room`, which is unknown.
FLOOR_PLAN_POINTS: dict[str, tuple[float, float]] = {
    "corridor_south": (10.0, 1.5),  # south end of the main (north-south) corridor
    "corridor_north": (10.0, 38.5),  # north end of the main corridor
    "crossing": (10.0, 20.0),  # main corridor x cross corridor
    "cross_west": (1.5, 20.0),  # west end of the east-west cross corridor
    "cross_east": (18.5, 20.0),  # east end of the cross corridor
    "ward_sw": (5.0, 3.2),  # south-west ward (door on the corridor)
    "ward_nw": (5.0, 36.9),  # north-west ward
    "ward_se": (15.0, 3.2),  # south-east ward
    "ward_ne_mid": (15.0, 30.85),  # east ward between the cross corridor and the north end
    "unmapped_room": (15.75, 36.9),  # north-east room: walled, no door, interior unknown
}

# Room bands along y (between the outer walls, the cross corridor and partition walls).
_ROOMS_Y = ((0.2, 6.2), (6.4, 12.3), (12.5, 18.3), (21.7, 27.7), (27.9, 33.8), (34.0, 39.8))
_PARTITIONS_Y = ((6.2, 6.4), (12.3, 12.5), (27.7, 27.9), (33.8, 34.0))
_CORRIDOR_X = (8.5, 11.5)  # main corridor, free width 3 m
_CROSS_Y = (18.5, 21.5)  # cross corridor, free width 3 m


def floor_plan(
    *,
    resolution: float = 0.05,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    door_width: float = 1.2,
) -> OccupancyMap:
    r"""A built-in hospital-like floor plan, 20 m (x) by 40 m (y), drawn by this code.

    Deterministic and file-free, so a study runs on a fresh machine. In its own frame
    (`origin = (0, 0, 0)`, the lower-left corner; see :data:`FLOOR_PLAN_POINTS`):

    - outer walls 0.2 m thick around `[0, 20] x [0, 40]`;
    - a main corridor, `x in [8.5, 11.5]`, running the full length, and a cross corridor,
      `y in [18.5, 21.5]`, running the full width (both 3 m wide);
    - on either side of the main corridor three wards south and three north of the cross
      corridor (about 8 m x 6 m, 0.2 m walls), each with a door gap of `door_width` (m)
      in the corridor wall, centred on the ward, and two 2 m x 1 m beds along the outer
      wall;
    - the north-east room has no door and its interior is *unknown* (never mapped), to
      exercise unknown space.

    Cells are filled by whether their centre lies in a drawn rectangle, so any
    `resolution` (m/cell) works; the default 0.05 gives a `(800, 400)` grid.

    **Returns:** an :class:`OccupancyMap` with the given `origin` `(x, y, yaw)`.
    """
    resolution = float(resolution)
    if not (math.isfinite(resolution) and resolution > 0.0):
        raise ValueError(f"resolution must be positive (m/cell), got {resolution}")
    h, w = round(_H / resolution), round(_W / resolution)
    xc = (np.arange(w) + 0.5) * resolution  # (W,) cell-centre x
    yc = (np.arange(h) + 0.5) * resolution  # (H,) cell-centre y

    def box(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
        return ((yc >= y0) & (yc <= y1))[:, None] & ((xc >= x0) & (xc <= x1))[None, :]

    wall = np.zeros((h, w), dtype=bool)
    wall |= box(0.0, _W, 0.0, _T) | box(0.0, _W, _H - _T, _H)  # south, north
    wall |= box(0.0, _T, 0.0, _H) | box(_W - _T, _W, 0.0, _H)  # west, east
    cx0, cx1 = _CORRIDOR_X
    wall |= box(cx0 - _T, cx0, 0.0, _H) | box(cx1, cx1 + _T, 0.0, _H)  # corridor walls
    for x0, x1 in ((0.0, cx0), (cx1, _W)):  # cross-corridor walls and ward partitions
        wall |= box(x0, x1, _CROSS_Y[0] - _T, _CROSS_Y[0]) | box(
            x0, x1, _CROSS_Y[1], _CROSS_Y[1] + _T
        )
        for y0, y1 in _PARTITIONS_Y:
            wall |= box(x0, x1, y0, y1)
    wall &= ~box(_T, _W - _T, _CROSS_Y[0], _CROSS_Y[1])  # open the crossing

    unknown = np.zeros((h, w), dtype=bool)
    unmapped = _ROOMS_Y[-1]
    for y0, y1 in _ROOMS_Y:
        yd = 0.5 * (y0 + y1)
        for side in ("west", "east"):
            if side == "east" and (y0, y1) == unmapped:
                unknown |= box(cx1 + _T, _W - _T, y0, y1) & ~wall
                continue
            wx = (cx0 - _T, cx0) if side == "west" else (cx1, cx1 + _T)
            wall &= ~box(wx[0], wx[1], yd - 0.5 * door_width, yd + 0.5 * door_width)
            bx = (_T, _T + 2.0) if side == "west" else (_W - _T - 2.0, _W - _T)
            for by in ((yd - 2.0, yd - 1.0), (yd + 1.0, yd + 2.0)):
                wall |= box(bx[0], bx[1], by[0], by[1])
    unknown &= ~wall
    return OccupancyMap(wall, ~wall & ~unknown, resolution, origin)


# --------------------------------------------------------------------------- built-in maps


@dataclasses.dataclass(frozen=True)
class BuiltinMap:
    """A map that ships with fscbf, loaded by name (:func:`load_map`, ``--map NAME``).

    - `name`: its name; `description`: one line.
    - `start`, `goal`: a default route (m, map frame) between two free places, the one
      the hospital study drives when its scenario gives no `start`/`goal`.
    - `source`: where the map comes from and its licence.
    - `yaml`: the map_server YAML inside the package (relative to this module's folder);
      `None` for a map drawn by code (:func:`floor_plan`).
    """

    name: str
    description: str
    start: tuple[float, float]
    goal: tuple[float, float]
    source: str
    yaml: str | None = None

    def path(self) -> Path:
        """The installed map_server YAML (nav2's `map_server` reads it as it is).

        **Raises** :class:`MapError` for a map drawn by code, which has no file."""
        if self.yaml is None:
            raise MapError(f"map {self.name!r} is drawn by code (floor_plan); it has no file")
        return Path(str(files(__package__).joinpath(self.yaml)))


#: The built-in maps by name, the first the default of the hospital study.
MAPS: dict[str, BuiltinMap] = {
    m.name: m
    for m in (
        BuiltinMap(
            "floor-plan",
            "a hospital-like floor plan, 20 m x 40 m (floor_plan())",
            start=FLOOR_PLAN_POINTS["ward_sw"],
            goal=FLOOR_PLAN_POINTS["ward_nw"],
            source="fscbf (MIT)",
        ),
        BuiltinMap(
            "aws-hospital",
            "the AWS RoboMaker hospital, 26.55 m x 58.2 m at 0.05 m (the paper's floor)",
            start=(0.0, -33.0),  # the south entrance hall
            goal=(-10.0, 18.0),  # a north-west ward
            source="AWS RoboMaker hospital world (github.com/aws-robotics/"
            "aws-robomaker-hospital-world), MIT-0: maps/aws_hospital/LICENSE",
            yaml="maps/aws_hospital/hospital.yaml",
        ),
    )
}
