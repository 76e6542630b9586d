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

"""beacon_sim.ros_interface: message conversions, map rasterisation, markers, throttling, parameter checks."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import floorplan_from_dict
from beacon_sim.layout import Layout
from beacon_sim.occupancy import OCCUPIED
from beacon_sim.readings import channel_labels
from beacon_sim.ros_interface import (ParamSpec, ThrottledWarning, beacon_marker_size, channel_color,
                                      declare_parameters, layout_from_msg, layout_to_msg, occupancy_cells,
                                      odometry_msg, pose_from_msg, pose_stamped, pose_with_covariance,
                                      quaternion_to_yaw, rss_entries, rss_from_msg, rss_to_msg, scene_markers,
                                      yaw_to_quaternion)
from builtin_interfaces.msg import Time
from rclpy.parameter import Parameter
from visualization_msgs.msg import Marker

from ros_helpers import Graph, ros_graph  # noqa: F401 - ros_graph: fixture

STAMP = Time(sec=12, nanosec=345)


@pytest.fixture(scope="module")
def room():
    """10 x 6 floor, one interior wall x = 4 (y 0..4), one 1 x 1 pillar at (7..8, 2..3)."""
    return floorplan_from_dict({
        "extent": {"width": 10, "height": 6},
        "walls": [[0, 0, 10, 0], [4, 0, 4, 4]],
        "obstacles": [{"polygon": [[7, 2], [8, 2], [8, 3], [7, 3]]}],
        "candidates": {"points": [[1, 1], [5, 5], [9, 1]]},
    }, "room.yaml")


def test_rss_round_trip_and_labels():
    values = np.array([1e-4, 0.25, 1.0])
    msg = rss_to_msg(values, channel_labels(3), STAMP, "base_link")
    assert list(msg.name) == ["ch0", "ch1", "ch2"] and msg.header.frame_id == "base_link"
    assert msg.header.stamp == STAMP and not msg.velocity and not msg.effort
    np.testing.assert_array_equal(rss_from_msg(msg), values)
    assert rss_entries(msg) == (["ch0", "ch1", "ch2"], pytest.approx(values))
    with pytest.raises(ValueError):
        rss_to_msg(values, ["ch0"], STAMP, "base_link")
    msg.name = ["a"]
    with pytest.raises(ValueError):
        rss_from_msg(msg)


def test_layout_round_trip(room):
    lay = Layout(np.array([[1.0, 1.0], [5.0, 5.0]]), np.array([0, 2]), np.array([0.0, -3.0]), channels=4,
                 floorplan="room.yaml", propagation="nbp_metric")
    back = layout_from_msg(layout_to_msg(lay))
    np.testing.assert_allclose(back.positions, lay.positions)
    assert back.channel.tolist() == [0, 2] and back.channels == 4 and back.propagation == "nbp_metric"
    from std_msgs.msg import String
    with pytest.raises(ConfigError, match="layout message"):
        layout_from_msg(String(data="beacons: ["))


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5, math.pi - 1e-9])
def test_yaw_quaternion_round_trip(yaw):
    q = yaw_to_quaternion(yaw)
    assert q.x == q.y == 0.0 and q.z ** 2 + q.w ** 2 == pytest.approx(1.0)
    assert math.remainder(quaternion_to_yaw(q) - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_pose_messages_carry_planar_covariance():
    cov = np.array([[0.04, 0.01], [0.01, 0.09]])
    msg = pose_with_covariance(1.5, -2.0, 0.3, cov, STAMP, "map", yaw_variance=0.2)
    c = np.array(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_array_equal(c[:2, :2], cov)
    assert c[5, 5] == 0.2 and c[2, 2] == c[3, 3] == c[4, 4] == 1e6  # z, roll, pitch: not estimated
    for m in (msg, pose_stamped(1.5, -2.0, 0.3, STAMP, "map"),
              odometry_msg(1.5, -2.0, 0.3, (1.0, 0.0, 0.1), STAMP, "odom", "base_link")):
        p = pose_from_msg(m)
        assert (p.x, p.y) == (1.5, -2.0) and p.yaw == pytest.approx(0.3) and p.stamp == STAMP
    odom = odometry_msg(0, 0, 0, (1.0, 0.5, 0.1), STAMP, "odom", "base_link", twist_variance=(0.01, 0.02, 0.03))
    assert odom.child_frame_id == "base_link" and odom.twist.twist.angular.z == 0.1
    assert np.array(odom.twist.covariance).reshape(6, 6)[[0, 1, 5], [0, 1, 5]].tolist() == [0.01, 0.02, 0.03]


def test_occupancy_cells_mark_walls_and_obstacles(room):
    cells = occupancy_cells(room, 0.5)
    assert cells.shape == (12, 20) and cells.dtype == np.int8  # rows = y, cols = x

    def at(x, y):
        return cells[int(y / 0.5), int(x / 0.5)]

    assert at(4.0, 2.0) == OCCUPIED and at(3.99, 2.0) == OCCUPIED  # the wall on a cell border: both sides
    assert at(4.1, 4.9) == 0  # past the wall's end
    assert at(7.5, 2.5) == OCCUPIED and at(2.0, 2.0) == 0 and at(9.0, 4.0) == 0
    assert at(5.0, 0.1) == OCCUPIED  # exterior wall y = 0
    # Every cell the x = 4 wall passes through (y 0..4) is occupied; no cell in the open top-left is.
    assert all(at(4.0, y) == OCCUPIED for y in np.arange(0.1, 4.0, 0.25))
    assert not cells[9:, :7].any()


def test_scene_markers(room):
    lay = Layout(np.array([[1.0, 1.0], [5.0, 5.0], [9.0, 1.0]]), np.array([0, 1, 0]), np.array([0.0, 10.0, -10.0]),
                 channels=2)
    items = scene_markers(room, lay, STAMP, "map").markers
    assert items[0].action == Marker.DELETEALL
    walls = next(m for m in items if m.ns == "walls")
    assert walls.type == Marker.LINE_LIST and len(walls.points) == 4
    assert len(next(m for m in items if m.ns == "obstacles").points) == 8
    beacons = [m for m in items if m.ns == "beacons"]
    assert [m.id for m in beacons] == [0, 1, 2] and all(m.header.frame_id == "map" for m in beacons)
    sizes = [m.scale.x for m in beacons]
    assert sizes[1] == pytest.approx(2 * sizes[0]) and sizes[2] == pytest.approx(sizes[0] / 2)
    np.testing.assert_allclose(sizes, beacon_marker_size(room, lay.tx_power_db))
    assert beacons[0].color == beacons[2].color != beacons[1].color
    assert len({(c.r, c.g, c.b) for c in map(channel_color, range(16))}) == 16
    assert [m.text for m in items if m.ns == "beacon_labels"] == ["b0 ch0", "b1 ch1", "b2 ch0"]


class _Logger:
    def __init__(self):
        self.lines = []

    def warning(self, text):
        self.lines.append(text)


def test_throttled_warning_counts_what_it_suppresses():
    now = [0.0]
    log = _Logger()
    warn = ThrottledWarning(log, period_s=5.0, clock=lambda: now[0])
    assert warn("bad", "dropped")
    for t in (1.0, 2.0, 3.0):
        now[0] = t
        assert not warn("bad", "dropped")
    assert warn("other", "different key")  # keys throttle separately
    now[0] = 5.5
    assert warn("bad", "dropped")
    assert log.lines == ["dropped", "different key", "dropped (3 more since the last report, 5 in all)"]
    assert warn.counts == {"bad": 5, "other": 1}


SPECS = (ParamSpec("rate", 10.0, "Hz", minimum=0.01, maximum=100.0),
         ParamSpec("mode", "a", "mode", choices=("a", "b"), read_only=True),
         ParamSpec("count", 3, "n", minimum=1))


def test_param_spec_checks():
    rate, mode, count = SPECS
    assert rate.check(5) == 5.0 and isinstance(rate.check(5), float)
    for bad, reason in [(0.0, "must be >= 0.01"), (101.0, "must be <= 100"), ("x", "expected a number"),
                        (float("nan"), "finite"), (True, "expected a number")]:
        with pytest.raises(ConfigError, match=f"parameter rate: .*{reason}"):
            rate.check(bad)
    with pytest.raises(ConfigError, match="one of a, b"):
        mode.check("c")
    with pytest.raises(ConfigError, match="expected an integer"):
        count.check(2.5)
    d = rate.descriptor()
    assert d.floating_point_range[0].from_value == 0.01 and d.dynamic_typing
    assert count.descriptor().integer_range[0].from_value == 1 and mode.descriptor().read_only


def test_declare_parameters_on_a_node(ros_domain):
    with Graph(domain_id=ros_domain) as g:
        import rclpy
        node = rclpy.create_node("params_probe", context=g.context,
                                 parameter_overrides=[Parameter("rate", value=20), Parameter("mode", value="b")])
        try:
            values = declare_parameters(node, SPECS)
            assert values == {"rate": 20.0, "mode": "b", "count": 3}
            results = node.set_parameters([Parameter("rate", value=500.0), Parameter("mode", value="a"),
                                           Parameter("count", value=0), Parameter("rate", value=50.0)])
            assert [r.successful for r in results] == [False, False, False, True]
            assert "500" in results[0].reason and "read-only" in results[1].reason
            assert node.get_parameter("rate").value == 50.0
            assert node.describe_parameter("rate").floating_point_range[0].to_value == 100.0
        finally:
            node.destroy_node()
        bad = rclpy.create_node("params_bad", context=g.context, parameter_overrides=[Parameter("count", value=0)])
        try:
            with pytest.raises(ConfigError, match="parameter count: must be >= 1, got 0"):
                declare_parameters(bad, SPECS)
        finally:
            bad.destroy_node()


# A stop that lands while a callback runs: rclpy's signal thread shuts the context down (SIGTERM: it does only that,
# no KeyboardInterrupt), then the callback publishes on the dead context, as field_node's timer did under CPU load.
_STOPPING_NODE = '''
import os, signal, sys, time
from beacon_sim.ros_env import exit_process
from beacon_sim.ros_interface import run_node
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

class Stopping(Node):
    """argv[1] = 'stuck': the stop arrives during a 5 s callback; 'final': on_stop publishes a last message."""
    def __init__(self):
        super().__init__("stopping")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.create_publisher(String, "chatter", qos)
        self.create_timer(0.05, self.tick)
        self.ticks = 0

    def tick(self):
        self.ticks += 1
        self.pub.publish(String(data=f"tick {self.ticks}"))
        if sys.argv[1] == "stuck" and self.ticks == 5:
            print("stuck", flush=True)
            time.sleep(5.0)
            self.pub.publish(String(data="late"))

    def on_stop(self):
        if sys.argv[1] == "final":
            self.pub.publish(String(data=f"bye after {self.ticks}"))
            print("published the last", flush=True)

exit_process(run_node(Stopping, program="stopping"))
'''


def _stopping_node(tmp_path, mode: str) -> subprocess.Popen:
    root = Path(__file__).resolve().parent.parent
    # UDP only: a sample sent through shared memory lives in the writer's segment, which an exiting process may take
    # away before a reader held up by a loaded machine maps it; a datagram waits in the reader's socket.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
           "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
    return subprocess.Popen([sys.executable, "-c", _STOPPING_NODE, mode], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=tmp_path, env=env)


@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_during_a_long_callback_exits_cleanly_without_waiting_for_it(tmp_path, ros_domain, sig):
    proc = _stopping_node(tmp_path, "stuck")
    assert proc.stdout.readline().strip() == "stuck"
    sent = time.monotonic()
    proc.send_signal(sig)
    out = proc.communicate(timeout=30)[0]
    took = time.monotonic() - sent
    # The callback in progress gets STOP_CALLBACK_S (0.5 s), not its 5 s; the exit itself skips the teardown.
    assert proc.returncode == 0 and "Traceback" not in out, out
    assert took < 2.5, took


@pytest.mark.ros
def test_on_stop_publishes_a_last_message_that_arrives(tmp_path, ros_graph):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    received = ros_graph.collect(String, "chatter", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    proc = _stopping_node(tmp_path, "final")
    try:
        assert ros_graph.wait_for_messages(received, 3), "no ticks"
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=30)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "published the last" in out, out
    assert ros_graph.spin_until(lambda: received[-1].data.startswith("bye"), 15), [m.data for m in received[-3:]]
    ticks = int(received[-1].data.split()[-1])
    assert ticks >= 3 and [m.data for m in received[-2:-1]] == [f"tick {ticks}"]  # the last tick, then the bye


_HANGING_TEARDOWN_NODE = '''
import time
from beacon_sim.ros_env import exit_process
from beacon_sim.ros_interface import run_node
from rclpy.node import Node

class Hanging(Node):
    """Stands in for a middleware whose teardown never returns."""
    def __init__(self):
        super().__init__("hanging")
        self.timer = self.create_timer(0.05, self.first_tick)

    def first_tick(self):  # spinning: a stop now is a stop, not an abandoned build
        self.timer.cancel()
        print("up", flush=True)

    def destroy_node(self):
        print("tearing down", flush=True)
        time.sleep(60.0)

exit_process(run_node(Hanging, program="hanging"))
'''


def _node_process(tmp_path, code: str) -> subprocess.Popen:
    """Run ``code`` (a node script) in a fresh interpreter that imports this checkout, output on stdout."""
    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=tmp_path, env=env)


@pytest.mark.ros
def test_a_teardown_that_hangs_ends_the_process_with_the_threads_printed(tmp_path, ros_domain):
    from beacon_sim.ros_interface import STOP_TEARDOWN_S
    proc = _node_process(tmp_path, _HANGING_TEARDOWN_NODE)
    try:
        assert proc.stdout.readline().strip() == "up"
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=30)[0]
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "tearing down" in out, out
    assert "teardown did not finish" in out and "in destroy_node" in out, out  # the stuck thread's stack
    assert STOP_TEARDOWN_S <= took < STOP_TEARDOWN_S + 3.0, took


# The stop signal lands while the main thread is inside the stop Event's wait, holding the Event's own lock: CPython
# runs a handler at any bytecode, and a CI run's node once hung so (its stack: run_node -> Event.wait ->
# Condition._is_owned -> on_signal -> Event.set, waiting for the lock its own thread held). This Event takes its
# lock and raises the signal inside it, on the main thread's first timed wait after the node is up: every time.
_SIGNAL_IN_WAIT_NODE = '''
import signal, threading
from beacon_sim import ros_interface
from beacon_sim.ros_env import exit_process
from rclpy.node import Node

class SignalInsideWait(threading.Event):
    raised = False

    def wait(self, timeout=None):
        if (timeout is not None and not SignalInsideWait.raised
                and threading.current_thread() is threading.main_thread()):
            SignalInsideWait.raised = True
            with self._cond:  # held, as Condition.wait holds it while it checks ownership
                signal.raise_signal(signal.SIGINT)  # the handler runs here, before the with block ends
                print("handled inside the lock", flush=True)
        return super().wait(timeout)

class Quiet(Node):
    def __init__(self):
        super().__init__("quiet")

ros_interface.threading.Event = SignalInsideWait  # run_node's stop and spinning flags
exit_process(ros_interface.run_node(Quiet, program="quiet"))
'''


@pytest.mark.ros
def test_a_signal_that_lands_inside_the_stop_wait_still_stops_the_node(tmp_path, ros_domain):
    proc = _node_process(tmp_path, _SIGNAL_IN_WAIT_NODE)
    try:
        out = proc.communicate(timeout=20)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the node did not stop: its signal handler waits for a lock its own thread holds")
    assert "handled inside the lock" in out and proc.returncode == 0 and "Traceback" not in out, out


# A node module whose import takes seconds (torch's 1.7 s on this project's CPU), run as the console scripts run theirs.
_SLOW_IMPORT_NODE = '''
import sys, time
print("importing", flush=True)
time.sleep(float(sys.argv[1]))
from beacon_sim.ros_interface import run_node
from rclpy.node import Node
from std_msgs.msg import String

class Ticker(Node):
    def __init__(self):
        super().__init__("ticker")
        self.pub = self.create_publisher(String, "chatter", 10)
        self.create_timer(0.05, lambda: self.pub.publish(String(data="tick")))
        print("node up", flush=True)

def main():
    return run_node(Ticker, program="slow_import")
'''


@pytest.mark.ros
def test_the_participant_is_discovered_during_the_node_imports_and_then_handed_over(tmp_path, ros_graph):
    """run_entry_point makes the participant before the heavy imports; the placeholder leaves once the node is up."""
    from std_msgs.msg import String
    (tmp_path / "slow_import.py").write_text(_SLOW_IMPORT_NODE)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(Path(__file__).resolve().parent.parent),
                                                        os.environ.get("PYTHONPATH", "")])}
    code = "import sys; from beacon_sim.ros_env import run_entry_point; run_entry_point('slow_import')"
    proc = subprocess.Popen([sys.executable, "-c", code, "4.0", "--ros-args", "-r", "__node:=renamed"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)

    def names() -> list[str]:
        return [name for name, _ in ros_graph.node.get_node_names_and_namespaces()]

    try:
        assert proc.stdout.readline().strip() == "importing"
        # Seen while the module is still importing: the hidden placeholder, which the remap did not rename.
        assert ros_graph.spin_until(lambda: "_slow_import_starting" in names(), 3.5), names()
        assert proc.poll() is None and "renamed" not in names()
        assert proc.stdout.readline().strip() == "node up"
        # Then the node under its remapped name, alone: the placeholder is gone, the participant stays.
        assert ros_graph.spin_until(lambda: "renamed" in names() and "_slow_import_starting" not in names(), 10), \
            names()
        assert names().count("renamed") == 1
        received = ros_graph.collect(String, "chatter", 10)
        assert ros_graph.wait_for_messages(received, 3)
        proc.send_signal(signal.SIGINT)
        try:
            out = proc.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:  # seen once in CI under load: say where it hangs (run_entry_point's dump)
            proc.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
            proc.kill()
            pytest.fail("no exit 30 s after SIGINT; its threads:\n" + proc.communicate(timeout=10)[0][-6000:])
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "Traceback" not in out, out


def test_live_and_replayed_poses_carry_the_same_covariance():
    """One convention (beacon_sim.poses): the node's message and replay's bag message of the same estimate agree."""
    from beacon_cli.cmd_replay import pose_message_bytes
    from beacon_localizer.bagio import typestore
    from beacon_sim.poses import UNOBSERVED_VARIANCE
    cov = np.array([[0.3, 0.05], [0.05, 0.2]])
    live = pose_with_covariance(1.0, 2.0, 0.0, cov, STAMP, "map")
    stamp = STAMP.sec * 1_000_000_000 + STAMP.nanosec
    bag = typestore().deserialize_cdr(pose_message_bytes(stamp, 1.0, 2.0, cov, "map"),
                                      "geometry_msgs/msg/PoseWithCovarianceStamped")
    np.testing.assert_array_equal(np.asarray(live.pose.covariance), np.asarray(bag.pose.covariance))
    full = np.asarray(live.pose.covariance).reshape(6, 6)
    assert np.array_equal(full[:2, :2], cov) and np.all(np.diag(full)[2:] == UNOBSERVED_VARIANCE)
    assert live.pose.pose.orientation.w == bag.pose.pose.orientation.w == 1.0
