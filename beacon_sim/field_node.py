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
``field_node``: the simulated beacon field. Publishes what a robot's receiver would measure where the robot is.

Topics
  out ``rss`` (sensor_msgs/JointState)      noisy RSS readings at the true position, ``rate`` ticks per second:
                                            ``name`` = beacon ids (log-distance) or ``ch<i>``, packaged as
                                            ``publish_mode`` says (a vector per tick, a burst of one-reading
                                            messages, or one message per reading at its own jittered stamp)
  out ``ground_truth`` (PoseStamped)        the true pose, frame ``frame_id``, one per distinct RSS stamp (equal)
  out ``odom`` (nav_msgs/Odometry)          built-in trajectory only: odometry, child frame ``sensor_frame``
  out ``map`` (nav_msgs/OccupancyGrid)      the floor plan, walls and obstacles occupied (transient local)
  out ``markers`` (MarkerArray)             walls, obstacles, beacons coloured by channel (transient local)
  in  ``layout`` (std_msgs/String)          a new layout (YAML), swapped in live (RELIABLE + TRANSIENT_LOCAL)
  in  ``pose_topic`` (optional)             the robot pose from elsewhere, instead of the built-in trajectory

Scene: ``floorplan``, ``propagation``, ``layout`` as :func:`beacon_sim.scene.load_scene` resolves them (the layout's
references, then ``office`` and the paper's interference settings in the floor's units); without a layout, a
planner-free regular grid of beacons on candidate sites (:func:`beacon_sim.scene.default_layout`).

