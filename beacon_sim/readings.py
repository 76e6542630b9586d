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
RSS readings as receivers deliver them: named entries, any subset of a layout's, each checked on its own.

An RSS vector has one entry per beacon (log-distance profiles, named by the beacon's ``id``) or per channel
(interference profiles, ``ch<i>``). A real scanner reports some of them at a time: one beacon per message, a burst
of most, or all. A message (names, values) becomes a :class:`Reading`: the values in layout order and a presence
mask. Entries that cannot be used are dropped one by one and counted by cause (``DROP_CAUSES``); the rest of the
message is kept. A message without names keeps the original meaning: the whole vector in layout order.

Absent entries are absent: their value is NaN and their mask False; nothing is imputed. A reading outside the range
the profile can physically produce (:meth:`reading_bounds` of the propagation model: a negative linear power, a
+42 dBm BLE RSSI) is impossible and dropped like a NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np

DROP_CAUSES = ("unknown_name", "duplicate_name", "not_finite", "out_of_range")


def channel_labels(count: int) -> tuple[str, ...]:
    return tuple(f"ch{i}" for i in range(count))


def entry_labels(scene) -> tuple[str, ...]:
    """Return the name of each RSS entry of ``scene``: its beacons' ids (log-distance) or ``ch<i>`` (interference)."""
    if scene.profile.kind == "interference":
        return channel_labels(scene.rss_length)
    return scene.layout.beacon_ids


class MalformedMessage(ValueError):
    """
    The message as a whole cannot be read.

    It covers: names and values disagree, an unnamed vector of the wrong length, no entries at all.
    """


@dataclass(frozen=True)
class Reading:
    """One message's entries in layout order: ``values`` (K,) with NaN where absent, ``mask`` (K,) present."""

    values: np.ndarray
    mask: np.ndarray
    dropped: dict[str, int] = field(default_factory=dict)  # cause -> entries dropped from this message

    @property
    def present(self) -> int:
        return int(self.mask.sum())


@dataclass(frozen=True)
class ReadingSchema:
    """How the entries of one scene's RSS messages are named and what values they may take."""

    labels: tuple[str, ...]
    low: np.ndarray  # (K,) lowest possible reading per entry
    high: np.ndarray  # (K,) highest possible reading per entry

    @classmethod
    def for_scene(cls, scene) -> "ReadingSchema":
        low, high = scene.model.reading_bounds(scene.beacons)
        return cls(entry_labels(scene), low.double().cpu().numpy(), high.double().cpu().numpy())

    @property
    def length(self) -> int:
        return len(self.labels)

    @cached_property
    def index(self) -> dict[str, int]:
        """Entry name -> position in the layout's RSS vector."""
        return {name: i for i, name in enumerate(self.labels)}

    def parse(self, names: Sequence[str], values) -> Reading:
        """
        Entries of one message (``names`` may be empty: then ``values`` is the whole vector in layout order).

        Raises :class:`MalformedMessage` when the message as a whole is unusable; otherwise returns the usable
        entries (possibly none) and the count of dropped ones by cause.
        """
        vals = np.asarray(values, dtype=np.float64).reshape(-1)
        k = self.length
        if not len(vals):
            raise MalformedMessage("the message has no readings")
        if len(names) == 1 and len(vals) == 1:  # one beacon's reading, as a BLE scanner sends it: no arrays to scan
            return self._parse_one(str(names[0]), float(vals[0]))
        if len(names) == k and list(names) == self.label_list:
            names = ()  # named, complete and in layout order: a full vector
        if len(names) == 0:
            if len(vals) != k:
                raise MalformedMessage(f"an unnamed RSS vector has {len(vals)} entries, the layout needs {k} "
                                       "(name the entries to send a subset)")
            slots = np.arange(k)
            dropped: dict[str, int] = {}
        else:
            if len(names) != len(vals):
                raise MalformedMessage(f"RSS message has {len(names)} names but {len(vals)} values")
            index = self.index
            slots = np.array([index.get(str(n), -1) for n in names], dtype=np.int64)
            dropped = {}
            unknown = slots < 0
            if unknown.any():
                dropped["unknown_name"] = int(unknown.sum())
            if len(set(slots.tolist())) + max(0, int(unknown.sum()) - 1) < len(slots):
                counts = np.bincount(slots[~unknown], minlength=k)
                repeated = ~unknown & (counts[np.maximum(slots, 0)] > 1)
                dropped["duplicate_name"] = int(repeated.sum())  # two values for one beacon: neither can be trusted
                unknown |= repeated
            slots, vals = slots[~unknown], vals[~unknown]
        finite = np.isfinite(vals)
        if not finite.all():
            dropped["not_finite"] = int((~finite).sum())
        inside = finite & (vals >= self.low[slots]) & (vals <= self.high[slots])
        if (finite & ~inside).any():
            dropped["out_of_range"] = int((finite & ~inside).sum())
        out = np.full(k, np.nan)
        mask = np.zeros(k, dtype=bool)
        out[slots[inside]] = vals[inside]
        mask[slots[inside]] = True
        return Reading(out, mask, dropped)

    @cached_property
    def label_list(self) -> list[str]:
        """Return the labels as a list (a message's names compare against it)."""
        return list(self.labels)

    def _parse_one(self, name: str, value: float) -> Reading:
        out = np.full(self.length, np.nan)
        mask = np.zeros(self.length, dtype=bool)
        slot = self.index.get(name)
        if slot is None:
            return Reading(out, mask, {"unknown_name": 1})
        if not math.isfinite(value):
            return Reading(out, mask, {"not_finite": 1})
        if not self.low[slot] <= value <= self.high[slot]:
            return Reading(out, mask, {"out_of_range": 1})
        out[slot], mask[slot] = value, True
        return Reading(out, mask, {})

    def describe_drops(self, dropped: dict[str, int]) -> str:
        return ", ".join(f"{n} {cause.replace('_', ' ')}" for cause, n in dropped.items())


def stack(readings: Sequence[Reading]) -> tuple[np.ndarray, np.ndarray]:
    """(values (N, K), mask (N, K)) of several readings."""
    return np.stack([r.values for r in readings]), np.stack([r.mask for r in readings])
