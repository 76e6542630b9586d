# Copyright 2026 The beacon_localization authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Occupancy grids <-> floor plans: read, vectorise and rasterise Nav2 occupancy maps.

Occupancy grids <-> floor plans: read a Nav2 map_server map (YAML + PGM/PNG), vectorise it into a
:class:`~beacon_sim.floorplan.FloorPlan`, and rasterise a plan into the grid the field node publishes on ``map``.

Reading (:func:`read_map_yaml`) follows nav2_map_server's ``map_io.cpp`` (``loadMapYaml`` / ``loadMapFromFile``):

* fields: ``image`` (relative to the YAML's folder), ``resolution`` (m/cell, > 0), ``origin`` [x, y, yaw] (yaw must be 0
  here: a rotated grid has no axis-aligned plan frame), ``occupied_thresh`` and ``free_thresh`` (in [0, 1], free <
  occupied), ``negate`` (0/1 or a boolean), optional ``mode`` (``trinary`` default, ``scale``, ``raw``); other keys are
  ignored, as map_server does;
* a pixel's *shade* is the mean of its channel values (R, G, B; a grey pixel counts as R = G = B) scaled to [0, 1];
  in trinary mode an alpha channel is averaged in as a fourth channel (opaque = 1); the occupancy is
  ``p = 1 - shade`` (``p = shade`` with ``negate``);
* trinary: 100 if ``p > occupied_thresh``, 0 if ``p < free_thresh``, else -1 (unknown);
  scale: -1 where the pixel is not fully opaque, 100 / 0 as trinary, else ``rint(100 (p - free) / (occ - free))``;
  raw: ``round(255 shade)`` when it lies in 0..100, else -1 (``negate`` and the thresholds are not used);
* image row 0 is the top: grid row ``i`` is image row ``height - 1 - i``, so grid row 0 is the bottom (y = origin y).

The arithmetic is map_server's float64 arithmetic on 16-bit quanta (GraphicsMagick Q16: an 8-bit value ``v`` is
``257 v``), evaluated once per possible channel sum into a lookup table, so ties at a threshold resolve exactly as
map_server resolves them and the per-pixel work is one table look-up. The image size is checked against a pixel budget
from the header, before anything is decoded (Pillow reads headers lazily).

