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
``beacon info``: validate a floor plan, layout, propagation profile or layout text and print a summary.

``beacon info FILE [--json]``: validate a floor plan, layout, propagation profile or ``ix iy channel`` layout text
and print a summary.

What FILE is comes from its content: YAML with ``extent`` is a floor plan, with ``beacons`` (or the layout
``format``) a layout, with ``model`` a propagation profile; a text file whose first line holds two numbers is an NBP
map, three integers an ``ix iy channel`` layout. FILE may also be a shipped name (``office``, ``nbp_paper``).
A layout is also checked against the floor plan and profile it refers to (when it names them).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from beacon_planner.nbp_text import read_nbp_layout
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import read_text, read_yaml
from beacon_sim.floorplan import FloorPlan, floorplan_from_dict, is_map_yaml, load_floorplan
from beacon_sim.layout import FORMAT as LAYOUT_FORMAT
from beacon_sim.layout import Layout, layout_from_dict
from beacon_sim.propagation import profile_from_dict
from beacon_sim.resources import find_input
from beacon_sim.scene import find_floorplan, find_profile
from beacon_sim.validate import check_number

from .common import format_value, positive_float, print_json


def register(subparsers) -> None:
    parser = subparsers.add_parser("info", help="validate and summarise a floor plan, layout or propagation profile",
                                   description=__doc__.strip().split("\n\n")[0])
    parser.add_argument("file", metavar="FILE", help="a file or a shipped name (office, nbp_paper, ...)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--scale", type=positive_float, default=None,
                        help="multiplier for NBP text map coordinates (default 0.001)")
    parser.set_defaults(func=handle)


def describe(path: Path, *, scale: float | None = None) -> dict:
    """
    Load and validate ``path`` and return a JSON-ready summary.

    The summary has ``type`` = floorplan, layout, propagation or nbp_layout.
    """
    source = str(path)
    if path.suffix.lower() not in (".yaml", ".yml"):
        return _describe_text(path, scale)
    data = read_yaml(path)
    if scale is not None:
        raise ConfigError("--scale", None, "applies only to NBP text maps")
    if not isinstance(data, dict):
        raise ConfigError(source, None, f"expected a mapping, got {'nothing' if data is None else type(data).__name__}")
    if data.get("format") == LAYOUT_FORMAT or "beacons" in data:
        return _describe_layout(layout_from_dict(data, source))
    if "model" in data:
        profile = profile_from_dict(data, source, path.stem)
        return {"type": "propagation", "file": source, **profile.summary()}
    if "extent" in data:
        return _describe_plan(floorplan_from_dict(data, source))
    if is_map_yaml(data):
        return {**_describe_plan(load_floorplan(path)), "type": "floorplan", "format": "nav2_map"}
    raise ConfigError(source, None, "cannot tell what this is: expected a floor plan (extent), a Nav2 map (image), a "
                                    "layout (beacons) or a propagation profile (model)")


def _describe_text(path: Path, scale: float | None) -> dict:
    lines = read_text(path).splitlines()
    first = next((ln.split("#", 1)[0].split() for ln in lines if ln.split("#", 1)[0].strip()), [])
    if len(first) == 3:
        if scale is not None:
            raise ConfigError("--scale", None, "applies only to NBP text maps")
        cells, _ = read_nbp_layout(path)
        channels = int(cells[:, 2].max()) + 1
        return {"type": "nbp_layout", "file": str(path), "beacons": int(len(cells)),
                "channels": np.bincount(cells[:, 2], minlength=channels).tolist(),
                "grid_extent": [int(cells[:, 0].max()) + 1, int(cells[:, 1].max()) + 1]}
    return _describe_plan(load_floorplan(path, scale=scale))


def _describe_plan(plan: FloorPlan) -> dict:
    info = {"type": "floorplan", "file": plan.source, **plan.summary()}
    # 700 * 1e-3 is 0.7000000000000001: report the extent as the decimal the file meant.
    info.update(width=round(plan.width, 12), height=round(plan.height, 12))
    return info


