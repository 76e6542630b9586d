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
The nu-sbl planner's settings, zones and options.

The planner's settings: :class:`NusblConfig` (with its annealing, refinement and polish schedules), validated from a
request's options by :func:`config_from_request` (:func:`check_profile` insists on a log_distance profile), the ZOOM
zones (:class:`Zone`, from ``--zoom`` boxes or a zones file: :func:`parse_zones`, :func:`zones_from_file`) and the
method's options (:class:`NusblOptions`: its flags, node keys and checks, see :mod:`beacon_planner.options`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path


from beacon_localizer.grids import Box, box_from_map
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import read_yaml
from beacon_sim.floorplan import FloorPlan
from beacon_sim.propagation import LogDistanceModel, Profile
from beacon_sim.validate import Fields

from ..annealing import Schedule
from ..base import PlanRequest
from ..options import option, options_from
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
        Return the schedule of the refinement from the best layout.

        One run, moves a tenth of full size falling to 1/100, started cool (the average uphill probe accepted with
        probability 0.2) and cooled 100-fold.
        """
        return Schedule(iterations=self.refine_iterations, restarts=1, initial_acceptance=0.2, final_ratio=1e-2,
                        first_step=0.1, min_step=0.01)

    def grid_resolution(self, plan: FloorPlan) -> float:
        return self.resolution if self.resolution is not None else max(plan.width, plan.height) / 200.0

    def polish_config(self, plan: FloorPlan) -> PolishConfig:
        """
        Return the polish settings on ``polish_resolution``.

        The resolution is by default a quarter of the anneal grid's cell (but no finer than :data:`POLISH_MAX_CELLS`
        cells over the floor).
        """
        resolution = self.polish_resolution
        if resolution is None:
            resolution = max(self.grid_resolution(plan) / 4, math.sqrt(plan.width * plan.height / POLISH_MAX_CELLS))
        return PolishConfig(steps=self.polish_steps, resolution=resolution)


def check_profile(profile: Profile) -> LogDistanceModel:
    if profile.kind != "log_distance":
        raise ConfigError(profile.source or profile.name, "model",
                          f"nu-sbl plans for sequence-based localization under a log_distance profile; "
                          f"{profile.name!r} is {profile.kind!r} (pass --propagation sbl_paper)")
    return profile.model


@dataclass(frozen=True)
class NusblOptions:
    """The options users give (defaults: :class:`NusblConfig`'s; ``None``: derived, as each help says)."""

    optimize: str = option(NusblConfig.optimize, "what the annealer changes: power (of the --topology), position "
                           "(equal power) or joint", choices=OPTIMIZE)
    objective: str = option(NusblConfig.objective, "max-area (largest SBL face) or mean-error (Monte Carlo SBL error "
                            "under the profile's fading)", choices=OBJECTIVES)
    zoom: list | None = option(None, "ZOOM zone: re-optimise the powers for Max-Area inside this map-frame box "
                               "(repeatable), or a zones YAML file (zones: [[x0, y0, x1, y1], ...] or zones: {grid: "
                               "[nx, ny]})", metavar=("X0|FILE", "Y0 X1 Y1"), nargs="+", repeat=True)
    power_min: float | None = option(None, "lowest transmit power (default: the profile's tx_power_bounds_db)",
                                     metavar="DB")
    power_max: float | None = option(None, "highest transmit power (default: the profile's tx_power_bounds_db)",
                                     metavar="DB")
    iterations: int = option(NusblConfig.iterations, "annealing moves per restart", minimum=1)
    restarts: int = option(NusblConfig.restarts, "annealing runs, the first from the topology", minimum=1)
    resolution: float | None = option(None, "face-map cell size (default 1/200 of the longer side)", metavar="STEP",
                                      minimum=0.0, exclusive=True)
    topology: str = option(NusblConfig.topology, "start: a regular grid of --beacons N, or a layout file (fixed "
                           "positions for --optimize power)", metavar="grid|LAYOUT")
    smoothing: float = option(NusblConfig.smoothing, "max-area: the annealer minimises A_max + p-norm of the face "
                              "areas (0: A_max alone)", metavar="P", minimum=0.0)
    target_moves: float = option(NusblConfig.target_moves, "max-area: share of the moves aimed at the largest face "
                                 "(a beacon and its rank neighbour made equal at a random cell of it, by power or by "
                                 "moving the beacon)", metavar="SHARE", minimum=0.0, maximum=1.0)
    refine_iterations: int = option(NusblConfig.refine_iterations, "max-area: then anneal the best layout K moves "
                                    "more on a grid twice as fine, with small moves", metavar="K", minimum=0)
    polish_steps: int = option(NusblConfig.polish_steps, "max-area: then shrink the largest faces together, all "
                               "beacons moving at once, by up to K trust-region linear programs (0: off)",
                               metavar="K", minimum=0)
    polish_resolution: float | None = option(None, "face grid of the polish (default: a quarter of --resolution)",
                                             metavar="STEP", minimum=0.0, exclusive=True)
    error_points: int = option(NusblConfig.error_points, "mean-error: Monte Carlo positions", minimum=1)
    error_draws: int = option(NusblConfig.error_draws, "mean-error: fading draws per position", minimum=1)


def config_from_request(request: PlanRequest) -> NusblConfig:
    """Validate :class:`NusblConfig` from ``request.options`` (parsed flags or node parameters; None = default)."""
    model = check_profile(request.profile)
    opts = options_from(NusblOptions, request.options)
    low = float(model.tx_power_bounds_db[0]) if opts.power_min is None else opts.power_min
    high = float(model.tx_power_bounds_db[1]) if opts.power_max is None else opts.power_max
    if low > high:
        raise ConfigError("--power-min", None, f"{low:g} dB is above --power-max {high:g} dB")
    polish_resolution = opts.polish_resolution
    config = NusblConfig(optimize=opts.optimize, objective=opts.objective, power_bounds=(low, high),
                         resolution=opts.resolution, smoothing=opts.smoothing, target_moves=opts.target_moves,
                         polish_resolution=polish_resolution, topology=opts.topology, seed=int(request.seed),
                         zones=parse_zones(request.plan, opts.zoom), iterations=opts.iterations,
                         restarts=opts.restarts, error_points=opts.error_points, error_draws=opts.error_draws,
                         refine_iterations=opts.refine_iterations, polish_steps=opts.polish_steps)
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