Classes used for the floor plan (:meth:`OccupancyMap.classes`): occupied = 100, free = 0, unknown = everything else
(-1, and scale mode's in-between values, which lie between the two thresholds); in raw mode a value ``v`` is occupied
when ``v / 100 > occupied_thresh`` and free when ``v / 100 < free_thresh``.

Vectorising (:func:`floorplan_from_occupancy`), in plan coordinates ``x = col * res``, ``y = row * res``:

1. specks: occupied and unknown 8-connected components under ``min_area`` become free; then non-occupied
   4-connected components under ``min_area`` (pinholes in walls) become occupied;
2. outlines: each class's cells are merged into maximal runs per row, runs with the same columns in consecutive rows
   into one rectangle, and the rectangles unioned (GEOS): the outline follows the cell edges exactly, holes included;
3. ``shapely.simplify(tol, preserve_topology=True)`` (default tolerance: one cell); parts under ``min_area`` dropped;
4. an occupied polygon without holes becomes an obstacle whose edges attenuate ``wall_attenuation`` each (0.5 by
   default: a path through a wall enters and leaves, two edges, one standard wall). A polygon with holes (the walls
   around a room) is cut along vertical lines through its holes into simple pieces, obstacles with attenuation 0 (they
   only mark the area as not free; the cuts must not attenuate), and its rings (outline and hole outlines) become walls
   of ``wall_attenuation``. Unknown polygons become obstacles of attenuation 0 (not free, no loss);
5. candidate sites: the ``interior_grid`` lattice at ``spacing`` (as ``candidates: {spacing: s}``), kept where the
   cell is free and the point lies in the plan's free space.

The plan is built through :func:`~beacon_sim.floorplan.floorplan_from_dict` from the mapping
:func:`~beacon_sim.floorplan.write_floorplan` writes, so a written import reloads to the same geometry and hash.
The map origin [x, y] becomes the plan's ``origin``: the plan frame's (0, 0) corner is the grid's corner.

Why this toolset (measured on a 5000 x 5000 map, 250 m x 250 m at 0.05 m: the office tiled, 20,000 specks, 200
pillars, a diagonal wall, an unknown border; 2 cores): Pillow (already here through matplotlib) decodes the PGM in
0.14 s; scipy.ndimage labels the specks (1.9 s for the three passes); numpy runs + shapely/GEOS union outline the
occupied cells in 1.4 s, exactly (cell edges, holes nested). OpenCV's ``findContours`` traces in 0.12 s but follows
pixel *centres* (a one-cell wall is a zero-area contour): with the shapely assembly and a half-cell buffer to reach the
cell edges it takes 0.6 s and still differs from the cells by 4,900 cells of area; scikit-image's ``find_contours``
takes 2.5 s for the tracing alone, cuts every corner and returns unnested rings. The whole import takes 5.4 s at
575 MB peak RSS, so saving 0.8 s does not pay for a new dependency and inexact outlines: no OpenCV, no scikit-image.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import numpy as np
import shapely

from .errors import ConfigError
from .fileio import atomic_write_bytes, atomic_write_text, dump_yaml, read_yaml
from .floorplan import FloorPlan, floorplan_from_dict, interior_grid
from .validate import Fields, number_array

# OccupancyGrid cell values (nav2_util/occ_grid_values.hpp).
OCCUPIED, FREE, UNKNOWN = 100, 0, -1
MAP_MODES = ("trinary", "scale", "raw")
DEFAULT_MAX_PIXELS = 150_000_000  # ~12,000^2 cells (600 m square at 5 cm); Pillow itself refuses past ~179 M
_Q16 = 65535.0  # GraphicsMagick Q16 MaxRGB: map_server's quantum range


class CellClass:
    """Labels of :meth:`OccupancyMap.classes`."""

    FREE, OCCUPIED, UNKNOWN = 0, 1, 2


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """
    A map as map_server loads it.

    ``cells``: (rows, cols) int8 in OccupancyGrid order (row 0 at the bottom), values -1 (unknown) or 0..100.
    """

    cells: np.ndarray
    resolution: float
    origin: tuple[float, float, float]
    mode: str = "trinary"
    occupied_thresh: float = 0.65
    free_thresh: float = 0.25
    negate: bool = False
    image: str = ""
    source: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(n) for n in self.cells.shape)

    def classes(self) -> np.ndarray:
        """(rows, cols) uint8 :class:`CellClass` labels (see the module docstring for the rule per mode)."""
        v = self.cells
        if self.mode == "raw":
            occupied = (v >= 0) & (v / 100.0 > self.occupied_thresh)
            free = (v >= 0) & (v / 100.0 < self.free_thresh)
        else:
            occupied, free = v == OCCUPIED, v == FREE
        out = np.full(v.shape, CellClass.UNKNOWN, np.uint8)
        out[free] = CellClass.FREE
        out[occupied] = CellClass.OCCUPIED
        return out


@dataclass(frozen=True)
class MapImportOptions:
    """How :func:`floorplan_from_occupancy` vectorises a map (lengths in metres; None = relative to the cell size)."""

    simplify: float | None = None  # Douglas-Peucker tolerance (topology preserving); None = one cell, 0 = exact cells
    min_area: float | None = None  # specks and parts smaller than this are dropped (m^2); None = 4 cells
    spacing: float = 1.0  # candidate site lattice spacing
    wall_attenuation: float = 0.5  # per occupied boundary edge: a wall traversal crosses two

    def tolerance(self, resolution: float) -> float:
        return resolution if self.simplify is None else self.simplify

    def speck_area(self, resolution: float) -> float:
        return 4.0 * resolution ** 2 if self.min_area is None else self.min_area


