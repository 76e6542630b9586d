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
Localizing a recorded bag offline exactly as ``localizer_node`` would have (ROS-free; ``beacon replay``).

The RSS messages are taken in bag-time order, as the node receives them, and run through the node's own
:class:`~beacon_localizer.stream.StreamLocalizer` (named partial readings, the window, the publish rate, the
particle filter with the bag's odometry), batched for speed. The layout is the one recorded on the bag's layout
topic in force when a reading was recorded: the latest layout message at or before it, or the first one for
readings recorded before any (a latched layout can reach the recorder a little after the first readings); a
layout message that does not parse or fit the floor plan is skipped, as the nodes do.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout, layout_from_yaml
from beacon_sim.scene import Scene

from .bagio import RSS_TYPE, TRUTH_TYPE, BagReader, stamp_ns
from .metrics import StampedPoses
from .pipeline import Pipeline
from .stream import DEFAULT_WINDOW_S, Incoming, OdometryBuffer, StreamLocalizer

LAYOUT_TYPE = "std_msgs/msg/String"
ODOM_TYPE = "nav_msgs/msg/Odometry"
POSE_PREFIX = "pose_"
DEFAULT_BATCH = 1024


@dataclass
class Recording:
    """What replay needs from a bag: the readings, the layout messages, and (optionally) ground truth and odometry."""

    rss_topic: str
    stamp: np.ndarray  # (R,) int64 header.stamp, ns
    received: np.ndarray  # (R,) int64 bag time, ns
    names: list[list[str]]  # R entry-name lists (empty: a full vector in layout order)
    values: list[np.ndarray]  # R readings
    layouts: list[tuple[int, str]]  # (bag time, YAML text), in bag-time order
    truth_stamp: np.ndarray | None = None  # (T,) int64
    truth_position: np.ndarray | None = None  # (T, 2) map frame, as recorded
    odometry: list[tuple[int, float, float, float]] = field(default_factory=list)  # (stamp ns, x, y, yaw)


def read_recording(bag: BagReader, rss_topic: str = "rss", layout_topic: str = "layout",
                   truth_topic: str | None = None, odom_topic: str | None = None) -> Recording:
    """One pass over the RSS, layout and (if named and present) ground-truth and odometry topics."""
    rss = bag.find_topic(rss_topic)
    if rss is None:
        raise ConfigError(bag.source, rss_topic, "the bag has no RSS topic "
                          f"(topics: {', '.join(sorted(bag.topics)) or 'none'})")
    _check_type(bag, rss, RSS_TYPE)
    layout = bag.find_topic(layout_topic)
    if layout is not None:
        _check_type(bag, layout, LAYOUT_TYPE)
    truth = bag.find_topic(truth_topic) if truth_topic else None
    if truth is not None:
        _check_type(bag, truth, TRUTH_TYPE)
    odom = bag.find_topic(odom_topic) if odom_topic else None
    if odom is not None:
        _check_type(bag, odom, ODOM_TYPE)
    stamps, received, names, values, layouts, truth_rows, odometry = [], [], [], [], [], [], []
    for message in bag.messages([t for t in (rss, layout, truth, odom) if t]):
        msg = bag.decode(message)
        if message.topic == rss:
            stamps.append(stamp_ns(msg.header.stamp))
            received.append(message.timestamp)
            names.append([str(n) for n in msg.name])
            values.append(np.asarray(msg.position, dtype=np.float64))
        elif message.topic == layout:
            layouts.append((message.timestamp, msg.data))
        elif message.topic == truth:
            truth_rows.append((stamp_ns(msg.header.stamp), msg.pose.position.x, msg.pose.position.y))
        else:
            q = msg.pose.pose.orientation
            yaw = float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))
            odometry.append((stamp_ns(msg.header.stamp), msg.pose.pose.position.x, msg.pose.pose.position.y, yaw))
    if not stamps:
        raise ConfigError(bag.source, rss, "the RSS topic has no messages")
    layouts.sort(key=lambda item: item[0])
    rec = Recording(rss, np.array(stamps, dtype=np.int64), np.array(received, dtype=np.int64), names, values,
                    layouts, odometry=sorted(odometry))
    if truth_rows:
        rec.truth_stamp = np.array([r[0] for r in truth_rows], dtype=np.int64)
        rec.truth_position = np.array([r[1:] for r in truth_rows], dtype=np.float64).reshape(-1, 2)
    return rec


def _check_type(bag: BagReader, topic: str, msgtype: str) -> None:
    found = bag.topics[topic].msgtype
    if found != msgtype:
        raise ConfigError(bag.source, topic, f"expected {msgtype}, the bag has {found}")


