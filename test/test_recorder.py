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
recorder_node and ``beacon play`` across real processes over real DDS (loopback, a domain per test).

The publisher is this file run as a script (``python test_recorder.py publish ...``): it publishes rss /
ground_truth / pose topics at a fixed rate plus a latched layout and logs every message it sent, so the tests can
check the bag holds exactly those messages, in order, without gaps. Complete bags are read back with ``rosbags``
directly (an independent reader); bags a SIGKILL left unfinished with ``beacon_localizer.bagio.open_bag`` (rosbags
refuses an MCAP file without footer, as rosbag2 would until ``ros2 bag reindex``).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sqlite3
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

HERE = Path(__file__).resolve()
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TYPES = {"/rss": "sensor_msgs/msg/JointState", "/ground_truth": "geometry_msgs/msg/PoseStamped",
         "/pose": POSE, "/pose_net": POSE, "/layout": "std_msgs/msg/String"}
LAYOUT_TEXT = "beacons: []  # test layout\n"


# ------------------------------------------------------------------------------------------------ helpers


def spawn(args: list[str], log: Path) -> subprocess.Popen:
    """Start a child process with the whole environment (ROS_DOMAIN_ID from the ros_domain fixture) and a log file."""
    fh = open(log, "wb")
    try:
        return subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, env=dict(os.environ))
    finally:
        fh.close()


def recorder(ns: str, bag: Path, log: Path, *extra: str, topics="[rss,ground_truth,pose,pose_net,layout]"):
    return spawn([sys.executable, "-m", "beacon_localizer.recorder_node", "--ros-args", "-r", f"__ns:={ns}",
                  "-p", f"output:={bag}", "-p", f"topics:={topics}", "-p", "poll_seconds:=0.1", *extra], log)


def publisher(ns: str, log: Path, count: int, rate: float = 20.0):
    return spawn([sys.executable, str(HERE), "publish", "--namespace", ns, "--count", str(count), "--rate",
                  str(rate), "--log", str(log.with_suffix(".jsonl"))], log)


def wait_until(predicate, timeout: float, what: str, *procs: subprocess.Popen, logs=()):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        for p in procs:
            if p.poll() is not None:
                break
        time.sleep(0.05)
    text = "\n".join(Path(f).read_text(errors="replace")[-2000:] for f in logs if Path(f).exists())
    raise AssertionError(f"timed out waiting for {what}\n{text}")


def finish(proc: subprocess.Popen, sig=signal.SIGINT, timeout: float = 15.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


def metadata_count(bag: Path) -> int:
    import yaml
    try:
        return yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["message_count"]
    except (OSError, TypeError, KeyError):
        return -1


def read_bag(bag: Path, ns: str = "") -> tuple[dict, list[tuple[str, int, bytes]]]:
    """(topic -> connection, [(topic, bag time, data)]) straight from rosbags, topic names without ``ns``."""
    from rosbags.rosbag2 import Reader

    def name(topic: str) -> str:
        assert topic.startswith(ns + "/"), topic
        return topic[len(ns):]

    with Reader(bag) as reader:
        conns = {name(c.topic): c for c in reader.connections}
        return conns, [(name(c.topic), t, bytes(d)) for c, t, d in reader.messages()]


def read_killed_bag(bag: Path, ns: str = "") -> tuple[dict, list[tuple[str, int, bytes]], list[str]]:
    """Like :func:`read_bag` through ``open_bag`` (which recovers unfinished files), plus its warning lines."""
    from beacon_localizer.bagio import open_bag

    def name(topic: str) -> str:
        assert topic.startswith(ns + "/"), topic
        return topic[len(ns):]

    with open_bag(bag, warn=None) as reader:
        conns = {name(t.name): SimpleNamespace(msgtype=t.msgtype, msgcount=t.count,
                                               ext=SimpleNamespace(offered_qos_profiles=list(t.offered_qos)))
                 for t in reader.topics.values()}
        return conns, [(name(m.topic), m.timestamp, m.data) for m in reader.messages()], reader.warnings


def real_type_hash(msgtype: str) -> str:
    """
    Return the RIHS01 hash rosidl generated for ``msgtype``.

    Read from share/<pkg>/msg/<Type>.json of the installed package.
    """
    from ament_index_python.packages import get_package_share_directory
    pkg, kind, name = msgtype.split("/")
    info = json.loads((Path(get_package_share_directory(pkg)) / kind / f"{name}.json").read_text())
    return next(h["hash_string"] for h in info["type_hashes"] if h["type_name"] == msgtype)


def mcap_records(path: Path) -> list[tuple[int, bytes]]:
    """
    Read (opcode, body) of the top-level records of an MCAP file.

    (opcode, body) of the top-level records of an MCAP file (a plain reading of the MCAP spec, independent of
    the code under test); stops at the end of the file or at a record cut short.
    """
    data = path.read_bytes()
    assert data[:8] == b"\x89MCAP0\r\n"
    out, at = [], 8
    while at + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, at)
        if at + 9 + length > len(data):
            break
        out.append((opcode, data[at + 9:at + 9 + length]))
        at += 9 + length
    return out


