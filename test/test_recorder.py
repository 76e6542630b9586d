"""recorder_node and ``beacon play`` across real processes over real DDS (loopback, a domain per test).

The publisher is this file run as a script (``python test_recorder.py publish ...``): it publishes rss /
ground_truth / pose topics at a fixed rate plus a latched layout and logs every message it sent, so the tests can
check the bag holds exactly those messages, in order, without gaps. Bags are read back with ``rosbags`` directly.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve()
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TYPES = {"/rss": "sensor_msgs/msg/JointState", "/ground_truth": "geometry_msgs/msg/PoseStamped",
         "/pose": POSE, "/pose_net": POSE, "/layout": "std_msgs/msg/String"}
LAYOUT_TEXT = "beacons: []  # test layout\n"


# ------------------------------------------------------------------------------------------------ helpers


def spawn(args: list[str], log: Path) -> subprocess.Popen:
    """A child process with the whole environment (ROS_DOMAIN_ID from the ros_domain fixture) and a log file."""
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
    """What the publisher put in message ``entry`` of ``topic`` (see publisher_main)."""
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


def check_bag_against_publisher(bag: Path, pub_log: Path, ns: str):
    """Every recorded message is one the publisher sent, per topic in order with no gap or duplicate; returns the
    connections and, per topic, the publisher-log entries of the recorded messages."""
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    conns, messages = read_bag(bag, ns)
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
    """A namespace of this test's own: parallel test runs that happen to share the DDS domain stay apart."""
    return f"/t{uuid.uuid4().hex[:10]}"


# ------------------------------------------------------------------------------------------------ tests


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_split_writer_on_disk_is_always_a_valid_bag(tmp_path, storage):
    """What a SIGKILL would leave at each point: the finished splits only, described by a valid metadata.yaml."""
    from beacon_localizer.bagio import SplitBagWriter, make_qos
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types
    bag = tmp_path / "bag"
    writer = SplitBagWriter(bag, storage).open()
    assert read_bag(bag) == ({}, [])  # killed before anything: empty but readable
    writer.add_topic("/layout", TYPES["/layout"], [make_qos(3, 0, 1, 1, 2 ** 63 - 1, 2 ** 63 - 1, 1, 2 ** 63 - 1)])
    payload = [store.serialize_cdr(T["std_msgs/msg/String"](data=f"m{i}"), TYPES["/layout"]) for i in range(7)]
    for i in range(3):
        writer.write("/layout", 100 + i, payload[i])
    assert writer.flush() and not writer.flush()  # nothing new: no empty split
    for i in range(3, 7):
        writer.write("/layout", 100 + i, payload[i])
    conns, messages = read_bag(bag)  # the open split (m3..m6) is not in the bag yet
    assert [d for _, _, d in messages] == payload[:3] and conns["/layout"].msgcount == 3
    writer.close()
    conns, messages = read_bag(bag)
    assert [(t, d) for _, t, d in messages] == [(100 + i, p) for i, p in enumerate(payload)]
    assert conns["/layout"].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
    assert len(writer.files) == 2 and not (bag / ".open").exists()


def test_reading_a_killed_bag_removes_its_empty_staging_folder_only(tmp_path):
    """A SIGKILL between splits leaves an empty .open/ (with an empty split folder): the next read removes it. A
    staging folder with a file (a split being written) is left alone."""
    from beacon_localizer.bagio import SplitBagWriter, open_bag
    bag = tmp_path / "bag"
    SplitBagWriter(bag, "mcap").open().close()
    (bag / ".open" / "bag_1").mkdir(parents=True)
    with open_bag(bag) as reader:
        assert reader.topics == {}
    assert not (bag / ".open").exists()
    (bag / ".open" / "bag_1").mkdir(parents=True)
    (bag / ".open" / "bag_1" / "bag_1_0.mcap").write_bytes(b"partial")
    with open_bag(bag):
        pass
    assert (bag / ".open" / "bag_1" / "bag_1_0.mcap").exists()



