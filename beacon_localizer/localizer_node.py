"""``localizer_node``: live localization. Turns each RSS message into a pose with covariance.

Topics (QoS)
  in  ``rss`` (sensor_msgs/JointState)        RELIABLE + VOLATILE, KEEP_LAST ``queue_size`` (best-effort publishers
                                              match too). ``position`` = the reading, one entry per channel / beacon
  in  ``layout`` (std_msgs/String)            RELIABLE + TRANSIENT_LOCAL, depth 1: a layout YAML; swapped in live
  in  ``odom`` (nav_msgs/Odometry)            RELIABLE + VOLATILE, depth 50; only with ``tracking`` (motion model)
  out ``pose`` (PoseWithCovarianceStamped)    RELIABLE + VOLATILE, depth ``queue_size``; frame ``frame_id``, stamp =
                                              the stamp of the RSS message it came from
  out ``/diagnostics`` (DiagnosticArray)      RELIABLE + VOLATILE, depth 10, every ``diagnostics_period`` s

Pose covariance (row-major 6 x 6 over x, y, z, roll, pitch, yaw): the estimator's 2 x 2 covariance in the x/y block,
``UNOBSERVED_VARIANCE`` = 1e6 on the z, roll, pitch and yaw diagonal (not estimated: robot_localization and Nav2
then ignore them), zero elsewhere. The orientation is the identity quaternion.

Processing: the ``rss`` callback only enqueues the message (a bounded deque of ``queue_size``; when full the oldest
is dropped and counted). A worker thread takes everything pending, drops malformed readings (wrong length for the
layout, NaN / inf, empty; counted, throttled warning) and estimates the rest in one ``estimate`` call (``tracking``:
one particle-filter step per message, in order). A new layout (topic) or a changed method / option (parameters) is
built by a builder thread while the current estimator keeps serving, then swapped in atomically; readings that fit
the estimator being built (a new RSS length) wait for it instead of counting as malformed.

Scene: ``floorplan``, ``propagation``, ``layout`` as for ``field_node`` (the layout's references, then ``office`` and
``nbp_metric`` / ``nbp_paper``), except that an empty ``layout`` means: wait for the ``layout`` topic.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.field_node import resolve_scene
from beacon_sim.layout import Layout
from beacon_sim.ros_env import ensure_ros_environment
from beacon_sim.ros_interface import (ParamSpec, ThrottledWarning, declare_parameters, latched_qos, layout_from_msg,
                                      pose_from_msg, rss_from_msg, run_node, stream_qos)
from beacon_sim.scene import Scene

from .base import Estimate, Estimator, build_estimator, load_estimators
from .evaluation import estimator_options
from .tracking import ParticleFilter

from builtin_interfaces.msg import Time  # noqa: E402 - after ros_interface, which prepares the ROS environment
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rcl_interfaces.msg import SetParametersResult  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402

METHODS = ("net", "sbl", "lse", "knn", "bayes")
UNOBSERVED_VARIANCE = 1e6  # z, roll, pitch, yaw: not estimated from RSS
TRACK_RESET_S = 5.0  # a gap (or a backwards step) in RSS stamps longer than this restarts the particle filter
ODOM_MATCH_S = 0.5  # odometry older than this before an RSS stamp is not used for it
STOP_JOIN_S = 2.0  # destroy_node waits this long in all for the worker and builder threads

PARAMS = (
    ParamSpec("floorplan", "", "Floor plan: shipped name or file. Empty: the layout's reference, else 'office'",
              read_only=True),
    ParamSpec("floorplan_scale", 0.0, "Scale for NBP text maps (0: the format default 1/1000)", minimum=0.0,
              read_only=True),
    ParamSpec("layout", "", "Initial layout file or shipped name. Empty: wait for the 'layout' topic",
              read_only=True),
    ParamSpec("propagation", "", "Propagation profile: shipped name or file. Empty: the layout's reference, else "
                                 "nbp_metric (metre plans) / nbp_paper (NBP map units)", read_only=True),
    ParamSpec("method", "bayes", "Localizer (changing it rebuilds the estimator off the callback thread)",
              choices=METHODS),
    ParamSpec("tracking", False, "Wrap the estimator (bayes) in the particle filter, using odom when it comes"),
    ParamSpec("k", 4, "knn: neighbours", minimum=1, maximum=10000),
    ParamSpec("grid_step", 0.0, "sbl face-map cell, lse/bayes grid, knn survey spacing, floor units (0: the "
                                "method's default, 1/100 of the longer side; sbl 1/200)", minimum=0.0),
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
ESTIMATOR_PARAMS = ("method", "tracking", "k", "grid_step", "particles", "max_speed", "model_path", "device", "seed")


# ---- ROS-free core ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EstimatorConfig:
    """What the estimator is built from, besides the scene (the node's parameters of the same names)."""

    method: str = "bayes"
    tracking: bool = False
    k: int = 4
    grid_step: float = 0.0  # 0: the method's default
    particles: int = 2000
    max_speed: float = 0.0  # 0: see default_max_speed
    model_path: str = ""
    device: str = "cpu"
    seed: int = 0

    @classmethod
    def from_params(cls, params: dict) -> "EstimatorConfig":
        return cls(**{name: params[name] for name in ESTIMATOR_PARAMS})

    def options(self) -> dict:
        return estimator_options(self.method, k=self.k, grid_step=self.grid_step or None,
                                 model_path=self.model_path or None, device=self.device, seed=self.seed)

    def describe(self) -> str:
        return f"{self.method}{' + particle filter' if self.tracking else ''}"


def check_config(scene: Scene, config: EstimatorConfig) -> None:
    """Cheap compatibility checks, so a parameter change that cannot work is refused at once (ConfigError)."""
    estimators = load_estimators()
    if config.method not in estimators:
        raise ConfigError("parameter method", None, f"{config.method!r} is not available "
                                                    f"(have: {', '.join(sorted(estimators))})")
    if config.method == "lse" and scene.profile.kind != "log_distance":
        raise ConfigError("parameter method", None, f"lse needs a log_distance profile, {scene.profile.name} is "
                                                    f"{scene.profile.kind} (use bayes, knn or sbl)")
    if config.tracking and not hasattr(estimators[config.method], "log_likelihood_at"):
        raise ConfigError("parameter tracking", None, f"the particle filter needs a likelihood-based method "
                                                      f"(bayes), not {config.method}")


def default_max_speed(scene: Scene) -> float:
    """Twice field_node's default trajectory speed: 2 m/s on metre plans, 1/15 of the larger extent per second."""
    plan = scene.plan
    return 2.0 if plan.units == "m" else max(plan.width, plan.height) / 15.0


@dataclass(frozen=True)
class Pipeline:
    """One built estimator (optionally inside a particle filter) for one scene: swapped as a whole."""

    scene: Scene
    config: EstimatorConfig
    estimator: Estimator
    tracker: ParticleFilter | None
    build_seconds: float

    @property
    def input_length(self) -> int:
        return self.estimator.input_length


def build_pipeline(scene: Scene, config: EstimatorConfig) -> Pipeline:
    """Build the estimator (the slow part: grids, face maps, surveys, model loading). ConfigError when it cannot."""
    check_config(scene, config)
    start = time.perf_counter()
    estimator = build_estimator(config.method, scene, **config.options())
    tracker = None
    if config.tracking:
        tracker = ParticleFilter(estimator, particles=config.particles, seed=config.seed,
                                 max_speed=config.max_speed or default_max_speed(scene))
    return Pipeline(scene, config, estimator, tracker, time.perf_counter() - start)


class Reading(NamedTuple):
    msg: JointState
    received: float  # time.monotonic() at enqueue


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


class OdometryBuffer:
    """Recent odometry poses (stamp ns, x, y, yaw); the motion between two RSS stamps in the robot frame."""

    def __init__(self, size: int = 500):
        self.poses: deque = deque(maxlen=size)

    def add(self, stamp_ns: int, x: float, y: float, yaw: float) -> None:
        self.poses.append((stamp_ns, x, y, yaw))

    def at(self, stamp_ns: int) -> tuple[float, float, float] | None:
        """The latest pose stamped at or before ``stamp_ns`` (within ODOM_MATCH_S), else None."""
        best = None
        for s, x, y, yaw in reversed(list(self.poses)):
            if s <= stamp_ns:
                best = (x, y, yaw) if stamp_ns - s <= ODOM_MATCH_S * 1e9 else None
                break
        return best

    @staticmethod
    def motion(before: tuple[float, float, float], after: tuple[float, float, float]) -> np.ndarray:
        """(dx, dy, dtheta) from ``before`` to ``after`` in the robot frame of ``before``."""
        c, s = math.cos(before[2]), math.sin(before[2])
        dx, dy = after[0] - before[0], after[1] - before[1]
        dth = (after[2] - before[2] + math.pi) % (2 * math.pi) - math.pi
        return np.array([c * dx + s * dy, -s * dx + c * dy, dth])


class Track:
    """Sequential particle-filter steps over stamped readings: dt from the stamps, odometry between them."""

    def __init__(self, tracker: ParticleFilter, odometry: OdometryBuffer):
        self.tracker = tracker
        self.odometry = odometry
        self.last_stamp: int | None = None
        self.last_odom: tuple[float, float, float] | None = None

    def step(self, rss: np.ndarray, stamp_ns: int) -> Estimate:
        dt = None if self.last_stamp is None else (stamp_ns - self.last_stamp) * 1e-9
        odom = self.odometry.at(stamp_ns)
        if dt is None or dt < 0 or dt > TRACK_RESET_S:
            self.tracker.reset()
            dt = 0.0
        motion = None
        if odom is not None and self.last_odom is not None:
            motion = OdometryBuffer.motion(self.last_odom, odom)
        self.last_stamp, self.last_odom = stamp_ns, odom
        return self.tracker.step(rss, dt, motion)


class Statistics:
    """Counters and a window of latencies for the diagnostics, shared by the worker and the timer."""

    def __init__(self):
        self.lock = threading.Lock()
        self.published = self.malformed = self.no_layout = self.failed = self.batches = 0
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


def pose_message(x: float, y: float, covariance: np.ndarray, stamp: Time, frame_id: str
                 ) -> PoseWithCovarianceStamped:
    """Planar pose: (x, y, 0), identity orientation; covariance as in the module docstring."""
    msg = PoseWithCovarianceStamped(header=Header(stamp=stamp, frame_id=frame_id))
    msg.pose.pose.position.x = float(x)
    msg.pose.pose.position.y = float(y)
    cov = [0.0] * 36
    cov[0], cov[1], cov[6], cov[7] = (float(v) for v in np.asarray(covariance).reshape(4))
    cov[14] = cov[21] = cov[28] = cov[35] = UNOBSERVED_VARIANCE
    msg.pose.covariance = cov
    return msg


# ---- the node ----------------------------------------------------------------------------------------------------------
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
        scene = resolve_scene(p["floorplan"], p["propagation"], p["layout"], p["floorplan_scale"])
        if not p["layout"]:
            scene = Scene(scene.plan, scene.profile, None)  # resolve_scene's default grid is field_node's business
        self.base_scene = scene
        self.warn = ThrottledWarning(self.get_logger())
        self.stats = Statistics()
        self.queue = PendingQueue(p["queue_size"])
        self.odometry = OdometryBuffer()
        self.active: tuple[Pipeline, Track | None] | None = None  # swapped whole: the worker reads it once a batch
        self._last_counts = (0, 0)  # (received, dropped) at the previous diagnostics
        self.build_error = ""
        self._held: deque = deque(maxlen=p["queue_size"])  # readings waiting for the estimator being built
        self._request: tuple[Scene, EstimatorConfig] | None = None  # latest build wanted, not yet started
        self._building: tuple[Scene, EstimatorConfig] | None = None
        self._build_cond = threading.Condition()
        check_config(scene, self.config)
        if scene.layout is not None:
            self._install(build_pipeline(scene, self.config))  # at start: a bad configuration exits 2

        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, "pose", stream_qos(p["queue_size"]))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", stream_qos(10))
        self.create_subscription(JointState, "rss", self.on_rss, stream_qos(p["queue_size"]))
        self.create_subscription(String, "layout", self.on_layout, latched_qos())
        self.create_subscription(Odometry, "odom", self.on_odom, stream_qos(50))
        self.add_on_set_parameters_callback(self.check_parameters)
        self.add_post_set_parameters_callback(self.on_parameters_set)
        self.create_timer(p["diagnostics_period"], self.publish_diagnostics)
        for target, name in ((self._work, "localizer-worker"), (self._build_loop, "localizer-builder")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        plan = scene.plan
        where = (f"{scene.layout.count} beacons, RSS length {scene.rss_length}" if scene.layout is not None
                 else "waiting for a layout on 'layout'")
        self.get_logger().info(f"{self.config.describe()} on {plan.name} {plan.width:g} x {plan.height:g} "
                               f"{plan.units}, profile {scene.profile.name} ({scene.profile.kind}), {where}")

    def destroy_node(self):
        self._stop.set()
        if hasattr(self, "queue"):
            self.queue.wake()
        if hasattr(self, "_build_cond"):
            with self._build_cond:
                self._build_cond.notify_all()
        # One bound for both threads, not one each: a batch or a build in progress is abandoned (they are daemon
        # threads and publish nothing once the context is down), and a stop under CPU load stays well inside the
        # launcher's grace period.
        deadline = time.monotonic() + STOP_JOIN_S
        for thread in self._threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))
        return super().destroy_node()

    # ---- callbacks (executor thread): quick ----
    def on_rss(self, msg: JointState) -> None:
        self.queue.put(Reading(msg, time.monotonic()))

    def on_odom(self, msg: Odometry) -> None:
        pose = pose_from_msg(msg)
        if all(math.isfinite(v) for v in (pose.x, pose.y, pose.yaw)):
            stamp = msg.header.stamp
            self.odometry.add(stamp.sec * 1_000_000_000 + stamp.nanosec, pose.x, pose.y, pose.yaw)

    def on_layout(self, msg: String) -> None:
        try:
            layout: Layout = layout_from_msg(msg)
            scene = self.base_scene.with_layout(layout)
            check_config(scene, self.config)
        except ConfigError as exc:
            self.warn("layout", f"dropped a bad layout message: {exc}")
            return
        self.get_logger().info(f"new layout: {layout.count} beacons, RSS length {scene.rss_length}; building "
                               f"{self.config.describe()}")
        self._request_build(scene, self.config)

    def check_parameters(self, params) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in ESTIMATOR_PARAMS}
        if changes:
            try:
                check_config(self._current_scene(), replace(self.config, **changes))
            except (ConfigError, TypeError) as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def on_parameters_set(self, params) -> None:
        changes = {p.name: p.value for p in params if p.name in ESTIMATOR_PARAMS}
        if not changes:
            return
        self.config = replace(self.config, **changes)
        scene = self._current_scene()
        self.get_logger().info(f"parameters {', '.join(sorted(changes))} changed: building {self.config.describe()}")
        if scene.layout is not None:
            self._request_build(scene, self.config)

    # ---- building (builder thread) ----
    def _current_scene(self) -> Scene:
        """The scene of the newest layout: being built, else serving, else the base (no layout yet)."""
        with self._build_cond:
            wanted = self._request or self._building
        if wanted is not None:
            return wanted[0]
        active = self.active
        return active[0].scene if active is not None else self.base_scene

    def _request_build(self, scene: Scene, config: EstimatorConfig) -> None:
        with self._build_cond:
            self._request = (scene, config)  # replaces a request not started yet: only the newest is built
            self._build_cond.notify_all()

    def _pending_length(self) -> int | None:
        with self._build_cond:
            wanted = self._request or self._building
        return None if wanted is None else wanted[0].rss_length

    def _build_loop(self) -> None:
        while not self._stop.is_set():
            with self._build_cond:
                while self._request is None and not self._stop.is_set():
                    self._build_cond.wait(0.5)
                if self._stop.is_set():
                    return
                self._building, self._request = self._request, None
            scene, config = self._building
            try:
                pipeline = build_pipeline(scene, config)
            except Exception as exc:  # noqa: BLE001 - a failed build must not kill the builder: keep serving
                self.build_error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                active = self.active
                self.get_logger().error(f"could not build {config.describe()}: {self.build_error}; still serving "
                                        f"{active[0].config.describe() if active else 'nothing'}")
            else:
                self.build_error = ""
                self._install(pipeline)
                self.get_logger().info(f"now serving {config.describe()} for {scene.layout.count} beacons "
                                       f"(built in {pipeline.build_seconds:.2f} s)")
            with self._build_cond:
                self._building = None
            self.queue.wake()  # held readings can go now

    def _install(self, pipeline: Pipeline) -> None:
        track = Track(pipeline.tracker, self.odometry) if pipeline.tracker is not None else None
        self.active = (pipeline, track)

    # ---- processing (worker thread) ----
    def _work(self) -> None:
        while not self._stop.is_set():
            readings = self.queue.take_all(timeout=0.1)
            active = self.active
            pending = self._pending_length()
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

    def _process(self, readings: list[Reading], active: tuple[Pipeline, Track | None] | None,
                 pending: int | None) -> None:
        pipeline, track = active if active is not None else (None, None)
        rows, kept = [], []
        for reading in readings:
            try:
                rss = rss_from_msg(reading.msg)
            except ValueError as exc:
                self._malformed(str(exc))
                continue
            if pipeline is not None and len(rss) == pipeline.input_length:
                try:
                    rows.append(pipeline.estimator.check_input(rss)[0])
                    kept.append(reading)
                except ValueError as exc:
                    self._malformed(str(exc))
            elif pending is not None and len(rss) == pending:
                self._held.append(reading)  # fits the estimator being built
            elif pipeline is None:
                with self.stats.lock:
                    self.stats.no_layout += 1
                self.warn("no_layout", "dropped RSS: no layout yet (set the layout parameter or publish on "
                                       "'layout')")
            else:
                self._malformed(f"RSS vector has {len(rss)} entries, the layout needs {pipeline.input_length}")
        if not rows:
            return
        batch = np.stack(rows)
        if track is not None:
            parts = [track.step(row, _stamp_ns(r.msg)) for row, r in zip(batch, kept)]
            estimate = Estimate(np.concatenate([e.position for e in parts]),
                                np.concatenate([e.covariance for e in parts]))
        else:
            estimate = pipeline.estimator.estimate(batch)
        frame = self.params["frame_id"]
        now_ns = self.get_clock().now().nanoseconds
        done = time.monotonic()
        for (x, y), cov, reading in zip(estimate.position, estimate.covariance, kept):
            self.pose_pub.publish(pose_message(x, y, cov, reading.msg.header.stamp, frame))
        with self.stats.lock:
            s = self.stats
            s.published += len(kept)
            s.batches += 1
            s.batch_sizes.append(len(kept))
            s.stamp_ms.extend((now_ns - _stamp_ns(r.msg)) * 1e-6 for r in kept)
            s.receive_ms.extend((done - r.received) * 1e3 for r in kept)

    def _malformed(self, reason: str) -> None:
        with self.stats.lock:
            self.stats.malformed += 1
        self.warn("malformed", f"dropped a malformed RSS message: {reason}")

    # ---- diagnostics (executor thread) ----
    def publish_diagnostics(self) -> None:
        w = self.stats.take_window()
        s = self.stats
        active = self.active
        pipeline = active[0] if active is not None else None
        received, dropped = self.queue.received, self.queue.dropped
        window_received = received - self._last_counts[0]
        level, message = DiagnosticStatus.OK, "localizing"
        if pipeline is None:
            level, message = DiagnosticStatus.WARN, "waiting for a layout"
        elif self.build_error:
            level, message = DiagnosticStatus.WARN, f"last build failed: {self.build_error}"
        elif dropped > self._last_counts[1]:
            level, message = DiagnosticStatus.WARN, "falling behind: queue overflow dropped RSS messages"
        self._last_counts = (received, dropped)

        def stat(values: list[float], fn) -> str:
            return f"{fn(values):.3f}" if values else "nan"

        values = {
            "method": pipeline.config.method if pipeline else "",
            "tracking": str(bool(pipeline and pipeline.tracker is not None)).lower(),
            "requested_method": self.config.describe(),
            "beacons": pipeline.scene.layout.count if pipeline else 0,
            "rss_length": pipeline.input_length if pipeline else 0,
            "rebuilding": str(self._pending_length() is not None).lower(),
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
            "received": received, "published": s.published, "dropped": dropped, "malformed": s.malformed,
            "no_layout": s.no_layout, "failed": s.failed, "batches": s.batches, "queue": len(self.queue), "queue_peak": self.queue.peak,
            "held": len(self._held), "build_error": self.build_error,
        }
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: localization", message=message,
                                  hardware_id=self.get_fully_qualified_name(),
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        now = self.get_clock().now().to_msg()
        self.diag_pub.publish(DiagnosticArray(header=Header(stamp=now), status=[status]))


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def main(args: list[str] | None = None) -> int:
    ensure_ros_environment()
    torch.set_num_threads(1)  # small batches: intra-op threads add latency and fight the executor for the cores
    return run_node(LocalizerNode, args, program="localizer_node")


if __name__ == "__main__":
    sys.exit(main())