# ---- reading --------------------------------------------------------------------------------------------------------
def read_map_yaml(path: str | Path, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> OccupancyMap:
    """
    Load a Nav2 map YAML and its image with map_server's semantics.

    Every bad field raises a one-line :class:`ConfigError` naming the file and the field.
    """
    return map_from_dict(read_yaml(path), path, max_pixels=max_pixels)


def map_from_dict(data: object, path: str | Path, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> OccupancyMap:
    """:func:`read_map_yaml` on an already parsed YAML mapping (``path`` locates a relative ``image``)."""
    source = str(path)
    f = Fields(data, source)
    image_name = f.string("image")
    if not image_name.strip():
        raise f.error("image", "is empty")
    resolution = f.number("resolution", minimum=0.0, exclusive_minimum=True)
    origin = number_array(f.raw("origin"), source, "origin", (3,))
    if abs(origin[2]) > 1e-12:
        raise f.error("origin", f"yaw {origin[2]:g} rad is not supported: a floor plan is axis-aligned with the grid "
                                "(rotate the image and set yaw to 0)")
    occupied = f.number("occupied_thresh", minimum=0.0, maximum=1.0)
    free = f.number("free_thresh", minimum=0.0, maximum=1.0)
    if free >= occupied:
        raise f.error("free_thresh", f"must be below occupied_thresh ({free:g} >= {occupied:g})")
    negate = f.raw("negate")
    if isinstance(negate, bool) or negate in (0, 1):
        negate = bool(negate)
    else:
        raise f.error("negate", f"expected 0, 1, true or false, got {negate!r}")
    mode = f.string("mode", "trinary")
    if mode.lower() not in MAP_MODES:  # map_server's map_mode_from_string is case-insensitive
        raise f.error("mode", f"must be one of {', '.join(MAP_MODES)}, got {mode!r}")
    mode = mode.lower()
    image_path = Path(image_name).expanduser()
    if not image_path.is_absolute():
        image_path = Path(path).parent / image_path
    cells = _read_cells(image_path, source, mode=mode, negate=negate, occupied=occupied, free=free,
                        max_pixels=max_pixels)
    return OccupancyMap(cells, resolution, (float(origin[0]), float(origin[1]), 0.0), mode, occupied, free, negate,
                        str(image_path), source)


def _read_cells(image_path: Path, source: str, *, mode: str, negate: bool, occupied: float, free: float,
                max_pixels: int) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    def bad(message: str) -> ConfigError:
        return ConfigError(source, "image", f"{image_path}: {message}")

    if not image_path.is_file():
        raise bad("file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our budget below is the rule
            img = Image.open(image_path)  # header only
    except Image.DecompressionBombError as exc:
        raise bad(f"image too large ({exc})") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise bad(f"cannot read as an image ({exc.__class__.__name__}: {exc})") from None
    with img:
        width, height = img.size
        if width * height > max_pixels:
            raise bad(f"{width} x {height} = {width * height:,} pixels exceeds the budget of {max_pixels:,}")
        if width == 0 or height == 0:
            raise bad("image has no pixels")
        try:
            channel_sum, channels, quantum, alpha = _channel_sums(img, with_alpha=(mode == "trinary"))
        except (OSError, ValueError, SyntaxError) as exc:  # truncated or corrupt data shows up at decode time
            raise bad(f"cannot decode ({exc.__class__.__name__}: {exc})") from None
        except _Unsupported as exc:
            raise bad(str(exc)) from None
    lut = _cell_table(len_table=int(channel_sum.max()) + 1, channels=channels, quantum=quantum, mode=mode,
                      negate=negate, occupied=occupied, free=free)
    cells = lut[channel_sum]
    if mode == "scale" and alpha is not None:
        cells[alpha != alpha_max(quantum)] = UNKNOWN
    return np.ascontiguousarray(cells[::-1])  # image row 0 is the top; grid row 0 the bottom


class _Unsupported(Exception):
    pass


def alpha_max(quantum: int) -> int:
    return 255 if quantum == 257 else 65535


def _channel_sums(img, *, with_alpha: bool):
    """
    (integer channel-value sum per pixel, channel count, Q16 quanta per unit, alpha or None) of a Pillow image.

    The sum counts R, G and B (a grey pixel: 3 x grey, which averages to grey), plus alpha when ``with_alpha``
    (trinary mode) and the image has one; 8-bit values count 257 quanta each, 16-bit ones 1.
    """
    m = img.mode
    if m == "P":
        img = img.convert("RGBA" if "transparency" in img.info else "RGB")
    elif m == "PA":
        img = img.convert("RGBA")
    elif m == "1":
        img = img.convert("L")
    elif m in ("RGBX", "RGBa"):
        img = img.convert("RGB" if m == "RGBX" else "RGBA")
    elif m == "La":
        img = img.convert("LA")
    m = img.mode
    if m in ("I;16", "I;16B", "I;16L", "I"):
        grey = np.asarray(img)
        if grey.size and (grey.min() < 0 or grey.max() > 65535):
            raise _Unsupported(f"{m} pixels outside 0..65535")
        return grey.astype(np.uint32), 1, 1, None
    if m not in ("L", "LA", "RGB", "RGBA"):
        raise _Unsupported(f"unsupported pixel format {m!r} (use a grey, grey+alpha, RGB or RGBA PGM/PNG)")
    px = np.asarray(img)
    if m == "L":
        return px.astype(np.uint16), 1, 257, None
    if m == "RGB":
        return px.sum(axis=2, dtype=np.uint16), 3, 257, None
    colour = 3 * px[..., 0].astype(np.uint16) if m == "LA" else px[..., :3].sum(axis=2, dtype=np.uint16)
    alpha = px[..., -1]
    if with_alpha:
        return colour + alpha, 4, 257, alpha
    return colour, 3, 257, alpha


def _cell_table(*, len_table: int, channels: int, quantum: int, mode: str, negate: bool, occupied: float,
                free: float) -> np.ndarray:
    """Cell value for every channel sum 0..len_table-1, with map_server's float64 expressions."""
    total = np.arange(len_table, dtype=np.float64) * quantum  # sum of Q16 quanta (exact in float64)
    shade = (total / channels) / _Q16
    if mode == "raw":
        percent = np.floor(shade * 255 + 0.5)  # std::round: half away from zero (values are >= 0)
        return np.where((percent >= 0) & (percent <= 100), percent, UNKNOWN).astype(np.int8)
    occ = shade if negate else 1.0 - shade
    out = np.full(len_table, UNKNOWN, np.int8)
    if mode == "scale":
        between = np.rint((occ - free) / (occupied - free) * 100.0)
        out = np.clip(between, -128, 127).astype(np.int8)
    out[occ < free] = FREE
    out[occupied < occ] = OCCUPIED
    return out


# ---- vectorising ----------------------------------------------------------------------------------------------------
def floorplan_from_occupancy(occ: OccupancyMap, options: MapImportOptions | None = None, *,
                             name: str | None = None) -> FloorPlan:
    """
    Return the floor plan of a map (see the module docstring for the rules).

    ``meta["import"]`` records the options, counts and timing.
    """
    opts = options or MapImportOptions()
    started = time.perf_counter()
    data, stats = occupancy_floorplan_dict(occ, opts, name=name)
    plan = floorplan_from_dict(data, occ.source)
    stats["seconds"] = round(time.perf_counter() - started, 3)
    meta = {**plan.meta, "format": "nav2_map", "map": occ.source, "image": occ.image,
            "resolution": occ.resolution, "mode": occ.mode, "import": stats}
    return FloorPlan(**{**{f: getattr(plan, f) for f in plan.__dataclass_fields__}, "meta": meta})


def occupancy_floorplan_dict(occ: OccupancyMap, opts: MapImportOptions, *, name: str | None = None
                             ) -> tuple[dict, dict]:
    """(floor plan YAML mapping, statistics) of :func:`floorplan_from_occupancy`."""
    res = occ.resolution
    rows, cols = occ.shape
    if opts.spacing <= 0 or not math.isfinite(opts.spacing):
        raise ConfigError(occ.source, "spacing", f"must be a positive number, got {opts.spacing}")
    if opts.wall_attenuation < 0 or not math.isfinite(opts.wall_attenuation):
        raise ConfigError(occ.source, "wall_attenuation", f"must be >= 0, got {opts.wall_attenuation}")
    min_area = opts.speck_area(res)
    tol = opts.tolerance(res)
    classes = remove_specks(occ.classes(), max(0.0, min_area) / res ** 2)
    width, height = cols * res, rows * res

    def outline(label: int) -> list[shapely.Polygon]:
        geom = mask_outline(classes == label)
        geom = shapely.transform(geom, lambda xy: xy * res)
        if tol > 0:
            geom = shapely.simplify(geom, tol, preserve_topology=True)
        return [p for p in shapely.get_parts(shapely.make_valid(geom)).tolist()
                if isinstance(p, shapely.Polygon) and p.area >= max(min_area, 1e-12)]

    walls, obstacles = [], []
    occupied_parts = outline(CellClass.OCCUPIED)
    with_holes = 0
    for i, poly in enumerate(occupied_parts):
        if not poly.interiors:
            obstacles.append({"polygon": _ring(poly.exterior), "attenuation": opts.wall_attenuation,
                              "name": f"occupied{i}"})
            continue
        with_holes += 1
        for ring in (poly.exterior, *poly.interiors):
            pts = _ring(ring)
            for a, b in zip(pts, pts[1:] + pts[:1]):
                walls.append({"segment": [*a, *b], "attenuation": opts.wall_attenuation})
        for j, piece in enumerate(split_holes(poly)):
            obstacles.append({"polygon": _ring(piece.exterior), "attenuation": 0.0, "name": f"occupied{i}.{j}"})
    unknown_parts = outline(CellClass.UNKNOWN)
    for i, poly in enumerate(unknown_parts):
        for j, piece in enumerate(split_holes(poly)):
            obstacles.append({"polygon": _ring(piece.exterior), "attenuation": 0.0, "name": f"unknown{i}.{j}"})

    data = {
        "name": name or Path(occ.source).stem or "map",
        "description": f"imported from {Path(occ.source).name}: {cols} x {rows} cells at {res:g} m",
        "units": "m",
        "origin": [_num(occ.origin[0]), _num(occ.origin[1])],
        "extent": {"width": _num(width), "height": _num(height)},
        "walls": walls,
        "obstacles": obstacles,
    }
    # Sites: the {spacing: s} lattice, on free cells and in the vector free space (checked by floorplan_from_dict).
    nx = max(1, int(round(width / opts.spacing)) - 1)
    ny = max(1, int(round(height / opts.spacing)) - 1)
    sites, _ = interior_grid(width, height, nx, ny)
    ci = np.minimum((sites[:, 0] / res).astype(int), cols - 1)
    ri = np.minimum((sites[:, 1] / res).astype(int), rows - 1)
    sites = sites[classes[ri, ci] == CellClass.FREE]
    sites = np.round(sites, 9)
    if len(sites):
        free_space = _free_space(width, height, [o["polygon"] for o in obstacles])
        sites = sites[shapely.intersects_xy(free_space, sites[:, 0], sites[:, 1])]
    if not len(sites):
        raise ConfigError(occ.source, "spacing", f"no candidate site on a free cell at spacing {opts.spacing:g} m "
                                                 f"(free cells: {int((classes == CellClass.FREE).sum())})")
    data["candidates"] = {"points": [[_num(x), _num(y)] for x, y in sites]}
    stats = {"cells": [cols, rows], "simplify": tol, "min_area": min_area, "spacing": opts.spacing,
             "wall_attenuation": opts.wall_attenuation, "occupied_polygons": len(occupied_parts),
             "occupied_with_holes": with_holes, "unknown_polygons": len(unknown_parts),
             "obstacles": len(obstacles), "walls": len(walls), "candidates": int(len(sites))}
    return data, stats


def _free_space(width: float, height: float, polygons: list) -> shapely.Geometry:
    floor = shapely.box(0.0, 0.0, width, height)
    if polygons:
        floor = floor.difference(shapely.union_all([shapely.Polygon(p) for p in polygons]))
    shapely.prepare(floor)
    return floor


def _num(v: float) -> float | int:
    v = round(float(v), 9)  # cell multiples like 7 * 0.05 = 0.35000000000000003 are written as the decimal meant
    return int(v) if v == int(v) else v


def _ring(ring) -> list[list[float]]:
    """Return a ring's vertices, without the closing repeat, as rounded YAML numbers."""
    xy = np.asarray(ring.coords)[:-1]
    return [[_num(x), _num(y)] for x, y in xy]


def remove_specks(classes: np.ndarray, min_cells: float) -> np.ndarray:
    """Drop components smaller than ``min_cells`` cells (rule 1 of the module docstring); returns a new array."""
    from scipy import ndimage

    out = classes.copy()
    if min_cells <= 1:
        return out  # a single cell is never below the threshold when it is <= 1 cell

    def small(mask: np.ndarray, structure: np.ndarray) -> np.ndarray:
        labels, count = ndimage.label(mask, structure=structure)
        if count == 0:
            return np.zeros_like(mask)
        sizes = np.bincount(labels.ravel(), minlength=count + 1)
        tiny = sizes < min_cells
        tiny[0] = False
        return tiny[labels]

    eight, four = np.ones((3, 3), bool), ndimage.generate_binary_structure(2, 1)
    out[small(out == CellClass.OCCUPIED, eight)] = CellClass.FREE
    out[small(out != CellClass.OCCUPIED, four)] = CellClass.OCCUPIED  # pinholes in walls
    out[small(out == CellClass.UNKNOWN, eight)] = CellClass.FREE
    return out


def mask_outline(mask: np.ndarray) -> shapely.Geometry:
    """
    Return the union of the True cells of ``mask`` (rows, cols) as a (Multi)Polygon with holes.

    Cell (r, c) = square [c, c+1] x [r, r+1]; the polygon's edges are cell edges.

    Runs: per row, a +1/-1 step of the zero-padded row marks where a run starts/ends; runs with the same columns in
    consecutive rows merge into one rectangle (a vertical wall is one box, not one per row), and GEOS unions the
    rectangles (exact: every coordinate is an integer).
    """
    rows, cols = mask.shape
    padded = np.zeros((rows, cols + 2), np.int8)
    padded[:, 1:-1] = mask
    step = np.diff(padded, axis=1)
    start_r, start_c = np.nonzero(step == 1)
    _, end_c = np.nonzero(step == -1)  # row-major order: the k-th end closes the k-th start
    del padded, step
    if len(start_r) == 0:
        return shapely.Polygon()
    order = np.lexsort((start_r, end_c, start_c))
    r, s, e = start_r[order], start_c[order], end_c[order]
    new_box = np.ones(len(r), bool)
    new_box[1:] = (s[1:] != s[:-1]) | (e[1:] != e[:-1]) | (r[1:] != r[:-1] + 1)
    first = np.flatnonzero(new_box)
    last = np.r_[first[1:], len(r)] - 1
    boxes = shapely.box(s[first], r[first], e[first], r[last] + 1)
    return shapely.simplify(shapely.union_all(boxes), 0.0)  # tolerance 0: drops only the collinear vertices


def split_holes(poly: shapely.Polygon) -> list[shapely.Polygon]:
    """
    Split ``poly`` into simple polygons (no holes) covering it.

    Cut along the vertical line through a point inside the median hole (by x), recursively. The line crosses that
    hole's interior, so each side has at least one hole fewer; median cuts keep the recursion about log2(holes) deep.
    """
    out, stack = [], [poly]
    while stack:
        p = stack.pop()
        if not p.interiors:
            out.append(p)
            continue
        xs = sorted(shapely.Polygon(h).point_on_surface().x for h in p.interiors)
        x = xs[len(xs) // 2]
        minx, miny, maxx, maxy = p.bounds
        for half in (shapely.box(minx - 1, miny - 1, x, maxy + 1), shapely.box(x, miny - 1, maxx + 1, maxy + 1)):
            for part in shapely.get_parts(p.intersection(half)).tolist():
                if isinstance(part, shapely.Polygon) and part.area > 1e-12:
                    stack.append(shapely.simplify(part, 0.0))
    return out


# ---- rasterising and writing maps -------------------------------------------------------------------------------
def occupancy_cells(plan: FloorPlan, resolution: float) -> np.ndarray:
    """
    Return the int8 occupancy grid of ``plan`` that the field node publishes on ``map``.

    (rows = ceil(H / res), cols = ceil(W / res)) int8 grid, row-major from the plan's corner (0, 0): a cell is
    occupied (100) when its centre lies in an obstacle or within half a cell across a wall (every wall is at least one
    cell thick), else free (0). This is what the field node publishes on ``map``.

    The walls are noded and chained first (``line_merge``) and buffered with flat caps and mitre joins: a free end (a
    door jamb) stops where the wall stops, so a door keeps its width (square caps would narrow it by a cell), while
    chained corners stay closed. A hair over half a cell: a wall on a cell border marks the cells on both sides.
    """
    cols = max(1, int(math.ceil(plan.width / resolution - 1e-9)))
    rows = max(1, int(math.ceil(plan.height / resolution - 1e-9)))
    cx = (np.arange(cols) + 0.5) * resolution
    cy = (np.arange(rows) + 0.5) * resolution
    gx, gy = np.meshgrid(cx, cy)  # (rows, cols)
    parts = [shapely.Polygon(o.polygon) for o in plan.obstacles]
    if len(plan.walls):
        chains = shapely.line_merge(shapely.union_all(shapely.linestrings(plan.walls.reshape(-1, 2, 2))))
        parts.append(chains.buffer(0.5 * resolution * (1 + 1e-6), cap_style="flat", join_style="mitre"))
    grid = np.full((rows, cols), FREE, dtype=np.int8)
    if parts:
        blocked = shapely.union_all(parts)
        shapely.prepare(blocked)
        grid[shapely.intersects_xy(blocked, gx, gy)] = OCCUPIED
    return grid


@dataclass(frozen=True)
class MapFiles:
    yaml: Path
    image: Path


def write_map_yaml(plan: FloorPlan, resolution: float, path: str | Path) -> MapFiles:
    """
    Write ``plan`` as a Nav2 map (YAML + PGM next to it) from :func:`occupancy_cells`.

    That is the grid the field node publishes: the round trip of ``map`` through map_server's format.
    """
    return write_cells(occupancy_cells(plan, resolution), resolution, path, origin=plan.origin)


def write_cells(cells: np.ndarray, resolution: float, path: str | Path, *, origin=(0.0, 0.0)) -> MapFiles:
    """
    Write OccupancyGrid-order ``cells`` as map_saver does in trinary mode.

    0 (black) occupied, 254 free, 205 unknown, thresholds 0.65 / 0.196 (ROS's classic pair: 205 reads back as
    unknown, which 0.25 would call free), the image ``<stem>.pgm`` beside the YAML (both written atomically).
    """
    from PIL import Image

    path = Path(path)
    image_path = path.with_suffix(".pgm")
    pixels = np.full(cells.shape, 205, np.uint8)
    pixels[cells == FREE] = 254
    pixels[cells == OCCUPIED] = 0
    buf = BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels[::-1])).save(buf, format="PPM")  # mode L -> binary PGM (P5)
    atomic_write_bytes(image_path, buf.getvalue())
    meta = {"image": image_path.name, "mode": "trinary", "resolution": float(resolution),
            "origin": [float(origin[0]), float(origin[1]), 0.0], "negate": 0, "occupied_thresh": 0.65,
            "free_thresh": 0.196}
    atomic_write_text(path, dump_yaml(meta))
    return MapFiles(path, image_path)


# ---- round-trip agreement -----------------------------------------------------------------------------------------
def crossing_agreement(original: FloorPlan, imported: FloorPlan, *, points: int = 10_000, seed: int = 0,
                       sites: np.ndarray | None = None, wall_attenuation: float = 0.5) -> dict:
    """
    How well ``imported`` (a map import of ``original``) keeps the wall crossings, per (point, site) pair.

    Pairs: ``points`` uniform free points of ``original`` (seeded) x ``sites`` (default: its candidates), both kept
    where ``imported`` is free too. Per pair, ``c`` = walls the original path crosses (each wall counts once whatever
    its attenuation: an occupancy grid carries no attenuation) and ``c'`` = occupied regions the imported path
    traverses, ``round(wall_loss' / (2 wall_attenuation))`` (each traversal crosses two boundary edges; zero-loss
    edges, cuts and unknown space, do not count). Figures: ``line_of_sight`` = share with ``(c > 0) == (c' > 0)``,
    ``count`` = share with ``c == c'``, ``within_one`` = share with ``|c - c'| <= 1``, ``crossing_share`` = share with
    ``c > 0`` (what always answering "a wall" would score on line of sight).
    """
    from .geometry import path_features

    rng = np.random.default_rng(seed)
    drawn = original.sample_free(points, rng)
    pts = drawn[imported.is_free(drawn)]
    cand = original.candidates if sites is None else np.asarray(sites, float)
    st = cand[imported.is_free(cand) & original.is_free(cand)]
    c = path_features(original, pts, st).walls.numpy()
    c_imp = np.rint(path_features(imported, pts, st).wall_loss.numpy() / (2 * wall_attenuation))
    return {"points": int(len(pts)), "points_dropped": int(len(drawn) - len(pts)), "sites": int(len(st)),
            "pairs": int(c.size), "line_of_sight": float(((c > 0) == (c_imp > 0)).mean()),
            "count": float((c == c_imp).mean()), "within_one": float((np.abs(c - c_imp) <= 1).mean()),
            "crossing_share": float((c > 0).mean())}
