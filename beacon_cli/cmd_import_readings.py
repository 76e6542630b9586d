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
``beacon import-readings FILE.csv --layout L --out BAG``: a CSV of RSS readings as a rosbag2 recording.

One reading per row: ``stamp, beacon, rssi[, x, y[, z]]`` (header names, or 0-based positions with --no-header or
the --*-column options). The bag has what the recorder would have recorded from a live run: per-beacon RSS
messages on ``rss`` (sensor_msgs/JointState, name = [beacon id], position = [rssi], the row's stamp; an interference
layout's entries are channels, ch0 ..), the receiver's
position on ``ground_truth`` (geometry_msgs/PoseStamped, frame map) where x, y are given, and the layout on
``layout``; so ``beacon replay BAG`` and ``beacon bag-eval`` work on it as on a recording.

Rows are sorted by stamp (stable). Rows that cannot be used (unknown beacon, rssi not a number or not finite or
impossible for the profile, bad stamp, too few fields) are dropped and counted by cause; --strict makes the first
one an error naming file:line and the column. See beacon_localizer/readings_import.py for the full rules.
"""
from __future__ import annotations

import argparse

from beacon_localizer.bagio import STORAGES
from beacon_localizer.readings_import import FIELDS, STAMP_UNITS, ImportOptions, ImportSummary, import_readings

from .common import ProgressBar, load_layout_arg, non_negative_float, print_json

DELIMITER_NAMES = {"comma": ",", "semicolon": ";", "tab": "\t", "\\t": "\t", "space": " ", "auto": None}


def delimiter(text: str) -> str | None:
    if text in DELIMITER_NAMES:
        return DELIMITER_NAMES[text]
    if len(text) != 1:
        raise argparse.ArgumentTypeError(f"expected one character or {', '.join(DELIMITER_NAMES)}, got {text!r}")
    return text


def register(subparsers) -> None:
    p = subparsers.add_parser("import-readings", help="convert a CSV of RSS readings into a bag for replay / bag-eval",
                              description=__doc__.strip(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="CSV (UTF-8): one reading per row")
    p.add_argument("--layout", required=True, metavar="L", help="layout the readings were taken with (file or "
                                                                "shipped name); written into the bag")
    p.add_argument("--out", required=True, metavar="BAG", help="bag folder to create")
    p.add_argument("--force", action="store_true", help="replace --out if it is an existing bag")
    p.add_argument("--storage", choices=sorted(STORAGES), default="mcap", help="bag storage (default mcap)")
    columns = p.add_argument_group("columns (a header name or a 0-based position)")
    for name in FIELDS:
        optional = "" if name in ("stamp", "beacon", "rssi") else ", optional"
        columns.add_argument(f"--{name}-column", default=None, metavar="C",
                             help=f"{name} column (default: header {name!r}{optional}; position "
                                  f"{FIELDS.index(name)} with --no-header)")
    columns.add_argument("--no-header", action="store_true",
                         help="the first row is data: columns are positions")
    p.add_argument("--stamp-unit", choices=list(STAMP_UNITS), default="s",
                   help="unit of the stamp column (default s; decimals or integers)")
    p.add_argument("--delimiter", type=delimiter, default=None, metavar="D",
                   help="field separator: one character, or comma, semicolon, tab (default: detected)")
    p.add_argument("--group", action="store_true",
                   help="one RSS message per stamp holding every reading of that stamp (default: one per reading)")
    p.add_argument("--truth-every", type=non_negative_float, default=0.0, metavar="S",
                   help="at most one ground-truth pose every S seconds (default 0: one per distinct stamp)")
    p.add_argument("--strict", action="store_true", help="the first bad row is an error instead of a counted drop")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    layout, _ = load_layout_arg(args.layout)
    options = ImportOptions(
        columns={name: getattr(args, f"{name}_column") for name in FIELDS
                 if getattr(args, f"{name}_column") is not None},
        header=not args.no_header, delimiter=args.delimiter, stamp_unit=args.stamp_unit, strict=args.strict,
        group=args.group, truth_every_s=args.truth_every, storage=args.storage, force=args.force)
    with ProgressBar("import-readings", enabled=not args.quiet and not args.json) as bar:
        summary = import_readings(args.file, layout, args.out, options, progress=bar)
    if args.json:
        print_json(summary.to_dict())
    else:
        print(summary_text(summary))
    return 0


def summary_text(s: ImportSummary) -> str:
    never = [b for b in s.labels if b not in s.per_beacon]
    per = "one per reading" if not s.grouped else "grouped by stamp"
    lines = [f"wrote {s.out} ({s.storage}): {s.readings} readings in {s.messages} RSS messages ({per}) from "
             f"{s.rows} rows, {s.span_s:.3f} s of stamps, {s.truth_poses} ground-truth poses",
             f"{s.entry_kind}s: {len(s.per_beacon)} of {len(s.labels)} in the layout heard"
             + (f" (never: {_listing(never)})" if never else "")]
    if s.reordered:
        lines.append(f"sorted by stamp: {s.reordered} rows were out of order in the file")
    if s.dropped:
        lines.append(f"dropped {sum(s.dropped.values())} rows: " + _causes(s.dropped))
        if s.unknown_names:
            lines.append("unknown names: " + ", ".join(f"{name!r} x{n}" for name, n in
                                                       list(s.unknown_names.items())[:5])
                         + (", ..." if len(s.unknown_names) > 5 else ""))
    if s.truth_dropped:
        lines.append(f"ground truth left out: {_causes(s.truth_dropped)} (the readings kept)")
    if s.seconds > 1.0:  # a rate is only worth saying for files that take a while
        lines.append(f"converted in {s.seconds:.1f} s ({s.rows / s.seconds:,.0f} rows/s)")
    return "\n".join(lines)


def _causes(counts: dict[str, int]) -> str:
    return ", ".join(f"{n} {cause.replace('_', ' ')}" for cause, n in counts.items())


def _listing(items: list[str], limit: int = 8) -> str:
    return ", ".join(items[:limit]) + (f", ... ({len(items)} in all)" if len(items) > limit else "")
