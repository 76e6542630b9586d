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
``beacon replay BAG --method M [M ...]``: run localizers offline over the RSS recorded in a bag.

The ``sensor_msgs/JointState`` messages on ``--rss-topic`` are localized by each method exactly as
``localizer_node`` would (faster than real time, :mod:`beacon_localizer.replay`): named partial readings, bad
entries dropped one by one, ``--window`` / ``--publish-rate``, and with ``--tracking`` the particle filter updated by
every reading at its own stamp (with the odometry on ``--odom-topic`` when the bag has it). The layout is the one
recorded on the bag's ``layout`` topic (``std_msgs/String`` YAML) in force when the reading was recorded; only a bag
without layout messages uses ``--layout``. ``--floorplan`` / ``--propagation`` override what the layout refers to
(a relative reference resolves next to the bag, then from the working directory).

Outputs (any combination):

* ``--out BAG2``: a new bag (created atomically, never overwriting) with every input topic copied as is plus
  ``pose_<method>`` (``geometry_msgs/PoseWithCovarianceStamped``, frame ``--frame-id``, the covariance convention of
  :mod:`beacon_sim.poses`): header.stamp = the stamp of the newest reading it used. Its bag time is the bag time of
  the message that completed it plus the batched compute time per estimate, so ``beacon bag-eval BAG2`` reports
  accuracy, calibration and that compute latency.
