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
Beacon layouts: where the beacons are, on which channel, at what transmit power.

YAML format::

    format: beacon_localization/layout
    floorplan: office            # shipped name or path (relative to this file)
    floorplan_hash: 3f2a...      # optional: content hash of the plan it was made for (checked when present)
    propagation: nbp_paper       # shipped name or path
    channels: 8
    beacons:
      - {x: 1.5, y: 2.0, channel: 0, tx_power_db: 0.0}
      - {id: "c4:7c:8d:6a:01:02", x: 4.0, y: 2.0, z: 2.3}   # optional: unique id (default b<i>), height (m)
    model: model.pt              # optional trained inference network (relative to this file)
    metadata: {planner: grid}    # optional: who made it, objective value, ...

Frames: ``x`` / ``y`` are in the ROS ``map`` frame, as a user reads them off their map (RViz, a survey). A floor
plan's geometry is relative to its own corner, which sits at the plan's ``origin`` in the map frame ([0, 0] for the
shipped plans; a Nav2 map's origin for an imported one): :meth:`Layout.validate` brings the positions into the plan
frame, and writing a layout brings them back, so the file and the ``layout`` topic always carry map coordinates.

A beacon's ``id`` names its entry in RSS messages (log-distance profiles; default ``b<i>``, its place in the list).
A beacon with a height ``z`` (floor units above the floor) is at the slant distance sqrt(r^2 + (z - receiver_z)^2)
from a receiver at the profile's ``receiver_z``; one without ``z`` is taken at the receiver's height (the plan
geometry of the papers). The same YAML text travels on the ``layout`` topic (``std_msgs/String``, transient local).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .errors import ConfigError
from .fileio import atomic_write_text, dump_yaml, parse_yaml, plain_data, read_yaml
from .floorplan import FloorPlan
from .propagation import BeaconTensors, Profile, one_hot
from .validate import Fields

FORMAT = "beacon_localization/layout"
MAX_LAYOUT_BEACONS = 10_000  # beacons a layout may hold (estimators build tables per beacon)
MAX_LAYOUT_BYTES = 1 << 20  # YAML text of a layout: 10k beacons with MAC ids and heights take ~0.8 MB (parsing ~3 s)


@dataclass(frozen=True)
class Layout:
    positions: np.ndarray  # (N, 2)
    channel: np.ndarray  # (N,) int, 0-based
    tx_power_db: np.ndarray  # (N,)
    channels: int
    floorplan: str = ""
    propagation: str = ""
    floorplan_hash: str | None = None
    model: str | None = None
    metadata: dict = field(default_factory=dict)
    source: str = ""
    ids: tuple[str, ...] = ()  # one per beacon; empty: the defaults b0, b1, ...
    heights: np.ndarray | None = None  # (N,) heights above the floor, NaN where unset; None: none set
    # Map-frame position of the (0, 0) of ``positions``: (0, 0) for a layout read from a file or message (map
    # coordinates), the plan's origin once validated against it; None for a layout made in the frame of the plan it
    # will be validated against (every planner's).
    origin: tuple[float, float] | None = None

    @property
    def count(self) -> int:
        return int(len(self.positions))

    @property
    def beacon_ids(self) -> tuple[str, ...]:
        """Return the id of every beacon: as given, else ``b<i>``."""
        return self.ids if self.ids else default_ids(self.count)

    @property
    def has_heights(self) -> bool:
        return self.heights is not None and bool(np.isfinite(self.heights).any())

    def subset(self, keep) -> "Layout":
        """Return the layout of beacons ``keep`` (indices or a boolean mask), ids and heights kept with them."""
        index = np.arange(self.count)[np.asarray(keep)]
        return replace(self, positions=self.positions[index], channel=self.channel[index],
                       tx_power_db=self.tx_power_db[index], ids=tuple(self.beacon_ids[i] for i in index),
                       heights=None if self.heights is None else self.heights[index], model=None)

    def beacons_per_channel(self) -> list[int]:
        return np.bincount(self.channel, minlength=self.channels).astype(int).tolist()

    def tensors(self, *, dtype: torch.dtype = torch.float32, device=None) -> BeaconTensors:
        """Hard assignment (one-hot rows)."""
        assign = one_hot(torch.as_tensor(self.channel, dtype=torch.long, device=device), self.channels, dtype)
        heights = torch.as_tensor(self.heights, dtype=dtype, device=device) if self.has_heights else None
        return BeaconTensors(torch.as_tensor(self.positions, dtype=dtype, device=device), assign,
                             torch.as_tensor(self.tx_power_db, dtype=dtype, device=device), heights, self.beacon_ids)

    def model_path(self) -> Path | None:
        if not self.model:
            return None
        p = Path(self.model)
        return p if p.is_absolute() or not self.source else Path(self.source).parent / p

    def in_plan_frame(self, plan: FloorPlan) -> "Layout":
        """Return the layout with its positions in ``plan``'s frame: p_plan = p + origin_layout - origin_plan."""
        origin = tuple(float(v) for v in plan.origin)
        if self.origin is None:
            return replace(self, origin=origin)
        if tuple(self.origin) == origin:
            return self
        shift = np.asarray(self.origin, float) - np.asarray(origin, float)
        return replace(self, positions=np.asarray(self.positions, float) + shift, origin=origin)

    def map_positions(self) -> np.ndarray:
        """Positions in the ``map`` frame (what files and the ``layout`` topic carry)."""
        return np.asarray(self.positions, float) + np.asarray(self.origin or (0.0, 0.0), float)

    def validate(self, plan: FloorPlan, profile: Profile | None = None) -> "Layout":
        """Check against the floor plan (and profile); returns the layout in the plan's frame (use the result)."""
        self = self.in_plan_frame(plan)
        src = self.source or "layout"
        if self.floorplan_hash and self.floorplan_hash != plan.content_hash[:len(self.floorplan_hash)]:
            raise ConfigError(src, "floorplan_hash",
                              f"layout was made for another floor plan (hash {self.floorplan_hash[:12]}, "
                              f"{plan.name} has {plan.content_hash[:12]})")
        for i, ((x, y), c, p) in enumerate(zip(self.positions, self.channel, self.tx_power_db)):
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(p)):
                raise ConfigError(src, f"beacons[{i}]", f"position ({x:g}, {y:g}) and tx_power_db {p:g} must be finite")
            if not 0 <= c < self.channels:
                raise ConfigError(src, f"beacons[{i}].channel", f"channel {c} is outside 0..{self.channels - 1}")
            if not (-1e-9 <= x <= plan.width + 1e-9 and -1e-9 <= y <= plan.height + 1e-9):
                mx, my = plan.to_map((x, y))
                raise ConfigError(src, f"beacons[{i}]",
                                  f"position ({mx:g}, {my:g}) is outside {plan.name}'s {plan.extent_text()}")
        check_ids(self.beacon_ids, self.count, src)
        if profile is not None and profile.kind == "interference" and self.channels != profile.model.channels:
            raise ConfigError(src, "channels",
                              f"layout has {self.channels} channels, profile {profile.name} has "
                              f"{profile.model.channels}")
        return self

    def with_metadata(self, **extra) -> "Layout":
        return replace(self, metadata={**self.metadata, **extra})

    # ---- serialisation ---------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        out: dict = {"format": FORMAT, "floorplan": self.floorplan, "propagation": self.propagation}
        if self.floorplan_hash:
            out["floorplan_hash"] = self.floorplan_hash
        out["channels"] = int(self.channels)
        beacons = []
        for i, ((x, y), c, p) in enumerate(zip(self.map_positions(), self.channel, self.tx_power_db)):
            item = {"id": self.ids[i]} if self.ids else {}
            item.update({"x": round(float(x), 6), "y": round(float(y), 6)})
            if self.heights is not None and np.isfinite(self.heights[i]):
                item["z"] = round(float(self.heights[i]), 6)
            item.update({"channel": int(c), "tx_power_db": round(float(p), 4)})
            beacons.append(item)
        out["beacons"] = beacons
        if self.model:
            out["model"] = self.model
        if self.metadata:
            out["metadata"] = plain_data(self.metadata)
        return out

    def to_yaml(self) -> str:
        return dump_yaml(self.to_dict())

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, self.to_yaml())


