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
CSV of RSS readings -> a rosbag2 bag that ``beacon replay`` and ``beacon bag-eval`` take as a recording.

ROS-free; ``beacon import-readings``.

Input: a UTF-8 text table, one reading per row::

    stamp,beacon,rssi,x,y,z
    1700000000.100,c4:7c:8d:6a:01:02,-61.5,3.20,4.10
    1700000000.130,b1,-70.0,3.21,4.12,

* ``stamp``: when the reading was taken, in ``stamp_unit`` (``s`` default, ``ms``, ``us``, ``ns``); integers or
  decimals, parsed exactly (no float rounding: nanosecond stamps survive), >= 0 and before 2038 (a ROS
  ``builtin_interfaces/Time`` has int32 seconds).
* ``beacon``: the id of the beacon heard, as the layout names it (``id`` in the layout, default ``b<i>``); for an
  interference layout the RSS entries are channels, ``ch0`` .. ``ch<C-1>``.
* ``rssi``: the reading in the profile's units (dBm for log-distance profiles).
* ``x``, ``y`` (optional, both or neither) and ``z`` (optional, default 0): the receiver's true position in the map
  frame (as the layout's beacons) at that stamp (ground truth). An empty cell means "not known for this row".

Columns are found by header name (exact, else case-insensitive) or by 0-based position; a file without a header
row (``header=False``) is read by position, by default in the order above. The delimiter is a comma, semicolon or
tab (detected from the first line unless given). Blank lines and lines starting with ``#`` are skipped.

Rules:

* A row that cannot be used is dropped and counted by cause (:data:`ROW_DROP_CAUSES`): ``short_row`` (fewer
  fields than the columns need), ``bad_stamp`` (not a number, negative, past 2038), ``unknown_name`` (no such
  entry in the layout), ``bad_rssi`` (not a number), ``not_finite`` (NaN / inf), ``out_of_range`` (a value the
  profile cannot produce, which the localizer would drop too). A dropped row writes nothing, not even its
  ground truth. A bad position (``bad_position``) drops only that row's ground truth. With ``strict`` the first
  bad row is an error naming ``file:line`` and the column. When no row at all is usable, the error names the
  first bad row.
* Rows are sorted by stamp (stable: rows with equal stamps keep their file order), since a bag is in time order.
* RSS messages (``/rss``, ``sensor_msgs/msg/JointState``, frame ``base_link``): one per reading, ``name = [beacon]``,
  ``position = [rssi]``, header.stamp = the row's stamp, as a BLE scanner sends them; with ``group`` the readings
  of one stamp share a message (a beacon heard twice at one stamp starts another message at that stamp, so no
  message names a beacon twice).
* Ground truth (``/ground_truth``, ``geometry_msgs/msg/PoseStamped``, frame ``map``, identity orientation): one
  pose per distinct stamp that has a position (the first row's position where rows share a stamp); with
  ``truth_every_s`` > 0 at most one every that many seconds.
* The layout (``/layout``, ``std_msgs/msg/String``, latched) is written once, at the first message's time, with its
  floor plan / propagation / model references rewritten so they resolve from the bag's folder (shipped names stay
  names; files become paths relative to the bag's parent folder when under it, else absolute).
* Bag time = header.stamp for every message (the readings arrive when they were taken). Offered QoS as the
  recorder stores what the nodes offer: reliable, volatile (latched for the layout).
* The bag is built in a hidden folder next to ``out`` and renamed into place: an interrupted or failed import
  leaves no partial bag. An existing ``out`` is refused unless it is an empty folder, or a bag (a folder with
  ``metadata.yaml``) and ``force`` is set.
* Budget: files over :data:`MAX_INPUT_BYTES` and more than :data:`MAX_ROWS` data rows are refused before they fill
  the memory (rows are held compactly to be sorted: about 20 bytes each, 44 with a position, twice while sorting).
"""
from __future__ import annotations

import csv
import heapq
import math
import os
import shutil
import struct
import time
from array import array
from collections import Counter
from dataclasses import dataclass, field, replace
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from functools import lru_cache
from operator import itemgetter
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import make_staging_dir
from beacon_sim.layout import Layout
from beacon_sim.readings import ReadingSchema
from beacon_sim.resources import resolve
from beacon_sim.scene import load_scene

from .bagio import RSS_TYPE, STORAGES, TRUTH_TYPE, SplitBagWriter, make_qos, typestore

LAYOUT_TYPE = "std_msgs/msg/String"
RSS_TOPIC, TRUTH_TOPIC, LAYOUT_TOPIC = "/rss", "/ground_truth", "/layout"
SENSOR_FRAME, MAP_FRAME = "base_link", "map"  # field_node's defaults (sensor_frame, frame_id)
FIELDS = ("stamp", "beacon", "rssi", "x", "y", "z")
REQUIRED_FIELDS = ("stamp", "beacon", "rssi")
STAMP_UNITS = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}
_DIGITS = {n: len(str(n)) - 1 for n in STAMP_UNITS.values()}  # decimals of a unit that still are whole ns
ROW_DROP_CAUSES = ("short_row", "bad_stamp", "unknown_name", "bad_rssi", "not_finite", "out_of_range")
DELIMITERS = {",": "comma", ";": "semicolon", "\t": "tab"}
MAX_INPUT_BYTES = 2 * 1024 ** 3
MAX_ROWS = 50_000_000
MAX_STAMP_NS = (2 ** 31 - 1) * 1_000_000_000 + 999_999_999  # builtin_interfaces/Time.sec is an int32
_INFINITE = 2 ** 63 - 1
# What rmw reports for the nodes' publishers (stream_qos / latched_qos), as the recorder writes it into its bags.
STREAM_OFFER = make_qos(history=3, depth=0, reliability=1, durability=2, deadline_ns=_INFINITE,
                        lifespan_ns=_INFINITE, liveliness=1, liveliness_lease_ns=_INFINITE)
LATCHED_OFFER = make_qos(history=3, depth=0, reliability=1, durability=1, deadline_ns=_INFINITE,
                         lifespan_ns=_INFINITE, liveliness=1, liveliness_lease_ns=_INFINITE)
_SNIFF_BYTES = 64 * 1024
_PROGRESS_ROWS = 1 << 16


@dataclass(frozen=True)
class ImportOptions:
    """
    How to read the CSV and what to write.

    ``columns`` maps a field of :data:`FIELDS` to a header name or a 0-based position (a string of digits); unset
    fields use their default name (or position without header).
    """

    columns: dict[str, str] = field(default_factory=dict)
    header: bool = True
    delimiter: str | None = None  # None: detect comma, semicolon or tab from the first line
    stamp_unit: str = "s"
    strict: bool = False
    group: bool = False
    truth_every_s: float = 0.0
    storage: str = "mcap"
    force: bool = False
    max_bytes: int = MAX_INPUT_BYTES
    max_rows: int = MAX_ROWS


@dataclass
class ParsedReadings:
    """The usable rows in file order: stamp (ns), entry index in the layout, value, and position (NaN: none)."""

    stamp: np.ndarray  # (N,) int64
    entry: np.ndarray  # (N,) int32 index into labels
    value: np.ndarray  # (N,) float64
    position: np.ndarray | None  # (N, 3) float64, NaN rows without ground truth; None without x/y columns
    labels: tuple[str, ...]
    rows: int  # data rows read (blank and comment lines excluded)
    dropped: Counter  # row drop cause -> count
    truth_dropped: Counter  # bad_position -> count
    unknown_names: Counter  # name -> rows (at most 1000 distinct names are tracked)
    columns: dict[str, int | None]
    delimiter: str


@dataclass
class ImportSummary:
    out: Path
    rows: int
    readings: int
    messages: int
    per_beacon: dict[str, int]  # layout entry -> readings written (entries never heard: absent)
    labels: tuple[str, ...]
    entry_kind: str  # what the labels name: "beacon" (log-distance) or "channel" (interference)
    first_stamp: int
    last_stamp: int
    truth_poses: int
    reordered: int  # rows that were out of stamp order in the file
    dropped: dict[str, int]
    truth_dropped: dict[str, int]
    unknown_names: dict[str, int]
    seconds: float  # reading the CSV and writing the bag
    storage: str
    grouped: bool

    @property
    def span_s(self) -> float:
        return (self.last_stamp - self.first_stamp) * 1e-9

    def to_dict(self) -> dict:
        return {"bag": str(self.out), "storage": self.storage, "rows": self.rows, "readings": self.readings,
                "messages": self.messages, "grouped": self.grouped,
                "entry_kind": self.entry_kind, "beacons_seen": len(self.per_beacon),
                "beacons_in_layout": len(self.labels),
                "never_seen": [b for b in self.labels if b not in self.per_beacon], "per_beacon": self.per_beacon,
                "first_stamp_ns": self.first_stamp, "last_stamp_ns": self.last_stamp, "span_s": self.span_s,
                "truth_poses": self.truth_poses, "reordered_rows": self.reordered, "dropped": self.dropped,
                "truth_dropped": self.truth_dropped, "unknown_names": self.unknown_names,
                "seconds": self.seconds, "rows_per_s": self.rows / self.seconds if self.seconds > 0 else None}


Progress = Callable[[float, str], None]


# ---- stamps ---------------------------------------------------------------------------------------------------
def parse_stamp_ns(text: str, ns_per_unit: int) -> int:
    """
    Convert a stamp cell to integer nanoseconds, exactly (decimal arithmetic, half-even at the nanosecond).

    Raises ValueError with the reason (not a number, not finite, negative, past 2038).
    """
    t = text.strip()
    whole, dot, fraction = t.partition(".")
    try:
        if dot and len(fraction) <= _DIGITS[ns_per_unit] and whole.isdigit() and fraction.isdigit():
            # the common "1700000000.123" in plain digits: exact integer arithmetic, no Decimal
            ns = int(whole) * ns_per_unit + int(fraction) * (ns_per_unit // 10 ** len(fraction))
        else:
            ns = int(t) * ns_per_unit
    except ValueError:
        try:
            d = Decimal(t)
        except InvalidOperation:
            raise ValueError(f"not a number ({_show(t)})") from None
        if not d.is_finite():
            raise ValueError(f"not finite ({_show(t)})") from None
        if d.adjusted() > 30:  # far out of range; int() of it would build a huge number
            raise ValueError(f"out of range ({_show(t)})") from None
        ns = int((d * ns_per_unit).to_integral_value(ROUND_HALF_EVEN))
    if ns < 0:
        raise ValueError(f"negative ({_show(t)})")
    if ns > MAX_STAMP_NS:
        unit = next(u for u, n in STAMP_UNITS.items() if n == ns_per_unit)
        raise ValueError(f"past 2038 in {unit} ({_show(t)}): a ROS stamp has int32 seconds; wrong stamp unit?")
    return ns


def _show(text: str, limit: int = 40) -> str:
    return repr(text if len(text) <= limit else text[:limit] + "...")


# ---- CSV reading ----------------------------------------------------------------------------------------------
def _open_text(path: Path, max_bytes: int):
    """
    Open the file for csv (BOM stripped), after sanity checks.

    The checks keep a wrong file from becoming a traceback or filling the memory: exists, regular, within the
    budget, not binary.
    """
    if not path.exists():
        raise ConfigError(path, None, "file not found")
    if path.is_dir():
        raise ConfigError(path, None, "is a folder, not a CSV file")
    try:
        size = path.stat().st_size
        if size > max_bytes:
            raise ConfigError(path, None, f"{size / 1e9:.2f} GB is over the import budget of {max_bytes / 1e9:.2f} GB "
                                          "(rows are sorted in memory): split the file")
        with open(path, "rb") as raw:
            head = raw.read(_SNIFF_BYTES)
        if b"\0" in head:
            raise ConfigError(path, None, "is a binary file (NUL bytes), not a CSV text file")
        return open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise ConfigError(path, None, f"cannot read file ({exc.strerror or exc.__class__.__name__})") from None


def detect_delimiter(lines: Sequence[str]) -> str:
    """
    Return the delimiter among comma, semicolon and tab that the first content line uses most (ties: that order).

    A line with none of them (a single column) gives a comma.
    """
    for line in lines:
        if line.strip() and not line.lstrip().startswith("#"):
            counts = {d: line.count(d) for d in DELIMITERS}
            best = max(counts, key=lambda d: counts[d])
            return best if counts[best] else ","
    return ","


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def resolve_columns(requested: dict[str, str], header: list[str] | None, width: int, source: str
                    ) -> dict[str, int | None]:
    """Field -> column index (None: optional field absent). See the module doc for the rules."""
    unknown = set(requested) - set(FIELDS)
    if unknown:
        raise ValueError(f"unknown column fields {sorted(unknown)}")
    names = [h.strip() for h in header] if header is not None else None
    out: dict[str, int | None] = {}
    for i, name in enumerate(FIELDS):
        spec = requested.get(name)
        explicit = spec is not None
        flag = f"--{name}-column"
        if names is not None:
            spec = str(spec).strip() if explicit else name
            exact = [k for k, h in enumerate(names) if h == spec]
            folded = [k for k, h in enumerate(names) if h.casefold() == spec.casefold()]
            if len(exact) > 1 or (not exact and len(folded) > 1):
                raise ConfigError(source, "line 1", f"the header has column {spec!r} twice (name the column "
                                                    f"by position with {flag})")
            if exact or folded:
                out[name] = (exact or folded)[0]
            elif spec.isdigit() and explicit:
                out[name] = int(spec)
            elif explicit or name in REQUIRED_FIELDS:
                hint = (" (the first line looks like data: for a file without header give --no-header)"
                        if any(_is_number(h) for h in names) else f" (give {flag} NAME or POSITION)")
                raise ConfigError(source, "line 1", f"no column {spec!r} in the header (columns: "
                                                    f"{', '.join(names)}){hint}")
            else:
                out[name] = None
        else:
            if explicit and not str(spec).strip().isdigit():
                raise ConfigError(flag, None, f"without a header columns are 0-based positions, got {spec!r}")
            position = int(str(spec).strip()) if explicit else i
            out[name] = position if explicit or name in REQUIRED_FIELDS or position < width else None
        at = out[name]
        if at is not None and at >= width:
            what = "the header has" if names is not None else "the first row has"
            raise ConfigError(flag if explicit else source, None,
                              f"column {at} (0-based) of field {name} is past the {width} columns {what}")
    if (out["x"] is None) != (out["y"] is None):
        given, missing = ("x", "y") if out["y"] is None else ("y", "x")
        raise ConfigError(source, "line 1" if names is not None else None,
                          f"{'an' if given == 'x' else 'a'} {given} column without a {missing} column: ground "
                          f"truth needs both (give --{missing}-column)")
    if out["z"] is not None and out["x"] is None:
        raise ConfigError(source, None, "a z column without x and y columns")
    taken: dict[int, str] = {}
    for name, at in out.items():
        if at is not None:
            if at in taken:
                raise ConfigError(f"--{name}-column", None, f"column {at} is the {taken[at]} column already")
            taken[at] = name
    return out


class _BadRow(Exception):
    def __init__(self, cause: str, column: str, reason: str):
        super().__init__(reason)
        self.cause, self.column, self.reason = cause, column, reason


def read_readings_csv(path: str | os.PathLike, schema: ReadingSchema, options: ImportOptions = ImportOptions(),
                      progress: Progress | None = None) -> ParsedReadings:
    """
    Parse ``path`` (module doc: format and rules) against the entries of ``schema``.

    Streams the file; raises :class:`ConfigError` (one line, ``file:line`` where it applies) for what makes the
    whole file unusable.
    """
    path = Path(path)
    source = str(path)
    if options.stamp_unit not in STAMP_UNITS:
        raise ConfigError("--stamp-unit", None, f"unknown unit {options.stamp_unit!r} (choose "
                                                f"{', '.join(STAMP_UNITS)})")
    if options.delimiter is not None and len(options.delimiter) != 1:
        raise ConfigError("--delimiter", None, f"expected one character, got {options.delimiter!r}")
    ns_per_unit = STAMP_UNITS[options.stamp_unit]
    fh = _open_text(path, options.max_bytes)
    size = max(1, path.stat().st_size)
    try:
        with fh:
            try:
                sample = fh.read(_SNIFF_BYTES).splitlines()[:50]
                fh.seek(0)
                delimiter = options.delimiter or detect_delimiter(sample)
                reader = csv.reader(fh, delimiter=delimiter, strict=False)
                rows = _content_rows(reader)
                first = next(rows, None)
                if first is None:
                    raise ConfigError(source, None, "empty file (no header, no rows)" if options.header
                                      else "empty file (no rows)")
                header = first[1] if options.header else None
                columns = resolve_columns(options.columns, header, len(first[1]), source)
                if header is not None:
                    first = next(rows, None)
                    if first is None:
                        raise ConfigError(source, None, f"no data rows after the header (line {reader.line_num})")
                return _parse_rows(first, rows, reader, fh, size, source, columns, delimiter, schema,
                                   ns_per_unit, options, progress)
            except UnicodeDecodeError:
                line, byte = _first_undecodable(path)
                raise ConfigError(f"{source}:{line}", None, f"not UTF-8 text (a binary file?): byte 0x{byte:02x} "
                                                            "cannot be decoded") from None
            except csv.Error as exc:
                raise ConfigError(f"{source}:{reader.line_num}", None, f"unreadable CSV ({exc})") from None
    except OSError as exc:
        raise ConfigError(source, None, f"cannot read file ({exc.strerror or exc.__class__.__name__})") from None


def _first_undecodable(path: Path) -> tuple[int, int]:
    """(line, byte) of the first byte that is not UTF-8: the decoder reads in chunks, so it cannot tell the line."""
    with open(path, "rb") as fh:
        for number, raw in enumerate(fh, 1):
            try:
                raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                return number, raw[exc.start]
    return 0, 0


def _content_rows(reader) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of the rows that are neither blank nor comments."""
    for row in reader:
        if not row or (len(row) == 1 and not row[0].strip()) or row[0].lstrip().startswith("#"):
            continue
        yield reader.line_num, row


def _parse_rows(first, rows, reader, fh, size, source, columns, delimiter, schema: ReadingSchema, ns_per_unit,
                options: ImportOptions, progress) -> ParsedReadings:
    index = schema.index
    low, high = schema.low.tolist(), schema.high.tolist()
    c_stamp, c_beacon, c_rssi = columns["stamp"], columns["beacon"], columns["rssi"]
    c_x, c_y, c_z = columns["x"], columns["y"], columns["z"]
    has_truth = c_x is not None
    needed = max(c_stamp, c_beacon, c_rssi) + 1
    stamps, entries, values = array("q"), array("i"), array("d")
    xs, ys, zs = array("d"), array("d"), array("d")
    dropped, truth_dropped, unknown = Counter(), Counter(), Counter()
    first_bad: tuple[int, str, str] | None = None
    nan = math.nan
    count = 0
    isfinite = math.isfinite

    def parse_row(row: list[str]) -> None:
        if len(row) < needed:
            raise _BadRow("short_row", "", f"{len(row)} fields, the columns need {needed}")
        try:
            stamp = parse_stamp_ns(row[c_stamp], ns_per_unit)
        except ValueError as exc:
            raise _BadRow("bad_stamp", "stamp", str(exc)) from None
        name = row[c_beacon].strip()
        slot = index.get(name)
        if slot is None:
            if len(unknown) < 1000 or name in unknown:
                unknown[name] += 1
            raise _BadRow("unknown_name", "beacon", f"{_show(name)} is not an entry of the layout")
        text = row[c_rssi]
        try:
            value = float(text)
        except ValueError:
            raise _BadRow("bad_rssi", "rssi", f"not a number ({_show(text.strip())})") from None
        if not isfinite(value):
            raise _BadRow("not_finite", "rssi", f"not finite ({_show(text.strip())})")
        if not low[slot] <= value <= high[slot]:
            raise _BadRow("out_of_range", "rssi", f"{value:g} is outside what the profile can produce for "
                                                  f"{name} ([{low[slot]:g}, {high[slot]:g}])")
        stamps.append(stamp)
        entries.append(slot)
        values.append(value)

    def parse_position(row: list[str]) -> tuple[float, float, float]:
        cells = [row[c].strip() if c is not None and c < len(row) else "" for c in (c_x, c_y, c_z)]
        if not cells[0] and not cells[1]:
            return nan, nan, nan
        try:
            x, y, z = float(cells[0]), float(cells[1]), float(cells[2]) if cells[2] else 0.0
        except ValueError:
            raise _BadRow("bad_position", "x/y/z", f"position ({', '.join(map(_show, cells))}) is not numbers") \
                from None
        if not (isfinite(x) and isfinite(y) and isfinite(z)):
            raise _BadRow("bad_position", "x/y/z", f"position ({', '.join(map(_show, cells))}) is not finite")
        return x, y, z

    for line, row in _chain(first, rows):
        count += 1
        if count > options.max_rows:
            raise ConfigError(source, None, f"more than {options.max_rows} data rows, over the import budget "
                                            "(rows are sorted in memory): split the file")
        try:
            parse_row(row)
        except _BadRow as bad:
            if options.strict:
                raise ConfigError(f"{source}:{line}", f"column {bad.column}" if bad.column else None,
                                  f"{bad.reason} [{bad.cause}]") from None
            dropped[bad.cause] += 1
            if first_bad is None:
                first_bad = (line, bad.column, bad.reason)
            continue
        if has_truth:
            try:
                x, y, z = parse_position(row)
            except _BadRow as bad:
                if options.strict:
                    raise ConfigError(f"{source}:{line}", f"column {bad.column}", bad.reason) from None
                truth_dropped[bad.cause] += 1
                x = y = z = nan
            xs.append(x)
            ys.append(y)
            zs.append(z)
        if progress is not None and count % _PROGRESS_ROWS == 0:
            progress(0.5 * min(1.0, fh.buffer.tell() / size), f"read {count} rows")
    if not stamps:
        where = ""
        if first_bad is not None:
            bad_line, column, reason = first_bad
            where = f"; first bad row: line {bad_line}" + (f", column {column}" if column else "") + f": {reason}"
        causes = ", ".join(f"{n} {c.replace('_', ' ')}" for c, n in dropped.most_common())
        hint = ""
        if dropped.get("unknown_name") == count:
            hint = f" (the layout's entries: {', '.join(schema.labels[:8])}{', ...' if schema.length > 8 else ''})"
        raise ConfigError(source, None, f"no usable reading in {count} data rows ({causes}){where}{hint}")
    n = len(stamps)
    position = np.stack([np.frombuffer(a, dtype=np.float64) for a in (xs, ys, zs)], axis=1) if has_truth else None
    return ParsedReadings(stamp=np.frombuffer(stamps, dtype=np.int64).reshape(n),
                          entry=np.frombuffer(entries, dtype=np.int32).reshape(n),
                          value=np.frombuffer(values, dtype=np.float64).reshape(n), position=position,
                          labels=tuple(schema.labels), rows=count, dropped=dropped, truth_dropped=truth_dropped,
                          unknown_names=unknown, columns=columns, delimiter=delimiter)


def _chain(first, rest):
    yield first
    yield from rest


# ---- CDR ------------------------------------------------------------------------------------------------------
# Hand-written little-endian CDR (what rosbags' serializer produces, byte for byte: test_import_readings checks it),
# about ten times faster than building message objects: the conversion runs at CSV-parsing speed.
_ENCAPSULATION = b"\x00\x01\x00\x00"
_SEC_NSEC = struct.Struct("<iI")
_U32 = struct.Struct("<I")
_F64 = struct.Struct("<d")


def _cdr_pad(buf: bytearray, alignment: int) -> None:
    buf += b"\0" * (-(len(buf) - 4) % alignment)  # alignment counts from after the encapsulation header


def _cdr_string(buf: bytearray, text: bytes) -> None:
    _cdr_pad(buf, 4)
    buf += _U32.pack(len(text) + 1)
    buf += text
    buf += b"\0"


def joint_state_cdr(stamp_ns: int, frame_id: str, names: Sequence[str], values: Sequence[float]) -> bytes:
    """CDR of a ``sensor_msgs/msg/JointState`` with ``name`` and ``position`` set, ``velocity`` / ``effort`` empty."""
    buf = bytearray(_ENCAPSULATION)
    buf += _SEC_NSEC.pack(*divmod(int(stamp_ns), 1_000_000_000))
    _cdr_string(buf, frame_id.encode())
    _cdr_pad(buf, 4)
    buf += _U32.pack(len(names))
    for name in names:
        _cdr_string(buf, name.encode())
    _cdr_pad(buf, 4)
    buf += _U32.pack(len(values))
    if len(values):
        _cdr_pad(buf, 8)
        buf += struct.pack(f"<{len(values)}d", *values)
    _cdr_pad(buf, 4)
    buf += b"\0" * 8  # velocity, effort: empty sequences
    return bytes(buf)


class _OneReadingCdr:
    """JointState CDR of one named reading: everything but stamp and value is fixed per entry, so it is built once."""

    def __init__(self, labels: Sequence[str], frame_id: str):
        self.parts = []
        for label in labels:
            full = joint_state_cdr(0, frame_id, [label], [0.0])
            at = len(full) - 16  # the value sits before the two empty sequences
            self.parts.append((full[12:at], full[at + 8:]))

    def __call__(self, stamp_ns: int, entry: int, value: float) -> bytes:
        middle, tail = self.parts[entry]
        return b"".join((_ENCAPSULATION, _SEC_NSEC.pack(*divmod(stamp_ns, 1_000_000_000)), middle,
                         _F64.pack(value), tail))


def pose_stamped_cdr(stamp_ns: int, frame_id: str, x: float, y: float, z: float) -> bytes:
    """CDR of a ``geometry_msgs/msg/PoseStamped`` at (x, y, z) with the identity orientation."""
    return b"".join((_ENCAPSULATION, _SEC_NSEC.pack(*divmod(int(stamp_ns), 1_000_000_000)), _pose_frame(frame_id),
                     _POSE.pack(x, y, z, 0.0, 0.0, 0.0, 1.0)))


_POSE = struct.Struct("<7d")


@lru_cache(maxsize=8)
def _pose_frame(frame_id: str) -> bytes:
    """Return the frame id string of a PoseStamped and the padding that aligns the pose's doubles after it."""
    buf = bytearray(_ENCAPSULATION + bytes(8))
    _cdr_string(buf, frame_id.encode())
    _cdr_pad(buf, 8)
    return bytes(buf[12:])


def layout_message_cdr(text: str) -> bytes:
    store = typestore()
    return bytes(store.serialize_cdr(store.types[LAYOUT_TYPE](data=text), LAYOUT_TYPE))


# ---- the layout in the bag ------------------------------------------------------------------------------------
def _reference_from(value: str, kind: str | None, base: Path | None, bag_parent: Path) -> str:
    """``value`` (as written in a layout file in ``base``) rewritten to resolve from a bag in ``bag_parent``."""
    if not value:
        return value
    p = Path(value).expanduser()
    local = base / p if base is not None and not p.is_absolute() else p
    if kind is not None and "/" not in value and os.sep not in value and not local.is_file() and not p.is_file():
        return value  # a shipped name resolves anywhere
    if kind is not None:
        try:
            target = resolve(value, kind, base=base)
        except ConfigError:
            target = local
    else:
        target = local
    target = target.resolve()
    try:
        return str(target.relative_to(bag_parent.resolve()))
    except ValueError:
        return str(target)


def layout_for_bag(layout: Layout, bag_parent: Path) -> Layout:
    """
    Return the layout with its file references resolving from a bag in ``bag_parent``.

    Replay resolves a recorded layout's relative references next to the bag.
    """
    base = Path(layout.source).parent if layout.source else None
    return replace(layout,
                   floorplan=_reference_from(layout.floorplan, "floorplan", base, bag_parent),
                   propagation=_reference_from(layout.propagation, "propagation", base, bag_parent),
                   model=_reference_from(layout.model, None, base, bag_parent) if layout.model else layout.model)


# ---- writing --------------------------------------------------------------------------------------------------
def check_target(out: Path, force: bool) -> None:
    """Refuse an ``out`` that exists, unless it is an empty folder, or a bag folder and ``force`` is set."""
    if not (out.exists() or out.is_symlink()):
        return
    if out.is_dir() and not out.is_symlink():
        if not any(out.iterdir()):
            return
        if (out / "metadata.yaml").is_file():
            if force:
                return
            raise ConfigError("--out", None, f"{out} exists already (give --force to replace that bag, or pick a "
                                             "new name)")
        raise ConfigError("--out", None, f"{out} is a folder that is not a bag; pick a new name (--force only "
                                         "replaces a bag)")
    raise ConfigError("--out", None, f"{out} exists and is not a bag folder; pick a new name")


def message_bounds(stamps: np.ndarray, entries: np.ndarray) -> np.ndarray:
    """
    Return where each RSS message of ``group`` mode begins in the stamp-sorted rows, plus ``len(stamps)`` at the end.

    A new stamp starts a message, and so does an entry heard again at the same stamp.
    """
    n = len(stamps)
    new = np.ones(n, dtype=bool)
    new[1:] = stamps[1:] != stamps[:-1]
    runs = np.flatnonzero(new)
    ends = np.append(runs[1:], n)
    for lo, hi in zip(runs[ends - runs > 1].tolist(), ends[ends - runs > 1].tolist()):
        seen: set[int] = set()
        for i, entry in enumerate(entries[lo:hi].tolist(), lo):
            if entry in seen:
                new[i], seen = True, set()
            seen.add(entry)
    return np.append(np.flatnonzero(new), n)


def truth_indices(stamps: np.ndarray, position: np.ndarray | None, every_s: float) -> np.ndarray:
    """
    Return the stamp-sorted rows that get a ground-truth pose.

    The first with a position at each distinct stamp, at most one per ``every_s`` seconds when it is > 0.
    """
    if position is None:
        return np.zeros(0, dtype=np.int64)
    known = np.flatnonzero(np.isfinite(position[:, 0]))
    first = np.ones(len(known), dtype=bool)
    first[1:] = stamps[known[1:]] != stamps[known[:-1]]
    keep = known[first]
    if every_s > 0 and len(keep):
        gap = int(round(every_s * 1e9))
        thinned, last = [], None
        for row, stamp in zip(keep.tolist(), stamps[keep].tolist()):
            if last is None or stamp - last >= gap:
                thinned.append(row)
                last = stamp
        keep = np.array(thinned, dtype=np.int64)
    return keep


_CHUNK = 1 << 14  # rows turned into Python values at a time: the message loop stays fast, the memory flat


def _truth_stream(stamps: np.ndarray, xyz: np.ndarray) -> Iterator[tuple[int, str, bytes]]:
    for lo in range(0, len(stamps), _CHUNK):
        for stamp, (x, y, z) in zip(stamps[lo:lo + _CHUNK].tolist(), xyz[lo:lo + _CHUNK].tolist()):
            yield stamp, TRUTH_TOPIC, pose_stamped_cdr(stamp, MAP_FRAME, x, y, z)


def _rss_stream(stamps: np.ndarray, entries: np.ndarray, values: np.ndarray, bounds: np.ndarray | None,
                labels: Sequence[str]) -> Iterator[tuple[int, str, bytes]]:
    """RSS messages of the stamp-sorted rows: one per row, or one per ``bounds`` range (:func:`message_bounds`)."""
    one = _OneReadingCdr(labels, SENSOR_FRAME)
    if bounds is None:
        for lo in range(0, len(stamps), _CHUNK):
            hi = lo + _CHUNK
            for stamp, entry, value in zip(stamps[lo:hi].tolist(), entries[lo:hi].tolist(), values[lo:hi].tolist()):
                yield stamp, RSS_TOPIC, one(stamp, entry, value)
        return
    for c in range(0, len(bounds) - 1, _CHUNK):
        cuts = bounds[c:c + _CHUNK + 1].tolist()
        base = cuts[0]
        chunk_stamps = stamps[base:cuts[-1]].tolist()
        chunk_entries = entries[base:cuts[-1]].tolist()
        chunk_values = values[base:cuts[-1]].tolist()
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            stamp = chunk_stamps[lo - base]
            if hi - lo == 1:
                yield stamp, RSS_TOPIC, one(stamp, chunk_entries[lo - base], chunk_values[lo - base])
            else:
                yield stamp, RSS_TOPIC, joint_state_cdr(stamp, SENSOR_FRAME,
                                                        [labels[e] for e in chunk_entries[lo - base:hi - base]],
                                                        chunk_values[lo - base:hi - base])


def write_readings_bag(parsed: ParsedReadings, layout_text: str, out: Path, options: ImportOptions,
                       progress: Progress | None = None) -> tuple[int, int, int]:
    """
    Write the bag (module doc: topics and order) atomically to ``out``.

    Returns (reordered rows, RSS messages, truth poses).
    """
    if options.storage not in STORAGES:
        raise ConfigError("--storage", None, f"unknown storage {options.storage!r} (choose {', '.join(STORAGES)})")
    order = np.argsort(parsed.stamp, kind="stable")
    reordered = int(np.count_nonzero(order != np.arange(len(order))))
    stamps, entries, values = parsed.stamp[order], parsed.entry[order], parsed.value[order]
    position = parsed.position[order] if parsed.position is not None else None
    bounds = message_bounds(stamps, entries) if options.group else None
    messages = len(bounds) - 1 if bounds is not None else len(stamps)
    truth = truth_indices(stamps, position, options.truth_every_s)
    # At equal times the truth pose goes first (merge is stable in the order of its inputs), as the field node sends.
    stream = heapq.merge(_truth_stream(stamps[truth], position[truth] if len(truth) else np.zeros((0, 3))),
                         _rss_stream(stamps, entries, values, bounds, parsed.labels), key=itemgetter(0))
    total = messages + len(truth)

    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        staging = make_staging_dir(parent / out.name)
    except OSError as exc:
        raise ConfigError("--out", None, f"cannot create {out} ({exc.strerror or exc.__class__.__name__})") from None
    try:
        built = staging / out.name
        with SplitBagWriter(built, options.storage) as writer:
            writer.add_topic(LAYOUT_TOPIC, LAYOUT_TYPE, [LATCHED_OFFER])
            writer.add_topic(RSS_TOPIC, RSS_TYPE, [STREAM_OFFER])
            if len(truth):
                writer.add_topic(TRUTH_TOPIC, TRUTH_TYPE, [STREAM_OFFER])
            writer.write(LAYOUT_TOPIC, int(stamps[0]), layout_message_cdr(layout_text))
            write = writer.write
            for k, (stamp, topic, data) in enumerate(stream, 1):
                write(topic, stamp, data)
                if progress is not None and k % _PROGRESS_ROWS == 0:
                    progress(0.5 + 0.5 * k / total, f"wrote {k} of {total} messages")
        check_target(out, options.force)  # again: something may have appeared there meanwhile
        previous = None
        if out.exists():
            previous = staging / ".replaced"
            os.rename(out, previous)
        try:
            os.rename(built, out)
        except OSError:
            if previous is not None:
                os.rename(previous, out)
            raise
    except OSError as exc:
        raise ConfigError("--out", None, f"cannot write {out} ({exc.strerror or exc.__class__.__name__})") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if progress is not None:
        progress(1.0, f"wrote {total} messages")
    return reordered, messages, len(truth)


def import_readings(csv_path: str | os.PathLike, layout: Layout, out: str | os.PathLike,
                    options: ImportOptions = ImportOptions(), progress: Progress | None = None) -> ImportSummary:
    """Convert ``csv_path`` into the bag ``out`` for ``layout`` (module doc: format, rules, output)."""
    out = Path(out)
    check_target(out, options.force)
    if options.storage not in STORAGES:
        raise ConfigError("--storage", None, f"unknown storage {options.storage!r} (choose {', '.join(STORAGES)})")
    if not (math.isfinite(options.truth_every_s) and options.truth_every_s >= 0):
        raise ConfigError("--truth-every", None, f"expected seconds >= 0, got {options.truth_every_s!r}")
    scene = load_scene(layout=layout)  # validates the layout against its floor plan and profile
    schema = ReadingSchema.for_scene(scene)
    t0 = time.perf_counter()  # the conversion alone: rows/s that do not depend on loading the scene
    parsed = read_readings_csv(csv_path, schema, options, progress)
    bag_parent = (out.parent if str(out.parent) else Path(".")).resolve()
    layout_text = layout_for_bag(layout, bag_parent).to_yaml()
    reordered, messages, poses = write_readings_bag(parsed, layout_text, out, options, progress)
    per_entry = np.bincount(parsed.entry, minlength=len(parsed.labels))
    return ImportSummary(
        out=out, rows=parsed.rows, readings=len(parsed.stamp), messages=messages,
        per_beacon={parsed.labels[i]: int(c) for i, c in enumerate(per_entry) if c},
        labels=parsed.labels, entry_kind="channel" if scene.profile.kind == "interference" else "beacon",
        first_stamp=int(parsed.stamp.min()), last_stamp=int(parsed.stamp.max()),
        truth_poses=poses, reordered=reordered, dropped=dict(parsed.dropped.most_common()),
        truth_dropped=dict(parsed.truth_dropped), unknown_names=dict(parsed.unknown_names.most_common()),
        seconds=time.perf_counter() - t0, storage=options.storage, grouped=options.group)
