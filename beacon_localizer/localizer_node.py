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
``localizer_node``: live localization. Turns RSS messages into poses with covariance.

Topics (QoS)
  in  ``rss`` (sensor_msgs/JointState)        RELIABLE + VOLATILE, KEEP_LAST ``queue_size`` (best-effort publishers
                                              match too). ``name`` = beacon ids (log-distance) or ``ch<i>``
                                              (interference), ``position`` = the readings: any subset, any order;
                                              no names = a full vector in layout order
  in  ``layout`` (std_msgs/String)            RELIABLE + TRANSIENT_LOCAL, depth 1: a layout YAML; swapped in live
  in  ``odom`` (nav_msgs/Odometry)            RELIABLE + VOLATILE, depth 50; only with ``tracking`` (motion model)
  out ``pose`` (PoseWithCovarianceStamped)    RELIABLE + VOLATILE, depth ``queue_size``; frame ``frame_id``, stamp =
                                              the newest reading it used
  out ``/diagnostics`` (DiagnosticArray)      RELIABLE + VOLATILE, depth 10, every ``diagnostics_period`` s

Pose covariance: :func:`beacon_sim.ros_interface.pose_covariance` (the estimator's 2 x 2 in the x/y block, 1e6 on
the unobserved z, roll, pitch and yaw). The orientation is the identity quaternion.

Processing: the ``rss`` callback only enqueues the message (a bounded deque of ``queue_size``; when full the oldest
is dropped and counted). A worker thread takes everything pending and runs it through the
:class:`~beacon_localizer.stream.StreamLocalizer`: entries that cannot be used (unknown or duplicated names, NaN,
impossible values) are dropped one by one, counted by cause in ``/diagnostics`` with a throttled warning, and the
rest of the message is used; ``window`` and ``publish_rate`` decide which readings make an estimate and how often
(see that module). A new layout (topic) or a changed method / option (parameters) is built by a builder thread while
the current estimator keeps serving, then swapped in atomically; readings that fit only the estimator being built
(names or an RSS length of the new layout) wait for it instead of counting as malformed. A layout message is
parsed and validated on the builder thread too (the executor only checks its size, ``MAX_LAYOUT_BYTES``): one that
is too big, unparsable or invalid for the floor plan and profile is dropped, counted in ``/diagnostics``
(``layouts_rejected_<cause>``, ``layout_error``, a WARN status) and the current estimator keeps serving.

