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
``beacon bag-eval BAG``: localization accuracy of every pose topic in a recorded bag.

Each ``geometry_msgs/PoseWithCovarianceStamped`` pose is paired with the ground truth (``geometry_msgs/PoseStamped``
on ``ground_truth``) of the measurement it came from by exact ``header.stamp``; the RSS message with that stamp
gives the latency (bag receive time of the pose minus that of the RSS) and the RSS messages no pose answered count
as dropped. Thresholds are in the units of the poses (metres for metric plans, map units otherwise); the defaults
0.1 0.2 0.5 suit metre-scale plans, pass your own for others.
"""
from __future__ import annotations

import argparse
import json
import math

from beacon_localizer.bagio import open_bag, read_localization
from beacon_localizer.metrics import DEFAULT_THRESHOLDS, LocalizerReport, evaluate_localizer, format_table
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import plain_data


def register(subparsers) -> None:
    p = subparsers.add_parser("bag-eval", help="accuracy, calibration and latency of the poses in a bag",
                              description=__doc__.strip(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", help="rosbag2 directory (or a single .mcap / .db3 file)")
    p.add_argument("--json", action="store_true", help="print one JSON object keyed by pose topic")
    p.add_argument("--thresholds", type=float, nargs="+", default=list(DEFAULT_THRESHOLDS), metavar="D",
                   help="failure-rate thresholds in the poses' units (default: %(default)s)")
    p.add_argument("--pose-topics", nargs="+", metavar="TOPIC",
                   help="pose topics to evaluate (default: every PoseWithCovarianceStamped topic)")
    p.add_argument("--truth-topic", default="ground_truth", help="ground-truth topic (default: %(default)s)")
    p.add_argument("--rss-topic", default="rss", help="RSS topic for latency and drops (default: %(default)s)")
    p.set_defaults(func=run)


def evaluate_bag(path: str, pose_topics: list[str] | None = None, thresholds=DEFAULT_THRESHOLDS,
                 truth_topic: str = "ground_truth", rss_topic: str = "rss") -> dict[str, LocalizerReport]:
    """Pose topic -> report. Raises ConfigError for unreadable bags and missing topics."""
    for t in thresholds:
        if not (math.isfinite(t) and t > 0):
            raise ConfigError("--thresholds", None, f"thresholds must be positive numbers, got {t:g}")
    with open_bag(path) as bag:
        rec = read_localization(bag, truth_topic, rss_topic, pose_topics)
    return {topic: evaluate_localizer(poses, rec.truth_stamp, rec.truth_position, rec.rss_stamp,
                                      rec.rss_received, thresholds)
            for topic, poses in rec.poses.items()}


def run(args) -> int:
    reports = evaluate_bag(args.bag, args.pose_topics, args.thresholds, args.truth_topic, args.rss_topic)
    if args.json:
        data = {t: plain_data(r.to_dict(), finite=True) for t, r in reports.items()}
        print(json.dumps(data, indent=2, allow_nan=False))
    else:
        print(format_table(reports, args.thresholds))
    return 0