def mcap_string(body: bytes, at: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", body, at)
    return body[at + 4:at + 4 + n].decode(), at + 4 + n


def mcap_string_map(body: bytes, at: int) -> dict[str, str]:
    (n,) = struct.unpack_from("<I", body, at)
    at, end, out = at + 4, at + 4 + n, {}
    while at < end:
        key, at = mcap_string(body, at)
        out[key], at = mcap_string(body, at)
    return out


def mcap_channels_and_metadata(path: Path) -> tuple[dict[str, dict[str, str]], list[dict]]:
    """Channel topic -> channel metadata, and the ``rosbag2`` metadata records' serialized_metadata (parsed)."""
    import yaml
    channels, metadata = {}, []
    for opcode, body in mcap_records(path):
        if opcode == 0x04:  # Channel: id, schema id, topic, message encoding, metadata
            topic, at = mcap_string(body, 4)
            _, at = mcap_string(body, at)
            channels[topic] = mcap_string_map(body, at)
        elif opcode == 0x0C:  # Metadata: name, metadata
            name, at = mcap_string(body, 0)
            if name == "rosbag2":
                metadata.append(yaml.safe_load(mcap_string_map(body, at)["serialized_metadata"]))
    return channels, metadata


def published(log: Path) -> list[dict]:
    path = log.with_suffix(".jsonl")
    lines = path.read_text().splitlines() if path.exists() else []
    return [json.loads(line) for line in lines if line.endswith("}")]


def by_topic(messages):
    out: dict[str, list] = {}
    for topic, t, data in messages:
        out.setdefault(topic, []).append((t, data))
    return out


def expected_content(topic: str, entry: dict):
    """Return what the publisher put in message ``entry`` of ``topic`` (see publisher_main)."""
    i, stamp = entry["i"], entry["stamp"]
    if topic == "/layout":
        return LAYOUT_TEXT
    if topic == "/rss":
        return stamp, [float(i), -float(i)]
    offset = {"/ground_truth": 0.0, "/pose": 0.3, "/pose_net": 0.4}[topic]
    return stamp, round(0.1 * i + offset, 9)


def recorded_content(topic: str, msg):
    if topic == "/layout":
        return msg.data
    stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
    if topic == "/rss":
        return stamp, msg.position.tolist()
    pose = msg.pose if topic == "/ground_truth" else msg.pose.pose
    if topic != "/ground_truth":
        assert msg.pose.covariance[0] == msg.pose.covariance[7] == 0.04
    return stamp, round(pose.position.x, 9)


def check_bag_against_publisher(bag: Path, pub_log: Path, ns: str, messages=None):
    """
    Check the bag against the publisher's log.

    Every recorded message is one the publisher sent, per topic in order with no gap or duplicate; returns the
    connections and, per topic, the publisher-log entries of the recorded messages. ``messages``: (connections,
    messages) already read (default: :func:`read_bag`).
    """
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    conns, messages = read_bag(bag, ns) if messages is None else messages
    sent: dict[str, list[dict]] = {}
    for entry in published(pub_log):
        sent.setdefault(entry["topic"], []).append(entry)
    recorded = {}
    for topic, items in by_topic(messages).items():
        assert conns[topic].msgtype == TYPES[topic]
        content = [recorded_content(topic, store.deserialize_cdr(d, TYPES[topic])) for _, d in items]
        expected = [expected_content(topic, e) for e in sent[topic]]
        start = expected.index(content[0])
        assert content == expected[start:start + len(content)], f"{topic}: gap, duplicate or altered message"
        times = [t for t, _ in items]
        assert times == sorted(times)
        recorded[topic] = sent[topic][start:start + len(content)]
    return conns, recorded


@pytest.fixture
def ros_env(ros_domain, tmp_path, monkeypatch):
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    return tmp_path


@pytest.fixture
def ns() -> str:
    """Return a namespace of this test's own: parallel test runs that happen to share the DDS domain stay apart."""
    return f"/t{uuid.uuid4().hex[:10]}"


# ------------------------------------------------------------------------------------------------ tests


SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}