Scene: ``floorplan``, ``propagation``, ``layout``, ``receiver_z`` as :func:`beacon_sim.scene.load_scene` resolves
them, except that an empty ``layout`` means: wait for the ``layout`` topic.
"""
from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import replace
from typing import NamedTuple

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.layout import MAX_LAYOUT_BYTES, Layout
from beacon_sim.readings import DROP_CAUSES, MalformedMessage, ReadingSchema
from beacon_sim.ros_env import ensure_ros_environment, run_entry_point
from beacon_sim.ros_interface import (ParamSpec, ThrottledWarning, declare_parameters, latched_qos,
                                      layout_from_msg, pose_from_msg, pose_with_covariance, rss_entries, run_node,
                                      stamp_ns, stream_qos)
from beacon_sim.scene import Scene, load_scene

from .pipeline import (ESTIMATOR_FIELDS, LOCALITY, METHODS, TRACKERS, EstimatorConfig, Pipeline, build_pipeline,
                       check_config)
from .stream import DEFAULT_WINDOW_S, Incoming, OdometryBuffer, PendingQueue, Statistics, StreamLocalizer

from builtin_interfaces.msg import Time  # noqa: E402 - after ros_interface, which prepares the ROS environment
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rcl_interfaces.msg import SetParametersResult  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402

LAYOUT_REJECT_CAUSES = ("oversize", "unparsable", "invalid")
UNPARSED = object()  # the reading schema of a layout message still being parsed (any reading may fit it)
STOP_JOIN_S = 0.5  # destroy_node waits this long in all for the worker and builder threads (a stop takes < 1 s)
ESTIMATOR_PARAMS = ESTIMATOR_FIELDS
STREAM_PARAMS = ("window", "publish_rate")

PARAMS = (
    ParamSpec("floorplan", "", "Floor plan: shipped name or file. Empty: the layout's reference, else 'office'",
              read_only=True),
    ParamSpec("floorplan_scale", 0.0, "Scale for NBP text maps (0: the format default 1/1000)", minimum=0.0,
              read_only=True),
    ParamSpec("layout", "", "Initial layout file or shipped name. Empty: wait for the 'layout' topic",
              read_only=True),
    ParamSpec("propagation", "", "Propagation profile: shipped name or file. Empty: the layout's reference, else "
                                 "nbp_metric (metre plans) / nbp_paper (NBP map units)", read_only=True),
    ParamSpec("receiver_z", -1.0, "Receiver height above the floor, floor units (< 0: the profile's receiver_z)",
              read_only=True),
    ParamSpec("method", "bayes", "Localizer (changing it rebuilds the estimator off the callback thread)",
              choices=METHODS),
    ParamSpec("tracking", False, "Wrap the estimator in a tracker (every reading updates it at its own stamp)"),
    ParamSpec("tracker", "particles", "tracking: particles (the particle filter, using odom when it comes) or grid "
                                      "(an exact Bayes filter on the estimator's grid; random-walk motion only)",
              choices=TRACKERS),
    ParamSpec("window", DEFAULT_WINDOW_S, "Seconds: an estimate uses the latest reading of each beacon within this "
                                          "long of the newest (0: the newest stamp's readings only)",
              minimum=0.0, maximum=3600.0),
    ParamSpec("publish_rate", 0.0, "Poses per second of stamp time at most (0: one per message, or per filter "
                                   "update with tracking)", minimum=0.0, maximum=10000.0),
    ParamSpec("k", 4, "knn: neighbours", minimum=1, maximum=10000),
    ParamSpec("grid_step", 0.0, "sbl face-map cell, lse/bayes grid, knn survey spacing, floor units (0: the "
                                "method's default, 1/100 of the longer side, sbl 1/200; at most 0.5 m on metre "
                                "plans)", minimum=0.0),
    ParamSpec("locality", "auto", "bayes, lse, sbl, knn: tables of the pairs that matter, for large floors (auto: past "
                                  "1M cell x beacon pairs for bayes, 4M for lse and knn, 16.7M pairs of ranks for sbl)",
              choices=LOCALITY),
    ParamSpec("detect_failures", False, "interference profiles, any method but lse (a net: bayes serves the "
                                        "survivors after a verdict): find dead beacons from the "
                                        "readings (a CUSUM of the Bayes factor of each beacon's death or revival, "
                                        "and of a pair's) and serve the layout without them, rebuilt on a thread "
                                        "of its own, until they transmit again; dead_beacon in /diagnostics"),
    ParamSpec("silence_s", 10.0, "log-distance profiles with a sensitivity floor: report a beacon in /diagnostics "
                                 "(silent_beacons) once it has gone unheard this many seconds where the poses say it "
                                 "should be heard (0: never)", minimum=0.0, maximum=86400.0),
    ParamSpec("particles", 2000, "tracking: particle count", minimum=10, maximum=1_000_000),
    ParamSpec("max_speed", 0.0, "tracking without odometry: the largest robot speed, floor units per second (0: "
                                "2 m/s on metre plans, 1/15 of the larger extent per second otherwise)", minimum=0.0),
    ParamSpec("model_path", "", "net: model.pt (empty: the layout's model field)"),
    ParamSpec("device", "cpu", "bayes, net: torch device (cpu, cuda, cuda:1)"),
    ParamSpec("seed", 0, "Seed of the sbl/knn calibration and of the particle filter", minimum=0,
              maximum=2 ** 31 - 1),
    ParamSpec("frame_id", "map", "Frame of the published poses (the floor plan frame)", read_only=True),
    ParamSpec("queue_size", 1000, "Pending RSS messages kept; beyond it the oldest is dropped", minimum=1,
              maximum=1_000_000, read_only=True),
    ParamSpec("diagnostics_period", 1.0, "Seconds between /diagnostics messages", minimum=0.05, maximum=3600.0,
              read_only=True),
)


class Queued(NamedTuple):
    msg: JointState
    received: float  # time.monotonic() at enqueue


# ---- the node --------------------------------------------------------------------------------------------------------
class LocalizerNode(Node):
    def __init__(self):
        super().__init__("localizer_node")
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        try:
            self._setup()
        except BaseException:
            self.destroy_node()
            raise

    def _setup(self) -> None:
        p = self.params = declare_parameters(self, PARAMS)
        self.config = EstimatorConfig.from_params(p)
        scene = load_scene(p["floorplan"], p["propagation"], p["layout"], scale=p["floorplan_scale"] or None,
                           receiver_z=p["receiver_z"] if p["receiver_z"] >= 0 else None,
                           sources=("parameter floorplan", "parameter propagation", "parameter layout"))
        self.base_scene = scene
        self.warn = ThrottledWarning(self.get_logger())
        self.stats = Statistics()
        self.queue = PendingQueue(p["queue_size"])
        self.odometry = OdometryBuffer()
        self.active: StreamLocalizer | None = None  # swapped whole: the worker reads it once a batch
        self._last_counts = (0, 0)  # (received, dropped) at the previous diagnostics
        self.build_error = ""
        self.layouts_received = 0
        self.layouts_rejected: Counter = Counter()  # by cause: oversize, unparsable, invalid
        self.layout_error = ""  # why the newest layout message was rejected ("" once one is accepted)
        self._held: deque = deque(maxlen=p["queue_size"])  # readings waiting for the estimator being built
        # Latest build wanted, not yet started: a scene, or a layout message's text to parse first.
        self._request: tuple[Scene | str, EstimatorConfig] | None = None
        self._building: tuple[Scene | str, EstimatorConfig, ReadingSchema | object] | None = None
        self._build_cond = threading.Condition()
        check_config(scene, self.config)

        # Topics first, then the first build: discovery runs in DDS's own threads meanwhile, and readings that
        # arrive wait in the subscription's history until the executor spins (first pose sooner after start).
        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, "pose", stream_qos(p["queue_size"]))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", stream_qos(10))
        self.create_subscription(JointState, "rss", self.on_rss, stream_qos(p["queue_size"]))
        self.create_subscription(String, "layout", self.on_layout, latched_qos())
        self.create_subscription(Odometry, "odom", self.on_odom, stream_qos(50))
        self.add_on_set_parameters_callback(self.check_parameters)
        self.add_post_set_parameters_callback(self.on_parameters_set)
        self.create_timer(p["diagnostics_period"], self.publish_diagnostics)
        if scene.layout is not None:
            self._install(build_pipeline(scene, self.config, background=True))  # at start: a bad configuration exits 2
        for target, name in ((self._work, "localizer-worker"), (self._build_loop, "localizer-builder")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        plan = scene.plan
        where = (f"{scene.layout.count} beacons, RSS length {scene.rss_length}" if scene.layout is not None
                 else "waiting for a layout on 'layout'")
        self.get_logger().info(f"{self.config.describe()} on {plan.name} {plan.width:g} x {plan.height:g} "
                               f"{plan.units}, profile {scene.profile.name} ({scene.profile.kind}), {where}, "
                               f"window {p['window']:g} s")

    def on_stop(self) -> None:
        """Call by run_node after the stop signal, before destroy: the last /diagnostics, with the final counts."""
        self.publish_diagnostics(final=True)

    def destroy_node(self):
        self._stop.set()
        if hasattr(self, "queue"):
            self.queue.wake()
        if hasattr(self, "_build_cond"):
            with self._build_cond:
                self._build_cond.notify_all()
        # One bound for both threads, not one each: a batch or a build in progress is abandoned (they are daemon
        # threads, publish nothing once the context is down, and the process exits right after).
        deadline = time.monotonic() + STOP_JOIN_S
        for thread in self._threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))
        return super().destroy_node()

    # ---- callbacks (executor thread): quick ----
    def on_rss(self, msg: JointState) -> None:
        self.queue.put(Queued(msg, time.monotonic()))

    def on_odom(self, msg: Odometry) -> None:
        pose = pose_from_msg(msg)
        if all(math.isfinite(v) for v in (pose.x, pose.y, pose.yaw)):
            self.odometry.add(stamp_ns(msg.header.stamp), pose.x, pose.y, pose.yaw)

    def on_layout(self, msg: String) -> None:
        """
        Check a layout message's size and hand it to the builder thread.

        Executor thread: only the size check; parsing and validation run on the builder thread (a big layout
        must not stall the readings), the newest text replacing one not yet started.
        """
        self.layouts_received += 1
        if len(msg.data) > MAX_LAYOUT_BYTES:
            self._reject_layout("oversize", f"{len(msg.data):,} bytes exceed a layout's budget of "
                                            f"{MAX_LAYOUT_BYTES:,}")
            return
        self._request_build(msg.data, self.config)

    def _reject_layout(self, cause: str, reason: str) -> None:
        self.layouts_rejected[cause] += 1
        self.layout_error = reason
        self.warn("layout", f"dropped a layout message ({cause}): {reason}")

    def _parse_layout(self, text: str, config: EstimatorConfig) -> Scene | None:
        """Builder thread: the scene of a layout message, or None (rejected, counted by cause)."""
        try:
            layout: Layout = layout_from_msg(String(data=text))
        except Exception as exc:  # noqa: BLE001 - ConfigError, or anything a crafted text finds: never the builder
            self._reject_layout("unparsable", str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            return None
        try:
            scene = self.base_scene.with_layout(layout)
            check_config(scene, config)
        except Exception as exc:  # noqa: BLE001 - as above
            self._reject_layout("invalid", str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            return None
        self.layout_error = ""
        self.get_logger().info(f"new layout: {layout.count} beacons, RSS length {scene.rss_length}; building "
                               f"{config.describe()}")
        return scene

    def check_parameters(self, params) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in ESTIMATOR_PARAMS}
        if changes:
            try:
                check_config(self._current_scene(), replace(self.config, **changes))
            except (ConfigError, TypeError) as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def on_parameters_set(self, params) -> None:
        for p in params:
            if p.name in STREAM_PARAMS:
                self.params[p.name] = float(p.value)
        if any(p.name in STREAM_PARAMS for p in params) and self.active is not None:
            self._install(self.active.pipeline)  # a new window / rate: same estimator, the stream starts afresh
        changes = {p.name: p.value for p in params if p.name in ESTIMATOR_PARAMS}
        if not changes:
            return
        self.config = replace(self.config, **changes)
        self.get_logger().info(f"parameters {', '.join(sorted(changes))} changed: building {self.config.describe()}")
        with self._build_cond:  # a layout message not parsed yet is the newest layout: build that one
            text = next((w[0] for w in (self._request, self._building) if w is not None and isinstance(w[0], str)),
                        None)
        if text is not None:
            self._request_build(text, self.config)
            return
        scene = self._current_scene()
        if scene.layout is not None:
            self._request_build(scene, self.config)

    # ---- building (builder thread) ----
    def _current_scene(self) -> Scene:
        """
        Return the scene of the newest layout: being built, else serving, else the base (no layout yet).

        A layout message not parsed yet does not count (its scene is not known).
        """
        with self._build_cond:
            wanted = [w for w in (self._request, self._building) if w is not None and isinstance(w[0], Scene)]
        if wanted:
            return wanted[0][0]
        active = self.active
        return active.pipeline.scene if active is not None else self.base_scene

    def _request_build(self, scene: Scene | str, config: EstimatorConfig) -> None:
        with self._build_cond:
            self._request = (scene, config)  # replaces a request not started yet: only the newest is built
            self._build_cond.notify_all()

    def _pending_schema(self) -> ReadingSchema | None:
        """How the readings of the scene being built (or about to be) are named, when it is another layout."""
        with self._build_cond:
            building, request = self._building, self._request
        if building is not None:
            return building[2]
        if request is not None:
            return UNPARSED if isinstance(request[0], str) else ReadingSchema.for_scene(request[0])
        return None

    def _build_loop(self) -> None:
        while not self._stop.is_set():
            with self._build_cond:
                while self._request is None and not self._stop.is_set():
                    self._build_cond.wait(0.5)
                if self._stop.is_set():
                    return
                scene, config = self._request
                self._request = None
                if isinstance(scene, str):  # a layout message's text
                    self._building = (scene, config, UNPARSED)
            if isinstance(scene, str):
                scene = self._parse_layout(scene, config)
                with self._build_cond:
                    self._building = None if scene is None else (scene, config, ReadingSchema.for_scene(scene))
                if scene is None:
                    self.queue.wake()  # readings held for it go to the current estimator
                    continue
            else:
                with self._build_cond:
                    self._building = (scene, config, ReadingSchema.for_scene(scene))
            try:
                pipeline = build_pipeline(scene, config, background=True)
            except Exception as exc:  # noqa: BLE001 - a failed build must not kill the builder: keep serving
                self.build_error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                active = self.active
                self.get_logger().error(f"could not build {config.describe()}: {self.build_error}; still serving "
                                        f"{active.pipeline.config.describe() if active else 'nothing'}")
            else:
                self.build_error = ""
                self._install(pipeline)
                self.get_logger().info(f"now serving {config.describe()} for {scene.layout.count} beacons "
                                       f"(built in {pipeline.build_seconds:.2f} s)")
            with self._build_cond:
                self._building = None
            self.queue.wake()  # held readings can go now

    def _install(self, pipeline: Pipeline) -> None:
        self.active = StreamLocalizer(pipeline, self.odometry, window_s=self.params["window"],
                                      publish_rate=self.params["publish_rate"], silence_s=self.params["silence_s"])

    # ---- processing (worker thread) ----
    def _work(self) -> None:
        while not self._stop.is_set():
            readings = self.queue.take_all(timeout=0.1)
            active = self.active
            pending = self._pending_schema()
            if self._held and pending is None:
                readings = list(self._held) + readings  # the build they waited for is done (or gave up)
                self._held.clear()
            if not readings:
                continue
            try:
                self._process(readings, active, pending)
            except Exception as exc:  # noqa: BLE001 - one bad batch must not stop the node
                if not self.context.ok():
                    return  # Ctrl-C shut the context down before destroy_node stopped this thread
                with self.stats.lock:
                    self.stats.failed += len(readings)
                self.warn("estimate", f"estimation failed on a batch of {len(readings)}: {exc}")

    def _fits(self, schema: ReadingSchema | None, names, values) -> bool:
        """
        Check whether the message has usable entries under ``schema``.

        UNPARSED: a layout being parsed, which may fit.
        """
        if schema is None:
            return False
        if schema is UNPARSED:
            return True
        try:
            return schema.parse(names, values).present > 0
        except MalformedMessage:
            return False

    def _process(self, readings: list[Queued], stream: StreamLocalizer | None, pending: ReadingSchema | None
                 ) -> None:
        incoming = []
        for reading in readings:
            names, values = rss_entries(reading.msg)
            current = stream.schema if stream is not None else None
            if pending is not None and not self._fits(current, names, values) and self._fits(pending, names, values):
                self._held.append(reading)  # fits the estimator being built
            elif stream is None:
                with self.stats.lock:
                    self.stats.no_layout += 1
                self.warn("no_layout", "dropped RSS: no layout yet (set the layout parameter or publish on "
                                       "'layout')")
            else:
                incoming.append(Incoming(names, values, stamp_ns(reading.msg.header.stamp), reading.received))
        if not incoming:
            return
        outputs = stream.process(incoming)
        dropped = dict(stream.counts)
        stream.counts.clear()
        if dropped:
            causes = ", ".join(f"{cause} {n}" for cause, n in sorted(dropped.items()))
            self.warn("dropped", f"dropped RSS entries or messages ({causes}): {stream.last_error}")
        frame = self.params["frame_id"]
        now_ns = self.get_clock().now().nanoseconds
        done = time.monotonic()
        plan = stream.pipeline.scene.plan
        for out in outputs:
            sec, nanosec = divmod(out.stamp_ns, 1_000_000_000)
            stamp = Time(sec=int(sec), nanosec=int(nanosec))
            x, y = plan.to_map(out.position)  # estimators work in the plan frame; the pose is in the map frame
            self.pose_pub.publish(pose_with_covariance(x, y, 0.0, out.covariance, stamp, frame))
        with self.stats.lock:
            s = self.stats
            s.dropped.update(dropped)
            if outputs:
                s.published += len(outputs)
                s.batches += 1
                s.batch_sizes.append(len(outputs))
                s.stamp_ms.extend((now_ns - o.stamp_ns) * 1e-6 for o in outputs)
                s.receive_ms.extend((done - o.received) * 1e3 for o in outputs)

    # ---- diagnostics (executor thread) ----
    def publish_diagnostics(self, final: bool = False) -> None:
        """Publish the periodic status; ``final``: the last one, at a stop ("stopped ...")."""
        w = self.stats.take_window()
        s = self.stats
        active = self.active
        pipeline = active.pipeline if active is not None else None
        received, dropped = self.queue.received, self.queue.dropped
        window_received = received - self._last_counts[0]
        level, message = DiagnosticStatus.OK, "localizing"
        if pipeline is None:
            level, message = DiagnosticStatus.WARN, "waiting for a layout"
        elif self.build_error:
            level, message = DiagnosticStatus.WARN, f"last build failed: {self.build_error}"
        elif self.layout_error:
            level, message = DiagnosticStatus.WARN, f"rejected the last layout: {self.layout_error}"
        elif dropped > self._last_counts[1]:
            level, message = DiagnosticStatus.WARN, "falling behind: queue overflow dropped RSS messages"
        dead = getattr(pipeline.estimator, "dead_id", "") if pipeline else ""
        rebuild_error = getattr(pipeline.estimator, "rebuild_error", "") if pipeline else ""
        if rebuild_error and level == DiagnosticStatus.OK:
            level, message = DiagnosticStatus.WARN, rebuild_error
        silence = active.silence if active is not None else None
        silent = ",".join(silence.silent()) if silence is not None else ""
        if silent and level == DiagnosticStatus.OK:
            level, message = DiagnosticStatus.WARN, f"not heard where they should be: {silent}"
        if dead and level == DiagnosticStatus.OK:
            level, message = DiagnosticStatus.WARN, (f"beacon {dead} reads as dead: serving the layout without it"
                                                     if "," not in dead else
                                                     f"beacons {dead} read as dead: serving the layout without them")
        self._last_counts = (received, dropped)
        if final:
            message = f"stopped ({message})"

        def stat(values: list[float], fn) -> str:
            return f"{fn(values):.3f}" if values else "nan"

        with s.lock:
            causes = dict(s.dropped)
        values = {
            "method": pipeline.config.method if pipeline else "",
            "tracking": str(bool(pipeline and pipeline.tracker is not None)).lower(),
            "requested_method": self.config.describe(),
            "beacons": pipeline.scene.layout.count if pipeline else 0,
            "rss_length": pipeline.input_length if pipeline else 0,
            "window_s": f"{self.params['window']:g}",
            "publish_rate_hz": f"{self.params['publish_rate']:g}",
            "rebuilding": str(self._pending_schema() is not None).lower(),
            "build_seconds": f"{pipeline.build_seconds:.3f}" if pipeline else "nan",
            "input_rate_hz": f"{window_received / w['span']:.2f}",
            "pose_rate_hz": f"{sum(w['batch_sizes']) / w['span']:.2f}",
            "latency_stamp_ms_mean": stat(w["stamp_ms"], np.mean),
            "latency_stamp_ms_max": stat(w["stamp_ms"], np.max),
            "latency_receive_ms_mean": stat(w["receive_ms"], np.mean),
            "latency_receive_ms_p50": stat(w["receive_ms"], np.median),
            "latency_receive_ms_max": stat(w["receive_ms"], np.max),
            "batch_mean": stat(w["batch_sizes"], np.mean),
            "batch_max": stat(w["batch_sizes"], np.max),
            "received": received, "published": s.published, "dropped": dropped,
            "malformed": causes.get("malformed", 0) + causes.get("no_entries", 0),
            "dropped_entries": sum(causes.get(c, 0) for c in DROP_CAUSES),
            **{f"dropped_{cause}": causes.get(cause, 0) for cause in DROP_CAUSES},
            "dropped_stale": causes.get("stale", 0),
            "dropped_partial_unsupported": causes.get("partial_unsupported", 0),
            "no_layout": s.no_layout, "failed": s.failed, "batches": s.batches, "queue": len(self.queue),
            "queue_peak": self.queue.peak, "held": len(self._held), "build_error": self.build_error,
            "layouts_received": self.layouts_received, "layouts_rejected": sum(self.layouts_rejected.values()),
            **{f"layouts_rejected_{c}": self.layouts_rejected[c] for c in LAYOUT_REJECT_CAUSES},
            "layout_error": self.layout_error,
            "dead_beacon": dead,
            "silent_beacons": silent,
        }
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: localization", message=message,
                                  hardware_id=self.get_fully_qualified_name(),
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        msg = DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()), status=[status])
        self.diag_pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    ensure_ros_environment()
    torch.set_num_threads(1)  # small batches: intra-op threads add latency and fight the executor for the cores
    return run_node(LocalizerNode, args, program="localizer_node")


if __name__ == "__main__":
    run_entry_point(__name__)
