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
``beacon import-layout FILE --floorplan F --out layout.yaml``: an ``ix iy channel`` text layout as a layout file.

The cells index the floor plan's candidate grid (see :mod:`beacon_planner.nbp_text`); the channel count defaults to
the propagation profile's. A bad line is reported with the file and line number.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from beacon_planner.base import check_channel_count
from beacon_planner.nbp_text import floorplan_hash, layout_from_cells, read_nbp_layout
from beacon_sim.errors import ConfigError

from .common import (add_floorplan_arguments, add_propagation_argument, load_plan_arg,
                     load_profile_arg, positive_int, print_json)


def register(subparsers) -> None:
    parser = subparsers.add_parser("import-layout", help="convert an 'ix iy channel' text layout into a layout file",
                                   description=__doc__.strip().split("\n\n")[0])
    parser.add_argument("file", metavar="FILE", help="text layout, one 'ix iy channel' line per beacon")
    add_floorplan_arguments(parser)
    add_propagation_argument(parser)
    parser.add_argument("--channels", type=positive_int, default=None, metavar="C",
                        help="channel count (default: the profile's, for interference profiles)")
    parser.add_argument("--out", required=True, metavar="LAYOUT", help="layout file to write (YAML)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.is_dir():
        raise ConfigError("--out", None, f"{out} is a folder; give the layout file name (e.g. {out}/layout.yaml)")
    source = Path(args.file)
    cells, lines = read_nbp_layout(source)
    plan, plan_at = load_plan_arg(args.floorplan, args.scale)
    profile, profile_at = load_profile_arg(args.propagation)
    check_channel_count(profile, args.channels)
    channels = args.channels or getattr(profile.model, "channels", None) or int(cells[:, 2].max()) + 1
    metadata = {"imported_from": str(source.resolve())}
    if args.scale is not None:
        metadata["floorplan_scale"] = args.scale
    layout = layout_from_cells(plan, cells, channels, source=str(source), lines=lines,
                               floorplan=plan_at.reference(out.parent), propagation=profile_at.reference(out.parent),
                               floorplan_hash=floorplan_hash(plan), metadata=metadata)
    layout.validate(plan, profile).save(out)
    if args.json:
        print_json({"layout": str(out), "beacons": layout.count, "channels": layout.beacons_per_channel()})
    else:
        print(f"wrote {out}: {layout.count} beacons on {layout.channels} channels "
              f"(per channel {layout.beacons_per_channel()})")
    return 0
