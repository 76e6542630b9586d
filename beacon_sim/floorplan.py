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
Floor plans: extent, walls, obstacles, candidate beacon sites and named regions.

Two on-disk formats are read:

* YAML (our format, metres)::

    name: office
    units: m
    extent: {width: 30.0, height: 20.0}        # the floor is [0, width] x [0, height]
    walls:                                      # [x1, y1, x2, y2], or a mapping with an attenuation
      - [0, 0, 30, 0]
      - {segment: [10, 0, 10, 8], attenuation: 2.0}   # counts as 2 standard walls
    obstacles:                                  # solid polygons: not free space, their edges attenuate
      - {polygon: [[4, 4], [5, 4], [5, 5], [4, 5]], attenuation: 1.0, name: pillar}
    candidates: {grid: [25, 20]}                # or {spacing: 1.5} or {points: [[x, y], ...]}
    origin: [-12.5, 3.0]                        # optional (default [0, 0]): map-frame position of the corner (0, 0)
    regions:                                    # optional, for the APEC planner
      - {name: lobby, polygon: [[...]], priority: HIGH, frequency: OFTEN, neighbors: [hall]}

* a Nav2 map_server map (a YAML with an ``image`` key: PGM/PNG, ``resolution``, ``origin``, thresholds), converted
  with the default options of :func:`beacon_sim.occupancy.floorplan_from_occupancy` (``beacon import-map`` writes the
  conversion as a floor plan YAML, with options);
* the NBP text format of Schaff et al.'s code (``W H`` / ``NX NY`` / one ``x1 y1 x2 y2`` wall per line), read with a
  scale factor (the paper divides all coordinates by 1000).

A wall's *attenuation* is its weight in "standard walls": the propagation profile turns the summed weight along a path
into a loss (beta^weight for ``interference``, ``wall_loss_db * weight`` for ``log_distance``).

