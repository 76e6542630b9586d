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
Tests of ``beacon replay``.

``beacon replay`` on synthetic bags written here with rosbags: RSS simulated from a known layout along a known
path, ground truth with the same stamps, the layout on its topic (swapped mid-bag in one test).
"""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from rosbags.rosbag2 import StoragePlugin, Writer

from beacon_cli import cmd_replay
from beacon_cli.main import main
from beacon_localizer.bagio import open_bag, typestore
from beacon_localizer.base import build_estimator
from beacon_sim.layout import Layout
from beacon_sim.poses import UNOBSERVED_VARIANCE
from beacon_sim.scene import load_scene

from localizer_toys import single_torch_thread  # noqa: F401  (autouse: one torch thread)

T = typestore().types
T0 = 1_700_000_000_000_000_000
STEP = 100_000_000  # 10 Hz
N = 40
SIGMA_DB = 1.0
# 1 dB shadowing at eta = 2 scales a range by 10^(+-1/20) = +-12 %: with 9 beacons 15 m apart the noise moves an
# estimate by about a metre. So each method's RMSE must stay within NOISE_MARGIN of what it scores on the noise-free
# readings of the same path (bayes: ~0.3 m, its grid; sbl: ~3 m, the size of its faces with only 9 beacons).
NOISE_MARGIN = 1.5


@pytest.fixture
def profile(tmp_path):
    path = tmp_path / "low_noise.yaml"
    path.write_text(f"name: low_noise\nmodel: log_distance\np_d0_db: 37.0\nd0: 1.0\neta: 2.0\nsigma_db: {SIGMA_DB}\n"
                    "wall_loss_db: 5.0\nd_min: 0.01\n")
    return path


def grid_layout(profile, spacing: float = 15.0, offset: float = 5.0) -> Layout:
    coords = np.arange(offset, 40.0, spacing)
    xy = np.array([[x, y] for x in coords for y in coords], dtype=float)
    return Layout(xy, np.zeros(len(xy), int), np.zeros(len(xy)), 1, floorplan="square40", propagation=str(profile))


def path_points(n: int = N) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([4.0 + 32.0 * t, 20.0 + 12.0 * np.sin(2 * np.pi * t)], 1)


def header(stamp: int, frame: str):
    sec, nsec = divmod(stamp, 10 ** 9)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame)


def rss_msg(stamp: int, values: np.ndarray):
    values = np.asarray(values, dtype=np.float64)
    return T["sensor_msgs/msg/JointState"](header=header(stamp, "robot"), name=[f"b{i}" for i in range(len(values))],
                                           position=values, velocity=np.zeros(0), effort=np.zeros(0))


def truth_msg(stamp: int, xy):
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(xy[0]), y=float(xy[1]), z=0.0),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    return T["geometry_msgs/msg/PoseStamped"](header=header(stamp, "map"), pose=pose)


def simulate(layouts: list[Layout], points: np.ndarray, switch: int | None = None, seed: int = 3) -> list[np.ndarray]:
    """Read at ``points``: from layouts[0], and from layouts[1] from index ``switch`` on."""
    generator = torch.Generator().manual_seed(seed)
    out = []
    for i, p in enumerate(points):
        layout = layouts[1] if switch is not None and i >= switch else layouts[0]
        out.append(load_scene(layout=layout).sample_rss(p[None], generator)[0])
    return out


def write_bag(path, readings, points, layout_events=(), *, with_rss=True, storage="mcap", bad_names=()):
    """
    Write a synthetic bag of readings, ground truth and layouts.

    ``layout_events``: (index of the reading it precedes, Layout). Bag time = stamp + 2 ms. Readings at the indices
    ``bad_names`` get one name too few.
    """
    store = typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}

        def put(topic, msgtype, t, msg):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], t, store.serialize_cdr(msg, msgtype))

        events = dict((i, lay) for i, lay in layout_events)
        for i, (values, xy) in enumerate(zip(readings, points)):
            stamp = T0 + i * STEP
            if i in events:
                put("/layout", "std_msgs/msg/String", stamp + 1_000_000,
                    T["std_msgs/msg/String"](data=events[i].to_yaml()))
            put("/ground_truth", "geometry_msgs/msg/PoseStamped", stamp + 2_000_000, truth_msg(stamp, xy))
            if with_rss:
                msg = rss_msg(stamp, values)
                if i in bad_names:
                    msg.name = msg.name[:-1]
                put("/rss", "sensor_msgs/msg/JointState", stamp + 2_000_000, msg)
    return path


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def direct_estimates(method: str, layout: Layout, readings) -> np.ndarray:
    est = build_estimator(method, load_scene(layout=layout))
    return est.estimate(np.stack(readings)).position


def noise_free_rmse(method: str, layout: Layout, points: np.ndarray) -> float:
    scene = load_scene(layout=layout)
    est = build_estimator(method, scene).estimate(scene.mean_rss(points)).position
    return float(np.sqrt(np.mean(np.sum((est - points) ** 2, axis=1))))


def bag_eval(capsys, bag) -> dict:
    assert main(["bag-eval", str(bag), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_poses_match_the_estimator_and_bag_eval_reads_them(tmp_path, capsys, profile, storage):
    layout = grid_layout(profile)
    points = path_points()
    readings = simulate([layout], points)
    bag = write_bag(tmp_path / "in", readings, points, [(0, layout)], storage=storage)
    out, table = tmp_path / "out", tmp_path / "poses.csv"
    assert main(["replay", str(bag), "--method", "bayes", "sbl", "--out", str(out), "--storage", storage,
                 "--csv", str(table), "--quiet", "--batch", "16"]) == 0
    capsys.readouterr()

    rows = read_csv(table)
    assert list(rows[0]) == ["method", "stamp", "x", "y", "cov_xx", "cov_xy", "cov_yy"]
    for method in ("bayes", "sbl"):
        mine = [r for r in rows if r["method"] == method]
        assert [int(r["stamp"]) for r in mine] == [T0 + i * STEP for i in range(N)]
        xy = np.array([[float(r["x"]), float(r["y"])] for r in mine])
        np.testing.assert_allclose(xy, direct_estimates(method, layout, readings), atol=1e-9)
        assert all(float(r["cov_xx"]) > 0 and float(r["cov_yy"]) > 0 for r in mine)

    report = bag_eval(capsys, out)
    assert set(report) == {"/pose_bayes", "/pose_sbl"}
    for topic, r in report.items():
        assert r["count"] == N and r["dropped"] == 0 and r["unmatched"] == 0, topic
        floor = noise_free_rmse(topic[len("/pose_"):], layout, points)
        assert r["rmse"] < floor + NOISE_MARGIN, (topic, r["rmse"], floor)
        assert r["latency_ms"]["median"] >= 0.0
    with open_bag(out) as copy, open_bag(bag) as original:
        for name, topic in original.topics.items():
            assert copy.topics[name].count == topic.count and copy.topics[name].msgtype == topic.msgtype
        assert copy.topics["/pose_bayes"].count == N
        first = copy.decode(next(copy.messages(["/pose_bayes"])))
        assert first.header.frame_id == "map" and first.pose.covariance[35] == UNOBSERVED_VARIANCE
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "low_noise.yaml", "out", "poses.csv"]


def test_layout_swap_mid_bag_uses_the_layout_in_force(tmp_path, capsys, profile):
    first, second = grid_layout(profile), grid_layout(profile, spacing=10.0, offset=5.0)  # 9 then 16 beacons
    points = path_points()
    switch = N // 2
    readings = simulate([first, second], points, switch)
    # The first layout reaches the bag after three readings (a latched topic discovered late); the second at switch.
    bag = write_bag(tmp_path / "in", readings, points, [(3, first), (switch, second)])
    table = tmp_path / "poses.csv"
    assert main(["replay", str(bag), "--method", "sbl", "--csv", str(table), "--quiet"]) == 0
    rows = read_csv(table)
    assert len(rows) == N
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    np.testing.assert_allclose(xy[:switch], direct_estimates("sbl", first, readings[:switch]), atol=1e-9)
    np.testing.assert_allclose(xy[switch:], direct_estimates("sbl", second, readings[switch:]), atol=1e-9)


def test_partial_and_bad_readings_as_the_node_takes_them(tmp_path, capsys, profile):
    """
    Partial and bad readings are handled as the node takes them.

    A named subset is localized from its entries (with the window's latest of the others, as the node does); a
    reading whose every entry is unusable, or whose names and values disagree, is skipped and counted.
    """
    layout = grid_layout(profile)
    points = path_points()
    readings = simulate([layout], points)
    readings[5] = readings[5][:-1]  # the last beacon missing: a partial reading, fine
    readings[9] = np.full_like(readings[9], np.nan)  # nothing usable
    readings[12] = readings[12].copy()
    readings[12][3] = 42.0  # one impossible entry: dropped, the rest used
    bag = write_bag(tmp_path / "in", readings, points, [(0, layout)], bad_names={20})
    out = tmp_path / "out"
    assert main(["replay", str(bag), "--method", "sbl", "--out", str(out), "--quiet", "--window", "0"]) == 0
    err = capsys.readouterr().err
    assert "skipped 2 of 40 readings" in err and "1 out of range" in err and "1 not finite" not in err
    r = bag_eval(capsys, out)["/pose_sbl"]
    assert r["count"] == N - 2 and r["dropped"] == 2
    sbl = build_estimator("sbl", load_scene(layout=layout))
    present = np.ones(len(readings[0]), bool)
    present[-1] = False
    full = np.where(present, np.r_[readings[5], 0.0], np.nan)
    want = sbl.estimate(full[None], present[None]).position[0]
    with open_bag(out) as replayed:
        poses = {m.timestamp: replayed.decode(m) for m in replayed.messages(["/pose_sbl"])}
    got = [p for p in poses.values() if p.header.stamp.sec * 10 ** 9 + p.header.stamp.nanosec == T0 + 5 * STEP]
    assert len(got) == 1
    np.testing.assert_allclose([got[0].pose.pose.position.x, got[0].pose.pose.position.y], want, atol=1e-9)


def test_layout_option_when_the_bag_has_none_and_report(tmp_path, capsys, profile):
    layout = grid_layout(profile)
    layout_file = tmp_path / "layout.yaml"
    layout.save(layout_file)
    points = path_points()
    bag = write_bag(tmp_path / "in", simulate([layout], points), points)
    err = one_line_error(capsys, ["replay", str(bag), "--csv", str(tmp_path / "x.csv")])
    assert "no usable layout" in err and "--layout" in err
    report_dir = tmp_path / "report"
    assert main(["replay", str(bag), "--method", "sbl", "--layout", str(layout_file), "--report", str(report_dir),
                 "--quiet"]) == 0
    assert sorted(p.name for p in report_dir.iterdir()) == ["error_cdf.png", "report.json", "report.md",
                                                            "trajectory.png"]
    summary = json.loads((report_dir / "report.json").read_text())
    metrics = summary["methods"]["sbl"]["metrics"]
    assert metrics["count"] == N and metrics["rmse"] < noise_free_rmse("sbl", layout, points) + NOISE_MARGIN
    assert "| pose_sbl | 40 |" in (report_dir / "report.md").read_text()


def test_a_failing_write_leaves_no_partial_bag(tmp_path, capsys, profile, monkeypatch):
    layout = grid_layout(profile)
    points = path_points()
    bag = write_bag(tmp_path / "in", simulate([layout], points), points, [(0, layout)])
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) > 10:
            raise OSError(28, "No space left on device")
        return real(*args, **kwargs)

    real = cmd_replay.pose_message_bytes
    monkeypatch.setattr(cmd_replay, "pose_message_bytes", failing)
    with pytest.raises(OSError):
        main(["replay", str(bag), "--method", "sbl", "--out", str(tmp_path / "out"), "--quiet"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "low_noise.yaml"]


def test_bad_inputs_are_one_line_errors(tmp_path, capsys, profile):
    layout = grid_layout(profile)
    points = path_points(5)
    not_a_bag = tmp_path / "notes.txt"
    not_a_bag.write_text("hello\n")
    assert "not a rosbag2 bag" in one_line_error(capsys, ["replay", str(not_a_bag), "--csv", str(tmp_path / "a")])
    assert "no such bag" in one_line_error(capsys, ["replay", str(tmp_path / "missing"), "--csv", "a.csv"])
    no_rss = write_bag(tmp_path / "no_rss", simulate([layout], points), points, [(0, layout)], with_rss=False)
    err = one_line_error(capsys, ["replay", str(no_rss), "--csv", str(tmp_path / "b.csv")])
    assert "rss" in err and "no RSS topic" in err
    good = write_bag(tmp_path / "good", simulate([layout], points), points, [(0, layout)])
    assert "nothing to write" in one_line_error(capsys, ["replay", str(good)])
    assert "exists already" in one_line_error(capsys, ["replay", str(good), "--out", str(no_rss)])
    assert "--k" in one_line_error(capsys, ["replay", str(good), "--method", "sbl", "--k", "3", "--csv", "c.csv"])
    assert not (tmp_path / "b.csv").exists()


def test_one_beacon_messages_replay_like_the_vectors_they_came_from(tmp_path, capsys, profile):
    """
    One-beacon messages replay like the vectors they came from.

    A bag of one-beacon messages (each vector sent as bursts of single readings sharing its stamp): replay gives
    a pose per message, the last of each stamp is the vector's pose (bayes, and bayes tracked), and bag-eval scores
    the bursts by those last poses.
    """
    layout = grid_layout(profile)
    points = path_points(12)
    readings = simulate([layout], points)
    store = typestore()
    bag = tmp_path / "in"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        rss = writer.add_connection("/rss", "sensor_msgs/msg/JointState", typestore=store)
        truth = writer.add_connection("/ground_truth", "geometry_msgs/msg/PoseStamped", typestore=store)
        lay = writer.add_connection("/layout", "std_msgs/msg/String", typestore=store)
        writer.write(lay, T0, store.serialize_cdr(T["std_msgs/msg/String"](data=layout.to_yaml()),
                                                  "std_msgs/msg/String"))
        for i, (values, xy) in enumerate(zip(readings, points)):
            stamp = T0 + i * STEP
            writer.write(truth, stamp + 1, store.serialize_cdr(truth_msg(stamp, xy), "geometry_msgs/msg/PoseStamped"))
            for k, e in enumerate(np.random.default_rng(i).permutation(len(values))):
                msg = T["sensor_msgs/msg/JointState"](header=header(stamp, "robot"), name=[f"b{e}"],
                                                      position=values[[e]], velocity=np.zeros(0), effort=np.zeros(0))
                writer.write(rss, stamp + 2 + k, store.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    for run, extra in enumerate(([], ["--tracking", "--particles", "300"], ["--tracking", "--tracker", "grid"])):
        table, out = tmp_path / f"poses{run}.csv", tmp_path / f"out{run}"
        assert main(["replay", str(bag), "--method", "bayes", "--csv", str(table), "--out", str(out), "--quiet"]
                    + extra) == 0
        capsys.readouterr()
        rows = read_csv(table)
        assert len(rows) == len(readings) * len(readings[0])  # a pose per message
        last = {}
        for r in rows:
            last[int(r["stamp"])] = np.array([float(r["x"]), float(r["y"])])
        from beacon_localizer.pipeline import EstimatorConfig, build_pipeline
        from beacon_localizer.stream import Incoming, OdometryBuffer, StreamLocalizer
        config = EstimatorConfig(tracking=bool(extra), particles=300, tracker=extra[-1] if "grid" in extra else
                                 "particles")
        want = StreamLocalizer(build_pipeline(load_scene(layout=layout), config), OdometryBuffer()).process(
            [Incoming([], v, T0 + i * STEP, 0) for i, v in enumerate(readings)])
        for w in want:
            np.testing.assert_allclose(last[w.stamp_ns], w.position, atol=1e-9)
        report = bag_eval(capsys, out)["/pose_bayes"]
        assert report["count"] == len(readings) and report["unmatched"] == 0


def test_replay_detect_failures_is_wired_to_the_pipeline(tmp_path, capsys, profile):
    layout = grid_layout(profile)
    points = path_points()
    bag = write_bag(tmp_path / "in", simulate([layout], points), points, [(0, layout)])
    err = one_line_error(capsys, ["replay", str(bag), "--method", "bayes", "--detect-failures", "--csv",
                                  str(tmp_path / "poses.csv"), "--quiet"])
    assert "detect_failures" in err and "log-distance readings name their beacons" in err, err


def test_replay_names_a_beacon_that_goes_unheard_where_it_should_be_heard(tmp_path, capsys):
    """A bag whose readings never hold b4 (15 s in the middle of the 9-beacon square): replay names it silent."""
    floor = tmp_path / "floor.yaml"
    floor.write_text("name: floor\nmodel: log_distance\np_d0_db: 37.0\nd0: 1.0\neta: 2.0\nsigma_db: 1.0\n"
                     "wall_loss_db: 5.0\nd_min: 0.01\nsensitivity_db: -95.0\n")
    layout = grid_layout(floor)
    points = path_points(150)  # 15 s at 10 Hz
    readings = simulate([layout], points)
    named = {}
    for missing in (None, 4):
        store = typestore()
        bag = tmp_path / f"in{missing}"
        with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            rss = writer.add_connection("/rss", "sensor_msgs/msg/JointState", typestore=store)
            lay = writer.add_connection("/layout", "std_msgs/msg/String", typestore=store)
            writer.write(lay, T0, store.serialize_cdr(T["std_msgs/msg/String"](data=layout.to_yaml()),
                                                      "std_msgs/msg/String"))
            for i, values in enumerate(readings):
                keep = [e for e in range(len(values)) if e != missing]
                msg = T["sensor_msgs/msg/JointState"](header=header(T0 + i * STEP, "robot"),
                                                      name=[f"b{e}" for e in keep], position=values[keep],
                                                      velocity=np.zeros(0), effort=np.zeros(0))
                writer.write(rss, T0 + i * STEP + 2, store.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
        assert main(["replay", str(bag), "--method", "bayes", "--csv", str(tmp_path / "poses.csv"), "--quiet"]) == 0
        err = capsys.readouterr().err
        named[missing] = err.split("not heard where they should be: ")[1].split()[0] if "not heard" in err else ""
    assert named == {None: "", 4: "b4"}, named
