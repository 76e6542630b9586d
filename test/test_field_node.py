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

"""field_node: the simulation core in-process, and the node as a real subprocess over DDS on the test's domain."""
from __future__ import annotations

import math
import signal

import numpy as np
import pytest
import yaml

from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout
from beacon_sim.scene import Scene, default_layout, find_floorplan, find_profile, load_scene
from beacon_sim.simulator import FieldSimulator
from beacon_sim.trajectory import Trajectory, TrajectoryConfig, plan_trajectory

from ros_helpers import NodeProcess, ros_graph, run_to_exit  # noqa: F401 - ros_graph is a fixture

from beacon_sim.ros_interface import (latched_qos, layout_to_msg, pose_from_msg, pose_stamped, rss_from_msg,
                                      stream_qos)
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray


def resolve_scene(floorplan=None, propagation=None, layout=None) -> Scene:
    """Return the field node's scene: load_scene, and the default grid layout when none is given."""
    scene = load_scene(floorplan, propagation, layout)
    return scene if scene.layout is not None else scene.with_layout(default_layout(scene.plan, scene.profile))


@pytest.fixture
def quiet_profile(tmp_path):
    """Log-distance without shadowing: every sample equals the model mean, so values can be checked exactly."""
    path = tmp_path / "quiet.yaml"
    path.write_text(yaml.safe_dump({"model": "log_distance", "name": "quiet", "sigma_db": 0.0, "eta": 2.0,
                                    "wall_loss_db": 4.0, "sensitivity_db": -120.0}))
    return path


def _layout(plan, profile_path, sites, channels=1) -> Layout:
    sites = np.asarray(sites, dtype=float)
    return Layout(positions=sites, channel=np.arange(len(sites)) % channels, tx_power_db=np.linspace(-3, 3, len(sites)),
                  channels=channels, floorplan="office", propagation=str(profile_path),
                  floorplan_hash=plan.content_hash[:16])


def _stamp_ns(msg) -> int:
    return Time.from_msg(msg.header.stamp).nanoseconds


def _xy(pose_msg) -> np.ndarray:
    p = pose_from_msg(pose_msg)
    return np.array([p.x, p.y])


def _paired(rss: list, truth: list) -> list[tuple]:
    by_stamp = {_stamp_ns(m): m for m in truth}
    return [(r, by_stamp[_stamp_ns(r)]) for r in rss if _stamp_ns(r) in by_stamp]


# ---- in-process: the simulation core ---------------------------------------------------------------------------------
def test_default_layout_is_a_spread_grid_on_candidate_sites():
    plan = find_floorplan("office")
    profile = find_profile("nbp_metric")
    lay = default_layout(plan, profile)
    assert lay.channels == profile.model.channels == 8
    assert 12 <= lay.count <= 20  # about two per channel
    # On distinct candidate sites.
    d = np.linalg.norm(lay.positions[:, None] - plan.candidates[None], axis=2)
    assert np.all(d.min(axis=1) < 1e-12) and len(np.unique(d.argmin(axis=1))) == lay.count
    # Every channel used; co-channel beacons farther apart than beacons are on average from their nearest neighbour.
    assert set(lay.channel.tolist()) == set(range(8))
    pair = np.linalg.norm(lay.positions[:, None] - lay.positions[None], axis=2) + np.eye(lay.count) * 1e9
    same = lay.channel[:, None] == lay.channel[None]
    assert pair[same].min() > 2 * pair.min(axis=1).mean()
    lay.validate(plan, profile)
    assert Scene(plan, profile, lay).rss_length == 8


def test_resolve_scene_defaults_by_units(nbp_maps):
    assert resolve_scene().profile.name == "nbp_metric"
    assert resolve_scene().plan.name == "office"
    nbp = resolve_scene(str(nbp_maps / "map1.txt"))
    assert nbp.profile.name == "nbp_paper" and nbp.plan.width == pytest.approx(1.0)


def test_simulator_same_seed_same_numbers():
    scene = resolve_scene()
    traj = plan_trajectory(scene.plan, TrajectoryConfig(seed=5))
    times = np.arange(0.0, 3.0, 0.1)

    def run(seed):
        sim = FieldSimulator(scene, traj, seed=seed, odom_noise=0.05)
        ticks = [sim.tick(t) for t in times]
        return np.array([k.rss for k in ticks]), np.array([k.twist for k in ticks])

    rss_a, tw_a = run(11)
    rss_b, tw_b = run(11)
    rss_c, _ = run(12)
    np.testing.assert_array_equal(rss_a, rss_b)
    np.testing.assert_array_equal(tw_a, tw_b)
    assert not np.allclose(rss_a, rss_c)
    assert rss_a.shape == (len(times), 8) and np.all(rss_a >= 0) and np.all(rss_a <= 1.0)


