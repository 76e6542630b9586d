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
Tests of a floor plan whose corner is not the map frame's origin.

A floor plan whose corner is not the map frame's origin (every Nav2 map that slam_toolbox writes): layouts,
surveys, readings CSVs, bags, poses, ground truth and markers are in the map frame, the plan's geometry relative to
its corner. The test data are made in the plan frame and shifted by the test itself (p_map = p_plan + ORIGIN), so a
boundary that forgot to convert shows up as a 13 m error, not as a self-consistent one.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import yaml

from beacon_cli.main import main
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import write_floorplan
from beacon_sim.geometry import path_features
from beacon_sim.layout import load_layout
from beacon_sim.occupancy import write_map_yaml
from beacon_sim.scene import default_layout, find_floorplan, find_profile, load_scene

from localizer_toys import single_torch_thread  # noqa: F401  (autouse: one torch thread)
from ros_helpers import NodeProcess, ros_graph, stamp_of, xy_of  # noqa: F401 - fixture

ORIGIN = np.array([-12.5, 3.25])
ETA, WALL_DB, SIGMA_DB = 2.2, 5.0, 1.0


def layout_yaml(positions_map: np.ndarray, floorplan: str, propagation: str) -> dict:
    return {"format": "beacon_localization/layout", "floorplan": floorplan, "propagation": propagation,
            "channels": 1, "beacons": [{"id": f"tag{i}", "x": float(x), "y": float(y)}
                                       for i, (x, y) in enumerate(positions_map)]}


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """
    Import a Nav2 map of the office with its corner at ORIGIN, with a profile and 9 beacons.

    A Nav2 map of the office with its corner at ORIGIN, imported; a 1 dB profile; 9 beacons given in map
    coordinates (the office's plan-frame sites + ORIGIN).
    """
    folder = tmp_path_factory.mktemp("site")
    office = find_floorplan("office")
    write_map_yaml(replace(office, origin=tuple(ORIGIN)), 0.1, folder / "map.yaml")
    assert main(["import-map", str(folder / "map.yaml"), "--out", str(folder / "floor.yaml")]) == 0
    (folder / "quiet.yaml").write_text(yaml.safe_dump({"model": "log_distance", "name": "quiet", "eta": ETA,
                                                       "sigma_db": SIGMA_DB, "wall_loss_db": WALL_DB}))
    plan_frame = default_layout(office, find_profile(folder / "quiet.yaml"), 9).positions
    (folder / "layout.yaml").write_text(yaml.safe_dump(layout_yaml(plan_frame + ORIGIN, "floor.yaml", "quiet.yaml")))
    return {"folder": folder, "beacons_plan": plan_frame}


def simulate(scene, points_plan: np.ndarray, seed: int) -> np.ndarray:
    """Read at plan-frame points from the scene's model (its layout in the plan frame)."""
    return scene.model.sample(path_features(scene.plan, points_plan, scene.layout.positions, dtype=torch.float64),
                              scene.beacons, torch.Generator().manual_seed(seed)).numpy()


