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
Tests of the pictures.

Pictures: PNG sizes, the artists drawn (beacon markers per channel, walls, faces, ellipses) and the numbers behind
them (interpolation, CDF steps, ellipse axes, stamp pairing) against hand-derived values.
"""
from __future__ import annotations

import struct

import numpy as np
import pytest
from matplotlib.colors import to_rgba_array

from beacon_localizer import plots
from beacon_localizer.facemap import build_face_map
from beacon_localizer.metrics import StampedPoses, chi2_2_ppf, evaluate_localizer
from beacon_sim.floorplan import floorplan_from_dict
from beacon_sim.layout import Layout

from localizer_toys import log_distance_scene


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def plan_with_obstacle():
    return floorplan_from_dict({"name": "box", "extent": {"width": 10, "height": 6},
                                "walls": [[4, 0, 4, 4], [4, 4, 6, 4]],
                                "obstacles": [{"name": "pillar", "polygon": [[7, 1], [9, 1], [9, 3], [7, 3]]}],
                                "candidates": {"spacing": 1.0}}, "box")


def three_channel_layout() -> Layout:
    xy = np.array([[1, 1], [2, 5], [3, 3], [5, 5], [6, 1], [9, 5]], dtype=float)
    return Layout(xy, np.array([0, 0, 1, 2, 2, 2]), np.array([0.0, 10.0, -10.0, 0.0, 0.0, 20.0]), 3)


def test_layout_figure_png_size_and_artists(tmp_path):
    plan, layout = plan_with_obstacle(), three_channel_layout()
    fig, (ax,) = plots.new_figure(size=(5.0, 3.0), dpi=80)
    drawn = plots.draw_floorplan(ax, plan)
    collections = plots.draw_beacons(ax, layout)
    assert len(drawn["walls"].get_segments()) == 2 and len(drawn["obstacles"]) == 1
    assert sorted(collections) == [0, 1, 2]
    colors = plots.channel_colors(3)
    for c, coll in collections.items():
        rows = np.flatnonzero(layout.channel == c)
        np.testing.assert_allclose(coll.get_offsets(), layout.positions[rows])
        face = to_rgba_array(coll.get_facecolor())  # one row shared by every marker of the collection
        np.testing.assert_allclose(np.broadcast_to(face, (len(rows), 4)), np.tile(colors[c], (len(rows), 1)))
    # Diameter doubles per +10 dB: areas of 0, +10, -10 and +20 dB beacons are 1, 4, 1/4 and 16 times the base.
    np.testing.assert_allclose(collections[0].get_sizes() / plots.BEACON_AREA, [1.0, 4.0])
    np.testing.assert_allclose(collections[1].get_sizes() / plots.BEACON_AREA, [0.25])
    np.testing.assert_allclose(collections[2].get_sizes() / plots.BEACON_AREA, [1.0, 1.0, 16.0])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["ch0 (2)", "ch1 (1)", "ch2 (3)"]
    assert len({tuple(c) for c in colors}) == 3
    path = plots.save_png(fig, tmp_path / "layout.png")
    data = path.read_bytes()
    assert png_size(data) == (400, 240) and len(data) > 5000
    assert [p.name for p in tmp_path.iterdir()] == ["layout.png"]  # no temporary file left
    assert png_size(plots.png_bytes(plots.layout_figure(plan, layout, size=(4, 4), dpi=50))) == (200, 200)


def test_many_channels_get_distinct_colours():
    for n in (4, 12, 32):
        colors = plots.channel_colors(n)
        assert colors.shape == (n, 4) and len({tuple(np.round(c, 6)) for c in colors}) == n


def test_heatmap_interpolation_is_exact_for_a_linear_field_and_blank_off_the_free_space():
    plan = plan_with_obstacle()
    rng = np.random.default_rng(0)
    locations = np.concatenate([[[0, 0], [10, 0], [0, 6], [10, 6]], plan.sample_free(60, rng)])
    values = 1.0 + 0.5 * locations[:, 0] - 0.25 * locations[:, 1]
    xe, ye, grid = plots.interpolate_errors(plan, locations, values, step=0.5)
    assert grid.shape == (12, 20) and len(xe) == 21 and len(ye) == 13
    cx, cy = np.meshgrid(0.5 * (xe[1:] + xe[:-1]), 0.5 * (ye[1:] + ye[:-1]))
    inside = ~grid.mask
    np.testing.assert_allclose(grid[inside], (1.0 + 0.5 * cx - 0.25 * cy)[inside], atol=1e-9)
    in_pillar = (cx > 7) & (cx < 9) & (cy > 1) & (cy < 3)
    assert in_pillar.sum() == 16 and np.all(grid.mask[in_pillar]) and inside.sum() == 240 - 16
    # Too few locations to triangulate: the nearest value everywhere.
    _, _, two = plots.interpolate_errors(plan, np.array([[1.0, 1.0], [9.0, 5.0]]), np.array([2.0, 7.0]), step=1.0)
    assert two[0, 0] == 2.0 and two[-1, -1] == 7.0


def test_heatmap_figure_draws_the_mesh_and_beacons():
    plan, layout = plan_with_obstacle(), three_channel_layout()
    fig = plots.heatmap_figure(plan, plan.sample_free(40, np.random.default_rng(1)), np.arange(40.0), layout,
                               size=(4, 3), dpi=60)
    ax = fig.axes[0]
    meshes = [c for c in ax.collections if c.__class__.__name__ == "QuadMesh"]
    assert len(meshes) == 1 and meshes[0].get_clim() == (0.0, 39.0)
    assert len(fig.axes) == 2  # the plot and its colour bar
    assert png_size(plots.png_bytes(fig))[1] == 180


def test_face_map_colours_each_face_once():
    scene = log_distance_scene()
    face_map = build_face_map(scene.plan, scene.model, scene.beacons, 0.25)
    fig, (ax,) = plots.new_figure()
    image = plots.draw_face_map(ax, face_map, seed=4)
    rgba = image.get_array()
    labels = face_map.labels.T
    assert rgba.shape[:2] == labels.shape
    colors = plots.face_colors(face_map.face_count, 4)
    np.testing.assert_allclose(rgba[labels >= 0][:, :3], colors[labels[labels >= 0]][:, :3])
    colours = {tuple(c) for c in rgba[labels >= 0][:, :3].round(9)}
    assert len(colours) == face_map.face_count > 20
    assert np.all(rgba[labels < 0][:, 3] == 0)
    assert image.get_extent() == [face_map.box[0], face_map.box[2], face_map.box[1], face_map.box[3]]


def test_error_cdf_steps():
    fig, (ax,) = plots.new_figure()
    lines = plots.draw_error_cdf(ax, {"a": np.array([3.0, 1.0, 2.0, 4.0]), "empty": np.zeros(0)}, units="m",
                                 thresholds=[2.5])
    assert list(lines) == ["a"]
    np.testing.assert_allclose(lines["a"].get_xdata(), [0, 1, 2, 3, 4])
    np.testing.assert_allclose(lines["a"].get_ydata(), [0, 0.25, 0.5, 0.75, 1.0])
    assert lines["a"].get_label() == f"a (RMSE {np.sqrt(7.5):.3g})"


def test_ellipse_axes_from_the_chi2_quantile():
    k = chi2_2_ppf(0.95)
    c45 = 0.5 * np.array([[5.0, 3.0], [3.0, 5.0]])  # eigenvalues 4 and 1 along the diagonals
    cov = np.stack([np.diag([4.0, 1.0]), np.diag([1.0, 9.0]), c45, np.zeros((2, 2)), np.full((2, 2), np.nan)])
    width, height, angle, valid = plots.ellipse_axes(cov)
    np.testing.assert_allclose(width[:3], 2 * np.sqrt(k * np.array([4.0, 9.0, 4.0])))
    np.testing.assert_allclose(height[:3], 2 * np.sqrt(k * np.array([1.0, 1.0, 1.0])))
    np.testing.assert_allclose(np.mod(angle[:3], 180.0), [0.0, 90.0, 45.0], atol=1e-9)
    assert valid.tolist() == [True, True, True, False, False]


def test_trajectory_figure_draws_truth_estimates_and_ellipses():
    plan, layout = plan_with_obstacle(), three_channel_layout()
    t = np.linspace(0, 1, 300)
    truth = np.stack([1 + 8 * t, 3 + 2 * np.sin(6 * t)], 1)
    cov = np.tile(np.diag([0.04, 0.01]), (300, 1, 1))
    cov[::7] = 0.0  # "unknown" covariances get no ellipse
    fig = plots.trajectory_figure(plan, truth, {"sbl": (truth + 0.1, cov), "lse": (truth - 0.1, cov[:0] + 0.01)},
                                  layout, size=(4, 3), dpi=50)
    ax = fig.axes[0]
    line = [ln for ln in ax.get_lines() if ln.get_label() == "ground truth"]
    assert len(line) == 1 and len(line[0].get_xdata()) == 300
    ellipses = [c for c in ax.collections if c.__class__.__name__ == "EllipseCollection"]
    stride = 2  # 300 estimates, at most 150 ellipses
    kept = np.arange(0, 300, stride)
    assert len(ellipses[0].get_offsets()) == int(np.sum(kept % 7 != 0))
    assert png_size(plots.png_bytes(fig)) == (200, 150)


def test_paired_errors_agree_with_the_bag_eval_pairing():
    rng = np.random.default_rng(2)
    truth_stamp = np.arange(20, dtype=np.int64) * 10
    truth_xy = rng.uniform(0, 5, (20, 2))
    stamp = np.array([0, 10, 10, 35, 50, 190], dtype=np.int64)  # a repeat, and a stamp without truth
    est = truth_xy[[0, 1, 1, 0, 5, 19]] + np.array([[0.3, 0], [9, 9], [0, 0.4], [1, 1], [0, 0], [0.5, 0]])  # last
    errors = plots.paired_errors(stamp, est, truth_stamp, truth_xy)
    np.testing.assert_allclose(np.sort(errors), [0.0, 0.3, 0.4, 0.5])
    poses = StampedPoses(stamp, est, np.tile(np.eye(2), (6, 1, 1)), stamp)
    report = evaluate_localizer(poses, truth_stamp, truth_xy)
    assert report.errors.rmse == pytest.approx(np.sqrt(np.mean(errors ** 2)))


def test_demo_figures_writes_layout_trajectory_and_cdf(tmp_path):
    from beacon_localizer.bagio import LocalizationRecording

    scene = log_distance_scene()
    stamps = np.arange(30, dtype=np.int64) * 100
    truth = np.stack([np.linspace(1, 9, 30), np.full(30, 7.0)], 1)
    poses = StampedPoses(stamps[::2], truth[::2] + 0.2, np.tile(np.eye(2) * 0.05, (15, 1, 1)), stamps[::2] + 1)
    rec = LocalizationRecording(stamps, truth, stamps, stamps, {"/pose": poses})
    out = plots.demo_figures(tmp_path, scene, {"/ground_truth": rec}, {"/pose": None})
    assert sorted(out) == ["error_cdf", "layout", "trajectory"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["error_cdf.png", "layout.png", "trajectory.png"]
    assert all(png_size(p.read_bytes()) == (700, 600) for p in out.values())