def layout_schedule(rec: Recording, source: str, scene_for: Callable[[Layout], Scene], fallback: Scene | None
                    ) -> tuple[list[Scene], np.ndarray, list[str]]:
    """Return the scene in force for every reading: (scenes, index (R,) into scenes, reasons for skipped layouts)."""
    scenes: list[Scene] = []
    times: list[int] = []
    skipped: list[str] = []
    known: dict[str, int] = {}
    bad: set[str] = set()
    for i, (t, text) in enumerate(rec.layouts):
        if text in bad:
            continue
        if text in known:
            scenes.append(scenes[known[text]])
            times.append(t)
            continue
        try:
            scene = scene_for(layout_from_yaml(text, f"{source}:layout[{i}]"))
        except ConfigError as exc:
            skipped.append(str(exc))
            bad.add(text)
            continue
        known[text] = len(scenes)
        scenes.append(scene)
        times.append(t)
    if not scenes:
        if fallback is None:
            why = f" (skipped {len(skipped)} unusable: {skipped[0]})" if skipped else ""
            raise ConfigError(source, "layout", f"the bag has no usable layout message{why}; give --layout")
        return [fallback], np.zeros(len(rec.stamp), dtype=np.int64), skipped
    # Latest layout at or before each reading; readings before the first layout use the first.
    index = np.searchsorted(np.array(times, dtype=np.int64), rec.received, side="right") - 1
    return scenes, np.maximum(index, 0), skipped


@dataclass
class ReplayedPoses:
    method: str
    stamp: np.ndarray  # (N,) int64: header.stamp of the newest reading used
    received: np.ndarray  # (N,) int64: bag time of the message that completed it + compute time per estimate
    position: np.ndarray  # (N, 2) map frame
    covariance: np.ndarray  # (N, 2, 2)
    seconds: float = 0.0  # summed wall time of the stream processing
    silent: tuple[str, ...] = ()  # beacons named silent at some point (log-distance: unheard where expected)

    @property
    def topic(self) -> str:
        return POSE_PREFIX + self.method

    def stamped(self) -> StampedPoses:
        return StampedPoses(self.stamp, self.position, self.covariance, self.received)


@dataclass
class Replay:
    poses: dict[str, ReplayedPoses]
    readings: int
    malformed: int  # messages with nothing usable (malformed, or every entry dropped)
    layouts_used: int
    layouts_skipped: list[str] = field(default_factory=list)  # why each unusable layout message was skipped
    scenes: list[Scene] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)  # what the first method's stream dropped, by cause


def localize(rec: Recording, scenes: Sequence[Scene], scene_index: np.ndarray,
             make_pipeline: Callable[[str, Scene], Pipeline], methods: Sequence[str], *,
             window_s: float = DEFAULT_WINDOW_S, publish_rate: float = 0.0, batch: int = DEFAULT_BATCH,
             progress: Callable[[float, str], None] | None = None) -> tuple[dict[str, ReplayedPoses], Counter]:
    """
    Compute every method's poses over the recording, as the node would publish them.

    Returns (method -> poses, drop counts of the first method by cause).
    """
    pipelines: dict[tuple[int, str], Pipeline] = {}
    distinct = {id(s): k for k, s in enumerate(scenes)}
    cuts = np.flatnonzero(np.diff(scene_index)) + 1
    bounds = np.concatenate([[0], cuts, [len(rec.values)]]).astype(int)
    total = len(rec.values) * len(methods)
    done = 0
    out: dict[str, ReplayedPoses] = {}
    first_counts: Counter = Counter()
    for m, method in enumerate(methods):
        counts: Counter = Counter()
        parts: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        seconds = 0.0
        silent: set[str] = set()
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            scene = scenes[int(scene_index[lo])]
            key = (distinct[id(scene)], method)
            if key not in pipelines:
                pipelines[key] = make_pipeline(method, scene)
            odometry = OdometryBuffer(size=len(rec.odometry) + 1)
            for row in rec.odometry:
                odometry.add(*row)
            stream = StreamLocalizer(pipelines[key], odometry, window_s=window_s, publish_rate=publish_rate,
                                     counts=counts)
            for start in range(lo, hi, batch):
                stop = min(hi, start + batch)
                messages = [Incoming(rec.names[i], rec.values[i], int(rec.stamp[i]), int(rec.received[i]))
                            for i in range(start, stop)]
                t0 = time.perf_counter()
                results = stream.process(messages)
                elapsed = time.perf_counter() - t0
                seconds += elapsed
                if stream.silence is not None:
                    silent.update(stream.silence.silent())
                if results:
                    per = int(round(elapsed / len(results) * 1e9))
                    # Estimators work in the plan frame; a replayed pose, like a published one, is in the map frame.
                    parts.extend((o.stamp_ns, int(o.received) + per, scene.plan.to_map(o.position), o.covariance)
                                 for o in results)
                done += stop - start
                if progress is not None:
                    progress(done / total, f"{method}: {stop}/{len(rec.values)} readings")
        if m == 0:
            first_counts = counts
        out[method] = ReplayedPoses(
            method=method, stamp=np.array([p[0] for p in parts], dtype=np.int64),
            received=np.array([p[1] for p in parts], dtype=np.int64),
            position=np.array([p[2] for p in parts], dtype=np.float64).reshape(-1, 2),
            covariance=np.array([p[3] for p in parts], dtype=np.float64).reshape(-1, 2, 2), seconds=seconds,
            silent=tuple(sorted(silent)))
    return out, first_counts
