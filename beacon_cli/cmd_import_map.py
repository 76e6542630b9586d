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
``beacon import-map MAP.yaml --out floor.yaml``: a Nav2 map_server map (YAML + PGM/PNG) as a floor plan.

Occupied cells become obstacle polygons (simplified, specks dropped), unknown cells non-free space without loss, and
candidate sites fill the free cells at a spacing; see :mod:`beacon_sim.occupancy` for the rules. Every command and
node also reads a map YAML directly (with the default options); this writes the conversion once, with options.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import write_floorplan
from beacon_sim.occupancy import MapImportOptions, floorplan_from_occupancy, read_map_yaml

from .common import non_negative_float, positive_float, print_json


def register(subparsers) -> None:
    parser = subparsers.add_parser("import-map", help="convert a Nav2 map (YAML + PGM/PNG) into a floor plan YAML",
                                   description=__doc__.strip().split("\n\n")[0])
    parser.add_argument("map", metavar="MAP", help="map_server YAML (image, resolution, origin, thresholds, ...)")
    parser.add_argument("--out", required=True, metavar="FLOOR", help="floor plan file to write (YAML)")
    parser.add_argument("--simplify", type=non_negative_float, default=None, metavar="M",
                        help="outline simplification tolerance in metres (default: one cell; 0: exact cell edges)")
    parser.add_argument("--min-area", type=non_negative_float, default=None, metavar="M2",
                        help="drop occupied/unknown specks and fill pinholes smaller than this (m^2; default 4 cells)")
    parser.add_argument("--spacing", type=positive_float, default=MapImportOptions.spacing, metavar="M",
                        help=f"candidate site spacing on free cells (default {MapImportOptions.spacing:g} m)")
    parser.add_argument("--wall-attenuation", type=non_negative_float, default=MapImportOptions.wall_attenuation,
                        metavar="W", help="attenuation of each occupied boundary edge, in standard walls (default "
                                          f"{MapImportOptions.wall_attenuation:g}: a wall traversal crosses two edges)")
    parser.add_argument("--name", default=None, help="plan name (default: the map file's stem)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    source, out = Path(args.map), Path(args.out)
    if out.is_dir():
        raise ConfigError("--out", None, f"{out} is a folder; give the floor plan file name (e.g. {out}/floor.yaml)")
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise ConfigError("--out", None, f"{out}: a floor plan is a YAML file (.yaml)")
    if out.resolve() == source.resolve():
        raise ConfigError("--out", None, f"{out} is the input map; write the floor plan to another file")
    started = time.perf_counter()
    occ = read_map_yaml(source)
    if out.resolve() == Path(occ.image).resolve():
        raise ConfigError("--out", None, f"{out} is the map's image; write the floor plan to another file")
    options = MapImportOptions(simplify=args.simplify, min_area=args.min_area, spacing=args.spacing,
                               wall_attenuation=args.wall_attenuation)
    plan = floorplan_from_occupancy(occ, options, name=args.name)
    stats = plan.meta["import"]
    write_floorplan(plan, out, header=f"imported by beacon import-map from {source}\n"
                                      f"options: simplify {stats['simplify']:g} m, min-area {stats['min_area']:g} m^2, "
                                      f"spacing {stats['spacing']:g} m, wall-attenuation {stats['wall_attenuation']:g}")
    seconds = time.perf_counter() - started
    cols, rows = stats["cells"]
    summary = {"floorplan": str(out), "map": str(source), "cells": [cols, rows], "resolution": occ.resolution,
               "width": plan.width, "height": plan.height, "origin": list(plan.origin),
               "obstacles": len(plan.obstacles), "occupied_polygons": stats["occupied_polygons"],
               "unknown_polygons": stats["unknown_polygons"], "walls": int(len(plan.walls)),
               "free_area": round(plan.free_area, 3), "candidates": int(len(plan.candidates)),
               "seconds": round(seconds, 3), "hash": plan.content_hash[:16]}
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {out}: {cols} x {rows} cells at {occ.resolution:g} m -> {plan.width:g} x {plan.height:g} m, "
              f"{stats['occupied_polygons']} occupied polygons ({stats['occupied_with_holes']} with holes) and "
              f"{stats['unknown_polygons']} unknown -> {len(plan.obstacles)} obstacles + {len(plan.walls)} boundary "
              f"walls, free area {plan.free_area:.1f} m^2, {len(plan.candidates)} candidates, {seconds:.2f} s")
    return 0
