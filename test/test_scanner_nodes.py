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
Tests of readings as scanners deliver them, across real processes over real DDS.

Readings as scanners deliver them, across real processes over real DDS: one-beacon messages give the poses of the
vectors they came from (with and without tracking), beacons dying mid-run do not stop the poses (and the dead BLE
beacon is named in /diagnostics), and a localizer detecting failures names dead interference beacons.
"""
from __future__ import annotations

import re
import signal

import numpy as np
import pytest
import torch

from beacon_localizer.pipeline import EstimatorConfig, build_pipeline
from beacon_localizer.stream import Incoming, OdometryBuffer, StreamLocalizer
from beacon_sim.readings import entry_labels
from beacon_sim.scene import load_scene
from beacon_sim.simulator import FieldSimulator, ReceptionConfig
from beacon_sim.trajectory import TrajectoryConfig, plan_trajectory

from ros_helpers import NodeProcess, covariance_of, ros_graph, stamp_of, xy_of  # noqa: F401 - ros_graph: fixture

from beacon_sim.ros_interface import rss_to_msg, stream_qos
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.time import Time
from sensor_msgs.msg import JointState

from localizer_toys import single_torch_thread, write_ble_office  # noqa: F401 - autouse fixture


@pytest.fixture(scope="module")
def office(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scanner")
    write_ble_office(folder)  # grid.yaml: 4 x 2 beacons
    return folder


def _field_start_ns(log: str) -> int:
    """
    Return the field node's t = 0 as a stamp, read from its log.

    The field node's t = 0 as a stamp, from the first ``[INFO] [<wall s>] [field_node]: beacon(s) ... stopped
    transmitting at t = <t> s`` line of its log (ROS's default console format).
    """
    match = re.search(r"\[(\d+\.\d+)\] \[[^]]*\]: beacon\(s\) .* stopped transmitting at t = ([\d.]+) s", log)
    assert match, log
    return int(float(match.group(1)) * 1e9 - float(match.group(2)) * 1e9)


def _cov(msg) -> np.ndarray:
    return covariance_of(msg)[:2, :2]


@pytest.mark.timeout(150)
def test_one_beacon_messages_give_the_poses_of_their_vectors(ros_graph, tmp_path, office):
    """
    One-beacon messages give the poses of their vectors.

    Vectors along a path, each sent as one-beacon messages (a burst sharing the vector's stamp, in shuffled
    order): the last pose a localizer publishes for each stamp is the pose of the vector, for bayes alone and for
    bayes inside the particle filter.
    """
    layout = str(office / "grid.yaml")
    scene = load_scene(layout=layout)
    sim = FieldSimulator(scene, plan_trajectory(scene.plan, TrajectoryConfig(seed=4)), seed=4)
    ticks = [sim.tick(t) for t in np.arange(0.0, 3.0, 0.1)]
    labels = entry_labels(scene)
    g = ros_graph
    plain: list = []
    tracked: list = []
    subs = [g.node.create_subscription(PoseWithCovarianceStamped, topic, store.append, stream_qos(1000))
            for topic, store in (("pose", plain), ("pose_tracked", tracked))]
    rss_pub = g.publisher(JointState, "rss", stream_qos(1000))
    base = g.node.get_clock().now().nanoseconds
    rng = np.random.default_rng(0)
    stamps = [base + i * 100_000_000 for i in range(len(ticks))]
    messages = []
    for tick, stamp in zip(ticks, stamps):
        for e in rng.permutation(len(labels)):
            messages.append(rss_to_msg(tick.rss[[e]], [labels[e]], Time(nanoseconds=stamp).to_msg(), "base_link"))
    common = {"layout": layout, "seed": 5, "diagnostics_period": 0.5}
    with NodeProcess("localizer_node", tmp_path, params=common, ros_args=["-r", "__node:=plain"], name="plain") as a, \
            NodeProcess("localizer_node", tmp_path, params={**common, "tracking": True, "particles": 400},
                        ros_args=["-r", "pose:=pose_tracked", "-r", "__node:=tracked"], name="tracked") as b:
        diag = g.collect(DiagnosticArray, "/diagnostics", stream_qos(10))
        assert g.wait_for_matched(rss_pub, 2) and all(g.wait_for_matched(s) for s in subs), a.output() + b.output()
        assert g.spin_until(lambda: {d.status[0].name.split(":")[0] for d in diag} >= {"plain", "tracked"}), \
            a.output() + b.output()  # both are serving (built) before the burst
        for msg in messages:
            rss_pub.publish(msg)
        assert g.wait_for_messages(plain, len(messages)) and g.wait_for_messages(tracked, len(messages)), \
            a.output() + b.output()
        assert a.stop(signal.SIGINT) == 0 and b.stop(signal.SIGINT) == 0

    def last_perstamp_of(poses):
        out = {}
        for p in poses:
            out[stamp_of(p)] = p
        return out

    vectors = [Incoming([], t.rss, s, 0.0) for t, s in zip(ticks, stamps)]
    bayes = StreamLocalizer(build_pipeline(scene, EstimatorConfig(seed=5))).process(vectors)
    filtered = StreamLocalizer(build_pipeline(scene, EstimatorConfig(tracking=True, particles=400, seed=5)),
                               OdometryBuffer()).process(vectors)
    for got, want in ((last_perstamp_of(plain), bayes), (last_perstamp_of(tracked), filtered)):
        assert sorted(got) == stamps
        for w in want:
            np.testing.assert_allclose(xy_of(got[w.stamp_ns]), w.position, atol=1e-6)
            np.testing.assert_allclose(_cov(got[w.stamp_ns]), w.covariance, rtol=1e-6, atol=1e-9)
    errors = np.linalg.norm(np.array([w.position for w in filtered]) - [t.position for t in ticks], axis=1)
    assert np.sqrt(np.mean(errors[5:] ** 2)) < 2.0, errors


@pytest.mark.timeout(150)
def test_beacons_dying_mid_run_do_not_stop_the_poses(ros_graph, tmp_path, office):
    """
    Beacons dying mid-run do not stop the poses.

    field_node as a BLE scanner (one message per reading, 90 % detection, one beacon dead from the start, the
    others failing at seeded times): the localizer keeps publishing honest poses after the deaths.
    """
    layout = str(office / "grid.yaml")
    scene = load_scene(layout=layout)
    reception = ReceptionConfig(publish_mode="per_beacon", detection=0.9, dead=("b3",), failure_rate=0.08)
    seed = next(s for s in range(100) if 1.0 < np.sort(FieldSimulator(scene, None, seed=s, reception=reception)
                                                       .death_time)[2] < 3.0)  # two more die within 3 s
    deaths = np.sort(FieldSimulator(scene, None, seed=seed, reception=reception).death_time)
    g = ros_graph
    poses = g.collect(PoseWithCovarianceStamped, "pose", stream_qos(1000))
    truth = g.collect(PoseStamped, "ground_truth", stream_qos(1000))
    rss = g.collect(JointState, "rss", stream_qos(1000))
    diag = g.collect(DiagnosticArray, "/diagnostics", stream_qos(10))
    field_params = {"layout": layout, "seed": seed, "rate": 5.0, "publish_mode": "per_beacon", "detection": 0.9,
                    "dead_beacons": "b3", "beacon_failure_rate": 0.08}
    loc_params = {"layout": layout, "window": 1.0, "publish_rate": 5.0, "silence_s": 2.0, "diagnostics_period": 0.5}
    with NodeProcess("localizer_node", tmp_path, params=loc_params) as loc, \
            NodeProcess("field_node", tmp_path, params=field_params) as field:
        assert g.wait_for_messages(rss, 20), field.output()
        # The field's clock starts before discovery completes, so the first messages heard may come seconds in:
        # its start, in stamps, is read back from the log line of the first death (b3, dead from the start).
        assert g.spin_until(lambda: "stopped transmitting" in field.stderr(), 10), field.output()
        start = _field_start_ns(field.stderr())
        # Run until the third death is 3 s behind in the stream, then a little more.
        assert g.spin_until(lambda: rss and stamp_of(rss[-1]) - start > (deaths[2] + 3.0) * 1e9, 60), field.output()
        assert loc.stop() == 0 and field.stop() == 0
    assert all(len(m.name) == 1 for m in rss)  # one reading per message
    ids = scene.layout.beacon_ids
    life = dict(zip(ids, FieldSimulator(scene, None, seed=seed, reception=reception).death_time))
    # No reading from a beacon after its death (tolerance: the stamp is taken a moment after the tick's time) ...
    for m in rss:
        assert (stamp_of(m) - start) * 1e-9 < life[m.name[0]] + 0.05, (m.name[0], (stamp_of(m) - start) * 1e-9)
    # ... and every beacon alive for a second after the first message heard is heard.
    first = (stamp_of(rss[0]) - start) * 1e-9
    must_hear = {i for i in ids if life[i] > first + 1.0}
    heard = {m.name[0] for m in rss}
    assert "b3" not in heard and must_hear <= heard and len(must_hear) >= 3, (heard, must_hear, first)
    late = [p for p in poses if stamp_of(p) > start + (deaths[2] + 1.0) * 1e9]
    assert len(late) >= 8, (len(poses), deaths[:3])  # 5 Hz for 2 s after the third death
    by_stamp = {stamp_of(t): xy_of(t) for t in truth}
    errors = np.array([np.linalg.norm(xy_of(p) - by_stamp[stamp_of(p)]) for p in late if stamp_of(p) in by_stamp])
    assert len(errors) >= 8 and np.sqrt(np.mean(errors ** 2)) < 6.0, errors
    assert "stopped transmitting" in field.stderr() and "Traceback" not in loc.stderr()
    assert torch.isfinite(torch.as_tensor(np.array([_cov(p) for p in late]))).all()
    # /diagnostics names b3 (unheard for 2 s where the poses say it should be heard), and only beacons that died.
    silent = [set(v.split(",")) for v in (_diagnostic_value(d, "silent_beacons") for d in diag) if v]
    assert any("b3" in named for named in silent), [_diagnostic_value(d, "silent_beacons") for d in diag]
    dead_by_end = {i for i in ids if life[i] < (stamp_of(rss[-1]) - start) * 1e-9}
    assert set().union(*silent) <= dead_by_end, (silent, dead_by_end)


def _diagnostic_value(msg, key: str) -> str | None:
    return next((kv.value for kv in msg.status[0].values if kv.key == key), None)


@pytest.mark.timeout(150)
def test_a_localizer_detecting_failures_reports_dead_beacons_and_keeps_publishing(ros_graph, tmp_path):
    """
    A localizer detecting failures reports two dead beacons and keeps publishing.

    field_node on the office demo layout (interference channels) with b5 and b10 dead from the start, each channel
    in a message of its own (``per_beacon``); localizer_node with ``detect_failures`` names both in /diagnostics (a
    warning) and its poses go on; one without it names none.
    """
    g = ros_graph
    diag = g.collect(DiagnosticArray, "/diagnostics", stream_qos(10))
    poses = g.collect(PoseWithCovarianceStamped, "pose", stream_qos(1000))
    common = {"layout": "office_demo", "diagnostics_period": 0.5, "publish_rate": 10.0}
    field_params = {"layout": "office_demo", "seed": 0, "rate": 10.0, "dead_beacons": "b5,b10",
                    "publish_mode": "per_beacon"}
    plain_args = ["-r", "pose:=pose_plain", "-r", "__node:=plain"]
    with NodeProcess("localizer_node", tmp_path, params={**common, "detect_failures": True},
                     ros_args=["-r", "__node:=detecting"], name="detecting") as loc, \
            NodeProcess("localizer_node", tmp_path, params=common, ros_args=plain_args, name="plain") as plain, \
            NodeProcess("field_node", tmp_path, params=field_params) as field:

        def reported() -> bool:
            return any(d.status[0].name.startswith("detecting") and _diagnostic_value(d, "dead_beacon") == "b5,b10"
                       for d in diag)

        assert g.spin_until(reported, 90), loc.output() + field.output()
        count = len(poses)
        assert g.spin_until(lambda: len(poses) >= count + 10, 10), loc.output()  # it goes on publishing
        assert loc.stop() == 0 and plain.stop() == 0 and field.stop() == 0
    mine = [d for d in diag if d.status[0].name.startswith("detecting")]
    first = next(i for i, d in enumerate(mine) if _diagnostic_value(d, "dead_beacon") == "b5,b10")
    assert mine[first].status[0].level == DiagnosticStatus.WARN and "b5,b10" in mine[first].status[0].message
    assert all(_diagnostic_value(d, "dead_beacon") in ("", "b5", "b10", "b5,b10") for d in mine)
    assert all(_diagnostic_value(d, "dead_beacon") == "" for d in diag if d.status[0].name.startswith("plain"))
    assert "(detecting dead beacons)" in _diagnostic_value(mine[-1], "requested_method")
    assert "Traceback" not in loc.stderr() + plain.stderr()
