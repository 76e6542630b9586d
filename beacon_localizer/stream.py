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
Localizing a stream of RSS messages as a live receiver delivers them (ROS-free).

``localizer_node`` and ``beacon replay`` run the same :class:`StreamLocalizer`, so a bag replays exactly as the
node localized it.

Messages are (names, values, stamp): any subset of the layout's entries, in any order, one reading or all
(:class:`~beacon_sim.readings.ReadingSchema` drops bad entries one by one, counted by cause). A
:class:`ReadingWindow` keeps the latest reading of each entry with its stamp.

* **Without tracking** an estimate uses the latest reading of every entry within ``window`` seconds of the newest
  stamp (``window`` 0: the readings of the newest stamp only), and is made for every message (``publish_rate`` 0)
  or at most ``publish_rate`` times per second of stamp time. Its stamp is the newest reading's stamp.
* **With tracking** (the particle filter of :mod:`beacon_localizer.tracking`) every reading updates the filter at
  its own stamp, with the motion model (and odometry) between stamps. A likelihood estimator (bayes) takes each
  reading as it is. Any other estimator takes pose measurements, each made from a *fresh set* (readings not used
  before, the latest per entry): a set is complete when every entry in the window has reported anew, or when an
  entry reports a second time before that (the next round has begun; the first set of a stream always ends so,
  since nothing tells how many entries a round holds); so every reading counts exactly once.
  Poses follow the updates, at most ``publish_rate`` per second of stamp time.