* ``--csv FILE``: one row per pose, ``method,stamp,x,y,cov_xx,cov_xy,cov_yy`` (stamp in integer nanoseconds, the
  reading's header.stamp).
* ``--report DIR``: a report folder (bag-eval metrics against ``--truth-topic``, error CDF, trajectory with 95 %
  ellipses).

Messages with nothing usable (malformed, or every entry dropped) are skipped and counted, as the node does.
"""
from __future__ import annotations

import argparse
import heapq
import io
import os
import shutil
import sys
from pathlib import Path
from typing import Iterator

import numpy as np

from beacon_localizer.bagio import POSE_TYPE, STORAGES, BagReader, SplitBagWriter, make_qos, open_bag, typestore
from beacon_localizer.base import estimator_names
from beacon_localizer.evaluation import check_method_options
from beacon_localizer.metrics import DEFAULT_THRESHOLDS, evaluate_localizer
from beacon_localizer.pipeline import TRACKERS, EstimatorConfig, build_pipeline
from beacon_localizer.replay import (DEFAULT_BATCH, POSE_PREFIX, Recording, Replay, ReplayedPoses, layout_schedule,
                                     localize, read_recording)
from beacon_localizer.stream import DEFAULT_WINDOW_S
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_text, make_staging_dir
from beacon_sim.layout import Layout
from beacon_sim.poses import pose_covariance
from beacon_sim.scene import Scene, load_scene

from .common import (ProgressBar, add_localizer_options, add_propagation_argument, add_receiver_z_argument,
                     localizer_options, non_negative_float, positive_float, positive_int)

# A stream topic as the nodes publish it: KEEP_LAST 10, RELIABLE, VOLATILE, no deadline/lifespan, automatic liveliness.
STREAM_QOS = make_qos(history=1, depth=10, reliability=1, durability=2, deadline_ns=2 ** 63 - 1,
                      lifespan_ns=2 ** 63 - 1, liveliness=1, liveliness_lease_ns=2 ** 63 - 1)


def register(subparsers) -> None:
    methods = estimator_names()
    p = subparsers.add_parser("replay", help="run localizers offline over a bag's RSS; write poses to a bag or CSV",
                              description=__doc__.strip(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", metavar="BAG", help="rosbag2 directory (or a single .mcap / .db3 file)")
    p.add_argument("--method", nargs="+", default=["bayes"], choices=methods, metavar="M",
                   help=f"localizers ({', '.join(methods)}; default bayes)")
    p.add_argument("--layout", default=None, metavar="L", help="layout when the bag has none on its layout topic")
    p.add_argument("--floorplan", default=None, metavar="F", help="floor plan (default: the layout's reference)")
    p.add_argument("--scale", type=positive_float, default=None,
                   help="multiplier for NBP text map coordinates (default: the layout's, else 0.001)")
    add_propagation_argument(p, None, "the layout's reference")
    add_receiver_z_argument(p)
    p.add_argument("--out", default=None, metavar="BAG2", help="new bag: the input plus pose_<method> topics")
    p.add_argument("--storage", choices=sorted(STORAGES), default="mcap", help="storage of --out (default mcap)")
    p.add_argument("--csv", default=None, metavar="FILE", help="poses as CSV")
    p.add_argument("--report", default=None, metavar="DIR", help="report folder (metrics, CDF, trajectory)")
    p.add_argument("--thresholds", type=positive_float, nargs="+", default=list(DEFAULT_THRESHOLDS), metavar="D",
                   help="failure-rate thresholds of --report in floor units (default: %(default)s)")
    p.add_argument("--rss-topic", default="rss", help="RSS topic (default: %(default)s)")
    p.add_argument("--layout-topic", default="layout", help="layout topic (default: %(default)s)")
    p.add_argument("--truth-topic", default="ground_truth", help="ground truth for --report (default: %(default)s)")
    p.add_argument("--frame-id", default="map", help="frame of the poses (default: %(default)s)")
    p.add_argument("--batch", type=positive_int, default=DEFAULT_BATCH, help="readings per estimate call "
                                                                             "(default %(default)s)")
    p.add_argument("--tracking", action="store_true",
                   help="wrap each method in a tracker, as localizer_node's tracking parameter")
    p.add_argument("--detect-failures", action="store_true",
                   help="interference profiles: find dead beacons from the readings and localize on the layout "
                        "without them (a net: bayes on the survivors), as localizer_node's detect_failures parameter")
    p.add_argument("--tracker", choices=TRACKERS, default="particles",
                   help="tracking: the particle filter (particles, default; follows odometry) or the exact Bayes "
                        "filter on the estimator's grid (grid)")
    p.add_argument("--window", type=non_negative_float, default=DEFAULT_WINDOW_S, metavar="S",
                   help="seconds of readings an estimate uses, as the node's window (default %(default)s)")
    p.add_argument("--publish-rate", type=non_negative_float, default=0.0, metavar="HZ",
                   help="poses per second of stamp time at most (default 0: one per message / update)")
    p.add_argument("--particles", type=positive_int, default=2000, help="tracking: particles (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="particle filter and sbl/knn calibration seed (default 0)")
    p.add_argument("--odom-topic", default="odom", help="odometry for --tracking (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_localizer_options(p)
    p.set_defaults(func=handle)


# ---- writing ------------------------------------------------------------------------------------------------------
def pose_message_bytes(stamp: int, x: float, y: float, cov_xy: np.ndarray, frame_id: str) -> bytes:
    """CDR of a planar PoseWithCovarianceStamped (identity orientation, the covariance of beacon_sim.poses)."""
    types = typestore().types
    sec, nanosec = divmod(int(stamp), 1_000_000_000)
    cov = pose_covariance(cov_xy)
    header = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                          frame_id=frame_id)
    pose = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    msg = types[POSE_TYPE](header=header,
                           pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov))
    return bytes(typestore().serialize_cdr(msg, POSE_TYPE))


def _pose_stream(poses: ReplayedPoses, topic: str, frame_id: str) -> Iterator[tuple[int, int, str, bytes]]:
    order = np.argsort(poses.received, kind="stable")
    for i in order.tolist():
        yield (int(poses.received[i]), 1, topic,
               pose_message_bytes(poses.stamp[i], *poses.position[i], poses.covariance[i], frame_id))


def write_bag(bag: BagReader, out: Path, poses: dict[str, ReplayedPoses], *, storage: str = "mcap",
              frame_id: str = "map") -> Path:
    """
    Copy every topic of ``bag`` and add one pose topic per method, as the new bag ``out``.

    The messages are merged in bag-time order. Built in a hidden folder next to ``out`` and renamed into place: no
    partial bag on failure.
    """
    if out.exists():
        raise ConfigError("--out", None, f"{out} exists already; replay never overwrites (pick a new name)")
    topics = {p.method: "/" + p.topic for p in poses.values()}
    for topic in topics.values():
        if topic in bag.topics:
            raise ConfigError("--out", None, f"the input bag has a {topic} topic already (replayed before?)")
    parent = out.parent if str(out.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    staging = make_staging_dir(parent / out.name)
    try:
        writer = SplitBagWriter(staging / out.name, storage)
        with writer:
            for topic in bag.topics.values():
                writer.add_topic(topic.name, topic.msgtype, topic.offered_qos)
            for topic in topics.values():
                writer.add_topic(topic, POSE_TYPE, [STREAM_QOS])
            copied = ((m.timestamp, 0, m.topic, m.data) for m in bag.messages())
            streams = [_pose_stream(p, topics[p.method], frame_id) for p in poses.values()]
            for timestamp, _, topic, data in heapq.merge(copied, *streams, key=lambda item: item[:2]):
                writer.write(topic, timestamp, data)
        os.rename(staging / out.name, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out


def poses_csv(poses: dict[str, ReplayedPoses]) -> str:
    buffer = io.StringIO()
    buffer.write("method,stamp,x,y,cov_xx,cov_xy,cov_yy\n")
    for p in poses.values():
        order = np.argsort(p.stamp, kind="stable")
        for i in order.tolist():
            c = p.covariance[i]
            values = (p.position[i, 0], p.position[i, 1], c[0, 0], 0.5 * (c[0, 1] + c[1, 0]), c[1, 1])
            buffer.write(f"{p.method},{int(p.stamp[i])}," + ",".join(repr(float(v)) for v in values) + "\n")
    return buffer.getvalue()


# ---- the command --------------------------------------------------------------------------------------------------
def replay_bag(args: argparse.Namespace, bag: BagReader, progress=None) -> tuple[Replay, Recording]:
    methods = list(dict.fromkeys(args.method))
    given = localizer_options(args)
    check_method_options(methods, given)
    rec = read_recording(bag, args.rss_topic, args.layout_topic, args.truth_topic if args.report else None,
                         args.odom_topic if args.tracking else None)
    base = Path(bag.source).resolve()

    def scene_for(layout: Layout) -> Scene:
        return load_scene(args.floorplan, args.propagation, layout, scale=args.scale, receiver_z=args.receiver_z)

    fallback = load_scene(args.floorplan, args.propagation, args.layout, scale=args.scale,
                          receiver_z=args.receiver_z) if args.layout else None
    scenes, index, skipped = layout_schedule(rec, str(base), scene_for, fallback)
    if rec.layouts and args.layout and len(skipped) < len(rec.layouts):
        print(f"beacon replay: using the layout recorded in the bag; --layout {args.layout} ignored",
              file=sys.stderr)

    def make_pipeline(method: str, scene: Scene):
        config = EstimatorConfig(method=method, tracking=args.tracking, tracker=args.tracker, k=given["k"] or 4,
                                 grid_step=given["grid_step"] or 0.0, particles=args.particles,
                                 model_path=given["model_path"] or "", device=given["device"] or "cpu",
                                 seed=args.seed, locality=given["locality"] or "auto",
                                 detect_failures=args.detect_failures)
        return build_pipeline(scene, config)

    poses, counts = localize(rec, scenes, index, make_pipeline, methods, window_s=args.window,
                             publish_rate=args.publish_rate, batch=args.batch, progress=progress)
    distinct = list({id(s): s for s in scenes}.values())
    unusable = counts.get("malformed", 0) + counts.get("no_entries", 0)
    return Replay(poses, len(rec.values), unusable, len({id(scenes[i]) for i in set(index.tolist())}), skipped,
                  distinct, dict(counts)), rec


def handle(args: argparse.Namespace) -> int:
    if not (args.out or args.csv or args.report):
        raise ConfigError("replay", None, "nothing to write: give --out BAG2, --csv FILE and/or --report DIR")
    if args.report:
        from beacon_localizer.report import check_report_target
        check_report_target(args.report, "--report")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists():
        raise ConfigError("--out", None, f"{out} exists already; replay never overwrites (pick a new name)")
    if args.csv and Path(args.csv).is_dir():
        raise ConfigError("--csv", None, f"{args.csv} is a folder")
    with open_bag(args.bag) as bag, ProgressBar("replay", enabled=not args.quiet) as bar:
        result, rec = replay_bag(args, bag, bar)
        if out is not None:
            write_bag(bag, out, result.poses, storage=args.storage, frame_id=args.frame_id)
    if args.csv:
        atomic_write_text(args.csv, poses_csv(result.poses))
    if args.report:
        write_replay_report(Path(args.report), args, result, rec)
    for p in result.poses.values():
        per = 1e3 * p.seconds / len(p.stamp) if len(p.stamp) else float("nan")
        silent = f"; not heard where they should be: {', '.join(p.silent)}" if p.silent else ""
        print(f"{p.topic}: {len(p.stamp)} poses, {per:.3g} ms per estimate (batched){silent}", file=sys.stderr)
    if result.malformed:
        print(f"beacon replay: skipped {result.malformed} of {result.readings} readings (malformed, or every entry "
              "unusable)", file=sys.stderr)
    entries = {k: v for k, v in result.dropped.items() if k not in ("malformed", "no_entries")}
    if entries:
        print("beacon replay: dropped " + ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in sorted(entries.items())),
              file=sys.stderr)
    if result.layouts_skipped:
        print(f"beacon replay: skipped {len(result.layouts_skipped)} unusable layout message(s), first: "
              f"{result.layouts_skipped[0]}", file=sys.stderr)
    for path in (out, args.csv, args.report):
        if path:
            print(path)
    return 0


def write_replay_report(out_dir: Path, args: argparse.Namespace, result: Replay, rec: Recording) -> Path:
    """bag-eval metrics of each method against the ground truth (if recorded), error CDF and trajectory."""
    from beacon_localizer import plots
    from beacon_localizer.report import markdown_table, write_report

    scene = result.scenes[-1]
    thresholds = tuple(args.thresholds)
    metrics, errors = {}, {}
    if rec.truth_stamp is not None:
        for p in result.poses.values():
            metrics[p.topic] = evaluate_localizer(p.stamped(), rec.truth_stamp, rec.truth_position, rec.stamp,
                                                  rec.received, thresholds).to_dict()
            errors[p.method] = plots.paired_errors(p.stamp, p.position, rec.truth_stamp, rec.truth_position)
    summary = {"bag": str(args.bag), "readings": result.readings, "malformed": result.malformed,
               "layouts_used": result.layouts_used, "layouts_skipped": len(result.layouts_skipped),
               "floorplan": scene.plan.name, "units": scene.plan.units, "thresholds": list(thresholds),
               "methods": {p.method: {"topic": p.topic, "poses": int(len(p.stamp)),
                                      "ms_per_estimate": 1e3 * p.seconds / len(p.stamp) if len(p.stamp) else None,
                                      "metrics": metrics.get(p.topic)}
                           for p in result.poses.values()}}
    md = [f"# Replay of {args.bag}", "",
          f"{result.readings} readings ({result.malformed} skipped as malformed), {result.layouts_used} layout(s); "
          f"floor plan {scene.plan.name}, errors in {scene.plan.units}.", ""]
    figures: dict = {}
    if metrics:
        header = ["topic", "poses", "RMSE", "median", "p95", "max",
                  *[f"> {t:g}" for t in thresholds], "cov95", "ms/estimate"]
        rows = [[topic, m["count"], m["rmse"], m["median"], m["p95"], m["max"],
                 *[m["failure_rate"][f"{t:g}"] for t in thresholds], m["coverage95"],
                 summary["methods"][topic[len(POSE_PREFIX):]]["ms_per_estimate"]]
                for topic, m in metrics.items()]
        md += [markdown_table(header, rows), "", "![error CDF](error_cdf.png)", ""]
        figures["error_cdf"] = lambda: plots.cdf_figure(errors, units=scene.plan.units, thresholds=thresholds)
    else:
        md += [f"(no ground truth on {args.truth_topic}: no accuracy metrics)", ""]
    truth = None
    if rec.truth_stamp is not None:
        truth = rec.truth_position[np.argsort(rec.truth_stamp, kind="stable")]
    estimates = {p.method: (p.position, p.covariance) for p in result.poses.values()}
    figures["trajectory"] = lambda: plots.trajectory_figure(scene.plan, truth, estimates, scene.layout)
    md += ["![trajectory, estimates and 95 % ellipses](trajectory.png)"]
    return write_report(out_dir, summary, figures, "\n".join(md), flag="--report")
