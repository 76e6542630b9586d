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
ROS 2 glue every node shares: QoS profiles, message conversions, scene visualisation, parameters, ``main()``.

Wire conventions (decided for the whole suite):

* RSS: ``sensor_msgs/JointState`` on ``rss``; ``header.stamp`` = measurement time (equal to the stamp of the
  ``ground_truth`` pose of the same measurement), ``header.frame_id`` = receiver frame, ``name[i]`` = ``ch<i>``
  (interference channels) or ``b<i>`` (log-distance beacons), ``position[i]`` = the reading (linear power or dBm).
* Layout: ``std_msgs/String`` with the layout YAML on ``layout``, RELIABLE + TRANSIENT_LOCAL, depth 1.
* Poses: ``geometry_msgs/PoseWithCovarianceStamped`` on ``pose``, frame ``map``; planar (z = 0, yaw only).
"""
from __future__ import annotations

import array
import colorsys
import faulthandler
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from .errors import ConfigError
from .ros_env import ensure_ros_environment, init_ros, release_participant

ensure_ros_environment()  # before rclpy is imported: the wheels read these at import and init

import rclpy  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import (Point, Pose, PoseStamped, PoseWithCovarianceStamped, Quaternion,  # noqa: E402
                               Vector3)
from nav_msgs.msg import OccupancyGrid, Odometry  # noqa: E402
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,  # noqa: E402
                                SetParametersResult)
from rclpy.exceptions import ParameterException  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import ColorRGBA, Header, String  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from .floorplan import FloorPlan  # noqa: E402
from .occupancy import occupancy_cells  # noqa: E402
from .layout import Layout, layout_from_yaml  # noqa: E402
from .poses import UNOBSERVED_VARIANCE, pose_covariance  # noqa: E402


# ---- QoS ----------------------------------------------------------------------------------------------------------
def stream_qos(depth: int = 10) -> QoSProfile:
    """
    Return the QoS of the measurement streams (rss, ground_truth, odom, pose).

    The profile is RELIABLE + VOLATILE, so reliable and best-effort subscribers both match.
    """
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos(depth: int = 1) -> QoSProfile:
    """State a late joiner needs (layout, map, markers): RELIABLE + TRANSIENT_LOCAL."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


# ---- RSS <-> JointState --------------------------------------------------------------------------------------------
def rss_to_msg(values: np.ndarray, labels: Sequence[str], stamp: Time, frame_id: str) -> JointState:
    vals = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    if len(labels) != len(vals):
        raise ValueError(f"{len(vals)} RSS values but {len(labels)} labels")
    msg = JointState(header=Header(stamp=stamp, frame_id=frame_id), name=list(labels))
    msg.position = array.array("d", vals.tobytes())
    return msg


def rss_from_msg(msg: JointState) -> np.ndarray:
    """Return the reading as float64 (K,); raises ValueError when names and values disagree in length."""
    values = np.asarray(msg.position, dtype=np.float64)
    if msg.name and len(msg.name) != len(values):
        raise ValueError(f"RSS message has {len(msg.name)} names but {len(values)} values")
    return values


def rss_entries(msg: JointState) -> tuple[list[str], np.ndarray]:
    """(names, values float64) of an RSS message, unchecked: :class:`beacon_sim.readings.ReadingSchema` checks."""
    return list(msg.name), np.asarray(msg.position, dtype=np.float64)


def stamp_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


# ---- layout <-> String --------------------------------------------------------------------------------------------
def layout_to_msg(layout: Layout) -> String:
    return String(data=layout.to_yaml())


def layout_from_msg(msg: String, source: str = "layout message") -> Layout:
    """Parse (not validate: use ``Scene.with_layout`` / ``Layout.validate``); malformed text raises ConfigError."""
    return layout_from_yaml(msg.data, source)


# ---- poses ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanarPose:
    x: float
    y: float
    yaw: float
    stamp: Time
    frame_id: str