A gap or a step back in stamps longer than ``TRACK_RESET_S`` (a replay looping, a clock reset) starts afresh: the
window is emptied and the filter reset. A reading older than the one its entry holds changes nothing ("stale").
"""
from __future__ import annotations

import bisect
import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from beacon_sim.readings import MalformedMessage, Reading

from .base import Estimate
from .pipeline import Pipeline
from .silence import SilenceConfig, SilenceMonitor, applies
from .tracking import ReadingMeasurement

TRACK_RESET_S = 5.0  # a gap (or a backwards step) in stamps longer than this restarts the stream
ODOM_MATCH_S = 0.5  # odometry older than this before a stamp is not used for it
DEFAULT_WINDOW_S = 1.0


class Incoming(NamedTuple):
    """One RSS message: entry names (empty: a full vector in layout order), values, stamp (ns), receive time."""

    names: Sequence[str]
    values: np.ndarray
    stamp_ns: int
    received: float


@dataclass(frozen=True)
class Output:
    """A pose to publish: stamped with the newest reading it used."""

    stamp_ns: int
    position: np.ndarray  # (2,)
    covariance: np.ndarray  # (2, 2)
    received: float  # receive time of the message that completed it
    entries: int  # entries it used (without tracking: present in the window)


class OdometryBuffer:
    """
    The latest ``size`` odometry poses (stamp ns, x, y, yaw) in stamp order.

    Also the motion between two stamps in the robot frame. Look-ups bisect the stamps (a replay holds a whole bag's
    odometry).
    """

    def __init__(self, size: int = 500):
        self.size = int(size)
        self._stamps: list[int] = []
        self._poses: list[tuple[float, float, float]] = []

    def add(self, stamp_ns: int, x: float, y: float, yaw: float) -> None:
        stamp_ns = int(stamp_ns)
        i = len(self._stamps) if not self._stamps or stamp_ns >= self._stamps[-1] else \
            bisect.bisect_right(self._stamps, stamp_ns)
        self._stamps.insert(i, stamp_ns)
        self._poses.insert(i, (x, y, yaw))
        if len(self._stamps) > 2 * self.size:  # trim in bulk: amortised O(1) per pose
            del self._stamps[:-self.size], self._poses[:-self.size]

    def at(self, stamp_ns: int) -> tuple[float, float, float] | None:
        """Return the latest pose stamped at or before ``stamp_ns`` (within ODOM_MATCH_S), else None."""
        i = bisect.bisect_right(self._stamps, stamp_ns) - 1
        if i < 0 or i < len(self._stamps) - self.size or stamp_ns - self._stamps[i] > ODOM_MATCH_S * 1e9:
            return None
        return self._poses[i]

    @staticmethod
    def motion(before: tuple[float, float, float], after: tuple[float, float, float]) -> np.ndarray:
        """(dx, dy, dtheta) from ``before`` to ``after`` in the robot frame of ``before``."""
        c, s = math.cos(before[2]), math.sin(before[2])
        dx, dy = after[0] - before[0], after[1] - before[1]
        dth = (after[2] - before[2] + math.pi) % (2 * math.pi) - math.pi
        return np.array([c * dx + s * dy, -s * dx + c * dy, dth])


class ReadingWindow:
    """The latest reading of each of K entries, its stamp, and whether it is fresh (not yet in a pose measurement)."""

    def __init__(self, length: int):
        self.length = length
        self.reset()

    def reset(self) -> None:
        self.values = np.full(self.length, np.nan)
        self.stamps = np.full(self.length, np.iinfo(np.int64).min, dtype=np.int64)
        self.fresh = np.zeros(self.length, dtype=bool)
        self.newest: int | None = None

    def add(self, reading: Reading, stamp_ns: int) -> np.ndarray:
        """Take the reading's entries that are newer than what the window holds; returns that mask (K,)."""
        update = reading.mask & (stamp_ns >= self.stamps)
        self.values[update] = reading.values[update]
        self.stamps[update] = stamp_ns
        self.fresh |= update
        if update.any():
            self.newest = stamp_ns if self.newest is None else max(self.newest, stamp_ns)
        return update

    def within(self, window_ns: int) -> np.ndarray:
        """(K,) entries whose latest reading is within ``window_ns`` of the newest stamp."""
        if self.newest is None:
            return np.zeros(self.length, dtype=bool)
        return self.stamps >= self.newest - window_ns

    def current(self, window_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(values (K,), mask (K,)) of the entries within the window."""
        mask = self.within(window_ns)
        return np.where(mask, self.values, np.nan), mask


class StreamLocalizer:
    """
    One pipeline's estimates over a stream of messages (see the module docstring).

    ``counts`` collects what was dropped, by cause (message-level ``malformed``, ``no_entries``, ``stale``,
    ``partial_unsupported`` and the per-entry causes of :data:`beacon_sim.readings.DROP_CAUSES`).
    """

    def __init__(self, pipeline: Pipeline, odometry: OdometryBuffer | None = None, *,
                 window_s: float = DEFAULT_WINDOW_S, publish_rate: float = 0.0, counts: Counter | None = None,
                 silence_s: float = SilenceConfig.seconds):
        self.pipeline = pipeline
        self.estimator = pipeline.estimator
        self.tracker = pipeline.tracker
        self.schema = pipeline.schema
        self.odometry = odometry
        self.window_ns = int(round(window_s * 1e9))
        self.min_gap_ns = int(round(1e9 / publish_rate)) if publish_rate > 0 else 0
        self.counts = counts if counts is not None else Counter()
        self.window = ReadingWindow(self.schema.length)
        self._observe = getattr(self.estimator, "observe", None)  # a failure detector sees every reading once
        # Log-distance beacons that go unheard where the poses say they should be heard (silence_s 0: none).
        self.silence = (SilenceMonitor(pipeline.scene, SilenceConfig(seconds=silence_s))
                        if silence_s > 0 and applies(pipeline.scene) else None)
        self.last_error = ""
        self._restart(None)

    def _restart(self, stamp_ns: int | None) -> None:
        self.window.reset()
        self._round = np.zeros(self.schema.length, dtype=bool)  # entries of the failure detector's current round
        if self.silence is not None:
            self.silence.reset()
        if self.tracker is not None:
            self.tracker.reset()
        self._origin = stamp_ns
        self._next_due: int | None = None
        self._scan_odom = None
        self._rounds = 0  # pose measurements made: the first round ends only when an entry reports again

    # ---- one message ------------------------------------------------------------------------------------------
    def parse(self, message: Incoming) -> Reading | None:
        """Return the message's usable entries, or None (counted) when it has none."""
        try:
            reading = self.schema.parse(message.names, message.values)
        except MalformedMessage as exc:
            self.counts["malformed"] += 1
            self.last_error = str(exc)
            return None
        for cause, n in reading.dropped.items():
            self.counts[cause] += n
        if reading.dropped:
            self.last_error = f"dropped {self.schema.describe_drops(reading.dropped)}"
        if not reading.present:
            self.counts["no_entries"] += 1
            return None
        return reading

    def _admit(self, reading: Reading, stamp_ns: int) -> bool:
        """Restart after a jump in time; False (counted) for a reading that brings nothing newer."""
        newest = self.window.newest
        if newest is not None and abs(stamp_ns - newest) > TRACK_RESET_S * 1e9:
            self._restart(stamp_ns)
        if self._origin is None:
            self._origin = stamp_ns
        if not (reading.mask & (stamp_ns >= self.window.stamps)).any():
            self.counts["stale"] += 1
            return False
        return True

    def _take(self, reading: Reading, stamp_ns: int) -> None:
        """
        Add the reading to the window; a failure detector weighs its new entries given the others of their round.

        A round ends when one of its entries reports again. Weighed entry by entry, each given the ones before it in
        its round, a round's factors add up to those of the round's reading as a whole (the chain rule), as if it had
        come in one message; given every other entry of the window instead, each entry would count the evidence of
        the position the others pin down once more.
        """
        taken = self.window.add(reading, stamp_ns)
        if self.silence is not None:
            self.silence.heard(reading.mask, stamp_ns)
        if self._observe is None or not taken.any():
            return
        if (taken & self._round).any():
            self._round[:] = False
        values, mask = self.window.current(self.window_ns)
        new = taken & mask
        context = self._round & mask
        self._round |= new
        if new.any():
            self._observe(values[None], (context | new)[None], context[None])

    def _due(self, stamp_ns: int) -> bool:
        if not self.min_gap_ns:
            return True
        if self._next_due is None or stamp_ns >= self._next_due:
            self._next_due = stamp_ns + self.min_gap_ns
            return True
        return False

    # ---- a batch of messages ----------------------------------------------------------------------------------
    def process(self, messages: Sequence[Incoming]) -> list[Output]:
        """Every pose these messages produce, in order."""
        if self.tracker is None:
            out = self._estimate_windows(messages)
        else:
            out = []
            for message in messages:
                out.extend(self._track(message))
        if self.silence is not None:
            self.silence.advance([(o.stamp_ns, o.position) for o in out])
        return out

    def _full_vectors(self, messages: Sequence[Incoming]) -> np.ndarray | None:
        """
        Return the batch's readings (N, K) when every message is a whole, valid vector, else None.

        That is: every message in layout order, with stamps that never go back; then the window after each message
        is that message (the common case, done in one go).
        """
        labels = self.schema.label_list
        k = self.schema.length
        stamps = [m.stamp_ns for m in messages]
        newest = self.window.newest
        if newest is not None and (stamps[0] < newest or stamps[0] - newest > TRACK_RESET_S * 1e9):
            return None
        if any(b < a or b - a > TRACK_RESET_S * 1e9 for a, b in zip(stamps, stamps[1:])):
            return None
        if any(len(m.values) != k or (len(m.names) and list(m.names) != labels) for m in messages):
            return None
        values = np.stack([np.asarray(m.values, dtype=np.float64) for m in messages])
        if not (np.isfinite(values).all() and (values >= self.schema.low).all() and
                (values <= self.schema.high).all()):
            return None
        return values

    def _estimate_windows(self, messages: Sequence[Incoming]) -> list[Output]:
        values = self._full_vectors(messages) if messages else None
        if values is not None:
            if self._origin is None:
                self._origin = messages[0].stamp_ns
            last = Reading(values[-1], np.ones(len(values[-1]), dtype=bool))
            self.window.add(last, messages[-1].stamp_ns)
            if self.silence is not None:
                every = np.ones(values.shape[1], dtype=bool)
                for m in messages:
                    self.silence.heard(every, m.stamp_ns)
            if self._observe is not None:
                self._observe(values)  # whole vectors: each one a round
                self._round[:] = True
            due = [i for i, m in enumerate(messages) if self._due(m.stamp_ns)]
            if not due:
                return []
            estimate = self.estimator.estimate(values[due])
            k = values.shape[1]
            return [Output(messages[i].stamp_ns, estimate.position[j], estimate.covariance[j], messages[i].received,
                           k) for j, i in enumerate(due)]
        rows, masks, meta = [], [], []
        for message in messages:
            reading = self.parse(message)
            if reading is None or not self._admit(reading, message.stamp_ns):
                continue
            self._take(reading, message.stamp_ns)
            if not self._due(self.window.newest):
                continue
            values, mask = self.window.current(self.window_ns)
            if not mask.all() and not self.estimator.accepts_partial:
                self.counts["partial_unsupported"] += 1
                continue
            rows.append(values)
            masks.append(mask)
            meta.append((self.window.newest, message.received, int(mask.sum())))
        if not rows:
            return []
        estimate = self.estimator.estimate(np.stack(rows), np.stack(masks))
        return [Output(stamp, estimate.position[i], estimate.covariance[i], received, n)
                for i, (stamp, received, n) in enumerate(meta)]

    def _track(self, message: Incoming) -> list[Output]:
        reading = self.parse(message)
        stamp = message.stamp_ns
        if reading is None or not self._admit(reading, stamp):
            return []
        estimates: list[tuple[Estimate, int]] = []
        if self.tracker.by_likelihood:
            values, mask = self.window.current(self.window_ns)
            context = ReadingMeasurement(values, mask) if mask.any() else None
            self._take(reading, stamp)
            measurement = ReadingMeasurement(reading.values, None if reading.mask.all() else reading.mask)
            estimates.append((self._update(measurement, stamp, context), reading.present))
        else:
            if (reading.mask & self.window.fresh).any():  # an entry reports again: the round before is complete
                estimates.extend(self._pose_update())
            self._take(reading, stamp)
            if self._rounds and not (self.window.within(self.window_ns) & ~self.window.fresh).any():
                estimates.extend(self._pose_update())  # every entry in the window has reported anew
        out = []
        for estimate, entries in estimates:
            if self._due(self.window.newest):
                out.append(Output(self.window.newest, estimate.position[0], estimate.covariance[0],
                                  message.received, entries))
        return out

    def _pose_update(self) -> list[tuple[Estimate, int]]:
        """Make a pose measurement from the fresh readings within the window; they are used up."""
        w = self.window
        mask = w.fresh & w.within(self.window_ns)
        w.fresh[:] = False
        if not mask.any():
            return []
        self._rounds += 1
        if not mask.all() and not self.estimator.accepts_partial:
            self.counts["partial_unsupported"] += 1
            return []
        values = np.where(mask, w.values, np.nan)
        measurement = self.tracker.measurement(values, None if mask.all() else mask)
        stamp = int(w.stamps[mask].max())
        return [(self._update(measurement, stamp, None), int(mask.sum()))]

    def _update(self, measurement, stamp_ns: int, context) -> Estimate:
        """One filter update at ``stamp_ns``, with the odometry's motion when it starts a new scan."""
        pf = self.tracker
        t = (stamp_ns - self._origin) * 1e-9
        odom = self.odometry.at(stamp_ns) if self.odometry is not None else None
        motion = None
        if pf.state is None or t > pf.scan_stamp + pf.scan_merge:
            if pf.state is not None and odom is not None and self._scan_odom is not None:
                motion = OdometryBuffer.motion(self._scan_odom, odom)
            self._scan_odom = odom
        return pf.update(measurement, t, motion, context=context)


# ---- the node's threading helpers ------------------------------------------------------------------------------------
class PendingQueue:
    """Bounded FIFO shared by the subscription callback (put) and the worker (take_all); counts what overflowed."""

    def __init__(self, size: int):
        self.items: deque = deque(maxlen=int(size))
        self.cond = threading.Condition()
        self.received = 0
        self.dropped = 0
        self.peak = 0

    def put(self, item) -> None:
        with self.cond:
            self.received += 1
            if len(self.items) == self.items.maxlen:
                self.dropped += 1  # deque(maxlen) discards the oldest on append
            self.items.append(item)
            self.peak = max(self.peak, len(self.items))
            self.cond.notify()

    def take_all(self, timeout: float) -> list:
        with self.cond:
            if not self.items:
                self.cond.wait(timeout)
            out = list(self.items)
            self.items.clear()
        return out

    def wake(self) -> None:
        with self.cond:
            self.cond.notify_all()

    def __len__(self) -> int:
        return len(self.items)


class Statistics:
    """Counters and a window of latencies for the diagnostics, shared by the worker and the timer."""

    def __init__(self):
        self.lock = threading.Lock()
        self.published = self.no_layout = self.failed = self.batches = 0
        self.dropped: Counter = Counter()  # by cause (see StreamLocalizer)
        self.window_start = time.monotonic()
        self._reset_window()

    def _reset_window(self) -> None:
        self.stamp_ms: list[float] = []
        self.receive_ms: list[float] = []
        self.batch_sizes: list[int] = []

    def take_window(self) -> dict:
        with self.lock:
            now = time.monotonic()
            span = max(now - self.window_start, 1e-9)
            out = {"span": span, "stamp_ms": self.stamp_ms, "receive_ms": self.receive_ms,
                   "batch_sizes": self.batch_sizes}
            self.window_start = now
            self._reset_window()
        return out
