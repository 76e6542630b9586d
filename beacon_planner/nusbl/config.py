"""
The planner's settings: :class:`NusblConfig` (with its annealing, refinement and polish schedules), validated from a
request's options by :func:`config_from_request` (:func:`check_profile` insists on a log_distance profile), the ZOOM
zones (:class:`Zone`, from ``--zoom`` boxes or a zones file: :func:`parse_zones`, :func:`zones_from_file`) and the
method's CLI flags (:func:`add_arguments`).
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from beacon_localizer.grids import Box, box_from_map
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import read_yaml
from beacon_sim.floorplan import FloorPlan
from beacon_sim.propagation import LogDistanceModel, Profile
from beacon_sim.validate import Fields

from ..annealing import Schedule
from ..base import PlanRequest
from .polish import PolishConfig

OPTIMIZE = ("power", "position", "joint")
POLISH_MAX_CELLS = 2_000_000  # the polish finds every face on its grid each step: 2e6 cells take ~1 s
OBJECTIVES = ("max-area", "mean-error")


@dataclass(frozen=True)
class Zone:
    name: str
    box: Box


@dataclass(frozen=True)
class NusblConfig:
    optimize: str = "joint"
    objective: str = "max-area"
    power_bounds: tuple[float, float] = (-10.0, 10.0)
    iterations: int = 8000  # one long run beat several short ones at equal time (see benchmarks/reproduce_nusbl.py)
    restarts: int = 1
    resolution: float | None = None  # None: 1/200 of the floor's longer side
    topology: str = "grid"  # "grid" or a layout file whose positions (and powers) start the search
    zones: tuple[Zone, ...] = ()
    error_points: int = 300  # mean-error: Monte Carlo sample positions
    error_draws: int = 4  # mean-error: fading draws per position
    smoothing: float = 2.0  # max-area: p of the p-norm of the face areas added to the cost (0: none)
    target_moves: float = 0.5  # max-area: share of the moves aimed at the largest face (MoveSet.toward)
    refine_iterations: int = 0  # max-area: moves of a final anneal of the best layout on a grid twice as fine
    polish_steps: int = 20  # max-area: linear programs of the minimax polish (:func:`polish`) at the end (0: none)
    polish_resolution: float | None = None  # its grid; None: a quarter of the anneal grid's cell
    seed: int = 0

    def schedule(self) -> Schedule:
        return Schedule(iterations=self.iterations, restarts=self.restarts)

    def refine_schedule(self) -> Schedule:
        """
        The refinement from the best layout: one run, moves a tenth of full size falling to 1/100, started
        cool (the average uphill probe accepted with probability 0.2) and cooled 100-fold.
        """
        return Schedule(iterations=self.refine_iterations, restarts=1, initial_acceptance=0.2, final_ratio=1e-2,
                        first_step=0.1, min_step=0.01)

    def grid_resolution(self, plan: FloorPlan) -> float:
        return self.resolution if self.resolution is not None else max(plan.width, plan.height) / 200.0

    def polish_config(self, plan: FloorPlan) -> PolishConfig:
        """
        The polish on ``polish_resolution``, by default a quarter of the anneal grid's cell (but no finer than
        :data:`POLISH_MAX_CELLS` cells over the floor).
        """
        resolution = self.polish_resolution
        if resolution is None:
            resolution = max(self.grid_resolution(plan) / 4, math.sqrt(plan.width * plan.height / POLISH_MAX_CELLS))
        return PolishConfig(steps=self.polish_steps, resolution=resolution)


def _flag(key: str) -> str:
    return f"--{key.replace('_', '-')}"


def _option(options: dict, key: str, default, kind):
    value = options.get(key)
    if value is None:
        return default
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ConfigError(_flag(key), None, f"expected an integer, got {value!r}")
        return int(value)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not math.isfinite(float(value)):
            raise ConfigError(_flag(key), None, f"expected a finite number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ConfigError(_flag(key), None, f"expected a string, got {value!r}")
    return value


def check_profile(profile: Profile) -> LogDistanceModel:
    if profile.kind != "log_distance":
        raise ConfigError(profile.source or profile.name, "model",
                          f"nu-sbl plans for sequence-based localization under a log_distance profile; "
                          f"{profile.name!r} is {profile.kind!r} (pass --propagation sbl_paper)")
    return profile.model


def config_from_request(request: PlanRequest) -> NusblConfig:
    """Validate :class:`NusblConfig` from ``request.options`` (parsed flags or node parameters; None = default)."""
    model = check_profile(request.profile)
    opts = request.options or {}
    d = NusblConfig()
    optimize = _option(opts, "optimize", d.optimize, str)
    if optimize not in OPTIMIZE:
        raise ConfigError("--optimize", None, f"expected one of {', '.join(OPTIMIZE)}, got {optimize!r}")
    objective = _option(opts, "objective", d.objective, str)
    if objective not in OBJECTIVES:
        raise ConfigError("--objective", None, f"expected one of {', '.join(OBJECTIVES)}, got {objective!r}")
    low = _option(opts, "power_min", float(model.tx_power_bounds_db[0]), float)
    high = _option(opts, "power_max", float(model.tx_power_bounds_db[1]), float)
    if low > high:
        raise ConfigError("--power-min", None, f"{low:g} dB is above --power-max {high:g} dB")
    smoothing = _option(opts, "smoothing", d.smoothing, float)
    if smoothing < 0:
        raise ConfigError("--smoothing", None, f"must be >= 0, got {smoothing:g}")
    target_moves = _option(opts, "target_moves", d.target_moves, float)
    if not 0.0 <= target_moves <= 1.0:
        raise ConfigError("--target-moves", None, f"must be in [0, 1], got {target_moves:g}")
    resolution = _option(opts, "resolution", None, float)
    if resolution is not None and resolution <= 0:
        raise ConfigError("--resolution", None, f"must be > 0, got {resolution:g}")
    polish_resolution = _option(opts, "polish_resolution", None, float)
    if polish_resolution is not None and polish_resolution <= 0:
        raise ConfigError("--polish-resolution", None, f"must be > 0, got {polish_resolution:g}")
    ints = {}
    for key, default, minimum in (("iterations", d.iterations, 1), ("restarts", d.restarts, 1),
                                  ("error_points", d.error_points, 1), ("error_draws", d.error_draws, 1),
                                  ("refine_iterations", d.refine_iterations, 0),
                                  ("polish_steps", d.polish_steps, 0)):
        ints[key] = _option(opts, key, default, int)
        if ints[key] < minimum:
            raise ConfigError(_flag(key), None, f"must be >= {minimum}, got {ints[key]}")
    config = NusblConfig(optimize=optimize, objective=objective, power_bounds=(low, high), resolution=resolution,
                         smoothing=smoothing, target_moves=target_moves, polish_resolution=polish_resolution,
                         topology=_option(opts, "topology", d.topology, str), seed=int(request.seed),
                         zones=parse_zones(request.plan, opts.get("zoom")), **ints)
    if polish_resolution is not None and request.plan.width * request.plan.height / polish_resolution ** 2 \
            > POLISH_MAX_CELLS:
        raise ConfigError("--polish-resolution", None, f"{polish_resolution:g} gives more than {POLISH_MAX_CELLS:,} "
                                                       f"cells on the {request.plan.width:g} x "
                                                       f"{request.plan.height:g} floor")
    if config.resolution is not None and config.resolution > min(request.plan.width, request.plan.height) / 4:
        raise ConfigError("--resolution", None, f"{config.resolution:g} is too coarse for the "
                                                f"{request.plan.width:g} x {request.plan.height:g} floor")
    return config


def parse_zones(plan: FloorPlan, value) -> tuple[Zone, ...]:
    """
    ``--zoom``: boxes [x0, y0, x1, y1] (repeatable) and/or zones files; each box must lie inside the floor.

    Zones file (YAML)::

        zones:                       # a list of boxes ...
          - [0, 0, 20, 20]
          - {name: north, box: [0, 20, 40, 40]}
        # ... or a partition of the floor:  zones: {grid: [nx, ny]}
    """
    if value is None or (isinstance(value, (list, tuple)) and len(value) == 0):
        return ()
    items = [value] if isinstance(value, str) or _is_box(value) else list(value)
    zones: list[Zone] = []
    for item in items:
        if isinstance(item, (list, tuple)) and len(item) == 1 and isinstance(item[0], str) and not _is_number(item[0]):
            item = item[0]
        if isinstance(item, (str, Path)):
            zones += zones_from_file(plan, item)
            continue
        if not _is_box(item):
            raise ConfigError("--zoom", None, f"expected x0 y0 x1 y1 or a zones file, got {item!r}")
        zones.append(Zone(f"zone{len(zones)}", _zone_box(plan, item, "--zoom", None)))
    return tuple(zones)


def _is_number(text) -> bool:
    try:
        float(text)
        return True
    except (TypeError, ValueError):
        return False


def _is_box(value) -> bool:
    return isinstance(value, (list, tuple)) and len(value) == 4 and all(_is_number(v) for v in value)


def _zone_box(plan: FloorPlan, box, source: str, field: str | None) -> Box:
    try:
        return box_from_map(plan, [float(v) for v in box])  # a user's box: map frame
    except ConfigError as exc:
        raise ConfigError(source, field, exc.message) from None


def zones_from_file(plan: FloorPlan, path) -> list[Zone]:
    source = str(path)
    if not Path(source).is_file():
        raise ConfigError("--zoom", None, f"{source!r} is neither x0 y0 x1 y1 nor a zones file")
    f = Fields(read_yaml(source), source)
    f.unknown_keys(["zones"])
    raw = f.raw("zones")
    if isinstance(raw, dict):
        g = f.mapping("zones")
        g.unknown_keys(["grid"])
        shape = g.sequence("grid")
        if len(shape) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in shape):
            raise g.error("grid", f"expected two positive integers [nx, ny], got {shape!r}")
        nx, ny = shape
        dx, dy = plan.width / nx, plan.height / ny
        return [Zone(f"zone{ix}_{iy}", (ix * dx, iy * dy, (ix + 1) * dx, (iy + 1) * dy))
                for ix in range(nx) for iy in range(ny)]
    zones = []
    for i, item in enumerate(f.sequence("zones")):
        field = f"zones[{i}]"
        if isinstance(item, dict):
            zf = Fields(item, source, field)
            zf.unknown_keys(["name", "box"])
            box, name = zf.raw("box"), zf.string("name", f"zone{i}")
            field = f"{field}.box"
        else:
            box, name = item, f"zone{i}"
        if not _is_box(box):
            raise ConfigError(source, field, f"expected [x0, y0, x1, y1], got {box!r}")
        zones.append(Zone(name, _zone_box(plan, box, source, field)))
    if not zones:
        raise f.error("zones", "no zone given")
    return zones


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = NusblConfig()
    parser.add_argument("--optimize", choices=OPTIMIZE, default=d.optimize,
                        help="what the annealer changes: power (of the --topology), position (equal power) or joint "
                             f"(default {d.optimize})")
    parser.add_argument("--objective", choices=OBJECTIVES, default=d.objective,
                        help="max-area (largest SBL face) or mean-error (Monte Carlo SBL error under the profile's "
                             f"fading) (default {d.objective})")
    parser.add_argument("--zoom", nargs="+", action="append", metavar=("X0|FILE", "Y0 X1 Y1"),
                        help="ZOOM zone: re-optimise the powers for Max-Area inside this map-frame box (repeatable), "
                             "or a zones YAML file (zones: [[x0, y0, x1, y1], ...] or zones: {grid: [nx, ny]})")
    parser.add_argument("--power-min", type=float, metavar="DB", help="lowest transmit power (default: the "
                                                                      "profile's tx_power_bounds_db)")
    parser.add_argument("--power-max", type=float, metavar="DB", help="highest transmit power (default: the "
                                                                      "profile's tx_power_bounds_db)")
    parser.add_argument("--iterations", type=int, default=d.iterations, help=f"annealing moves per restart "
                                                                             f"(default {d.iterations})")
    parser.add_argument("--restarts", type=int, default=d.restarts, help="annealing runs, the first from the "
                                                                         f"topology (default {d.restarts})")
    parser.add_argument("--resolution", type=float, metavar="STEP", help="face-map cell size (default 1/200 of the "
                                                                         "longer side)")
    parser.add_argument("--topology", default=d.topology, metavar="grid|LAYOUT",
                        help="start: a regular grid of --beacons N, or a layout file (fixed positions for "
                             "--optimize power)")
    parser.add_argument("--smoothing", type=float, default=d.smoothing, metavar="P",
                        help="max-area: the annealer minimises A_max + p-norm of the face areas (0: A_max alone) "
                             f"(default {d.smoothing:g})")
    parser.add_argument("--target-moves", type=float, default=d.target_moves, metavar="SHARE",
                        help="max-area: share of the moves aimed at the largest face (a beacon and its rank "
                             "neighbour made equal at a random cell of it, by power or by moving the beacon) "
                             f"(default {d.target_moves:g})")
    parser.add_argument("--refine-iterations", type=int, default=d.refine_iterations, metavar="K",
                        help="max-area: then anneal the best layout K moves more on a grid twice as fine, with small "
                             f"moves (default {d.refine_iterations})")
    parser.add_argument("--polish-steps", type=int, default=d.polish_steps, metavar="K",
                        help="max-area: then shrink the largest faces together, all beacons moving at once, by up to "
                             f"K trust-region linear programs (default {d.polish_steps}; 0: off)")
    parser.add_argument("--polish-resolution", type=float, metavar="STEP",
                        help="face grid of the polish (default: a quarter of --resolution)")
    parser.add_argument("--error-points", type=int, default=d.error_points,
                        help=f"mean-error: Monte Carlo positions (default {d.error_points})")
    parser.add_argument("--error-draws", type=int, default=d.error_draws,
                        help=f"mean-error: fading draws per position (default {d.error_draws})")
