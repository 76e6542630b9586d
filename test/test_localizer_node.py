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
Tests of localizer_node.

localizer_node: the ROS-free pieces in-process, and the node as a real subprocess over DDS on the test's domain
(fed by field_node, or by RSS the test publishes).
"""
from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest
import torch
import yaml

from beacon_localizer.localizer_node import PARAMS
from beacon_localizer.pipeline import EstimatorConfig, build_pipeline, check_config
from beacon_localizer.stream import Incoming, OdometryBuffer, PendingQueue, StreamLocalizer
from beacon_sim.errors import ConfigError
from beacon_sim.layout import MAX_LAYOUT_BYTES
from beacon_sim.poses import UNOBSERVED_VARIANCE
from beacon_sim.readings import DROP_CAUSES
from beacon_sim.resources import config_dir
from beacon_sim.scene import Scene, default_layout, find_floorplan, find_profile, load_scene
from beacon_sim.simulator import FieldSimulator
from beacon_sim.trajectory import TrajectoryConfig, plan_trajectory

from ros_helpers import (NodeProcess, covariance_of, ros_graph, run_to_exit, stamp_of,  # noqa: F401 - fixture
                         xy_of)

from beacon_sim.ros_interface import latched_qos, layout_to_msg, rss_from_msg, rss_to_msg, stream_qos
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from localizer_toys import single_torch_thread  # noqa: F401 - autouse fixture


@pytest.fixture(scope="module")
def office(tmp_path_factory):
    """Write the office plan with a 1 dB log-distance profile and two layouts (9 and 12 beacons) on candidate sites."""
    folder = tmp_path_factory.mktemp("office")
    (folder / "quiet1.yaml").write_text(yaml.safe_dump({"model": "log_distance", "name": "quiet1", "sigma_db": 1.0,
                                                        "eta": 2.2, "wall_loss_db": 5.0}))
    plan = find_floorplan("office")
    profile = find_profile(folder / "quiet1.yaml")
    for name, count in (("nine", 8), ("twelve", 12)):
        default_layout(plan, profile, count).save(folder / f"{name}.yaml")  # refers to office and quiet1.yaml
    return folder


def _diagnostics(received: list) -> dict[str, str]:
    status = received[-1].status[0]
    return {kv.key: kv.value for kv in status.values}


def _diag_value(received: list, key: str) -> str | None:
    return _diagnostics(received).get(key) if received else None


def _check_against_estimator(poses, rss_by_stamp, pipeline, frame="map") -> int:
    """Every pose equals the in-process estimate of the RSS with its stamp; returns how many were checked."""
    checked = 0
    for pose in poses:
        rss = rss_by_stamp.get(stamp_of(pose))
        if rss is None:
            continue
        expected = pipeline.estimator.estimate(rss_from_msg(rss)[None])
        np.testing.assert_allclose(xy_of(pose), expected.position[0], rtol=0, atol=1e-6)
        full = np.diag([0.0, 0.0] + [UNOBSERVED_VARIANCE] * 4)  # x/y block from the estimator, z..yaw unobserved
        full[:2, :2] = expected.covariance[0]
        np.testing.assert_allclose(covariance_of(pose), full, rtol=1e-6, atol=1e-9)
        assert pose.header.frame_id == frame and pose.pose.pose.orientation.w == 1.0
        checked += 1
    return checked


# ---- in-process ----------------------------------------------------------------------------------------------------
def test_queue_drops_the_oldest_and_counts_it():
    q = PendingQueue(3)
    for i in range(5):
        q.put(i)
    assert q.take_all(0.0) == [2, 3, 4] and q.dropped == 2 and q.received == 5 and q.peak == 3
    assert q.take_all(0.0) == []


def test_odometry_motion_is_in_the_robot_frame():
    odom = OdometryBuffer()
    odom.add(1_000_000_000, 1.0, 1.0, math.pi / 2)
    odom.add(2_000_000_000, 1.0, 3.0, math.pi)
    assert odom.at(1_500_000_000) == (1.0, 1.0, math.pi / 2)
    assert odom.at(500_000_000) is None and odom.at(9_000_000_000) is None  # before the first / too old
    # Facing +y, moving 2 along +y is 2 straight ahead; then a quarter turn left.
    np.testing.assert_allclose(OdometryBuffer.motion(odom.at(1_000_000_000), odom.at(2_000_000_000)),
                               [2.0, 0.0, math.pi / 2], atol=1e-12)


def test_incompatible_configurations_are_refused_cheaply(office):
    scene = load_scene("office", str(office / "quiet1.yaml"), str(office / "nine.yaml"))
    check_config(scene, EstimatorConfig(method="lse"))
    check_config(scene, EstimatorConfig(method="sbl", tracking=True))  # any estimator can be tracked
    interference = Scene(scene.plan, find_profile("nbp_metric"), None)
    with pytest.raises(ConfigError, match="parameter method: lse needs a log_distance profile"):
        check_config(interference, EstimatorConfig(method="lse"))
    pipeline = build_pipeline(scene, EstimatorConfig(method="bayes", tracking=True, particles=50))
    assert pipeline.tracker.count == 50 and pipeline.input_length == 9


# ---- the node as a subprocess ----------------------------------------------------------------------------------------
@pytest.mark.timeout(120)
def test_poses_from_field_node_are_the_estimators_near_the_truth_and_method_switches_live(ros_graph, tmp_path,
                                                                                          office):
    layout = str(office / "nine.yaml")
    scene = load_scene(layout=layout)
    bayes = build_pipeline(scene, EstimatorConfig(method="bayes"))
    knn = build_pipeline(scene, EstimatorConfig(method="knn"))
    g = ros_graph
    rss = g.collect(JointState, "rss", stream_qos(500))
    truth = g.collect(PoseStamped, "ground_truth", stream_qos(500))
    poses = g.collect(PoseWithCovarianceStamped, "pose", stream_qos(500))
    diag = g.collect(DiagnosticArray, "/diagnostics", stream_qos(10))
    with NodeProcess("localizer_node", tmp_path, params={"layout": layout, "method": "bayes",
                                                         "diagnostics_period": 0.3}) as loc, \
            NodeProcess("field_node", tmp_path, params={"layout": layout, "rate": 20.0, "seed": 2}) as field:
        # Discovery runs per pair of processes: the localizer may hear field_node before this test does, so wait
        # for poses whose RSS and ground truth this test received too.
        def heard_all(count: int) -> bool:
            seen = {stamp_of(r) for r in rss} & {stamp_of(t) for t in truth}
            return sum(stamp_of(p) in seen for p in poses) >= count

        assert g.spin_until(lambda: heard_all(25), timeout=40), loc.output() + field.output()
        truth_by_stamp = {stamp_of(t): xy_of(t) for t in truth}
        rss_by_stamp = {stamp_of(r): r for r in rss}
        first = list(poses)
        assert _check_against_estimator(first, rss_by_stamp, bayes) >= 20
        errors = np.array([np.linalg.norm(xy_of(p) - truth_by_stamp[stamp_of(p)]) for p in first
                           if stamp_of(p) in truth_by_stamp])
        # Monte Carlo on this scene (beacon evaluate, 1 dB, 9 beacons, bayes) gives RMSE 0.44 m and max 2.3 m over
        # 600 readings: allow twice that RMSE over the few dozen trajectory points.
        assert len(errors) >= 20 and np.sqrt(np.mean(errors ** 2)) < 0.9 and errors.max() < 3.0, errors

        client = AsyncParameterClient(g.node, "localizer_node")
        assert client.wait_for_services(timeout_sec=20.0)

        def set_params(**values):
            future = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
            assert g.spin_until(future.done)
            return future.result().results

        assert set_params(method="knn")[0].successful
        refused = set_params(k=0)[0]  # out of range: refused, the node keeps its knn
        assert not refused.successful
        assert g.spin_until(lambda: _diag_value(diag, "method") == "knn"), loc.output()
        start = len(poses)
        assert g.wait_for_messages(poses, start + 15), loc.output()
        rss_by_stamp = {stamp_of(r): r for r in rss}
        assert _check_against_estimator(poses[start + 3:], rss_by_stamp, knn) >= 8  # after the in-flight ones
        d = _diagnostics(diag)
        assert d["beacons"] == "9" and d["malformed"] == "0" and d["dropped"] == "0"
        assert float(d["latency_stamp_ms_mean"]) < 1000.0
        assert field.stop() == 0
        g.spin_until(lambda: False, 0.5)  # the last poses in flight arrive
        heard = len(poses)
        assert loc.stop(signal.SIGINT) == 0
    # Its last /diagnostics come after the stop, with the final counts: every pose this test heard was published.
    assert g.spin_until(lambda: diag[-1].status[0].message.startswith("stopped"), 5), diag[-1].status[0].message
    assert int(_diagnostics(diag)["published"]) >= heard > 0
    assert "Traceback" not in loc.stderr()


@pytest.mark.timeout(120)
def test_layout_from_the_topic_malformed_rss_and_a_live_swap(ros_graph, tmp_path, office):
    profile = str(office / "quiet1.yaml")
    nine = load_scene(layout=str(office / "nine.yaml"))
    twelve = nine.with_layout(load_scene(layout=str(office / "twelve.yaml")).layout)
    points = np.array([[3.0, 4.0], [12.0, 15.0], [25.0, 6.0]])
    g = ros_graph
    poses = g.collect(PoseWithCovarianceStamped, "pose", stream_qos(1000))
    diag = g.collect(DiagnosticArray, "/diagnostics", stream_qos(10))
    rss_pub = g.publisher(JointState, "rss", stream_qos(1000))
    layout_pub = g.publisher(String, "layout", latched_qos())
    sent: dict[int, np.ndarray] = {}

    def reading(scene, point, labels=None, values=None, keep=None):
        vals = np.asarray(scene.mean_rss(point[None])[0] if values is None else values, float)
        names = [f"b{i}" for i in range(len(vals))]
        if keep is not None:  # a named subset, in the order given
            vals, names = vals[keep], [names[i] for i in keep]
        msg = rss_to_msg(vals, names, g.node.get_clock().now().to_msg(), "base_link")
        if labels is not None:
            msg.name = labels  # deliberately inconsistent with the values
        sent[stamp_of(msg)] = point
        return msg

    def answered(since: int, scene) -> bool:
        return any(len(sent.get(stamp_of(p), ())) and np.linalg.norm(xy_of(p) - sent[stamp_of(p)]) < 0.5
                   for p in poses[since:]) and scene.layout.count == int(_diag_value(diag, "beacons") or 0)

    # window 0: each estimate from its own message's readings, so a partial message stands on its own
    params = {"floorplan": "office", "propagation": profile, "method": "bayes", "diagnostics_period": 0.2,
              "window": 0.0}
    with NodeProcess("localizer_node", tmp_path, params=params) as loc:
        assert g.spin_until(lambda: diag and diag[-1].status[0].message == "waiting for a layout"), loc.output()
        assert g.wait_for_matched(rss_pub) and g.wait_for_matched(layout_pub), loc.output()
        layout_pub.publish(layout_to_msg(nine.layout))
        # Noise-free readings: the bayes posterior mean is within a cell or two of the point.
        assert g.publish_until(rss_pub, lambda: reading(nine, points[0]), lambda: answered(0, nine)), loc.output()

        # Malformed as a whole: empty, names and values disagreeing, an unnamed vector of the wrong length, every
        # entry unknown. Dropped, counted, no pose, node alive.
        start = len(poses)
        unnamed = reading(nine, points[1], values=np.zeros(5))
        unnamed.name = []
        bad = [reading(nine, points[1], labels=[], values=np.zeros(0)),
               reading(nine, points[1], labels=["b0", "b1"], values=np.full(9, -60.0)), unnamed,
               reading(nine, points[1], labels=["x1", "x2"], values=np.full(2, -60.0))]
        for msg in bad:
            rss_pub.publish(msg)
        assert g.spin_until(lambda: _diag_value(diag, "malformed") == "4"), _diagnostics(diag)
        # One NaN and one impossible value (+42 dBm) in an otherwise good message: those two entries are dropped,
        # the pose comes from the other seven.
        good = nine.mean_rss(points[1][None])[0]
        spoiled = good.copy()
        spoiled[[2, 6]] = np.nan, 42.0
        assert g.publish_until(rss_pub, lambda: reading(nine, points[1], values=spoiled),
                               lambda: answered(start, nine)), _diagnostics(diag)
        assert g.spin_until(lambda: int(_diag_value(diag, "dropped_out_of_range")) >= 1), _diagnostics(diag)
        d = _diagnostics(diag)
        assert int(d["dropped_not_finite"]) >= 1 and int(d["dropped_out_of_range"]) >= 1
        assert d["dropped_unknown_name"] == "2"  # the message of two unknown names
        assert int(d["dropped_entries"]) == sum(int(d[f"dropped_{cause}"]) for cause in DROP_CAUSES)
        assert not {stamp_of(m) for m in bad} & {stamp_of(p) for p in poses}
        # Any named subset, in any order.
        start = len(poses)
        assert g.publish_until(rss_pub, lambda: reading(nine, points[2], keep=[7, 0, 4, 2, 5]),
                               lambda: answered(start, nine)), _diagnostics(diag)

        # A burst well above 200 msg/s is batched, every reading answered, nothing dropped.
        burst = [reading(nine, points[i % 3]) for i in range(300)]
        for msg in burst:
            rss_pub.publish(msg)
        stamps = {stamp_of(m) for m in burst}
        assert g.spin_until(lambda: stamps <= {stamp_of(p) for p in poses}, 30), _diagnostics(diag)
        assert g.spin_until(lambda: int(_diagnostics(diag)["batches"]) < int(_diagnostics(diag)["published"]))

        # Bad layout messages: each dropped and counted by cause, the nine-beacon estimator keeps serving.
        outside = yaml.safe_load(layout_to_msg(nine.layout).data)
        outside["beacons"][0]["x"] = 1e4
        for i, text in enumerate(("x" * (MAX_LAYOUT_BYTES + 1), "beacons: [", yaml.safe_dump(outside))):
            layout_pub.publish(String(data=text))  # one at a time: the latched topic keeps only the newest
            assert g.spin_until(lambda: _diag_value(diag, "layouts_rejected") == str(i + 1)), _diagnostics(diag)
        d = _diagnostics(diag)
        assert [d[f"layouts_rejected_{c}"] for c in ("oversize", "unparsable", "invalid")] == ["1", "1", "1"], d
        assert d["rss_length"] == "9" and d["layout_error"] and diag[-1].status[0].level == DiagnosticStatus.WARN
        start = len(poses)
        assert g.publish_until(rss_pub, lambda: reading(nine, points[2]), lambda: answered(start, nine)), d
        # A layout of 10,000 beacons (within the size budget; the last one off the floor) takes seconds to parse:
        # readings sent meanwhile are answered at once, the parse runs off the executor.
        huge = dict(outside, beacons=[dict(outside["beacons"][1], x=1.0 + i % 25, y=1.0 + (i // 25) % 15)
                                      for i in range(9999)] + [outside["beacons"][0]])
        layout_pub.publish(String(data=yaml.safe_dump(huge, default_flow_style=None)))
        layout_sent = time.monotonic()
        assert g.spin_until(lambda: _diag_value(diag, "rebuilding") == "true", 5), _diagnostics(diag)
        start = len(poses)
        assert g.publish_until(rss_pub, lambda: reading(nine, points[2]), lambda: answered(start, nine)), d
        answered_after = time.monotonic() - layout_sent
        assert g.spin_until(lambda: _diag_value(diag, "layouts_rejected") == "4", 60), _diagnostics(diag)
        rejected_after = time.monotonic() - layout_sent
        assert answered_after < rejected_after - 0.5, (answered_after, rejected_after)
        assert _diag_value(diag, "layouts_rejected_invalid") == "2"

        # A new layout with another RSS length: picked up, 12-entry readings accepted.
        layout_pub.publish(layout_to_msg(twelve.layout))
        # The layout and the RSS come on different topics, in no guaranteed order: 12-entry readings that beat the
        # layout to the node would count as malformed, so wait for the swap.
        assert g.spin_until(lambda: _diag_value(diag, "rss_length") == "12"), _diagnostics(diag)
        start = len(poses)
        assert g.publish_until(rss_pub, lambda: reading(twelve, points[2]), lambda: answered(start, twelve)), \
            _diagnostics(diag)
        d = _diagnostics(diag)
        assert d["rss_length"] == "12" and d["dropped"] == "0" and d["malformed"] == "4" and d["failed"] == "0"
        assert d["layout_error"] == "" and d["layouts_received"] == "6"
        assert loc.alive and loc.stop(signal.SIGTERM) == 0
    err = loc.stderr()
    assert "dropped RSS entries or messages" in err and "Traceback" not in err


@pytest.mark.timeout(120)
def test_tracking_steps_the_seeded_particle_filter_in_stamp_order(ros_graph, tmp_path, office):
    """
    Tracking steps the seeded particle filter in stamp order.

    A burst of readings along a trajectory, no odometry: the node's poses are exactly those of the same seeded
    filter stepped in-process through the same readings (dt from the stamps, batching notwithstanding).
    """
    layout = str(office / "nine.yaml")
    scene = load_scene(layout=layout)
    sim = FieldSimulator(scene, plan_trajectory(scene.plan, TrajectoryConfig(seed=3)), seed=3)
    ticks = [sim.tick(t) for t in np.arange(0.0, 4.0, 0.1)]
    g = ros_graph
    poses: list = []
    pose_sub = g.node.create_subscription(PoseWithCovarianceStamped, "pose", poses.append, stream_qos(500))
    diag = g.collect(DiagnosticArray, "/diagnostics", stream_qos(10))
    rss_pub = g.publisher(JointState, "rss", stream_qos(500))
    base = g.node.get_clock().now().nanoseconds
    msgs = [rss_to_msg(tick.rss, [f"b{i}" for i in range(9)], Time(nanoseconds=base + i * 100_000_000).to_msg(),
                       "base_link") for i, tick in enumerate(ticks)]
    params = {"layout": layout, "tracking": True, "particles": 300, "seed": 5, "diagnostics_period": 0.3}
    with NodeProcess("localizer_node", tmp_path, params=params) as loc:
        # Every reading must arrive and every pose come back: both ends matched before the burst.
        assert g.wait_for_matched(rss_pub) and g.wait_for_matched(pose_sub), loc.output()
        assert g.spin_until(lambda: _diag_value(diag, "tracking") == "true"), loc.output()
        for msg in msgs:
            rss_pub.publish(msg)
        assert g.wait_for_messages(poses, len(msgs)), loc.output()
        assert loc.stop() == 0
    assert [stamp_of(p) for p in poses] == [stamp_of(m) for m in msgs]
    replay = StreamLocalizer(build_pipeline(scene, EstimatorConfig(tracking=True, particles=300, seed=5)),
                             OdometryBuffer())
    expected = replay.process([Incoming(list(m.name), rss_from_msg(m), stamp_of(m), 0.0) for m in msgs])
    assert len(expected) == len(poses)
    for pose, want in zip(poses, expected):
        assert stamp_of(pose) == want.stamp_ns
        np.testing.assert_allclose(xy_of(pose), want.position, rtol=0, atol=1e-6)
        np.testing.assert_allclose(covariance_of(pose)[:2, :2], want.covariance, rtol=1e-6, atol=1e-9)
    errors = np.linalg.norm(np.array([xy_of(p) for p in poses]) - [t.position for t in ticks], axis=1)
    assert np.sqrt(np.mean(errors[5:] ** 2)) < 1.0, errors  # 1 dB readings: ~0.3-0.4 m in-process


def test_stream_feeds_the_filter_odometry_between_stamps_and_resets_after_a_gap(office):
    scene = load_scene(layout=str(office / "nine.yaml"))
    readings = scene.sample_rss(np.array([[3.0, 4.0], [3.5, 4.0], [3.5, 4.5], [3.5, 4.5]]),
                                torch.Generator().manual_seed(0))
    odom = OdometryBuffer()
    for i, (x, y, yaw) in enumerate([(0.0, 0.0, 0.0), (0.5, 0.0, math.pi / 2), (0.5, 0.5, math.pi / 2)]):
        odom.add(i * 100_000_000, x, y, yaw)
    stream = StreamLocalizer(build_pipeline(scene, EstimatorConfig(tracking=True, particles=200)), odom)
    manual = build_pipeline(scene, EstimatorConfig(tracking=True, particles=200)).tracker
    expected = [manual.step(readings[0], 0.0),
                manual.step(readings[1], 0.1, np.array([0.5, 0.0, math.pi / 2])),  # robot frame of the pose before
                manual.step(readings[2], 0.1, np.array([0.5, 0.0, 0.0]))]
    got = stream.process([Incoming([], readings[i], i * 100_000_000, 0.0) for i in range(3)])
    for e, o in zip(expected, got):
        np.testing.assert_allclose(o.position, e.position[0], atol=1e-12)
    manual.reset()
    restart = manual.step(readings[3], 0.0)
    after_gap = stream.process([Incoming([], readings[3], 200_000_000 + 6_000_000_000, 0.0)])
    np.testing.assert_allclose(after_gap[0].position, restart.position[0])


BAD_LAYOUT = "channels: 1\nbeacons: [{x: 1, y: oops}]\n"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("case", ["method", "receiver_z", "lse", "layout"])
def test_bad_configuration_exits_2_with_one_line(tmp_path, ros_domain, office, case):
    (tmp_path / "bad_layout.yaml").write_text(BAD_LAYOUT)
    params, expected = {
        "method": ({"method": "teleport"}, "parameter method: must be one of"),
        "receiver_z": ({"layout": str(office / "nine.yaml"), "receiver_z": 5000.0},
                       "receiver_z: must be a height in [0, 1000]"),
        "lse": ({"floorplan": "office", "propagation": "nbp_metric", "method": "lse"},
                "lse needs a log_distance profile"),
        "layout": ({"layout": str(tmp_path / "bad_layout.yaml")}, "bad_layout.yaml: beacons[0].y"),
    }[case]
    proc = run_to_exit("localizer_node", tmp_path, params=params)
    lines = [ln for ln in proc.stderr().splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.output()
    assert len(lines) == 1 and expected in lines[0], lines


def test_shipped_parameter_file_lists_every_parameter_with_its_default():
    shipped = yaml.safe_load((config_dir() / "nodes" / "localizer_node.yaml").read_text())
    values = shipped["/**"]["ros__parameters"]
    assert values == {spec.name: spec.default for spec in PARAMS}