Reception (``detection``, ``detection_width_db``, ``publish_mode``, ``scan_jitter``, ``dead_beacons``,
``beacon_failure_rate``): how a real scanner delivers readings, see :mod:`beacon_sim.simulator`. The defaults are
an ideal receiver and one full vector per tick. :class:`~beacon_sim.simulator.FieldSimulator` holds everything but
the ROS plumbing; the same seed and tick times give the same numbers.
"""
from __future__ import annotations

import math

import torch

from .errors import ConfigError
from .ros_env import ensure_ros_environment, run_entry_point
from .ros_interface import (POSE_TYPES, ParamSpec, ThrottledWarning, declare_parameters,
                            latched_qos, layout_from_msg, occupancy_grid, odometry_msg, pose_from_msg, pose_stamped,
                            rss_to_msg, run_node, scene_markers, stream_qos)
from .scene import default_layout, load_scene
from .simulator import PUBLISH_MODES, FieldSimulator, ReceptionConfig
from .trajectory import TrajectoryConfig, plan_trajectory

from rclpy.duration import Duration  # noqa: E402 - after ros_interface, which prepares the ROS environment
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import OccupancyGrid, Odometry  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

PARAMS = (
    ParamSpec("floorplan", "", "Floor plan: shipped name or file (YAML or NBP text). Empty: the layout's reference, "
                               "else 'office'", read_only=True),
    ParamSpec("floorplan_scale", 0.0, "Scale for NBP text maps (0: the format default 1/1000)", minimum=0.0,
              read_only=True),
    ParamSpec("layout", "", "Initial layout file or shipped name. Empty: a regular grid on candidate sites. Later "
                            "layouts arrive on the 'layout' topic", read_only=True),
    ParamSpec("propagation", "", "Propagation profile: shipped name or file. Empty: the layout's reference, else "
                                 "nbp_metric (metre plans) / nbp_paper (NBP map units)", read_only=True),
    ParamSpec("rate", 10.0, "Measurements per second", minimum=0.01, maximum=1000.0),
    ParamSpec("seed", 0, "Seed of the measurement noise, the trajectory and the odometry noise", minimum=0,
              maximum=2 ** 31 - 1, read_only=True),
    ParamSpec("frame_id", "map", "Frame of the floor plan, ground truth, map and markers", read_only=True),
    ParamSpec("sensor_frame", "base_link", "Receiver frame: RSS frame_id and odometry child frame", read_only=True),
    ParamSpec("odom_frame", "odom", "Frame of the odometry pose (coincides with frame_id at start)", read_only=True),
    ParamSpec("pose_topic", "", "Robot pose topic; empty: the built-in trajectory", read_only=True),
    ParamSpec("pose_type", "odometry", "Message type on pose_topic", choices=tuple(POSE_TYPES), read_only=True),
    ParamSpec("speed", 0.0, "Trajectory speed, floor units per second (0: 1 m/s on metre plans, 1/30 of the larger "
                            "extent per second otherwise)", minimum=0.0, maximum=1000.0, read_only=True),
    ParamSpec("waypoints", 20, "Random trajectory goals visited in a loop", minimum=2, maximum=10000,
              read_only=True),
    ParamSpec("clearance", 0.0, "Distance the trajectory keeps from walls and obstacles (0: 0.5 % of the larger "
                                "extent)", minimum=0.0, read_only=True),
    ParamSpec("odom_noise", 0.0, "Std-dev of white noise on each odometry twist component (floor units/s, rad/s)",
              minimum=0.0, maximum=100.0, read_only=True),
    ParamSpec("map_resolution", 0.0, "OccupancyGrid cell size (0: 1/300 of the larger extent)", minimum=0.0,
              read_only=True),
    ParamSpec("receiver_z", -1.0, "Receiver height above the floor, floor units (< 0: the profile's receiver_z); "
                                  "matters for beacons with a height", read_only=True),
    ParamSpec("publish_mode", "vector", "vector: one message per tick; burst: one message per reading, all with the "
                                        "tick's stamp; per_beacon: one message per reading at its own time",
              choices=PUBLISH_MODES, read_only=True),
    ParamSpec("detection", 1.0, "Probability that a reading is delivered (well above the sensitivity floor)",
              minimum=0.0, maximum=1.0, read_only=True),
    ParamSpec("detection_width_db", 0.0, "log-distance: delivery falls as Phi((mean RSS - floor) / width) towards the "
                                         "sensitivity floor (0: no fall-off)", minimum=0.0, maximum=100.0,
              read_only=True),
    ParamSpec("scan_jitter", 0.01, "per_beacon: readings spread over this many seconds before the tick", minimum=0.0,
              maximum=60.0, read_only=True),
    ParamSpec("dead_beacons", "", "Ids of beacons that never transmit (comma separated)", read_only=True),
    ParamSpec("beacon_failure_rate", 0.0, "Failures per beacon per second: beacons die during the run (seeded)",
              minimum=0.0, maximum=1000.0, read_only=True),
)


# ---- the node --------------------------------------------------------------------------------------------------------
class FieldNode(Node):
    def __init__(self):
        super().__init__("field_node")
        try:
            self._setup()
        except BaseException:
            self.destroy_node()  # a half-built node left to interpreter exit can stall DDS teardown
            raise

    def _setup(self) -> None:
        p = self.params = declare_parameters(self, PARAMS)
        scene = load_scene(p["floorplan"], p["propagation"], p["layout"], scale=p["floorplan_scale"] or None,
                           receiver_z=p["receiver_z"] if p["receiver_z"] >= 0 else None,
                           sources=("parameter floorplan", "parameter propagation", "parameter layout"))
        if scene.layout is None:
            scene = scene.with_layout(default_layout(scene.plan, scene.profile))
        plan = scene.plan
        size = max(plan.width, plan.height)
        self.external_pose = bool(p["pose_topic"])
        trajectory = None
        if not self.external_pose:
            speed = p["speed"] or (1.0 if plan.units == "m" else size / 30.0)
            trajectory = plan_trajectory(plan, TrajectoryConfig(speed=speed, waypoints=p["waypoints"],
                                                                seed=p["seed"], clearance=p["clearance"] or None))
        try:
            reception = ReceptionConfig(detection=p["detection"], detection_width_db=p["detection_width_db"],
                                        publish_mode=p["publish_mode"], scan_jitter=p["scan_jitter"],
                                        dead=tuple(d.strip() for d in p["dead_beacons"].split(",") if d.strip()),
                                        failure_rate=p["beacon_failure_rate"])
            self.sim = FieldSimulator(scene, trajectory, seed=p["seed"], odom_noise=p["odom_noise"],
                                      reception=reception)
        except ConfigError as exc:
            raise ConfigError(f"parameter {exc.source}", exc.field, exc.message) from None
        self.dead_reported: set[str] = set()
        self.warn = ThrottledWarning(self.get_logger())
        self.latest_pose = None

        self.rss_pub = self.create_publisher(JointState, "rss", stream_qos())
        self.truth_pub = self.create_publisher(PoseStamped, "ground_truth", stream_qos())
        self.odom_pub = None if self.external_pose else self.create_publisher(Odometry, "odom", stream_qos())
        self.map_pub = self.create_publisher(OccupancyGrid, "map", latched_qos())
        self.markers_pub = self.create_publisher(MarkerArray, "markers", latched_qos())
        self.create_subscription(String, "layout", self.on_layout, latched_qos())
        if self.external_pose:
            # Best effort accepts reliable and best-effort publishers alike.
            self.create_subscription(POSE_TYPES[p["pose_type"]], p["pose_topic"], self.on_pose,
                                     QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))

        now = self.get_clock().now()
        self.start_time = now
        resolution = p["map_resolution"] or size / 300.0
        self.map_pub.publish(occupancy_grid(plan, resolution, now.to_msg(), p["frame_id"]))
        self.publish_markers()
        self.timer = self.create_timer(1.0 / p["rate"], self.on_tick)
        self.add_post_set_parameters_callback(self.on_parameters_set)

        source = f"pose from {p['pose_topic']} ({p['pose_type']})" if self.external_pose else (
            f"trajectory of {p['waypoints']} waypoints, loop {trajectory.length:.4g} at {trajectory.speed:.4g}/s")
        self.get_logger().info(
            f"{plan.name} {plan.width:g} x {plan.height:g} {plan.units}, profile {scene.profile.name} "
            f"({scene.profile.kind}), {scene.layout.count} beacons, RSS length {scene.rss_length}, {source}, "
            f"{p['rate']:g} Hz")

    # ---- callbacks ----
    def on_parameters_set(self, params) -> None:
        for param in params:
            if param.name == "rate":
                self.params["rate"] = float(param.value)
                self.timer.cancel()
                self.destroy_timer(self.timer)
                self.timer = self.create_timer(1.0 / self.params["rate"], self.on_tick)
                self.get_logger().info(f"rate now {self.params['rate']:g} Hz")

    def on_layout(self, msg: String) -> None:
        try:
            self.sim.set_layout(layout_from_msg(msg))
        except ConfigError as exc:
            self.warn("layout", f"dropped a bad layout message: {exc}")
            return
        scene = self.sim.scene
        self.dead_reported = set()
        self.get_logger().info(f"new layout: {scene.layout.count} beacons on {scene.layout.channels} channels, "
                               f"RSS length {scene.rss_length}")
        self.publish_markers()

    def on_pose(self, msg) -> None:
        pose = pose_from_msg(msg)
        if pose.frame_id not in ("", self.params["frame_id"]):
            self.warn("pose_frame", f"dropped a pose in frame {pose.frame_id!r} (expected "
                                    f"{self.params['frame_id']!r}; no tf here)")
        elif not all(math.isfinite(v) for v in (pose.x, pose.y, pose.yaw)):
            self.warn("pose_nan", "dropped a pose with NaN or inf")
        else:
            self.latest_pose = pose

    def on_tick(self) -> None:
        now = self.get_clock().now()
        t = (now - self.start_time).nanoseconds * 1e-9
        if self.external_pose:
            if self.latest_pose is None:
                self.warn("no_pose", f"no pose received on {self.params['pose_topic']} yet")
                return
            x, y = self.sim.scene.plan.from_map((self.latest_pose.x, self.latest_pose.y))
            tick = self.sim.tick(t, (x, y, self.latest_pose.yaw))
        else:
            tick = self.sim.tick(t)
        p = self.params
        self._report_deaths(t)
        labels = self.sim.entry_labels
        truth_stamps: set[int] = set()
        for scan in tick.scans:
            stamp = (now + Duration(nanoseconds=int(round(scan.offset * 1e9)))).to_msg()
            self.rss_pub.publish(rss_to_msg(scan.values, [labels[e] for e in scan.entries], stamp, p["sensor_frame"]))
            key = stamp.sec * 1_000_000_000 + stamp.nanosec
            if key not in truth_stamps:
                truth_stamps.add(key)
                x, y = self.sim.scene.plan.to_map(scan.position[:2])
                self.truth_pub.publish(pose_stamped(x, y, scan.yaw, stamp, p["frame_id"]))
        if self.odom_pub is not None:
            twist_var = (self.sim.odom_noise ** 2,) * 3
            self.odom_pub.publish(odometry_msg(*tick.odom_pose, tick.twist, now.to_msg(), p["odom_frame"],
                                               p["sensor_frame"], pose_variance=tick.odom_variance,
                                               twist_variance=twist_var))

    def _report_deaths(self, t: float) -> None:
        dead = set(self.sim.dead_at(t)) - self.dead_reported
        if dead:
            self.dead_reported |= dead
            self.get_logger().info(f"beacon(s) {', '.join(sorted(dead))} stopped transmitting at t = {t:.1f} s "
                                   f"({len(self.dead_reported)} of {self.sim.scene.layout.count} dead)")

    def publish_markers(self) -> None:
        scene = self.sim.scene
        self.markers_pub.publish(scene_markers(scene.plan, scene.layout, self.get_clock().now().to_msg(),
                                               self.params["frame_id"]))


def main(args: list[str] | None = None) -> int:
    ensure_ros_environment()
    torch.set_num_threads(1)  # one point per tick: threads only add start-up and contention
    return run_node(FieldNode, args, program="field_node")


if __name__ == "__main__":
    run_entry_point(__name__)