def test_noise_free_odometry_reproduces_the_truth_through_corners():
    plan = find_floorplan("office")
    square = np.array([[2.0, 2.0], [5.0, 2.0], [5.0, 6.0], [2.0, 6.0], [2.0, 2.0]])
    scene = Scene(plan, find_profile("log_distance"), default_layout(plan, find_profile("log_distance")))
    sim = FieldSimulator(scene, Trajectory(square, speed=1.0), odom_noise=0.0)
    for t in np.arange(0.0, 15.0, 0.07):  # ticks land inside legs and straddle corners
        tick = sim.tick(t)
        np.testing.assert_allclose(tick.odom_pose[:2], tick.position, atol=1e-9)
        assert abs(math.remainder(tick.odom_pose[2] - tick.yaw, 2 * math.pi)) < 1e-9
    # Mid-leg the twist is the forward speed in the body frame.
    assert tick.twist[0] == pytest.approx(1.0) and abs(tick.twist[1]) < 1e-9


def test_odometry_noise_has_the_configured_spread_and_drifts():
    plan = find_floorplan("office")
    profile = find_profile("log_distance")
    traj = plan_trajectory(plan, TrajectoryConfig(seed=1))
    sim = FieldSimulator(Scene(plan, profile, default_layout(plan, profile)), traj, seed=2, odom_noise=0.2)
    times = np.arange(0.0, 60.0, 0.1)
    ticks = [sim.tick(t) for t in times]
    clean = FieldSimulator(Scene(plan, profile, default_layout(plan, profile)), traj, odom_noise=0.0)
    err = np.array([k.twist for k in ticks[1:]]) - np.array([clean.tick(t).twist for t in times][1:])
    assert np.std(err, axis=0) == pytest.approx([0.2, 0.2, 0.2], rel=0.15)
    drift = np.linalg.norm(np.array(ticks[-1].odom_pose[:2]) - ticks[-1].position)
    assert drift > 0.02
    assert ticks[-1].odom_variance[0] == pytest.approx(len(times[1:]) * (0.2 * 0.1) ** 2)


def test_bad_layout_is_refused_and_the_old_one_kept():
    scene = resolve_scene()
    sim = FieldSimulator(scene, None)
    bad = Layout(positions=np.array([[45.0, 1.0]]), channel=np.array([0]), tx_power_db=np.zeros(1), channels=8)
    with pytest.raises(ConfigError, match="outside"):
        sim.set_layout(bad)
    assert sim.scene is scene
    with pytest.raises(ConfigError, match="channels"):
        sim.set_layout(Layout(np.array([[1.0, 1.0]]), np.array([0]), np.zeros(1), channels=4))


# ---- the node as a subprocess ----------------------------------------------------------------------------------------
@pytest.mark.timeout(90)
def test_rss_equals_model_at_ground_truth_and_layout_swaps_live(ros_graph, tmp_path, quiet_profile):
    plan = find_floorplan("office")
    profile = find_profile(quiet_profile)
    first = _layout(plan, quiet_profile, [[2, 2], [9, 3], [15, 9.5], [20, 15], [28, 5]])
    second = _layout(plan, quiet_profile, [[1, 1], [5, 5], [10, 15], [14, 4], [21, 9], [25, 18], [29, 1]])
    first.save(tmp_path / "first.yaml")
    g = ros_graph
    rss = g.collect(JointState, "rss", stream_qos(100))
    truth = g.collect(PoseStamped, "ground_truth", stream_qos(100))
    layout_pub = g.publisher(String, "layout", latched_qos())
    with NodeProcess("field_node", tmp_path, params={"layout": str(tmp_path / "first.yaml"), "rate": 20.0,
                                                     "seed": 3}) as node:
        assert g.wait_for_messages(rss, 5) and g.wait_for_messages(truth, 5), node.output()
        pairs = _paired(rss, truth)
        assert len(pairs) >= 4
        model = Scene(plan, profile, first)
        for r, t in pairs:
            assert list(r.name) == [f"b{i}" for i in range(5)] and r.header.frame_id == "base_link"
            assert t.header.frame_id == "map"
            np.testing.assert_allclose(rss_from_msg(r), model.mean_rss(_xy(t)[None])[0], rtol=1e-9, atol=1e-9)

        assert g.wait_for_matched(layout_pub), node.output()
        layout_pub.publish(layout_to_msg(second))
        assert g.spin_until(lambda: len(rss[-1].position) == 7), node.output()
        start = len(rss)
        assert g.wait_for_messages(rss, start + 3) and g.wait_for_messages(truth, len(truth) + 1)
        model = Scene(plan, profile, second)
        pairs = _paired(rss[start:], truth)
        assert pairs
        for r, t in pairs:
            np.testing.assert_allclose(rss_from_msg(r), model.mean_rss(_xy(t)[None])[0], rtol=1e-9, atol=1e-9)

        markers = g.collect(MarkerArray, "markers", latched_qos())
        assert g.spin_until(lambda: markers and sum(m.ns == "beacons" for m in markers[-1].markers) == 7)

        # Malformed text, then valid YAML that does not fit the floor: both dropped, the node keeps measuring.
        layout_pub.publish(String(data="channels: [1, 2\nbeacons: {"))
        outside = second.to_dict()
        outside["beacons"][0]["x"] = 31.5
        layout_pub.publish(String(data=yaml.safe_dump(outside)))
        start = len(rss)
        assert g.wait_for_messages(rss, start + 10), node.output()
        assert node.alive and all(len(m.position) == 7 for m in rss[start:])
        assert node.stop(signal.SIGINT) == 0
    err = node.stderr()
    assert "dropped a bad layout message" in err and "Traceback" not in err