def yaw_to_quaternion(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def quaternion_to_yaw(q: Quaternion) -> float:
    """Yaw of a quaternion (rotation about z after roll/pitch; exact for planar poses)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def make_pose(x: float, y: float, yaw: float = 0.0) -> Pose:
    return Pose(position=Point(x=float(x), y=float(y), z=0.0), orientation=yaw_to_quaternion(float(yaw)))


def pose_stamped(x: float, y: float, yaw: float, stamp: Time, frame_id: str) -> PoseStamped:
    return PoseStamped(header=Header(stamp=stamp, frame_id=frame_id), pose=make_pose(x, y, yaw))


def pose_with_covariance(x: float, y: float, yaw: float, covariance_xy: np.ndarray, stamp: Time, frame_id: str,
                         *, yaw_variance: float = UNOBSERVED_VARIANCE) -> PoseWithCovarianceStamped:
    """
    Build a planar pose estimate with the suite's covariance convention.

    The convention is :func:`beacon_sim.poses.pose_covariance`.
    """
    msg = PoseWithCovarianceStamped(header=Header(stamp=stamp, frame_id=frame_id))
    msg.pose.pose = make_pose(x, y, yaw)
    msg.pose.covariance = array.array("d", pose_covariance(covariance_xy, yaw_variance=yaw_variance).tobytes())
    return msg


def odometry_msg(x: float, y: float, yaw: float, twist: Sequence[float], stamp: Time, frame_id: str,
                 child_frame_id: str, *, pose_variance: Sequence[float] = (0.0, 0.0, 0.0),
                 twist_variance: Sequence[float] = (0.0, 0.0, 0.0)) -> Odometry:
    """
    Build a planar odometry message.

    Pose in ``frame_id``, ``twist`` = (vx, vy, wz) in ``child_frame_id``; variances for (x, y, yaw) of the pose and
    (vx, vy, wz) of the twist.
    """
    msg = Odometry(header=Header(stamp=stamp, frame_id=frame_id), child_frame_id=child_frame_id)
    msg.pose.pose = make_pose(x, y, yaw)
    msg.pose.covariance = pose_covariance(np.diag(pose_variance[:2]), yaw_variance=pose_variance[2],
                                          planar_variance=0.0).tolist()
    vx, vy, wz = (float(v) for v in twist)
    msg.twist.twist.linear = Vector3(x=vx, y=vy, z=0.0)
    msg.twist.twist.angular = Vector3(x=0.0, y=0.0, z=wz)
    msg.twist.covariance = pose_covariance(np.diag(twist_variance[:2]), yaw_variance=twist_variance[2],
                                           planar_variance=0.0).tolist()
    return msg


POSE_TYPES = {"odometry": Odometry, "pose_stamped": PoseStamped, "pose_with_covariance": PoseWithCovarianceStamped}


def pose_from_msg(msg: Odometry | PoseStamped | PoseWithCovarianceStamped) -> PlanarPose:
    """x, y, yaw, stamp and frame of any of the three pose message types."""
    pose = msg.pose.pose if isinstance(msg, (Odometry, PoseWithCovarianceStamped)) else msg.pose
    return PlanarPose(pose.position.x, pose.position.y, quaternion_to_yaw(pose.orientation), msg.header.stamp,
                      msg.header.frame_id)


# ---- map and markers -----------------------------------------------------------------------------------------------
# The rasterisation is ROS-free (beacon_sim.occupancy); re-exported here for the nodes and existing callers.


def occupancy_grid(plan: FloorPlan, resolution: float, stamp: Time, frame_id: str) -> OccupancyGrid:
    """
    Return :func:`occupancy_cells` as an OccupancyGrid.

    ``info.origin`` is ``plan.origin``: the map-frame position of the plan's (0, 0) corner (a Nav2 map's origin,
    [0, 0] for the shipped plans), so the grid, the markers and every pose agree in the map frame.
    """
    cells = occupancy_cells(plan, resolution)
    msg = OccupancyGrid(header=Header(stamp=stamp, frame_id=frame_id))
    msg.info.map_load_time = stamp
    msg.info.resolution = float(resolution)
    msg.info.height, msg.info.width = (int(n) for n in cells.shape)
    msg.info.origin = make_pose(*plan.origin)
    msg.data = array.array("b", cells.tobytes())
    return msg


def channel_color(channel: int, alpha: float = 1.0) -> ColorRGBA:
    """Return a distinct saturated colour per channel (golden-ratio hue steps keep neighbouring channels apart)."""
    r, g, b = colorsys.hsv_to_rgb((channel * 0.6180339887) % 1.0, 0.85, 0.95)
    return ColorRGBA(r=r, g=g, b=b, a=alpha)


def beacon_marker_size(plan: FloorPlan, tx_power_db: np.ndarray) -> np.ndarray:
    """Marker diameter: 1.5 % of the larger extent at 0 dB, doubling every +10 dB (clipped to 1/4 .. 4 times)."""
    base = 0.015 * max(plan.width, plan.height)
    return base * np.clip(np.power(2.0, np.asarray(tx_power_db, dtype=float) / 10.0), 0.25, 4.0)


def scene_markers(plan: FloorPlan, layout: Layout | None, stamp: Time, frame_id: str) -> MarkerArray:
    """
    Build the markers of the scene.

    DELETEALL, then walls (grey lines), obstacle outlines (brown), one sphere + label per beacon (colour = channel,
    size = tx power). Sent whole on every layout change, so a swap never leaves stale beacons.
    """
    header = Header(stamp=stamp, frame_id=frame_id)
    size = max(plan.width, plan.height)
    out = [Marker(header=header, action=Marker.DELETEALL)]

    def lines(ns: str, segments: np.ndarray, color: ColorRGBA) -> Marker:
        # Plan-frame points; the marker's pose puts the plan's corner at its map-frame origin.
        m = Marker(header=header, ns=ns, id=0, type=Marker.LINE_LIST, action=Marker.ADD, pose=make_pose(*plan.origin),
                   color=color, scale=Vector3(x=0.004 * size, y=0.0, z=0.0))
        m.points = [Point(x=float(x), y=float(y), z=0.0) for x, y in segments.reshape(-1, 2)]
        return m

    if len(plan.walls):
        out.append(lines("walls", plan.walls, ColorRGBA(r=0.3, g=0.3, b=0.3, a=1.0)))
    if plan.obstacles:
        out.append(lines("obstacles", plan.segments[len(plan.walls):], ColorRGBA(r=0.55, g=0.35, b=0.15, a=1.0)))
    if layout is not None:
        diameters = beacon_marker_size(plan, layout.tx_power_db)
        ids = layout.beacon_ids
        at = plan.to_map(layout.in_plan_frame(plan).positions)
        for i, ((x, y), ch, d) in enumerate(zip(at, layout.channel, diameters)):
            out.append(Marker(header=header, ns="beacons", id=i, type=Marker.SPHERE, action=Marker.ADD,
                              pose=make_pose(x, y), scale=Vector3(x=float(d), y=float(d), z=float(d)),
                              color=channel_color(int(ch), 0.9)))
            out.append(Marker(header=header, ns="beacon_labels", id=i, type=Marker.TEXT_VIEW_FACING,
                              action=Marker.ADD, pose=make_pose(x + 0.6 * d, y + 0.6 * d),
                              scale=Vector3(x=0.0, y=0.0, z=0.02 * size), color=ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0),
                              text=f"{ids[i]} ch{int(ch)}"))
    return MarkerArray(markers=out)


# ---- throttled warnings ----------------------------------------------------------------------------------------------
class ThrottledWarning:
    """
    Log a recurring problem at most once per ``period_s`` per key, saying how many were suppressed in between.

    ``counts[key]`` is the total number of occurrences (report it in diagnostics). ``clock`` returns seconds.
    """

    def __init__(self, logger, period_s: float = 5.0, clock: Callable[[], float] = time.monotonic):
        self.logger = logger
        self.period_s = period_s
        self.clock = clock
        self.counts: dict[str, int] = {}
        self._last: dict[str, tuple[float, int]] = {}  # key -> (time logged, count then)

    def __call__(self, key: str, message: str) -> bool:
        total = self.counts[key] = self.counts.get(key, 0) + 1
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last[0] < self.period_s:
            return False
        skipped = total - 1 - (last[1] if last is not None else 0)
        self._last[key] = (now, total)
        suffix = f" ({skipped} more since the last report, {total} in all)" if skipped > 0 else ""
        self.logger.warning(f"{message}{suffix}")
        return True


# ---- parameters ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter. The type is the type of ``default`` (float parameters also take integers)."""

    name: str
    default: bool | int | float | str
    description: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False

    def descriptor(self) -> ParameterDescriptor:
        constraints = []
        if self.choices:
            constraints.append(f"one of: {', '.join(self.choices)}")
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=self.read_only,
                                additional_constraints="; ".join(constraints),
                                # A float parameter given as `-p rate:=10` arrives as an integer: accept it here and
                                # let check() coerce, instead of rclpy's type error.
                                dynamic_typing=isinstance(self.default, float))
        lo = -math.inf if self.minimum is None else self.minimum
        hi = math.inf if self.maximum is None else self.maximum
        if isinstance(self.default, float) and (self.minimum is not None or self.maximum is not None):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        elif isinstance(self.default, int) and not isinstance(self.default, bool) and (
                self.minimum is not None or self.maximum is not None):
            d.integer_range = [IntegerRange(from_value=int(max(lo, -2 ** 63)), to_value=int(min(hi, 2 ** 63 - 1)),
                                            step=1)]
        return d

    def check(self, value: Any) -> Any:
        """Return the value with the declared type, or raise ConfigError('parameter <name>: <reason>')."""
        src = f"parameter {self.name}"
        want = type(self.default)
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not want:
            kind = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}[want]
            raise ConfigError(src, None, f"expected {kind}, got {value!r}")
        if want is float and not math.isfinite(value):
            raise ConfigError(src, None, f"must be finite, got {value}")
        if self.minimum is not None and value < self.minimum:
            raise ConfigError(src, None, f"must be >= {self.minimum:g}, got {value!r}")
        if self.maximum is not None and value > self.maximum:
            raise ConfigError(src, None, f"must be <= {self.maximum:g}, got {value!r}")
        if self.choices is not None and value not in self.choices:
            raise ConfigError(src, None, f"must be one of {', '.join(self.choices)}, got {value!r}")
        return value