def layout_from_dict(data: object, source: str) -> Layout:
    f = Fields(data, source)
    f.unknown_keys(["format", "floorplan", "floorplan_hash", "propagation", "channels", "beacons", "model",
                    "metadata"])
    if f.has("format") and f.string("format") != FORMAT:
        raise f.error("format", f"expected {FORMAT!r}")
    channels = f.integer("channels", minimum=1, maximum=256)
    raw_hash = f.raw("floorplan_hash", None)
    if isinstance(raw_hash, (int, float)) and not isinstance(raw_hash, bool):
        raise f.error("floorplan_hash", f"YAML read the hash as the number {raw_hash!r}: quote it "
                      "(floorplan_hash: \"0123abcd...\")")
    items = f.sequence("beacons")
    if len(items) > MAX_LAYOUT_BEACONS:
        raise f.error("beacons", f"{len(items):,} beacons exceed the budget of {MAX_LAYOUT_BEACONS:,}")
    pos, chan, power, ids, heights = [], [], [], [], []
    for i, item in enumerate(items):
        bf = Fields(item, source, f"beacons[{i}]")
        bf.unknown_keys(["id", "x", "y", "z", "channel", "tx_power_db"])
        if bf.has("id") and not isinstance(bf.raw("id"), str):
            raise bf.error("id", f"expected a string, got {bf.raw('id')!r} (quote it: id: \"...\")")
        ids.append(bf.string("id", None))
        pos.append((bf.number("x"), bf.number("y")))
        heights.append(bf.number("z", math.nan, minimum=0.0, maximum=MAX_HEIGHT))
        chan.append(bf.integer("channel", 0, minimum=0, maximum=channels - 1))
        power.append(bf.number("tx_power_db", 0.0, minimum=-100.0, maximum=100.0))
    meta = f.raw("metadata", {})
    if not isinstance(meta, dict):
        raise f.error("metadata", "expected a mapping")
    given_ids = tuple(v if v is not None else default_id(i) for i, v in enumerate(ids)) \
        if any(v is not None for v in ids) else ()
    check_ids(given_ids or default_ids(len(items)), len(items), source)
    z = np.array(heights, float)
    return Layout(positions=np.array(pos, float).reshape(-1, 2), channel=np.array(chan, int),
                  tx_power_db=np.array(power, float), channels=channels, floorplan=f.string("floorplan", ""),
                  propagation=f.string("propagation", ""), floorplan_hash=f.string("floorplan_hash", None),
                  model=f.string("model", None), metadata=meta, source=source, ids=given_ids,
                  heights=z if np.isfinite(z).any() else None, origin=(0.0, 0.0))