@pytest.mark.timeout(90)
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_records_live_run_and_stops_cleanly_on_sigint(ros_env, ns, storage):
    import yaml
    from rosbags.interfaces import QosDurability, QosReliability
    bag, rec_log, pub_log = ros_env / "run", ros_env / "recorder.log", ros_env / "publisher.log"
    rec = recorder(ns, bag, rec_log, "-p", f"storage:={storage}", "-p", "split_seconds:=0.5")
    try:
        # Topics appear only after the recorder runs: it must find them by polling the graph.
        wait_until(lambda: (bag / "metadata.yaml").exists(), 20, "the recorder to start", rec, logs=[rec_log])
    except AssertionError:
        finish(rec)
        raise
    pub = publisher(ns, pub_log, count=30)
    try:
        assert pub.wait(60) == 0, pub_log.read_text()
        expected = 4 * 30 + 1  # rss, ground_truth, pose, pose_net + the latched layout
        wait_until(lambda: metadata_count(bag) == expected, 20, "every message in the bag's metadata", rec,
                   logs=[rec_log])
    finally:
        assert finish(rec) == 0, rec_log.read_text()
        finish(pub)

    conns, recorded = check_bag_against_publisher(bag, pub_log, ns)
    assert {t: len(v) for t, v in recorded.items()} == {"/rss": 30, "/ground_truth": 30, "/pose": 30,
                                                         "/pose_net": 30, "/layout": 1}
    # Offered QoS as the publishers reported it: reliable everywhere, the layout latched.
    for topic, conn in conns.items():
        (qos,) = conn.ext.offered_qos_profiles
        assert qos.reliability == QosReliability.RELIABLE
        assert qos.durability == (QosDurability.TRANSIENT_LOCAL if topic == "/layout" else QosDurability.VOLATILE)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == storage
    files = meta["relative_file_paths"]
    assert len(files) >= 2, "the recorder should have rolled over to new split files"
    assert [f["path"] for f in meta["files"]] == files
    assert sum(f["message_count"] for f in meta["files"]) == meta["message_count"] == expected
    assert {e["topic_metadata"]["name"]: e["message_count"] for e in meta["topics_with_message_count"]} == \
        {ns + t: len(v) for t, v in recorded.items()}
    assert sorted(p.name for p in bag.iterdir()) == sorted(files + ["metadata.yaml"])  # staging area removed

    # The recording evaluates: the publisher's poses are off by exactly 0.3 (pose) and 0.4 (pose_net).
    from beacon_cli.cmd_bag_eval import evaluate_bag
    reports = evaluate_bag(str(bag), truth_topic=f"{ns}/ground_truth", rss_topic=f"{ns}/rss")
    assert set(reports) == {f"{ns}/pose", f"{ns}/pose_net"}
    for topic, offset in (("/pose", 0.3), ("/pose_net", 0.4)):
        r = reports[ns + topic]
        assert r.errors.count == 30 and r.dropped == 0 and r.unmatched == 0
        assert r.errors.rmse == pytest.approx(offset, abs=1e-9) and r.errors.max == pytest.approx(offset, abs=1e-9)
        assert r.coverage95 == 1.0  # sigma 0.2: d^2 = 2.25 and 4 < 5.99
        assert -1000.0 < r.latency_median_ms < 1000.0  # pose and rss leave the publisher together


@pytest.mark.timeout(90)
@pytest.mark.parametrize("storage,sig", [("mcap", signal.SIGINT), ("sqlite3", signal.SIGTERM)])
def test_interrupt_mid_write_keeps_everything_up_to_the_signal(ros_env, ns, storage, sig):
    bag, rec_log, pub_log = ros_env / "run", ros_env / "recorder.log", ros_env / "publisher.log"
    rec = recorder(ns, bag, rec_log, "-p", f"storage:={storage}", "-p", "split_seconds:=0.3")
    pub = publisher(ns, pub_log, count=0, rate=100.0)
    try:
        wait_until(lambda: metadata_count(bag) > 50, 30, "a first split", rec, pub, logs=[rec_log, pub_log])
        time.sleep(0.17)  # land between two roll-overs rather than right after one
        sent_at_signal = len([e for e in published(pub_log) if e["topic"] == "/rss"])
        assert finish(rec, sig) == 0, rec_log.read_text()
    finally:
        finish(rec)
        finish(pub)
    _, recorded = check_bag_against_publisher(bag, pub_log, ns)
    last_index = recorded["/rss"][-1]["i"]
    # Only messages still in flight when the signal came may be missing (generous bound for a loaded machine).
    assert last_index >= sent_at_signal - 1 - 25, (last_index, sent_at_signal)
    assert recorded["/layout"] and len(recorded["/rss"]) >= 10  # the first split alone held > 50 messages


@pytest.mark.timeout(90)
def test_sigkill_keeps_every_finished_split(ros_env, ns):
    bag, rec_log, pub_log = ros_env / "run", ros_env / "recorder.log", ros_env / "publisher.log"
    split = 0.3
    rec = recorder(ns, bag, rec_log, "-p", f"split_seconds:={split}")
    pub = publisher(ns, pub_log, count=0, rate=100.0)
    try:
        wait_until(lambda: metadata_count(bag) > 50, 30, "a first split", rec, pub, logs=[rec_log, pub_log])
        time.sleep(0.5)
        rec.kill()
        killed_at = time.time_ns()
        rec.wait(10)
    finally:
        finish(rec)
        finish(pub)
    _, recorded = check_bag_against_publisher(bag, pub_log, ns)
    last = recorded["/rss"][-1]["stamp"]
    # SIGKILL loses the open split: about split_seconds, plus scheduling slack on a loaded machine.
    assert killed_at - last < (split + 1.5) * 1e9, (killed_at - last) / 1e9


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
    """Publish ``count`` (0: until SIGINT/SIGTERM) rounds of rss/ground_truth/pose/pose_net at ``rate`` Hz after
    the layout (latched) and once every topic has a subscriber; log every message (index, stamp) as JSON lines."""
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
