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
Synthetic office buildings of any size: the floors that the scaling benchmark and the locality tests run on.

A building of ``width`` x ``height`` metres is a stack of modules along y, each ``room + corridor + room`` deep
(default 6 + 3 + 6 = 15 m): a row of rooms ``room`` wide on each side of an east-west corridor, every room opening onto
the corridor through a door of ``door`` metres in the middle of its corridor wall. Modules meet back to back along a
solid wall; the rooms of a row are separated by partitions. On 30 x 15 m that is 24 walls, on 240 x 120 m 1291.
"""
from __future__ import annotations

import math

from .errors import ConfigError
from .floorplan import FloorPlan, floorplan_from_dict

MAX_BUILDING_SIDE = 2000.0  # metres: a synthetic floor beyond this is a typo, and its tables would not fit anyway


def office_building_dict(width: float, height: float, *, room: float = 6.0, corridor: float = 3.0,
                         door: float = 1.0, candidate_spacing: float = 2.0, regions: bool = False) -> dict:
    """
    Return the floor plan dict (our YAML format) of the synthetic office building.

    The building is the one described in the module docstring; with ``regions`` every room (MED priority, SOME visits)
    and corridor (HIGH, OFTEN) is an APEC region.
    """
    for name, value in (("width", width), ("height", height), ("room", room), ("corridor", corridor),
                        ("door", door), ("candidate_spacing", candidate_spacing)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError("building", name, f"expected a positive number of metres, got {value!r}")
    if max(width, height) > MAX_BUILDING_SIDE:
        raise ConfigError("building", "width" if width >= height else "height",
                          f"{max(width, height):g} m exceeds the {MAX_BUILDING_SIDE:g} m budget")
    if door >= room:
        raise ConfigError("building", "door", f"a {door:g} m door does not fit a {room:g} m room")
    module = 2 * room + corridor
    modules = max(1, int(round(height / module)))
    rooms = max(1, int(round(width / room)))
    room_w = width / rooms
    depth = height / modules  # modules stretched to fill the height exactly
    scale = depth / module
    walls = [[0, 0, width, 0], [width, 0, width, height], [width, height, 0, height], [0, height, 0, 0]]
    for m in range(modules):
        y0 = m * depth
        south, north = y0 + room * scale, y0 + (room + corridor) * scale
        if m > 0:
            walls.append([0, y0, width, y0])  # back to back with the module below
        for y in (south, north):  # corridor walls, one door per room
            x = 0.0
            for r in range(rooms):
                centre = (r + 0.5) * room_w
                walls.append([x, y, centre - door / 2, y])
                x = centre + door / 2
            walls.append([x, y, width, y])
        for r in range(1, rooms):  # partitions between rooms
            x = r * room_w
            walls.append([x, y0, x, south])
            walls.append([x, north, x, y0 + depth])
    walls = [[round(float(v), 6) for v in w] for w in walls]
    areas = []
    if regions:
        for m in range(modules):
            y0 = m * depth
            south, north, top = y0 + room * scale, y0 + (room + corridor) * scale, y0 + depth
            areas.append({"name": f"corridor{m}", "priority": "HIGH", "frequency": "OFTEN",
                          "polygon": [[0, south], [width, south], [width, north], [0, north]]})
            for r in range(rooms):
                x0, x1 = r * room_w, (r + 1) * room_w
                for side, (ya, yb) in (("s", (y0, south)), ("n", (north, top))):
                    areas.append({"name": f"room{m}{side}{r}", "priority": "MED", "frequency": "SOME",
                                  "polygon": [[x0, ya], [x1, ya], [x1, yb], [x0, yb]]})
        for a in areas:
            a["polygon"] = [[round(float(v), 6) for v in p] for p in a["polygon"]]
    return {"name": f"office_{width:g}x{height:g}",
            "description": f"synthetic {width:g} m x {height:g} m office: {modules} corridor(s), "
                           f"{2 * modules * rooms} rooms of {room_w:.3g} m with {door:g} m doors",
            "units": "m", "extent": {"width": float(width), "height": float(height)}, "walls": walls,
            "candidates": {"spacing": float(candidate_spacing)}, **({"regions": areas} if areas else {})}


def office_building(width: float, height: float, **options) -> FloorPlan:
    """
    Return the synthetic office building as a validated :class:`FloorPlan`.

    Options: see :func:`office_building_dict`.
    """
    data = office_building_dict(width, height, **options)
    return floorplan_from_dict(data, f"<building {data['name']}>")


def density_grid_target(plan: FloorPlan, area_per_beacon: float = 100.0) -> int:
    """Beacons of a grid layout at one beacon per ``area_per_beacon`` m^2 (at least one)."""
    return max(1, int(round(plan.width * plan.height / area_per_beacon)))