@pytest.mark.timeout(90)
def test_noisy_default_scene_pairs_stamps_and_latches_map_and_markers(ros_graph, tmp_path):
    g = ros_graph
    rss = g.collect(JointState, "rss", stream_qos(200))
    truth = g.collect(PoseStamped, "ground_truth", stream_qos(200))
    odom = g.collect(Odometry, "odom", stream_qos(200))
    with NodeProcess("field_node", tmp_path, params={"rate": 20.0, "seed": 1, "speed": 1.5}) as node:
        assert g.wait_for_messages(rss, 20) and g.wait_for_messages(odom, 20), node.output()
        g.spin_until(lambda: len(truth) >= len(rss), 5.0)

        # Late transient-local subscribers still get the map and the markers.
        grids = g.collect(OccupancyGrid, "map", latched_qos())
        markers = g.collect(MarkerArray, "markers", latched_qos())
        assert g.wait_for_messages(grids) and g.wait_for_messages(markers), node.output()
        assert node.stop(signal.SIGTERM) == 0

    # Where both streams were received, every RSS stamp is a ground-truth stamp and vice versa; stamps increase
    # at the configured rate.
    stamps = np.array([_stamp_ns(m) for m in rss], dtype=np.int64)
    truth_stamps = np.array([_stamp_ns(m) for m in truth], dtype=np.int64)
    lo, hi = max(stamps[0], truth_stamps[0]), min(stamps[-1], truth_stamps[-1])
    window = stamps[(stamps >= lo) & (stamps <= hi)]
    assert len(window) >= 10
    np.testing.assert_array_equal(window, truth_stamps[(truth_stamps >= lo) & (truth_stamps <= hi)])
    assert np.all(np.diff(stamps) > 0)
    assert np.median(np.diff(stamps)) * 1e-9 == pytest.approx(1 / 20.0, rel=0.25)
    plan = find_floorplan("office")
    scene = resolve_scene()
    values = np.array([rss_from_msg(r) for r in rss])
    assert values.shape[1] == 8 and [*rss[0].name] == [f"ch{i}" for i in range(8)]
    assert np.all(values >= 0) and np.all(values <= 1.0) and np.std(values, axis=0).min() > 0
    gt = np.array([_xy(t) for t in truth])
    assert plan.is_free(gt).all()
    dt = np.diff(np.array([_stamp_ns(t) for t in truth], dtype=np.int64)) * 1e-9  # difference first: ns are ~1e18
    step = np.linalg.norm(np.diff(gt, axis=0), axis=1) / dt
    assert np.median(step) == pytest.approx(1.5, rel=1e-3) and step.max() <= 1.5 * (1 + 1e-6)
    # The measured channel powers follow the model: averaged over the run, near the model mean.
    mean = scene.mean_rss(gt)
    assert np.corrcoef(np.log(values.mean(0)), np.log(mean.mean(0)))[0, 1] > 0.5

    # Odometry without noise = the truth, in odom -> base_link.
    by_stamp = {_stamp_ns(t): _xy(t) for t in truth}
    matched = [(o, by_stamp[_stamp_ns(o)]) for o in odom if _stamp_ns(o) in by_stamp]
    assert len(matched) >= 10
    for o, xy in matched:
        assert o.header.frame_id == "odom" and o.child_frame_id == "base_link"
        np.testing.assert_allclose(_xy(o), xy, atol=1e-6)
    assert np.median([o.twist.twist.linear.x for o in odom[1:]]) == pytest.approx(1.5, rel=1e-3)

    grid = grids[0]
    assert grid.header.frame_id == "map" and grid.info.resolution == pytest.approx(0.1)
    assert (grid.info.width, grid.info.height) == (300, 200)
    cells = np.frombuffer(bytes(grid.data), dtype=np.int8).reshape(200, 300)
    assert cells[40, 60] == 100 and cells[40, 30] == 0  # (6.0, 4.0) on a partition wall, (3, 4) inside the lab
    assert 0.01 < np.mean(cells == 100) < 0.1

    items = markers[-1].markers
    assert items[0].action == Marker.DELETEALL
    beacons = [m for m in items if m.ns == "beacons"]
    layout = scene.layout
    assert len(beacons) == layout.count
    np.testing.assert_allclose([[m.pose.position.x, m.pose.position.y] for m in beacons], layout.positions)
    colours = {int(c): (m.color.r, m.color.g, m.color.b) for m, c in zip(beacons, layout.channel)}
    assert len(set(colours.values())) == layout.channels
    assert any(m.ns == "walls" and len(m.points) == 2 * len(plan.walls) for m in items)


