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
Tests of ``beacon bag-eval``.

``beacon bag-eval`` on synthetic bags written with rosbags (known errors, covariances, latencies, drops) and on
bags that are not readable.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from beacon_cli.main import main
from beacon_localizer.bagio import SplitBagWriter, open_bag

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types
INF = QosTime(9223372036, 854775807)
QOS = [Qos(QosHistory.UNKNOWN, 0, QosReliability.RELIABLE, QosDurability.VOLATILE, INF, INF,
           QosLiveliness.AUTOMATIC, INF, False)]
N = 20
T0 = 1_700_000_000_000_000_000
STEP = 50_000_000  # 20 Hz


def header(i: int, frame: str):
    sec, nsec = divmod(T0 + i * STEP, 10 ** 9)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame)


def pose_msg(i, x, y, var):
    cov = np.zeros(36)
    cov[0] = cov[7] = var
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    return T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=header(i, "map"), pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov))


def synthetic_messages():
    """
    (topic, msgtype, bag time, message) of a 20-measurement run with two localizers.

    pose_a: +0.3 m in x for the first half, +0.4 m for the second; sigma 0.15 m, so d^2 = 4 (inside the 95 %
    ellipse, 5.99) then 7.1 (outside); latency 5 ms then 15 ms. pose_b: exact, but skips measurements 3 and 7 and
    publishes one pose whose stamp matches no measurement; zero covariance ("unknown").
    """
    rng = np.random.default_rng(7)
    truth = rng.uniform(0, 30, size=(N, 2))
    out = []
    for i in range(N):
        received = T0 + i * STEP + 2_000_000
        rss = T["sensor_msgs/msg/JointState"](header=header(i, "robot"), name=["ch0", "ch1"],
                                              position=np.array([1e-9, 2e-9]), velocity=np.zeros(0),
                                              effort=np.zeros(0))
        gt = T["geometry_msgs/msg/PoseStamped"](header=header(i, "map"), pose=pose_msg(i, *truth[i], 0).pose.pose)
        out.append(("/ground_truth", "geometry_msgs/msg/PoseStamped", received, gt))
        out.append(("/rss", "sensor_msgs/msg/JointState", received, rss))
        first_half = i < N // 2
        out.append(("/pose_a", "geometry_msgs/msg/PoseWithCovarianceStamped",
                    received + (5_000_000 if first_half else 15_000_000),
                    pose_msg(i, truth[i, 0] + (0.3 if first_half else 0.4), truth[i, 1], 0.15 ** 2)))
        if i not in (3, 7):
            out.append(("/pose_b", "geometry_msgs/msg/PoseWithCovarianceStamped", received + 1_000_000,
                        pose_msg(i, truth[i, 0], truth[i, 1], 0.0)))
    stray = pose_msg(0, 1.0, 1.0, 1.0)
    stray.header.stamp.nanosec += 1  # a stamp no measurement has
    out.append(("/pose_b", "geometry_msgs/msg/PoseWithCovarianceStamped", T0 + N * STEP, stray))
    return out


def write_bag(path, storage="mcap", skip=(), messages=None):
    messages = synthetic_messages() if messages is None else messages
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for topic, msgtype, t, msg in messages:
            if topic in skip:
                continue
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=STORE, offered_qos_profiles=QOS)
            writer.write(conns[topic], t, STORE.serialize_cdr(msg, msgtype))
    return path


def run_json(capsys, *args):
    code = main(["bag-eval", *map(str, args), "--json"])
    out = capsys.readouterr().out
    assert code == 0, out
    return json.loads(out)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_known_errors_come_out_exactly(tmp_path, capsys, storage):
    bag = write_bag(tmp_path / "bag", storage)
    report = run_json(capsys, bag, "--thresholds", "0.35", "0.5", "0.1")
    assert set(report) == {"/pose_a", "/pose_b"}
    a, b = report["/pose_a"], report["/pose_b"]
    assert a["count"] == N and a["dropped"] == 0 and a["unmatched"] == 0
    assert a["rmse"] == pytest.approx(math.sqrt((0.3 ** 2 + 0.4 ** 2) / 2), abs=1e-9)
    assert a["median"] == pytest.approx(0.35, abs=1e-9)
    assert a["p95"] == pytest.approx(0.4, abs=1e-9) and a["max"] == pytest.approx(0.4, abs=1e-9)
    assert a["failure_rate"] == {"0.35": 0.5, "0.5": 0.0, "0.1": 1.0}
    assert a["coverage95"] == 0.5
    assert a["latency_ms"] == {"median": pytest.approx(10.0), "p95": pytest.approx(15.0)}
    assert b["count"] == N - 2 and b["dropped"] == 2 and b["unmatched"] == 1
    assert b["rmse"] == pytest.approx(0.0, abs=1e-12) and b["max"] == pytest.approx(0.0, abs=1e-12)
    assert b["coverage95"] == 0.0  # a zero covariance claims certainty it cannot back
    assert b["latency_ms"] == {"median": pytest.approx(1.0), "p95": pytest.approx(1.0)}