def declare_parameters(node, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """
    Declare every spec (overrides from --ros-args / params files apply) and return the checked values.

    Run-time updates are checked the same way: a bad value is refused with the reason (``ros2 param set`` shows it).
    Raises ConfigError naming the first bad parameter.
    """
    values = {}
    for spec in specs:
        full = spec.descriptor()
        # Declare with the type only, check with our own messages, then attach the ranges and read_only flag.
        loose = ParameterDescriptor(name=spec.name, description=spec.description,
                                    dynamic_typing=full.dynamic_typing)
        try:
            param = node.declare_parameter(spec.name, spec.default, loose)
        except ParameterException as exc:
            raise ConfigError(f"parameter {spec.name}", None, str(exc).splitlines()[0]) from None
        values[spec.name] = spec.check(param.value)
        full.type = param.type_.value
        node.set_descriptor(spec.name, full)
    by_name = {s.name: s for s in specs}

    def on_set(params) -> SetParametersResult:
        for p in params:
            if p.name in by_name:
                try:
                    by_name[p.name].check(p.value)
                except ConfigError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
    return values


# ---- main() ----------------------------------------------------------------------------------------------------------
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
STOP_POLL_S = 0.05  # the longest wait, per round, of the main thread for a signal and of the spinner for the flag
STOP_CALLBACK_S = 0.5  # how long a callback in progress may finish after a stop
# After on_stop, before the node goes: the middleware may still be sending its last messages (a publish returns
# before the datagram left; destroying the writer at once lost the last message in about 1 stop in 5).
STOP_LINGER_S = 0.2
# Node destruction and the context's shutdown (the middleware's teardown) may take this long; past it the process
# leaves without them, after printing every thread's stack (a fresh-clone CI once saw a node not exit in 30 s).
STOP_TEARDOWN_S = 2.0


def _abandon_teardown(program: str, status: int) -> None:
    print(f"{program}: the middleware's teardown did not finish in {STOP_TEARDOWN_S:g} s: leaving without it; "
          "its threads:", file=sys.stderr, flush=True)
    faulthandler.dump_traceback(all_threads=True)
    os._exit(status)  # not exit_process: a stuck thread may hold a logging lock


def run_node(factory: Callable[[], Any], args: list[str] | None = None, *, program: str = "node") -> int:
    """
    Init, build the node, spin until Ctrl-C / SIGTERM / shutdown, clean up. Returns the exit status.

    Bad configuration (ConfigError while building, or unusable --ros-args) prints one line on stderr and returns 2,
    without a traceback; a normal stop returns 0.

    The stop is ours, not rclpy's: its signal handler would shut the context down at once, so nothing could be
    published after Ctrl-C. Here SIGINT / SIGTERM only set a flag (the executor spins on a worker thread, the main
    thread waits for the flag); then the executor stops between callbacks (one in progress gets
    ``STOP_CALLBACK_S``), the node's ``on_stop()`` (if it has
    one) runs while the context is still up (last diagnostics, a final state), the middleware gets
    ``STOP_LINGER_S`` to send them (waiting for acknowledgements would take the writer's heartbeat period, 3 s
    measured), and only then is the node destroyed
    and the context shut down. A second signal during that cleanup is ignored; a signal while the node is still
    being built abandons the build. A teardown that hangs (the middleware's) ends the process after
    ``STOP_TEARDOWN_S``, with the stop's status.
    """
    ensure_ros_environment()
    try:
        init_ros(args)
    except Exception as exc:  # noqa: BLE001 - rcl reports unusable --ros-args as RCLError/RuntimeError
        print(f"{program}: command line: {str(exc).strip().splitlines()[0]}", file=sys.stderr)
        return 2
    stop, spinning = threading.Event(), threading.Event()
    # The handler only appends here: it runs on the main thread, which may be inside stop.wait() holding the
    # Event's own lock, and a stop.set() from the handler would then wait for that lock forever (a CI run's node
    # hung so, its stack: run_node -> Event.wait -> Condition._is_owned -> on_signal -> Event.set -> lock).
    signalled: list[int] = []

    def on_signal(signum, _frame) -> None:
        signalled.append(signum)
        if not spinning.is_set():  # still building the node: abandon the build now
            raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS}
    node = executor = None
    failure: list[BaseException] = []
    status = 0

    def spin() -> None:
        try:
            while not stop.is_set() and rclpy.ok():
                executor.spin_once(timeout_sec=STOP_POLL_S)
        except ExternalShutdownException:
            pass
        except BaseException as exc:  # noqa: BLE001 - re-raised on the main thread
            failure.append(exc)
        finally:
            stop.set()

    try:
        node = factory()
        release_participant()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        spinner = threading.Thread(target=spin, name="executor", daemon=True)
        spinner.start()
        spinning.set()
        while not signalled and not stop.wait(STOP_POLL_S):  # short waits: a signal is seen within one
            pass
        stop.set()  # the spinner's flag, set here and never from the handler
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
        spinner.join(timeout=STOP_CALLBACK_S)  # the callback in progress finishes; the spinner sees the flag
        if failure:
            raise failure[0]
        on_stop = getattr(node, "on_stop", None)
        if on_stop is not None and rclpy.ok():
            on_stop()
            time.sleep(STOP_LINGER_S)
    except ConfigError as exc:
        print(f"{program}: {exc}", file=sys.stderr)
        status = 2
    except KeyboardInterrupt:
        pass
    except BaseException:
        status = 1
        raise
    finally:
        watchdog = threading.Timer(STOP_TEARDOWN_S, _abandon_teardown, (program, status))
        watchdog.daemon = True
        watchdog.start()
        try:
            if executor is not None:
                executor.shutdown(timeout_sec=0.0)
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            watchdog.cancel()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return status