@pytest.mark.timeout(90)
def test_pose_from_a_topic_drives_the_measurements(ros_graph, tmp_path, quiet_profile):
    plan = find_floorplan("office")
    profile = find_profile(quiet_profile)
    model = Scene(plan, profile, default_layout(plan, profile))
    g = ros_graph
    rss = g.collect(JointState, "rss", stream_qos(100))
    truth = g.collect(PoseStamped, "ground_truth", stream_qos(100))
    pose_pub = g.publisher(PoseStamped, "robot/pose", stream_qos())
    params = {"propagation": str(quiet_profile), "pose_topic": "robot/pose", "pose_type": "pose_stamped",
              "rate": 20.0}
    with NodeProcess("field_node", tmp_path, params=params) as node:
        assert g.wait_for_matched(pose_pub), node.output()
        assert g.wait_for_publishers("rss") and g.wait_for_publishers("ground_truth")
        assert g.node.count_publishers("odom") == 0 and not rss  # no pose yet: nothing measured

        def stream(x, y, yaw, frame):
            return lambda: pose_stamped(x, y, yaw, g.node.get_clock().now().to_msg(), frame)

        for x, y, yaw in [(3.0, 4.0, 0.5), (20.5, 15.0, -2.0)]:
            assert g.publish_until(pose_pub, stream(x, y, yaw, "map"),
                                   lambda: truth and np.allclose(_xy(truth[-1]), [x, y])), node.output()
            assert pose_from_msg(truth[-1]).yaw == pytest.approx(yaw)
            assert g.spin_until(lambda: _paired(rss[-3:], truth[-3:]) != [], 5.0)
            r, t = _paired(rss[-3:], truth[-3:])[-1]
            np.testing.assert_allclose(rss_from_msg(r), model.mean_rss(_xy(t)[None])[0], rtol=1e-9)
            np.testing.assert_allclose(_xy(t), [x, y])
        # A pose in another frame is dropped (no tf here): the ground truth stays where it was.
        assert g.publish_until(pose_pub, stream(12.0, 12.0, 0.0, "elsewhere"),
                               lambda: "frame 'elsewhere'" in node.stderr())
        assert g.wait_for_messages(truth, len(truth) + 3)
        assert not any(np.allclose(_xy(t), [12.0, 12.0]) for t in truth)  # the wrong-frame pose was dropped
        assert node.stop() == 0


BAD_PLAN = "extent: {width: 10, height: 5}\nwalls:\n  - [0, 0, 10, 0]\n  - [0, 0, 12, 5]\ncandidates: {grid: [2, 2]}\n"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("case", ["floorplan", "layout", "rate", "pose_type"])
def test_bad_configuration_exits_2_with_one_line(tmp_path, ros_domain, case):
    (tmp_path / "bad_plan.yaml").write_text(BAD_PLAN)
    (tmp_path / "bad_layout.yaml").write_text("channels: 8\nbeacons: [{x: 1, y: oops}]\n")
    params, expected = {
        "floorplan": ({"floorplan": str(tmp_path / "bad_plan.yaml")}, "bad_plan.yaml: walls[1]: endpoint (12, 5)"),
        "layout": ({"layout": str(tmp_path / "bad_layout.yaml")}, "bad_layout.yaml: beacons[0].y"),
        "rate": ({"rate": -1.0}, "parameter rate: must be >= 0.01"),
        "pose_type": ({"pose_type": "twist"}, "parameter pose_type: must be one of"),
    }[case]
    proc = run_to_exit("field_node", tmp_path, params=params)
    lines = [ln for ln in proc.stderr().splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.output()
    assert len(lines) == 1 and expected in lines[0], lines