def test_pose_topic_selection_and_table(tmp_path, capsys):
    bag = write_bag(tmp_path / "bag")
    assert set(run_json(capsys, bag, "--pose-topics", "pose_b")) == {"/pose_b"}
    assert main(["bag-eval", str(bag)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["topic", "count", "rmse", "median", "p95", "max", ">0.1", ">0.2", ">0.5", "cov95",
                                "lat_med_ms", "lat_p95_ms", "dropped"]
    row_a = table[1].split()
    assert row_a[:6] == ["/pose_a", "20", "0.354", "0.350", "0.400", "0.400"]
    assert row_a[6:] == ["1.000", "1.000", "0.000", "0.500", "10.0", "15.0", "0"]
    assert any("1 pose(s) without ground truth" in line for line in table)


def test_without_rss_latency_and_drops_are_absent(tmp_path, capsys):
    report = run_json(capsys, write_bag(tmp_path / "bag", skip={"/rss"}))
    assert report["/pose_a"]["latency_ms"] is None and report["/pose_a"]["dropped"] is None
    assert report["/pose_a"]["rmse"] == pytest.approx(math.sqrt(0.125), abs=1e-9)


def test_split_bag_from_our_writer_reads_the_same(tmp_path, capsys):
    """The recorder's writer: many split files, one metadata.yaml; same numbers as the single-file bag."""
    bag = tmp_path / "split"
    with SplitBagWriter(bag, "mcap") as writer:
        for k, (topic, msgtype, t, msg) in enumerate(synthetic_messages()):
            if topic not in writer.topics:
                writer.add_topic(topic, msgtype, QOS)
            writer.write(topic, t, STORE.serialize_cdr(msg, msgtype))
            if k % 7 == 6:
                writer.split()
            elif k % 5 == 4:
                writer.flush()
    assert len(writer.files) > 5
    split = run_json(capsys, bag)
    single = run_json(capsys, write_bag(tmp_path / "single"))
    assert split == single
    with open_bag(bag) as reader:
        assert reader.topics["/pose_b"].count == N - 1 and reader.topics["/rss"].offered_qos == tuple(QOS)


def error_line(capsys, *args) -> str:
    code = main(["bag-eval", *map(str, args)])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_missing_topics_are_one_line_errors(tmp_path, capsys):
    no_truth = write_bag(tmp_path / "no_truth", skip={"/ground_truth"})
    assert "ground_truth" in error_line(capsys, no_truth) and "no ground-truth topic" in error_line(capsys, no_truth)
    no_pose = write_bag(tmp_path / "no_pose", skip={"/pose_a", "/pose_b"})
    assert "no geometry_msgs/msg/PoseWithCovarianceStamped topic" in error_line(capsys, no_pose)
    good = write_bag(tmp_path / "good")
    assert "pose_c: pose topic not in the bag" in error_line(capsys, good, "--pose-topics", "pose_c")
    assert "expected geometry_msgs/msg/PoseWithCovarianceStamped" in error_line(capsys, good, "--pose-topics", "rss")
    assert "--thresholds" in error_line(capsys, good, "--thresholds", "-1")


@pytest.mark.parametrize("storage,suffix", [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_truncated_bag_is_a_one_line_error(tmp_path, capsys, storage, suffix):
    bag = write_bag(tmp_path / "bag", storage)
    (storage_file,) = bag.glob(f"*{suffix}")
    data = storage_file.read_bytes()
    storage_file.write_bytes(data[: len(data) // 2])
    line = error_line(capsys, bag)
    assert str(bag) in line and "truncated or corrupt" in line


def test_a_truncated_split_costs_only_that_split_with_one_warning(tmp_path, capsys):
    """
    A truncated split costs only that split, with one warning.

    Four splits, the third cut short: bag-eval runs on the rest (plus what the cut file still holds) and says so
    in one warning line naming the file.
    """
    bag = tmp_path / "split"
    messages = synthetic_messages()
    with SplitBagWriter(bag, "mcap", chunk_size=512) as writer:
        for k, (topic, msgtype, t, msg) in enumerate(messages):
            if topic not in writer.topics:
                writer.add_topic(topic, msgtype, QOS)
            writer.write(topic, t, STORE.serialize_cdr(msg, msgtype))
            if k % 20 == 19:
                writer.split()
    assert len(writer.files) == 4
    damaged = bag / writer.files[2].path
    data = damaged.read_bytes()
    damaged.write_bytes(data[: len(data) * 3 // 5])
    code = main(["bag-eval", str(bag), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: ") and str(damaged) in lines[0], err
    report = json.loads(out)
    full = run_json(capsys, write_bag(tmp_path / "single"))
    assert 0 < report["/pose_a"]["count"] < full["/pose_a"]["count"] == N  # the lost poses only
    with open_bag(bag, warn=None) as reader:
        assert reader.topics["/ground_truth"].count < N
        assert reader.topics["/rss"].type_hash == STORE.hash_rihs01("sensor_msgs/msg/JointState")


def test_non_bag_paths_are_one_line_errors(tmp_path, capsys):
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    assert "not a rosbag2 bag" in error_line(capsys, text)
    assert "no such bag" in error_line(capsys, tmp_path / "missing")
    (tmp_path / "empty_dir").mkdir()
    assert "without metadata.yaml" in error_line(capsys, tmp_path / "empty_dir")
    fake = tmp_path / "fake.mcap"
    fake.write_bytes(b"not an mcap file at all")
    assert "truncated or corrupt" in error_line(capsys, fake)
    bag = write_bag(tmp_path / "bag")
    next(bag.glob("*.mcap")).unlink()
    assert "truncated or corrupt" in error_line(capsys, bag)  # metadata lists a storage file that is gone