def _describe_layout(layout: Layout) -> dict:
    base = Path(layout.source).parent
    checked = []
    if layout.floorplan:
        scale = layout.metadata.get("floorplan_scale")
        if scale is not None:
            scale = check_number(scale, layout.source, "metadata.floorplan_scale", minimum=0.0, exclusive_minimum=True)
        plan = find_floorplan(layout.floorplan, base=base, source=f"{layout.source}: floorplan", scale=scale)
        outside = int((~plan.is_free(layout.validate(plan).positions)).sum()) if layout.count else 0
        checked.append("floorplan")
    else:
        outside = None
    if layout.propagation:
        profile = find_profile(layout.propagation, base=base, source=f"{layout.source}: propagation")
        if layout.floorplan:
            layout.validate(plan, profile)
        elif profile.kind == "interference" and layout.channels != profile.model.channels:
            raise ConfigError(layout.source, "channels",
                              f"layout has {layout.channels} channels, profile {profile.name} has "
                              f"{profile.model.channels}")
        checked.append("propagation")
    power = layout.tx_power_db
    return {"type": "layout", "file": layout.source, "beacons": layout.count,
            "channels": layout.beacons_per_channel(), "channel_count": layout.channels,
            "floorplan": layout.floorplan, "propagation": layout.propagation,
            "floorplan_hash": layout.floorplan_hash, "model": layout.model,
            "tx_power_db": [float(power.min()), float(power.max())] if layout.count else None,
            "ids": list(layout.ids) or None,
            "heights": int(np.isfinite(layout.heights).sum()) if layout.heights is not None else 0,
            "outside_free_space": outside, "checked_against": checked, "metadata": layout.metadata}


def render(info: dict) -> str:
    kind = info["type"]
    if kind == "floorplan":
        grid = info["candidate_grid"]
        regions = f": {', '.join(info['regions'])}" if info["regions"] else ""
        lines = [f"floor plan {info['name']} ({info['file']})",
                 f"  extent      {format_value(info['width'])} x {format_value(info['height'])} {info['units']}, "
                 f"free area {format_value(info['free_area'])}",
                 f"  walls       {info['walls']}, obstacles {info['obstacles']}",
                 f"  candidates  {info['candidates']}" + (f" (grid {grid[0]} x {grid[1]})" if grid else ""),
                 f"  regions     {len(info['regions'])}" + regions,
                 f"  hash        {info['hash']}"]
    elif kind in ("layout", "nbp_layout"):
        per = " ".join(f"ch{c}={n}" for c, n in enumerate(info["channels"]))
        lines = [f"{'layout' if kind == 'layout' else 'ix iy channel layout'} {info['file']}",
                 f"  beacons     {info['beacons']} on {len(info['channels'])} channels: {per}"]
        if kind == "nbp_layout":
            lines.append(f"  grid cells  up to {info['grid_extent'][0]} x {info['grid_extent'][1]}")
        else:
            lines += [f"  floorplan   {info['floorplan'] or '-'}", f"  propagation {info['propagation'] or '-'}"]
            if info["tx_power_db"]:
                lo, hi = info["tx_power_db"]
                lines.append(f"  tx power    {format_value(lo)} .. {format_value(hi)} dB")
            if info.get("ids"):
                shown = ", ".join(info["ids"][:6]) + (", ..." if len(info["ids"]) > 6 else "")
                lines.append(f"  ids         {shown}")
            if info.get("heights"):
                lines.append(f"  heights     {info['heights']} of {info['beacons']} beacons have a z")
            if info["outside_free_space"]:
                lines.append(f"  warning     {info['outside_free_space']} beacons lie inside obstacles")
            if info["model"]:
                lines.append(f"  model       {info['model']}")
            if info["checked_against"]:
                lines.append(f"  checked     against its {' and '.join(info['checked_against'])}")
            if info["metadata"]:
                lines.append("  metadata    " + ", ".join(f"{k}={format_value(v)}"
                                                          for k, v in info["metadata"].items()))
    else:
        params = {k: v for k, v in info.items() if k not in ("type", "file", "name", "model")}
        lines = [f"propagation profile {info['name']} ({info['file']}): model {info['model']}"]
        lines += [f"  {k:<18} {format_value(v)}" for k, v in params.items()]
    return "\n".join(lines)


def handle(args: argparse.Namespace) -> int:
    info = describe(find_input(args.file), scale=args.scale)
    if args.json:
        print_json(info)
    else:
        print(render(info))
    return 0