def string_payloads(n: int, pad: int = 0) -> list[bytes]:
    from beacon_localizer.bagio import typestore
    store = typestore()
    return [store.serialize_cdr(store.types["std_msgs/msg/String"](data=f"m{i}" + "x" * pad), TYPES["/layout"])
            for i in range(n)]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_writer_on_disk_is_always_a_valid_bag(tmp_path, storage):
    """
    The writer on disk is always a valid bag.

    What a SIGKILL would leave at each point (a copy of the bag directory taken while the writer is open): a
    metadata.yaml naming the one storage file, and every message written before the last flush, no more.
    """
    import yaml
    from beacon_localizer.bagio import SplitBagWriter, make_qos
    from beacon_sim.errors import ConfigError
    bag = tmp_path / "bag"
    storage_file = f"bag_0{SUFFIX[storage]}"

    def killed_copy(name: str) -> Path:
        copy = tmp_path / name
        shutil.copytree(bag, copy)
        return copy

    writer = SplitBagWriter(bag, storage, fsync=False).open()
    with pytest.raises(ConfigError, match="truncated or corrupt"):  # killed before any message: nothing to read
        read_killed_bag(killed_copy("k0"))
    writer.add_topic("/layout", TYPES["/layout"], [make_qos(3, 0, 1, 1, 2 ** 63 - 1, 2 ** 63 - 1, 1, 2 ** 63 - 1)])
    payload = string_payloads(7)
    for i in range(3):
        writer.write("/layout", 100 + i, payload[i])
    assert writer.flush() and not writer.flush()  # nothing new: nothing to do
    for i in range(3, 7):
        writer.write("/layout", 100 + i, payload[i])
    killed = killed_copy("k1")
    conns, messages, warnings = read_killed_bag(killed)  # m3..m6 came after the last flush
    assert [(t, d) for _, t, d in messages] == [(100 + i, payload[i]) for i in range(3)]
    assert len(warnings) == 1 and str(killed / storage_file) in warnings[0] and "3 message(s)" in warnings[0]
    meta = yaml.safe_load((killed / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["relative_file_paths"] == [storage_file] and meta["message_count"] == 3
    assert meta["ros_distro"] == "jazzy"
    assert writer.flush()
    conns, messages, warnings = read_killed_bag(killed_copy("k2"))
    assert [d for _, _, d in messages] == payload and len(warnings) == 1
    writer.close()
    conns, messages = read_bag(bag)  # the finished bag, read by rosbags
    assert [(t, d) for _, t, d in messages] == [(100 + i, p) for i, p in enumerate(payload)]
    assert conns["/layout"].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
    assert sorted(p.name for p in bag.iterdir()) == sorted([storage_file, "metadata.yaml"])  # no WAL left behind
    assert read_killed_bag(bag)[2] == []  # a finished bag reads without warning


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_truncated_split_is_read_with_one_warning_and_costs_only_itself(tmp_path, storage):
    from beacon_localizer.bagio import SplitBagWriter, open_bag
    bag = tmp_path / "bag"
    payload = string_payloads(180, pad=40)
    with SplitBagWriter(bag, storage, fsync=False, chunk_size=1024) as writer:
        writer.add_topic("/layout", TYPES["/layout"])
        for i, p in enumerate(payload):
            writer.write("/layout", 1000 + i, p)
            if i % 60 == 59:
                writer.split()
    assert [f.path for f in writer.files] == [f"bag_{k}{SUFFIX[storage]}" for k in range(3)]
    damaged = bag / writer.files[1].path
    data = damaged.read_bytes()
    damaged.write_bytes(data[: len(data) * 2 // 3])
    lines: list[str] = []
    with open_bag(bag, warn=lines.append) as reader:
        got = [(m.timestamp, m.data) for m in reader.messages()]
        got_again = [m.data for m in reader.messages()]
    assert len(lines) == 1 and str(damaged) in lines[0], lines  # once, naming the file
    assert [d for _, d in got] == got_again
    first, last = [(1000 + i, p) for i, p in enumerate(payload[:60])], [(1120 + i, p) for i, p in
                                                                        enumerate(payload[120:])]
    assert got[:60] == first and got[-60:] == last  # the other splits: every message
    salvaged = got[60:-60]
    assert salvaged == [(1060 + i, p) for i, p in enumerate(payload[60:60 + len(salvaged)])]  # nothing invented
    if storage == "mcap":
        assert len(salvaged) >= 20, len(salvaged)  # every complete chunk before the cut


def test_verbs_that_read_bags_exit_2_with_one_line_when_nothing_is_readable(tmp_path, capsys):
    from beacon_cli.main import main
    from beacon_localizer.bagio import SplitBagWriter
    bag = tmp_path / "bag"
    with SplitBagWriter(bag, "mcap", fsync=False) as writer:
        writer.add_topic("/rss", TYPES["/layout"])
        for i, p in enumerate(string_payloads(50)):
            writer.write("/rss", 1000 + i, p)
    storage_file = bag / "bag_0.mcap"
    storage_file.write_bytes(storage_file.read_bytes()[:40])  # the header and no more
    for args in (["bag-eval", str(bag)], ["play", str(bag)], ["replay", str(bag), "--csv", str(tmp_path / "p.csv")],
                 ["bag-eval", str(storage_file)]):
        code = main(args)
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and "truncated or corrupt" in lines[0], (args, err)
        assert "Traceback" not in err


@pytest.mark.timeout(90)
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_records_live_run_and_stops_cleanly_on_sigint(ros_env, ns, storage):
    """Default settings, as ``ros2 bag record``: one storage file for the whole run, rosbag2 Jazzy's metadata."""
    import yaml
    from rosbags.interfaces import QosDurability, QosReliability
    bag, rec_log, pub_log = ros_env / "run", ros_env / "recorder.log", ros_env / "publisher.log"
    rec = recorder(ns, bag, rec_log, "-p", f"storage:={storage}")
    try:
        # Topics appear only after the recorder runs: it must find them by polling the graph.
        wait_until(lambda: (bag / "metadata.yaml").exists(), 20, "the recorder to start", rec, logs=[rec_log])
    except AssertionError:
        finish(rec)
        raise
    pub = publisher(ns, pub_log, count=60)  # 3 s at 20 Hz
    try:
        assert pub.wait(60) == 0, pub_log.read_text()
        expected = 4 * 60 + 1  # rss, ground_truth, pose, pose_net + the latched layout
        wait_until(lambda: metadata_count(bag) == expected, 20, "every message in the bag's metadata", rec,
                   logs=[rec_log])
    finally:
        assert finish(rec) == 0, rec_log.read_text()
        finish(pub)

    conns, recorded = check_bag_against_publisher(bag, pub_log, ns)
    assert {t: len(v) for t, v in recorded.items()} == {"/rss": 60, "/ground_truth": 60, "/pose": 60,
                                                        "/pose_net": 60, "/layout": 1}
    # Offered QoS as the publishers reported it: reliable everywhere, the layout latched.
    for topic, conn in conns.items():
        (qos,) = conn.ext.offered_qos_profiles
        assert qos.reliability == QosReliability.RELIABLE
        assert qos.durability == (QosDurability.TRANSIENT_LOCAL if topic == "/layout" else QosDurability.VOLATILE)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == storage and meta["ros_distro"] == "jazzy"
    storage_file = f"run_0{SUFFIX[storage]}"
    assert meta["relative_file_paths"] == [storage_file], "no split by default"
    assert [f["path"] for f in meta["files"]] == [storage_file]
    assert sum(f["message_count"] for f in meta["files"]) == meta["message_count"] == expected
    assert {e["topic_metadata"]["name"]: e["message_count"] for e in meta["topics_with_message_count"]} == \
        {ns + t: len(v) for t, v in recorded.items()}
    hashes = {e["topic_metadata"]["name"][len(ns):]: e["topic_metadata"]["type_description_hash"]
              for e in meta["topics_with_message_count"]}
    assert hashes == {t: real_type_hash(TYPES[t]) for t in recorded}
    assert sorted(p.name for p in bag.iterdir()) == sorted([storage_file, "metadata.yaml"])  # no WAL left behind

    # Inside the storage file, where rosbag2 Jazzy puts them: the type hash per topic, ros_distro in the metadata.
    if storage == "mcap":
        from rosbags.rosbag2.storage_mcap import McapReader
        channels, records = mcap_channels_and_metadata(bag / storage_file)
        assert {t[len(ns):]: c["topic_type_hash"] for t, c in channels.items()} == hashes
        assert all(yaml.safe_load(c["offered_qos_profiles"]) for c in channels.values())
        assert len(records) == 2 and all(r["ros_distro"] == "jazzy" for r in records)  # at open and at close
        assert records[-1]["message_count"] == expected
        reader = McapReader(bag / storage_file)  # rosbags reads the same channel metadata from the summary
        reader.open()
        try:
            found = {c.topic[len(ns):]: mcap_string_map(struct.pack("<I", len(c.metadata)) + c.metadata, 0)
                     for c in reader.channels.values()}
        finally:
            reader.close()
        assert {t: m["topic_type_hash"] for t, m in found.items()} == hashes
    else:
        with sqlite3.connect(bag / storage_file) as db:
            assert db.execute("SELECT schema_version, ros_distro FROM schema").fetchall() == [(4, "jazzy")]
            topics = dict(db.execute("SELECT name, type_description_hash FROM topics").fetchall())
            assert {t[len(ns):]: h for t, h in topics.items()} == hashes
            stored = [yaml.safe_load(m) for (m,) in db.execute("SELECT metadata FROM metadata ORDER BY id")]
            assert stored[-1]["ros_distro"] == "jazzy" and stored[-1]["message_count"] == expected

    # The recording evaluates: the publisher's poses are off by exactly 0.3 (pose) and 0.4 (pose_net).
    from beacon_cli.cmd_bag_eval import evaluate_bag
    reports = evaluate_bag(str(bag), truth_topic=f"{ns}/ground_truth", rss_topic=f"{ns}/rss")
    assert set(reports) == {f"{ns}/pose", f"{ns}/pose_net"}
    for topic, offset in (("/pose", 0.3), ("/pose_net", 0.4)):
        r = reports[ns + topic]
        assert r.errors.count == 60 and r.dropped == 0 and r.unmatched == 0
        assert r.errors.rmse == pytest.approx(offset, abs=1e-9) and r.errors.max == pytest.approx(offset, abs=1e-9)
        assert r.coverage95 == 1.0  # sigma 0.2: d^2 = 2.25 and 4 < 5.99
        assert -1000.0 < r.latency_median_ms < 1000.0  # pose and rss leave the publisher together


@pytest.mark.timeout(90)
@pytest.mark.parametrize("storage,sig", [("mcap", signal.SIGINT), ("sqlite3", signal.SIGTERM)])
def test_interrupt_mid_write_keeps_everything_up_to_the_signal(ros_env, ns, storage, sig):
    """With ``split_seconds`` (rosbag2's --max-bag-duration) the recording rolls over to new files."""
    import yaml
    bag, rec_log, pub_log = ros_env / "run", ros_env / "recorder.log", ros_env / "publisher.log"
    rec = recorder(ns, bag, rec_log, "-p", f"storage:={storage}", "-p", "split_seconds:=0.3",
                   "-p", "flush_seconds:=0.2")
    pub = publisher(ns, pub_log, count=0, rate=100.0)
    try:
        wait_until(lambda: metadata_count(bag) > 50, 30, "a first flush", rec, pub, logs=[rec_log, pub_log])
        time.sleep(0.6)
        sent_at_signal = len([e for e in published(pub_log) if e["topic"] == "/rss"])
        assert finish(rec, sig) == 0, rec_log.read_text()
    finally:
        finish(rec)
        finish(pub)
    _, recorded = check_bag_against_publisher(bag, pub_log, ns)
    last_index = recorded["/rss"][-1]["i"]
    # Only messages still in flight when the signal came may be missing (generous bound for a loaded machine).
    assert last_index >= sent_at_signal - 1 - 25, (last_index, sent_at_signal)
    assert recorded["/layout"] and len(recorded["/rss"]) >= 10
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert len(meta["relative_file_paths"]) >= 2, "split_seconds should have rolled over to new files"
    assert sorted(p.name for p in bag.iterdir()) == sorted(meta["relative_file_paths"] + ["metadata.yaml"])


@pytest.mark.timeout(90)
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sigkill_keeps_everything_up_to_the_last_flush(ros_env, ns, storage):
    """
    SIGKILL keeps everything up to the last flush.

    No split (the default): the one storage file is unfinished after a SIGKILL, yet every message up to the last
    flush reads back (one warning naming the file), gap-free, and at most about flush_seconds is lost.
    """
    bag, rec_log, pub_log = ros_env / "run", ros_env / "recorder.log", ros_env / "publisher.log"
    flush = 0.5
    rec = recorder(ns, bag, rec_log, "-p", f"storage:={storage}", "-p", f"flush_seconds:={flush}")
    pub = publisher(ns, pub_log, count=0, rate=100.0)
    try:
        wait_until(lambda: metadata_count(bag) > 50, 30, "a first flush", rec, pub, logs=[rec_log, pub_log])
        time.sleep(1.2)
        flushed = metadata_count(bag)  # metadata.yaml describes the bag as of the last flush
        rec.kill()
        killed_at = time.time_ns()
        rec.wait(10)
    finally:
        finish(rec)
        finish(pub)
    storage_file = bag / f"run_0{SUFFIX[storage]}"
    # A kill in the middle of the atomic metadata rewrite leaves its hidden temporary file; nothing else is there.
    assert sorted(p.name for p in bag.iterdir() if not p.name.endswith(("-wal", "-shm"))
                  and not (p.name.startswith(".metadata.yaml.") and p.name.endswith(".tmp"))) == \
        sorted([storage_file.name, "metadata.yaml"])
    last_flush = metadata_count(bag)  # what the last completed flush recorded before the kill
    conns, messages, warnings = read_killed_bag(bag, ns)
    assert len(warnings) == 1 and str(storage_file) in warnings[0], warnings
    _, recorded = check_bag_against_publisher(bag, pub_log, ns, messages=(conns, messages))
    # SIGKILL loses only what came after the last flush: everything that flush described reads back. (How long
    # that is in seconds, flush_seconds plus however long the machine held the recorder up, is not asserted.)
    assert len(messages) >= last_flush >= flushed > 50, (len(messages), last_flush, flushed)
    assert recorded["/layout"]
    last = recorded["/rss"][-1]["stamp"]
    assert last < killed_at


@pytest.mark.timeout(60)
@pytest.mark.parametrize("storage,sig", [("mcap", signal.SIGINT), ("sqlite3", signal.SIGTERM)])
def test_signal_right_after_start_leaves_an_empty_readable_bag(ros_env, ns, storage, sig):
    bag, rec_log = ros_env / "run", ros_env / "recorder.log"
    rec = recorder(ns, bag, rec_log, "-p", f"storage:={storage}")
    try:
        wait_until(lambda: (bag / "metadata.yaml").exists(), 20, "the bag to be created", rec, logs=[rec_log])
    finally:
        code = finish(rec, sig)
    assert code == 0, rec_log.read_text()
    conns, messages = read_bag(bag, ns)
    assert messages == [] and conns == {}
    assert "Traceback" not in rec_log.read_text()


@pytest.mark.timeout(60)
def test_bad_parameters_exit_2_with_one_line(ros_env):
    existing = ros_env / "exists"
    existing.mkdir()
    cases = [(["-p", f"output:={ros_env / 'a'}", "-p", "storage:=tape"], "storage"),
             (["-p", f"output:={existing}"], "exists already"),
             (["-p", f"output:={ros_env / 'b'}", "-p", "split_seconds:=-1.0"], "split_seconds")]
    for args, needle in cases:
        done = subprocess.run([sys.executable, "-m", "beacon_localizer.recorder_node", "--ros-args", *args],
                              capture_output=True, text=True, timeout=30, env=dict(os.environ))
        assert done.returncode == 2, done.stderr
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and needle in lines[0], done.stderr
    assert not (ros_env / "a").exists() and not (ros_env / "b").exists()


@pytest.mark.timeout(60)
def test_play_republishes_bytes_with_scaled_timing_and_clock(ros_env, ns):
    import rclpy
    from rclpy.qos import QoSProfile
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    store = get_typestore(Stores.ROS2_JAZZY)
    inf = QosTime(9223372036, 854775807)

    def qos(durability):
        return Qos(QosHistory.UNKNOWN, 0, QosReliability.RELIABLE, durability, inf, inf, QosLiveliness.AUTOMATIC,
                   inf, False)

    t0, step, n = 1_700_000_000_000_000_000, 100_000_000, 11  # 11 RSS messages over 1 s of bag time
    bag = ros_env / "synthetic"
    T = store.types
    payloads = []
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        rss = writer.add_connection(f"{ns}/rss", TYPES["/rss"], typestore=store,
                                    offered_qos_profiles=[qos(QosDurability.VOLATILE)])
        layout = writer.add_connection(f"{ns}/layout", TYPES["/layout"], typestore=store,
                                       offered_qos_profiles=[qos(QosDurability.TRANSIENT_LOCAL)])
        writer.write(layout, t0, store.serialize_cdr(T["std_msgs/msg/String"](data=LAYOUT_TEXT), TYPES["/layout"]))
        for i in range(n):
            stamp = T["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=i * step)
            msg = T[TYPES["/rss"]](header=T["std_msgs/msg/Header"](stamp=stamp, frame_id="robot"),
                                   name=["ch0", "ch1"], position=np.array([i, -i], dtype=float),
                                   velocity=np.zeros(0), effort=np.zeros(0))
            payloads.append(store.serialize_cdr(msg, TYPES["/rss"]))
            writer.write(rss, t0 + i * step, payloads[-1])

    from beacon_sim.ros_env import ensure_ros_environment
    ensure_ros_environment()
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("play_listener", context=context)
        got: dict[str, list] = {"rss": [], "clock": [], "layout": []}
        node.create_subscription(JointState, f"{ns}/rss", lambda m: got["rss"].append((time.monotonic(), m)),
                                 QoSProfile(depth=100), raw=True)
        node.create_subscription(Clock, "/clock", lambda m: got["clock"].append(m), QoSProfile(depth=100))
        node.create_subscription(String, f"{ns}/layout", lambda m: got["layout"].append(m), QoSProfile(depth=10))
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        log = ros_env / "play.log"
        play = spawn([sys.executable, "-m", "beacon_cli.main", "play", str(bag), "--rate", "2", "--clock", "50",
                      "--wait-for", f"{ns}/rss", f"{ns}/layout", "clock", "--delay", "0.3"], log)
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and (play.poll() is None or len(got["rss"]) < n):
            executor.spin_once(timeout_sec=0.05)
        assert play.wait(5) == 0, log.read_text()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)

    assert [bytes(m) for _, m in got["rss"]] == payloads
    span = got["rss"][-1][0] - got["rss"][0][0]
    assert 0.35 < span < 0.9, span  # 1 s of bag time at rate 2 (loose: the machine is shared)
    assert [m.data for m in got["layout"]] == [LAYOUT_TEXT]
    clock = [m.clock.sec * 10 ** 9 + m.clock.nanosec for m in got["clock"]]
    assert clock == sorted(clock) and clock[0] == t0
    assert clock[-1] >= t0 + (n - 1) * step - 200_000_000 and clock[-1] <= t0 + n * step


# ------------------------------------------------------------------------------------------------ publisher


def publisher_main(argv: list[str]) -> int:
    """
    Publish ``count`` rounds of rss/ground_truth/pose/pose_net at ``rate`` Hz and log every message.

    Publish ``count`` (0: until SIGINT/SIGTERM) rounds of rss/ground_truth/pose/pose_net at ``rate`` Hz after
    the layout (latched) and once every topic has a subscriber; log every message (index, stamp) as JSON lines.
    """
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--log", required=True)
    ap.add_argument("--namespace", default="")
    args = ap.parse_args(argv)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(1))
    sys.path.insert(0, str(HERE.parent.parent))
    from beacon_sim.ros_env import ensure_ros_environment
    ensure_ros_environment()
    import rclpy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("test_publisher", namespace=args.namespace)
    reliable = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {"/rss": node.create_publisher(JointState, "rss", reliable),
            "/ground_truth": node.create_publisher(PoseStamped, "ground_truth", reliable),
            "/pose": node.create_publisher(PoseWithCovarianceStamped, "pose", reliable),
            "/pose_net": node.create_publisher(PoseWithCovarianceStamped, "pose_net", reliable)}
    layout = node.create_publisher(String, "layout", latched)
    out = open(args.log, "w")

    def send(topic, pub, msg, i, stamp):
        # Publish the message object: rclpy's serialize_message() output carries trailing padding that the wire
        # format does not (and that rosbags refuses), so the log records the content, not the bytes.
        pub.publish(msg)
        out.write(json.dumps({"topic": topic, "i": i, "stamp": stamp}) + "\n")
        out.flush()

    send("/layout", layout, String(data=LAYOUT_TEXT), 0, 0)  # before anyone listens: durability delivers it
    deadline = time.monotonic() + 30
    while not stop and any(p.get_subscription_count() < 1 for p in pubs.values()):
        if time.monotonic() > deadline:
            print("no recorder subscribed", file=sys.stderr)
            return 1
        time.sleep(0.02)
    i, next_time = 0, time.monotonic()
    while not stop and (args.count == 0 or i < args.count):
        now_ns = time.time_ns()
        stamp = node.get_clock().now().to_msg()
        stamp.sec, stamp.nanosec = divmod(now_ns, 10 ** 9)
        rss = JointState(name=["ch0", "ch1"], position=[float(i), -float(i)])
        rss.header.stamp, rss.header.frame_id = stamp, "robot"
        truth = PoseStamped()
        truth.header.stamp, truth.header.frame_id = stamp, "map"
        truth.pose.position.x, truth.pose.position.y = 0.1 * i, 1.0
        send("/rss", pubs["/rss"], rss, i, now_ns)
        send("/ground_truth", pubs["/ground_truth"], truth, i, now_ns)
        for topic, offset in (("/pose", 0.3), ("/pose_net", 0.4)):
            pose = PoseWithCovarianceStamped()
            pose.header.stamp, pose.header.frame_id = stamp, "map"
            pose.pose.pose.position.x, pose.pose.pose.position.y = 0.1 * i + offset, 1.0
            pose.pose.covariance[0] = pose.pose.covariance[7] = 0.04
            send(topic, pubs[topic], pose, i, now_ns)
        i += 1
        next_time += 1.0 / args.rate
        time.sleep(max(0.0, next_time - time.monotonic()))
    if not stop:  # finished its count: make sure the recorder has everything (a stopped run may have lost it)
        for pub in [*pubs.values(), layout]:
            pub.wait_for_all_acked(Duration(seconds=5))
    out.close()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "publish":
    sys.exit(publisher_main(sys.argv[2:]))