MAX_HEIGHT = 1000.0  # floor units: a beacon height above this is a typo, not a building


def default_id(index: int) -> str:
    return f"b{index}"


def default_ids(count: int) -> tuple[str, ...]:
    return tuple(default_id(i) for i in range(count))


def check_ids(ids: tuple[str, ...], count: int, source: str) -> None:
    """One id per beacon, each a non-empty string without surrounding blanks, none twice (ConfigError)."""
    if len(ids) != count:
        raise ConfigError(source, "beacons", f"{len(ids)} ids for {count} beacons")
    seen: dict[str, int] = {}
    for i, name in enumerate(ids):
        if not isinstance(name, str) or not name or name != name.strip():
            raise ConfigError(source, f"beacons[{i}].id", f"expected a non-empty id without surrounding blanks, "
                                                          f"got {name!r}")
        if name in seen:
            raise ConfigError(source, f"beacons[{i}].id", f"id {name!r} is also beacons[{seen[name]}]'s")
        seen[name] = i


def load_layout(path: str | Path) -> Layout:
    path = Path(path)
    if path.is_file() and path.stat().st_size > MAX_LAYOUT_BYTES:
        raise ConfigError(str(path), None, f"{path.stat().st_size:,} bytes exceed a layout's budget of "
                          f"{MAX_LAYOUT_BYTES:,}")
    return layout_from_dict(read_yaml(path), str(path))


def layout_from_yaml(text: str, source: str = "layout message") -> Layout:
    """Parse a layout from its YAML text (the ``layout`` topic); text over the size budget is refused before parsing."""
    if len(text) > MAX_LAYOUT_BYTES:
        raise ConfigError(source, None, f"{len(text):,} bytes exceed a layout's budget of {MAX_LAYOUT_BYTES:,} "
                          f"(at most {MAX_LAYOUT_BEACONS:,} beacons)")
    return layout_from_dict(parse_yaml(text, source), source)