def test_layouts_read_and_write_map_coordinates(site, tmp_path):
    folder = site["folder"]
    scene = load_scene(layout=folder / "layout.yaml")
    assert scene.plan.origin == tuple(ORIGIN)
    np.testing.assert_allclose(scene.layout.positions, site["beacons_plan"], atol=1e-9)  # plan frame inside
    scene.layout.save(tmp_path / "again.yaml")
    written = yaml.safe_load((tmp_path / "again.yaml").read_text())["beacons"]
    given = yaml.safe_load((folder / "layout.yaml").read_text())["beacons"]
    np.testing.assert_allclose([[b["x"], b["y"]] for b in written], [[b["x"], b["y"]] for b in given], atol=1e-6)
    # Validating twice moves nothing: the layout knows which frame its positions are in.
    twice = scene.layout.validate(scene.plan)
    np.testing.assert_array_equal(twice.positions, scene.layout.positions)
    # A beacon at plan-frame coordinates is outside the map-frame extent, and the error says so in map terms.
    data = layout_yaml(site["beacons_plan"], "floor.yaml", "quiet.yaml")
    (folder / "plan_frame.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"extent \[-12.5, 17.5\] x \[3.25, 23.25\] \(map frame\)"):
        load_scene(layout=folder / "plan_frame.yaml")


def test_markers_and_the_map_agree_in_the_map_frame(site):
    from beacon_sim.ros_interface import occupancy_grid, scene_markers
    from builtin_interfaces.msg import Time
    scene = load_scene(layout=site["folder"] / "layout.yaml")
    grid = occupancy_grid(scene.plan, 0.1, Time(), "map")
    assert (grid.info.origin.position.x, grid.info.origin.position.y) == tuple(ORIGIN)
    markers = scene_markers(scene.plan, scene.layout, Time(), "map").markers
    spheres = [m for m in markers if m.ns == "beacons"]
    np.testing.assert_allclose([[m.pose.position.x, m.pose.position.y] for m in spheres],
                               site["beacons_plan"] + ORIGIN, atol=1e-9)
    obstacles = next(m for m in markers if m.ns == "obstacles")  # plan-frame points placed by the marker's pose
    assert (obstacles.pose.position.x, obstacles.pose.position.y) == tuple(ORIGIN)


def test_survey_calibration_replay_and_knn_in_the_map_frame(site, tmp_path, capsys):
    """
    The README walkthrough on a map with an origin.

    A survey and a walk given in map coordinates calibrate the model and localize the walk in map coordinates.
    """
    folder = site["folder"]
    scene = load_scene(layout=folder / "layout.yaml")
    rng = np.random.default_rng(0)
    survey_plan = scene.plan.sample_free(150, rng)
    rss = simulate(scene, survey_plan, 1)
    survey = {"format": "beacon_localization/survey", "points": (survey_plan + ORIGIN).tolist(),
              "rss": rss.tolist(), "beacons": list(scene.layout.beacon_ids)}
    (tmp_path / "survey.yaml").write_text(yaml.safe_dump(survey))
    assert main(["calibrate", "--layout", str(folder / "layout.yaml"), "--survey", str(tmp_path / "survey.yaml"),
                 "--no-residual-maps", "--out", str(tmp_path / "calibrated.yaml"), "--json"]) == 0
    fit = json.loads(capsys.readouterr().out)
    # Unconverted survey points would sit 13 m from where they were heard: no exponent near 2.2 explains that.
    assert abs(fit["eta"] - ETA) < 0.1 and abs(fit["wall_loss_db"] - WALL_DB) < 1.0, fit

    # A walk in map coordinates, imported from CSV, replayed by bayes and knn (on the survey file).
    t = np.linspace(0.0, 1.0, 40)
    walk_plan = np.stack([3.0 + 24.0 * t, 10.0 + 3.0 * np.sin(2 * np.pi * t)], 1)
    walk_plan = walk_plan[scene.plan.is_free(walk_plan)]
    readings = simulate(scene, walk_plan, 2)
    with open(tmp_path / "walk.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stamp", "beacon", "rssi", "x", "y"])
        for i, (p, row) in enumerate(zip(walk_plan + ORIGIN, readings)):
            for b, value in zip(scene.layout.beacon_ids, row):
                w.writerow([f"{100 + 0.5 * i:.3f}", b, f"{value:.3f}", f"{p[0]:.4f}", f"{p[1]:.4f}"])
    assert main(["import-readings", str(tmp_path / "walk.csv"), "--layout", str(folder / "layout.yaml"),
                 "--out", str(tmp_path / "bag"), "--group"]) == 0
    capsys.readouterr()
    assert main(["replay", str(tmp_path / "bag"), "--method", "bayes", "--csv", str(tmp_path / "poses.csv"),
                 "--window", "0", "--report", str(tmp_path / "report")]) == 0
    with open(tmp_path / "poses.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["method"] == "bayes"]
    est = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    assert len(est) == len(walk_plan)
    errors = np.linalg.norm(est - (walk_plan + ORIGIN), axis=1)
    assert np.sqrt(np.mean(errors ** 2)) < 1.0, errors  # 1 dB, 9 beacons: ~0.4 m in the plan frame
    # The report scores the poses against the ground truth the bag carries (map frame too): the same errors.
    summary = json.loads((tmp_path / "report" / "report.json").read_text())
    assert math.isclose(summary["methods"]["bayes"]["metrics"]["rmse"], np.sqrt(np.mean(errors ** 2)), rel_tol=1e-3)

    from beacon_localizer.knn import FingerprintEstimator
    knn = FingerprintEstimator(scene, k=1, survey=tmp_path / "survey.yaml")
    hit = knn.estimate(rss[:20]).position  # each surveyed reading finds its own point
    np.testing.assert_allclose(scene.plan.to_map(hit), survey_plan[:20] + ORIGIN, atol=1e-9)


@pytest.mark.parametrize("method, extra", [
    ("grid", ["--beacons", "6", "--propagation", "log_distance"]),
    ("apec", ["--propagation", "log_distance", "--routers", "2", "--fingerprints", "8", "--batch", "2",
              "--candidates", "4", "--decouple", "3"]),
])
def test_planners_write_map_coordinates(tmp_path, capsys, method, extra):
    """The same plan on a floor moved by ORIGIN: every written position moves by ORIGIN, nothing else changes."""
    base = find_floorplan("apec_toy")
    write_floorplan(replace(base, origin=tuple(ORIGIN)), tmp_path / "moved.yaml")
    outs = {}
    for name, floor in (("base", "apec_toy"), ("moved", str(tmp_path / "moved.yaml"))):
        outs[name] = tmp_path / name
        assert main(["plan", "--method", method, "--floorplan", floor, *extra, "--seed", "3", "--quiet",
                     "--out", str(outs[name])]) == 0, capsys.readouterr().err
    layouts = {name: load_layout(out / "layout.yaml") for name, out in outs.items()}
    np.testing.assert_allclose(layouts["moved"].positions, layouts["base"].positions + ORIGIN, atol=1e-6)
    if method == "apec":
        points = {name: np.concatenate([r["points"] for r in yaml.safe_load((out / "survey.yaml").read_text())
                                        ["regions"]]) for name, out in outs.items()}
        np.testing.assert_allclose(points["moved"], points["base"] + ORIGIN, atol=1e-3)
        # knn reads the survey plan back into the plan frame: the survey points sit where the planner put them.
        from beacon_localizer.knn import FingerprintEstimator
        scene = load_scene(layout=outs["moved"] / "layout.yaml")
        knn = FingerprintEstimator(scene, survey=outs["moved"] / "survey.yaml")
        np.testing.assert_allclose(knn.survey.points, points["base"], atol=1e-3)


@pytest.mark.timeout(120)
def test_nodes_take_and_publish_poses_in_the_map_frame(site, ros_graph, tmp_path):
    """
    Check field_node and localizer_node over DDS on the moved map: poses in, ground truth and estimates out.

    The robot's pose comes from a topic in map coordinates, at points whose x is negative: read as plan coordinates
    they would be off the floor. The ground truth repeats them, and the localizer's poses land next to them.
    """
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped

    from beacon_sim.ros_interface import pose_stamped, stream_qos

    layout = str(site["folder"] / "layout.yaml")
    g = ros_graph
    truth = g.collect(PoseStamped, "ground_truth", stream_qos(500))
    poses = g.collect(PoseWithCovarianceStamped, "pose", stream_qos(500))
    robot = g.publisher(PoseStamped, "robot/pose", stream_qos())
    points = {"hall": np.array([5.0, 10.0]), "east room": np.array([24.0, 14.0])}  # plan frame, free
    with NodeProcess("localizer_node", tmp_path, params={"layout": layout, "method": "bayes"}) as loc, \
            NodeProcess("field_node", tmp_path, params={"layout": layout, "rate": 20.0, "seed": 4,
                                                        "pose_topic": "robot/pose", "pose_type": "pose_stamped"}) \
            as field:
        assert g.wait_for_matched(robot), field.output()
        for name, plan_xy in points.items():
            at = plan_xy + ORIGIN
            assert at[0] < 0 or name != "hall"

            def near(count: int = 5) -> list:
                seen = {stamp_of(t) for t in truth if np.allclose(xy_of(t), at)}
                return [xy_of(p) for p in list(poses) if stamp_of(p) in seen][-count:]

            def stream():
                return pose_stamped(at[0], at[1], 0.0, g.node.get_clock().now().to_msg(), "map")

            assert g.publish_until(robot, stream, lambda: len(near()) >= 5, timeout=40), loc.output() + field.output()
            errors = np.linalg.norm(np.array(near()) - at, axis=1)
            assert errors.max() < 1.5, (name, errors)  # 1 dB, 9 beacons; unconverted: 13 m or off the floor


def test_boxes_a_user_gives_are_in_the_map_frame(site):
    """Bayes' and sbl's ``box`` and NU-SBL's --zoom boxes: map coordinates in, the plan-frame box inside."""
    from beacon_localizer.bayes import GridBayesEstimator
    from beacon_planner.nusbl import parse_zones
    scene = load_scene(layout=site["folder"] / "layout.yaml")
    box_map = [-10.0, 5.0, 0.0, 15.0]
    plan_box = (2.5, 1.75, 12.5, 11.75)
    grid = GridBayesEstimator(scene, box=box_map).grid.points
    assert grid[:, 0].min() >= 2.5 and grid[:, 0].max() <= 12.5 and grid[:, 1].min() >= 1.75
    assert grid[:, 1].max() <= 11.75
    assert parse_zones(scene.plan, [box_map])[0].box == pytest.approx(plan_box)
    with pytest.raises(ConfigError, match=r"box \[0.0, 0.0, 5.0, 5.0\] \(map frame\) leaves .*\(map frame\)"):
        parse_zones(scene.plan, [[0.0, 0.0, 5.0, 5.0]])