Frames: the plan's own geometry (extent, walls, obstacles, candidates, regions) is in the *plan frame*, whose corner
is (0, 0); ``origin`` is where that corner sits in the ROS ``map`` frame (a Nav2 map's ``origin[0:2]``). Everything a
user gives or gets besides the plan itself is in the map frame: layouts (files and topic), surveys, readings CSVs,
bags, published poses, ground truth and markers, ``/initialpose``. Each of them converts once, where it enters or
leaves (:meth:`FloorPlan.to_map` / :meth:`FloorPlan.from_map`); the algorithms work in the plan frame. The ``map``
OccupancyGrid carries the origin as ``info.origin``. It is not part of :attr:`content_hash`.
"""
from __future__ import annotations

import hashlib
import math
import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import shapely

from .errors import ConfigError
from .fileio import atomic_write_text, dump_yaml, read_yaml
from .validate import Fields, number_array

PRIORITY_LEVELS = {"HIGH": 3, "MED": 2, "LOW": 1}
FREQUENCY_LEVELS = {"OFTEN": 3, "SOME": 2, "SELDOM": 1}
NBP_DEFAULT_SCALE = 1e-3
_EPS = 1e-9
MAX_EXTENT = 1e6  # floor units: a floor beyond 1000 km is a typo, and areas of it overflow
MAX_CANDIDATES = 2_000_000  # candidate sites a floor plan may define (the planners' tables grow with them)


@dataclass(frozen=True)
class Region:
    """A named sub-region of the floor with the APEC weights: priority c_i and visiting frequency (unnormalised)."""

    name: str
    polygon: np.ndarray  # (K, 2)
    priority: str = "MED"
    frequency: str = "SOME"
    neighbors: tuple[str, ...] | None = None  # None = derive from shared boundaries

    @property
    def priority_weight(self) -> int:
        return PRIORITY_LEVELS[self.priority]

    @property
    def frequency_weight(self) -> int:
        return FREQUENCY_LEVELS[self.frequency]

    @cached_property
    def shape(self) -> shapely.Polygon:
        return shapely.Polygon(self.polygon)


@dataclass(frozen=True)
class Obstacle:
    polygon: np.ndarray  # (K, 2)
    attenuation: float = 1.0
    name: str = ""


@dataclass(frozen=True, eq=False)
class FloorPlan:
    """A floor ``[0, width] x [0, height]`` (metres, or map units for imported NBP maps)."""

    name: str
    width: float
    height: float
    walls: np.ndarray  # (W, 4) x1 y1 x2 y2
    wall_attenuation: np.ndarray  # (W,)
    candidates: np.ndarray  # (L, 2) candidate beacon sites
    candidate_grid: tuple[int, int] | None = None  # (nx, ny) when the sites come from an interior grid
    candidate_index: np.ndarray | None = None  # (L, 2) grid indices (ix, iy) of each site, with candidate_grid
    obstacles: tuple[Obstacle, ...] = ()
    regions: tuple[Region, ...] = ()
    units: str = "m"
    source: str = ""
    meta: dict = field(default_factory=dict)
    origin: tuple[float, float] = (0.0, 0.0)  # map-frame position of the plan's (0, 0) corner (see module docstring)

    # ---- derived geometry -------------------------------------------------------------------------------------
    @cached_property
    def segments(self) -> np.ndarray:
        """Return every attenuating segment (walls, then obstacle edges), shape (S, 4)."""
        edges = [self.walls] + [_polygon_edges(o.polygon) for o in self.obstacles]
        return np.concatenate(edges, axis=0) if edges else np.zeros((0, 4))

    @cached_property
    def segment_grid(self):
        """
        Return the segments binned into cells (:class:`beacon_sim.geometry.SegmentGrid`) for short moves.

        The cells are 2 m on a metre plan (moves up to 1 m use it: a robot's between two readings), else 1/64 of the
        longer side.
        """
        from .geometry import SegmentGrid  # geometry imports this module
        return SegmentGrid(self.segments, 2.0 if self.units == "m" else max(self.width, self.height) / 64.0)

    @cached_property
    def segment_attenuation(self) -> np.ndarray:
        parts = [self.wall_attenuation] + [np.full(len(o.polygon), o.attenuation) for o in self.obstacles]
        return np.concatenate(parts)

    @cached_property
    def free_space(self) -> shapely.Geometry:
        """Return the floor minus the obstacles (walls are thin and do not remove area)."""
        floor = shapely.box(0.0, 0.0, self.width, self.height)
        if self.obstacles:
            floor = floor.difference(shapely.union_all([shapely.Polygon(o.polygon) for o in self.obstacles]))
        shapely.prepare(floor)
        return floor

    # ---- frames ---------------------------------------------------------------------------------------------------
    def to_map(self, points) -> np.ndarray:
        """Plan-frame points (..., 2) in the ROS ``map`` frame: p_map = p_plan + origin."""
        return np.asarray(points, dtype=float) + np.asarray(self.origin, dtype=float)

    def from_map(self, points) -> np.ndarray:
        """Map-frame points (..., 2) in the plan frame: p_plan = p_map - origin."""
        return np.asarray(points, dtype=float) - np.asarray(self.origin, dtype=float)

    def extent_text(self) -> str:
        """Return the extent as a user sees it: ``30 x 20 extent``, or ``extent [-10, 20] x [-5, 15] (map frame)``."""
        if not any(self.origin):
            return f"{self.width:g} x {self.height:g} extent"
        (x0, y0), (x1, y1) = self.to_map((0.0, 0.0)), self.to_map((self.width, self.height))
        return f"extent [{x0:g}, {x1:g}] x [{y0:g}, {y1:g}] (map frame)"

    @property
    def free_area(self) -> float:
        return float(self.free_space.area)

    def is_free(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of points (N, 2) inside the free space (boundary counts as inside)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        inside = (pts[:, 0] >= 0) & (pts[:, 0] <= self.width) & (pts[:, 1] >= 0) & (pts[:, 1] <= self.height)
        if self.obstacles and inside.any():
            inside[inside] = shapely.intersects_xy(self.free_space, pts[inside, 0], pts[inside, 1])
        return inside

    def sample_free(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points uniformly distributed over the free space (rejection sampling, seeded by ``rng``)."""
        if n > 0 and self.free_area <= 0.0:  # rejection sampling would never end
            raise ConfigError(self.source or self.name, "obstacles", "the obstacles cover the whole floor: there is "
                                                                     "no free space to place readings in")
        out = np.empty((0, 2))
        while len(out) < n:
            need = n - len(out)
            batch = rng.uniform((0.0, 0.0), (self.width, self.height), size=(max(16, int(need * 1.3) + 8), 2))
            out = np.concatenate([out, batch[self.is_free(batch)]])
        return out[:n]

    def grid_points(self, step: float, *, free_only: bool = True) -> tuple[np.ndarray, tuple[int, int]]:
        """Cell centres of a regular grid with cell size close to ``step``: (points (nx*ny, 2) x-major, (nx, ny))."""
        nx = max(1, int(round(self.width / step)))
        ny = max(1, int(round(self.height / step)))
        xs = (np.arange(nx) + 0.5) * self.width / nx
        ys = (np.arange(ny) + 0.5) * self.height / ny
        pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
        if free_only:
            pts = pts[self.is_free(pts)]
        return pts, (nx, ny)

    def crop(self, box: tuple[float, float, float, float]) -> "FloorPlan":
        """
        Return the part of the floor inside ``box`` = (x0, y0, x1, y1) (plan frame) as a floor plan of its own.

        Walls and obstacles are clipped to the box (shapely), candidate sites in it kept (boundary included), every
        coordinate shifted by (-x0, -y0), and the origin moved so that map-frame positions stay where they were:
        origin_crop = origin + (x0, y0). Wall crossings of a path between two points of the box are those of the full
        plan, since the box is convex. Regions and the candidate grid are not carried over.
        """
        x0, y0, x1, y1 = (float(v) for v in box)
        if not (0.0 <= x0 < x1 <= self.width and 0.0 <= y0 < y1 <= self.height):
            raise ValueError(f"crop box {box} is not inside the {self.width:g} x {self.height:g} floor")
        rect = shapely.box(x0, y0, x1, y1)
        shift = np.array([x0, y0, x0, y0])
        walls, attenuation = np.zeros((0, 4)), np.zeros(0)
        if len(self.walls):
            clipped = shapely.intersection(shapely.linestrings(self.walls.reshape(-1, 2, 2)), rect)
            keep = (shapely.get_type_id(clipped) == 1) & (shapely.length(clipped) > _EPS)  # 1: a LineString
            ends = shapely.get_coordinates(clipped[keep]).reshape(-1, 4)  # a clipped straight segment: 2 points
            walls, attenuation = ends - shift, self.wall_attenuation[keep]
        obstacles = []
        for o in self.obstacles:
            part = shapely.Polygon(o.polygon).intersection(rect)
            for poly in getattr(part, "geoms", [part]):
                if isinstance(poly, shapely.Polygon) and poly.area > _EPS:
                    obstacles.append(Obstacle(np.asarray(poly.exterior.coords)[:-1] - shift[:2], o.attenuation,
                                              o.name))
        c = self.candidates
        inside = (c[:, 0] >= x0) & (c[:, 0] <= x1) & (c[:, 1] >= y0) & (c[:, 1] <= y1)
        return FloorPlan(name=f"{self.name}[{x0:g}:{x1:g}, {y0:g}:{y1:g}]", width=x1 - x0, height=y1 - y0,
                         walls=walls, wall_attenuation=attenuation, candidates=c[inside] - shift[:2],
                         obstacles=tuple(obstacles), units=self.units, source=self.source, meta=dict(self.meta),
                         origin=(self.origin[0] + x0, self.origin[1] + y0))

    @cached_property
    def content_hash(self) -> str:
        """SHA-256 over the geometry (extent, segments, attenuations, candidates): identifies a plan across files."""
        payload = json.dumps({
            "extent": [round(self.width, 9), round(self.height, 9)],
            "segments": np.round(self.segments, 9).tolist(),
            "attenuation": np.round(self.segment_attenuation, 9).tolist(),
            "candidates": np.round(self.candidates, 9).tolist(),
        }).encode()
        return hashlib.sha256(payload).hexdigest()

    def summary(self) -> dict:
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "units": self.units,
            "walls": int(len(self.walls)),
            "obstacles": len(self.obstacles),
            "candidates": int(len(self.candidates)),
            "candidate_grid": list(self.candidate_grid) if self.candidate_grid else None,
            "regions": [r.name for r in self.regions],
            "free_area": round(self.free_area, 6),
            "hash": self.content_hash[:16],
        }


# ---- loading ------------------------------------------------------------------------------------------------------
def load_floorplan(path: str | Path, *, scale: float | None = None) -> FloorPlan:
    """
    Load a YAML floor plan, a Nav2 map YAML or an NBP text map.

    A Nav2 map YAML (an ``image`` key) is converted with the default import options; for an NBP text map ``scale``
    multiplies the coordinates (default 1/1000).
    """
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        if scale is not None:
            raise ConfigError(path, None, "a scale applies only to NBP text maps")
        data = read_yaml(path)
        if is_map_yaml(data):
            from .occupancy import floorplan_from_occupancy, map_from_dict  # Pillow/scipy only when a map is read
            return floorplan_from_occupancy(map_from_dict(data, path))
        return floorplan_from_dict(data, str(path))
    return load_nbp_map(path, scale=NBP_DEFAULT_SCALE if scale is None else scale)


def is_map_yaml(data: object) -> bool:
    """Return whether ``data`` is a Nav2 map_server YAML (``image`` + ``resolution``), not a floor plan (``extent``)."""
    return isinstance(data, dict) and "image" in data and "extent" not in data


def interior_grid(width: float, height: float, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Sites at ``linspace(0, W, nx+2)[1:-1] x linspace(0, H, ny+2)[1:-1]`` (NBP's candidate grid), x-major order.

    Returns (points (nx*ny, 2), indices (nx*ny, 2) as (ix, iy)).
    """
    xs = np.linspace(0.0, width, nx + 2)[1:-1]
    ys = np.linspace(0.0, height, ny + 2)[1:-1]
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    idx = np.stack([ix.ravel(), iy.ravel()], 1)
    return np.stack([xs[idx[:, 0]], ys[idx[:, 1]]], 1), idx


def load_nbp_map(path: str | Path, *, scale: float = NBP_DEFAULT_SCALE) -> FloorPlan:
    path = Path(path)
    src = str(path)
    if not (scale > 0 and np.isfinite(scale)):
        raise ConfigError(src, "scale", f"must be a positive number, got {scale}")
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise ConfigError(src, None, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(src, None, f"cannot read file ({exc})") from None
    rows = [(i + 1, ln.split()) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if len(rows) < 2:
        raise ConfigError(src, None, "an NBP map needs a 'W H' line, an 'NX NY' line and wall lines")

    def numbers(lineno: int, parts: list[str], count: int, what: str) -> list[float]:
        if len(parts) != count:
            raise ConfigError(src, f"line {lineno}", f"expected {count} numbers ({what}), got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise ConfigError(src, f"line {lineno}", f"expected numbers ({what}), got {' '.join(parts)!r}") from None
        if not all(np.isfinite(vals)):
            raise ConfigError(src, f"line {lineno}", "values must be finite")
        return vals

    w, h = numbers(*rows[0], 2, "W H")
    nx, ny = numbers(*rows[1], 2, "NX NY")
    if w <= 0 or h <= 0:
        raise ConfigError(src, f"line {rows[0][0]}", f"extent must be positive, got {w:g} x {h:g}")
    if nx != int(nx) or ny != int(ny) or nx < 1 or ny < 1:
        raise ConfigError(src, f"line {rows[1][0]}", f"candidate grid must be positive integers, got {nx:g} x {ny:g}")
    walls = np.array([numbers(n, p, 4, "x1 y1 x2 y2") for n, p in rows[2:]], dtype=float).reshape(-1, 4)
    for k, (lineno, _) in enumerate(rows[2:]):
        _check_segment(walls[k], w, h, src, f"line {lineno}")
    width, height = w * scale, h * scale
    cands, idx = interior_grid(width, height, int(nx), int(ny))
    return FloorPlan(name=path.stem, width=width, height=height, walls=walls * scale,
                     wall_attenuation=np.ones(len(walls)), candidates=cands, candidate_grid=(int(nx), int(ny)),
                     candidate_index=idx, units="map" if scale != 1 else "nbp", source=src,
                     meta={"format": "nbp", "scale": scale})


def floorplan_from_dict(data: object, source: str) -> FloorPlan:
    f = Fields(data, source)
    f.unknown_keys(["format", "name", "description", "units", "origin", "extent", "walls", "obstacles", "candidates",
                    "regions"])
    name = f.string("name", Path(source).stem or "floorplan")
    units = f.string("units", "m")
    origin = tuple(float(v) for v in number_array(f.raw("origin", [0.0, 0.0]), source, "origin", (2,)))
    description = f.string("description", "")
    ext = f.mapping("extent")
    width = ext.number("width", minimum=0.0, exclusive_minimum=True, maximum=MAX_EXTENT)
    height = ext.number("height", minimum=0.0, exclusive_minimum=True, maximum=MAX_EXTENT)

    walls, atten = [], []
    for i, item in enumerate(f.sequence("walls", [])):
        fld = f"walls[{i}]"
        if isinstance(item, dict):
            wf = Fields(item, source, fld)
            wf.unknown_keys(["segment", "attenuation", "name"])
            seg = number_array(wf.raw("segment"), source, f"{fld}.segment", (4,))
            a = wf.number("attenuation", 1.0, minimum=0.0)
        else:
            seg = number_array(item, source, fld, (4,))
            a = 1.0
        _check_segment(seg, width, height, source, fld)
        walls.append(seg)
        atten.append(a)

    obstacles = []
    for i, item in enumerate(f.sequence("obstacles", [])):
        of = Fields(item, source, f"obstacles[{i}]")
        of.unknown_keys(["polygon", "attenuation", "name"])
        poly = _polygon(of.raw("polygon"), source, f"obstacles[{i}].polygon", width, height)
        obstacles.append(Obstacle(poly, of.number("attenuation", 1.0, minimum=0.0), of.string("name", f"obstacle{i}")))

    plan_args = dict(name=name, width=width, height=height, walls=np.array(walls, float).reshape(-1, 4),
                     wall_attenuation=np.array(atten, float), obstacles=tuple(obstacles), units=units, source=source,
                     origin=origin, meta={"description": description} if description else {})
    # Candidates: resolved against free space, so build a provisional plan for the obstacle test.
    probe = FloorPlan(candidates=np.zeros((0, 2)), **plan_args)
    cands, grid, idx = _candidates(f, probe, source)

    regions = []
    names: set[str] = set()
    for i, item in enumerate(f.sequence("regions", [])):
        fld = f"regions[{i}]"
        rf = Fields(item, source, fld)
        rf.unknown_keys(["name", "polygon", "priority", "frequency", "neighbors"])
        rname = rf.string("name")
        if rname in names:
            raise ConfigError(source, f"{fld}.name", f"duplicate region name {rname!r}")
        names.add(rname)
        poly = _polygon(rf.raw("polygon"), source, f"{fld}.polygon", width, height)
        prio = rf.string("priority", "MED", choices=list(PRIORITY_LEVELS))
        freq = rf.string("frequency", "SOME", choices=list(FREQUENCY_LEVELS))
        neigh = rf.raw("neighbors", None)
        if neigh is not None:
            if not isinstance(neigh, list) or not all(isinstance(n, str) for n in neigh):
                raise ConfigError(source, f"{fld}.neighbors", "expected a list of region names")
            neigh = tuple(neigh)
        regions.append(Region(rname, poly, prio, freq, neigh))
    for i, r in enumerate(regions):
        for n in r.neighbors or ():
            if n not in names or n == r.name:
                raise ConfigError(source, f"regions[{i}].neighbors", f"unknown neighbour region {n!r}")
    _check_region_overlaps(regions, source)
    return FloorPlan(candidates=cands, candidate_grid=grid, candidate_index=idx, regions=tuple(regions), **plan_args)


def _candidates(f: Fields, plan: FloorPlan, source: str):
    if not f.has("candidates"):
        raise f.error("candidates", "missing required field (use {grid: [nx, ny]}, {spacing: s} or {points: [...]})")
    cf = f.mapping("candidates")
    cf.unknown_keys(["grid", "spacing", "points"])
    given = [k for k in ("grid", "spacing", "points") if cf.has(k)]
    if len(given) != 1:
        raise cf.error(None, "give exactly one of grid, spacing or points")
    if given[0] == "points":
        pts = number_array(cf.raw("points"), source, "candidates.points", (None, 2))
        outside = np.flatnonzero(~plan.is_free(pts))  # one vectorised test: imported maps list 10^4+ sites
        for i in outside[:1]:
            p = pts[i]
            raise ConfigError(source, f"candidates.points[{i}]",
                              f"site ({p[0]:g}, {p[1]:g}) is outside the free space of the {plan.width:g} x "
                              f"{plan.height:g} floor")
        if len(pts) == 0:
            raise ConfigError(source, "candidates.points", "needs at least one site")
        return pts, None, None
    if given[0] == "grid":
        g = cf.raw("grid")
        if not (isinstance(g, list) and len(g) == 2 and all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                                            for v in g)):
            raise ConfigError(source, "candidates.grid", f"expected two positive integers [nx, ny], got {g!r}")
        nx, ny = g
        if nx * ny > MAX_CANDIDATES:
            raise ConfigError(source, "candidates.grid", f"{nx} x {ny} sites exceed the budget of {MAX_CANDIDATES:,} "
                              f"(~{nx * ny * 32 / 2 ** 30:.3g} GiB of coordinates and indices)")
    else:
        s = cf.number("spacing", minimum=0.0, exclusive_minimum=True)
        cells = (plan.width / s) * (plan.height / s)
        if not math.isfinite(cells) or cells > MAX_CANDIDATES:
            raise ConfigError(source, "candidates.spacing", f"spacing {s:g} on a {plan.width:g} x {plan.height:g} "
                              f"floor gives ~{cells:.3g} sites, over the budget of {MAX_CANDIDATES:,}")
        nx = max(1, int(round(plan.width / s)) - 1)
        ny = max(1, int(round(plan.height / s)) - 1)
    pts, idx = interior_grid(plan.width, plan.height, nx, ny)
    keep = plan.is_free(pts)
    if not keep.any():
        raise ConfigError(source, "candidates", "no candidate site lies in free space")
    return pts[keep], (nx, ny), idx[keep]


def _check_segment(seg: np.ndarray, width: float, height: float, source: str, field: str) -> None:
    x1, y1, x2, y2 = (float(v) for v in seg)
    for x, y in ((x1, y1), (x2, y2)):
        if not (-_EPS <= x <= width + _EPS and -_EPS <= y <= height + _EPS):
            raise ConfigError(source, field,
                              f"endpoint ({x:g}, {y:g}) lies outside the extent {width:g} x {height:g}")
    if abs(x1 - x2) < _EPS and abs(y1 - y2) < _EPS:
        raise ConfigError(source, field, "wall has zero length")


def _polygon(value, source: str, field: str, width: float, height: float) -> np.ndarray:
    poly = number_array(value, source, field, (None, 2))
    if len(poly) < 3:
        raise ConfigError(source, field, f"a polygon needs at least 3 vertices, got {len(poly)}")
    for x, y in poly:
        if not (-_EPS <= x <= width + _EPS and -_EPS <= y <= height + _EPS):
            raise ConfigError(source, field, f"vertex ({x:g}, {y:g}) lies outside the extent {width:g} x {height:g}")
    shape = shapely.Polygon(poly)
    if not shape.is_valid or shape.area <= 0:
        raise ConfigError(source, field, "polygon is self-intersecting or has no area")
    return poly


def _check_region_overlaps(regions: list[Region], source: str) -> None:
    for i in range(len(regions)):
        for j in range(i + 1, len(regions)):
            inter = regions[i].shape.intersection(regions[j].shape).area
            if inter > 1e-6 * min(regions[i].shape.area, regions[j].shape.area):
                raise ConfigError(source, f"regions[{j}].polygon",
                                  f"region {regions[j].name!r} overlaps region {regions[i].name!r} "
                                  f"(shared area {inter:.3g})")


def _polygon_edges(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([poly, np.roll(poly, -1, axis=0)], axis=1)


# ---- writing ------------------------------------------------------------------------------------------------------
def floorplan_to_dict(plan: FloorPlan, *, digits: int = 9) -> dict:
    """
    Return the YAML mapping :func:`floorplan_from_dict` reads back to the same geometry.

    Coordinates are rounded to ``digits`` decimals. Candidates are written as ``grid`` when the plan has one (it
    reproduces the sites), else as ``points``.
    """
    def num(v) -> float | int:
        v = round(float(v), digits)
        return int(v) if v == int(v) and abs(v) < 1e15 else v

    def coords(arr) -> list:
        return [[num(x), num(y)] for x, y in np.asarray(arr).reshape(-1, 2)]

    out: dict = {"name": plan.name}
    if plan.meta.get("description"):
        out["description"] = str(plan.meta["description"])
    out["units"] = plan.units
    if any(plan.origin):
        out["origin"] = [num(v) for v in plan.origin]
    out["extent"] = {"width": num(plan.width), "height": num(plan.height)}
    walls = []
    for seg, a in zip(plan.walls, plan.wall_attenuation):
        seg = [num(v) for v in seg]
        walls.append(seg if a == 1.0 else {"segment": seg, "attenuation": num(a)})
    out["walls"] = walls
    out["obstacles"] = [{"polygon": coords(o.polygon), "attenuation": num(o.attenuation), "name": o.name}
                        for o in plan.obstacles]
    if plan.candidate_grid is not None:
        out["candidates"] = {"grid": [int(n) for n in plan.candidate_grid]}
    else:
        out["candidates"] = {"points": coords(plan.candidates)}
    if plan.regions:
        regions = []
        for r in plan.regions:
            item = {"name": r.name, "priority": r.priority, "frequency": r.frequency, "polygon": coords(r.polygon)}
            if r.neighbors is not None:
                item["neighbors"] = list(r.neighbors)
            regions.append(item)
        out["regions"] = regions
    return out


def write_floorplan(plan: FloorPlan, path: str | Path, *, header: str = "") -> None:
    """Write ``plan`` as a floor plan YAML (atomically); ``header`` lines become leading comments."""
    comment = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    atomic_write_text(path, comment + dump_yaml(floorplan_to_dict(plan)))
