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
Tests of readings as scanners deliver them.

Readings as scanners deliver them: named subsets, bad entries dropped one by one, beacon ids and heights, and
every estimator on partial readings (against the same estimator built for the present beacons alone).
"""
from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
import torch

from beacon_localizer.base import build_estimator
from beacon_localizer.facemap import faces_from_values, ranking_values
from beacon_localizer.grids import calibration_covariance
from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout, layout_from_yaml
from beacon_sim.propagation import LogDistanceModel, Profile
from beacon_sim.readings import MalformedMessage, ReadingSchema, entry_labels
from beacon_sim.scene import Scene
from localizer_toys import (BEACONS, interference_scene, log_distance_scene, mahalanobis2, room,  # noqa: F401
                            single_torch_thread)

PRESENT = np.array([True, False, True, True, False, True, True, False])  # 5 of the 8 toy beacons


def subset_scene(scene: Scene, present: np.ndarray) -> Scene:
    return Scene(scene.plan, scene.profile, scene.layout.subset(present))


# ---- beacon ids and heights ------------------------------------------------------------------------------------------
def test_layout_ids_and_heights_round_trip_and_default():
    text = """
channels: 1
beacons:
  - {x: 1, y: 1}
  - {id: "c4:7c:8d:6a:01:02", x: 2, y: 1, z: 2.5}
  - {id: "12:34:56", x: 3, y: 1}
"""
    lay = layout_from_yaml(text)
    assert lay.beacon_ids == ("b0", "c4:7c:8d:6a:01:02", "12:34:56")
    assert np.isnan(lay.heights[0]) and lay.heights[1] == 2.5 and lay.has_heights
    again = layout_from_yaml(lay.to_yaml())  # "12:34:56" would read back as a base-60 integer unquoted
    assert again.beacon_ids == lay.beacon_ids and np.array_equal(np.isnan(again.heights), np.isnan(lay.heights))
    plain = layout_from_yaml("channels: 1\nbeacons: [{x: 1, y: 1}, {x: 2, y: 2}]\n")
    assert plain.beacon_ids == ("b0", "b1") and plain.heights is None and "id" not in plain.to_yaml()
    assert plain.tensors().heights is None  # old layouts: the plan geometry, unchanged


@pytest.mark.parametrize("beacons, field, message", [
    ("[{id: a, x: 1, y: 1}, {id: a, x: 2, y: 2}]", "beacons[1].id", "also beacons[0]"),
    ("[{id: 12, x: 1, y: 1}]", "beacons[0].id", "quote it"),
    ("[{id: ' a', x: 1, y: 1}]", "beacons[0].id", "surrounding blanks"),
    ("[{x: 1, y: 1, z: -1}]", "beacons[0].z", ">= 0"),
    ("[{id: b1, x: 1, y: 1}, {x: 2, y: 2}]", "beacons[1].id", "also beacons[0]"),  # the default of the second
])
def test_bad_ids_and_heights_name_the_field(beacons, field, message):
    with pytest.raises(ConfigError, match=rf"{re.escape(field)}.*{re.escape(message)}"):
        layout_from_yaml(f"channels: 1\nbeacons: {beacons}\n", "lay.yaml")


def test_log_distance_with_heights_uses_the_slant_distance():
    """
    Log-distance with heights uses the slant distance.

    Hand-derived: beacon 2.5 m up, receiver 1.0 m up, 4 m apart on the plan: d = sqrt(16 + 1.5^2) = 4.2720 m,
    RSS = 0 - 37 - 22 log10(4.2720) = -50.874 dBm (no wall, eta 2.2).
    """
    model = dataclasses.replace(LogDistanceModel(), receiver_z=1.0)
    lay = Layout(np.array([[1.0, 1.0], [9.0, 1.0]]), np.zeros(2, int), np.zeros(2), 1,
                 heights=np.array([2.5, np.nan]))
    scene = Scene(room(walls=False), Profile("h", model), lay)
    got = scene.mean_rss(np.array([[5.0, 1.0]]))[0]
    assert got[0] == pytest.approx(-37.0 - 22.0 * math.log10(math.sqrt(16.0 + 1.5 ** 2)), abs=1e-9)
    assert got[0] == pytest.approx(-50.874, abs=1e-3)
    assert got[1] == pytest.approx(-37.0 - 22.0 * math.log10(4.0), abs=1e-9)  # no height: plan distance
    # The physical bound of beacon 0 is reached at its foot: d = 1.5 m.
    low, high = model.reading_bounds(scene.beacons)
    assert float(high[0]) == pytest.approx(-37.0 - 22.0 * math.log10(1.5) + 24.0)  # margin 4 sigma = 24 dB
    assert float(low[0]) == -math.inf  # no sensitivity floor: an ideal receiver


def test_interference_keeps_the_plan_geometry_unless_heights_are_set():
    scene = interference_scene(walls=False)
    point = np.array([[4.0, 3.0]])
    flat = scene.mean_rss(point)
    tall = dataclasses.replace(scene.layout, heights=np.full(8, 0.0))  # at the receiver's height 0: unchanged
    assert np.allclose(Scene(scene.plan, scene.profile, tall).mean_rss(point), flat)
    up = dataclasses.replace(scene.layout, heights=np.full(8, 3.0))
    higher = Scene(scene.plan, scene.profile, up).mean_rss(point)
    assert np.all(higher < flat)  # every beacon farther away


# ---- parsing messages ------------------------------------------------------------------------------------------------
def schema(scene: Scene) -> ReadingSchema:
    return ReadingSchema.for_scene(scene)


def test_named_subsets_in_any_order_land_in_layout_order():
    s = schema(log_distance_scene(sensitivity_db=-95.0))
    r = s.parse(["b5", "b0"], [-70.0, -60.0])
    assert r.mask.tolist() == [True, False, False, False, False, True, False, False]
    assert r.values[0] == -60.0 and r.values[5] == -70.0 and np.isnan(r.values[1]) and r.dropped == {}


def test_bad_entries_are_dropped_one_by_one_and_counted_by_cause():
    s = schema(log_distance_scene(sensitivity_db=-95.0))
    r = s.parse(["b0", "nope", "b1", "b2", "b2", "b3", "b4", "b6"],
                [-60.0, -61.0, math.nan, -62.0, -63.0, 42.0, -200.0, -70.0])
    assert r.dropped == {"unknown_name": 1, "duplicate_name": 2, "not_finite": 1, "out_of_range": 2}
    assert np.flatnonzero(r.mask).tolist() == [0, 6] and r.values[6] == -70.0


def test_unnamed_vectors_keep_their_meaning_and_malformed_messages_raise():
    scene = log_distance_scene(sensitivity_db=-95.0)
    s = schema(scene)
    full = scene.mean_rss(np.array([[3.0, 4.0]]))[0]
    r = s.parse([], full)
    assert r.mask.all() and np.array_equal(r.values, full)
    with_nan = full.copy()
    with_nan[2] = math.nan
    r = s.parse([], with_nan)  # one bad entry: the other seven are kept
    assert r.present == 7 and r.dropped == {"not_finite": 1}
    for names, values, message in (([], full[:5], "5 entries"), (["b0"], full[:2], "1 names but 2 values"),
                                   ([], [], "no readings")):
        with pytest.raises(MalformedMessage, match=message):
            s.parse(names, values)


def test_interference_entries_are_channels_and_impossible_powers_are_dropped():
    scene = interference_scene()
    s = schema(scene)
    assert entry_labels(scene) == ("ch0", "ch1", "ch2", "ch3")
    r = s.parse(["ch3", "ch0", "ch1", "ch2"], [0.5, -1e-3, 1.5, 1e300])
    assert r.dropped == {"out_of_range": 3} and np.flatnonzero(r.mask).tolist() == [3]


# ---- estimators on partial readings: the same as the estimator of the present beacons alone --------------------------
def readings(scene: Scene, points: np.ndarray, seed: int = 0) -> np.ndarray:
    return scene.sample_rss(points, torch.Generator().manual_seed(seed))


POINTS = np.array([[2.0, 3.0], [7.5, 2.0], [3.0, 8.0], [8.0, 7.0], [5.5, 9.0]])


@pytest.mark.parametrize("method, options", [("bayes", {"grid_step": 0.25}), ("lse", {"grid_step": 0.25}),
                                             ("knn", {"survey_step": 0.5, "calibration_samples": 0}),
                                             ("sbl", {"resolution": 0.1, "calibration_samples": 0})])
def test_a_partial_reading_is_localized_as_by_the_present_beacons_alone(method, options):
    scene = log_distance_scene(3.0, sensitivity_db=-80.0)
    rss = readings(scene, POINTS)
    full = build_estimator(method, scene, **options)
    alone = build_estimator(method, subset_scene(scene, PRESENT), **options)
    rss_nan = rss.copy()
    rss_nan[:, ~PRESENT] = math.nan  # absent values are ignored, whatever they hold
    got = full.estimate(rss_nan, np.broadcast_to(PRESENT, rss.shape))
    want = alone.estimate(rss[:, PRESENT])
    np.testing.assert_allclose(got.position, want.position, atol=1e-9)
    np.testing.assert_allclose(got.covariance, want.covariance, atol=1e-9)
    assert np.all(np.isfinite(got.position))


def test_bayes_likelihood_of_a_partial_reading_at_particles_needs_only_its_beacons():
    scene = log_distance_scene(4.0, sensitivity_db=-85.0)
    bayes = build_estimator("bayes", scene, grid_step=0.5)
    alone = build_estimator("bayes", subset_scene(scene, PRESENT), grid_step=0.5)
    rss = readings(scene, POINTS[:1])
    particles = np.random.default_rng(1).uniform(0.2, 9.8, (300, 2))
    particles = particles[scene.plan.is_free(particles)]
    got = bayes.log_likelihood_at(rss, particles, PRESENT[None])
    want = alone.log_likelihood_at(rss[:, PRESENT], particles)
    np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-12, atol=1e-9)
    mixed = np.stack([PRESENT, ~PRESENT])  # two rows, two patterns: the dense path
    both = bayes.log_likelihood_at(np.repeat(rss, 2, 0), particles, mixed)
    np.testing.assert_allclose(both[0].numpy(), want[0].numpy(), rtol=1e-12, atol=1e-9)


def test_interference_bayes_on_missing_channels_matches_the_channels_alone():
    scene = interference_scene(walls=True)
    rss = readings(scene, POINTS)
    present = np.array([True, False, True, True])
    bayes = build_estimator("bayes", scene, grid_step=0.25)
    grid_ll = bayes.log_likelihood(rss, mask=np.broadcast_to(present, rss.shape))
    # The channel likelihoods are independent: dropping channel 1 drops exactly its term.
    all_ll = bayes.log_likelihood(rss)
    only = bayes.log_likelihood(rss, mask=np.broadcast_to(~present, rss.shape))
    np.testing.assert_allclose(grid_ll.numpy() + only.numpy(), all_ll.numpy(), rtol=1e-9, atol=1e-6)
    particles = bayes.points[::7]
    at = bayes.log_likelihood_at(rss[:1], particles, present[None])
    np.testing.assert_allclose(at.numpy()[0], grid_ll.numpy()[0, ::7], rtol=1e-9, atol=1e-6)


def test_subset_face_map_equals_the_map_of_the_present_beacons():
    scene = log_distance_scene(0.0)
    sbl = build_estimator("sbl", scene, resolution=0.1, calibration_samples=0)
    sub = sbl.subset_map(PRESENT)
    builder = sbl.builder
    direct_values = ranking_values(scene.model, builder.features(scene.layout.positions[PRESENT]),
                                   scene.layout.subset(PRESENT).tensors(dtype=torch.float64))
    direct = faces_from_values(builder.grid, builder.neighbour_pairs, direct_values)
    assert sub.face_count == direct.face_count < sbl.face_map.face_count
    np.testing.assert_array_equal(sub.counts, direct.counts)
    np.testing.assert_allclose(sub.centroids, direct.centroids, atol=1e-9)
    np.testing.assert_allclose(sub.covariances, direct.covariances, atol=1e-9)
    np.testing.assert_array_equal(sub.cell_face, direct.cell_face)
    one = sbl.subset_map(np.eye(8, dtype=bool)[0])  # a single beacon ranks nothing: the whole (connected) floor
    assert one.face_count == 1 and one.areas[0] == pytest.approx(sbl.face_map.areas.sum())


def test_partial_readings_get_honest_covariances():
    """
    Sbl and knn calibrate their covariance term per count of present entries.

    The 95 % ellipses of readings with 3 of 8 entries hold about 95 % of the errors, although those errors are
    much larger than with all 8.
    """
    scene = log_distance_scene(4.0, sensitivity_db=-85.0)
    points = scene.plan.sample_free(1500, np.random.default_rng(3))
    rss = readings(scene, points, seed=5)
    mask = np.argsort(np.random.default_rng(4).random(rss.shape), axis=1) < 3
    for method, options in (("sbl", {"resolution": 0.1}), ("knn", {"survey_step": 0.5})):
        est = build_estimator(method, scene, seed=2, **options)
        partial, full = est.estimate(rss, mask), est.estimate(rss)
        e_partial = np.linalg.norm(partial.position - points, axis=1)
        e_full = np.linalg.norm(full.position - points, axis=1)
        assert np.sqrt(np.mean(e_partial ** 2)) > 1.3 * np.sqrt(np.mean(e_full ** 2)), method
        inside = np.mean(mahalanobis2(points, partial.position, partial.covariance) <= 5.991)
        assert 0.85 <= inside <= 0.99, (method, inside)


def test_calibration_with_present_entries_draws_that_many():
    scene = log_distance_scene(4.0)
    seen = []

    def estimate(rss, mask):
        seen.append(mask)
        from beacon_localizer.base import Estimate
        return Estimate(np.zeros((len(rss), 2)), np.zeros((len(rss), 2, 2)))

    calibration_covariance(estimate, scene, 50, 0, present=3)
    assert seen[0].shape == (50, 8) and (seen[0].sum(1) == 3).all()
    calibration_covariance(estimate, scene, 50, 0)
    assert seen[1] is None


# Ties united in plain Python or by the vectorised path; adjacent ties found on a dense adjacency or the CSR one.
@pytest.mark.parametrize("small_ties, dense_faces", [(48, 4096), (0, 4096), (48, 0), (0, 0)])
def test_matching_a_new_subset_on_the_full_map_equals_its_own_map(monkeypatch, small_ties, dense_faces):
    """
    A subset seen once is matched on the full map directly (no map built for it).

    The answer is the one its own subset map gives, for every pattern.
    """
    monkeypatch.setattr("beacon_localizer.facemap.SMALL_TIES", small_ties)
    monkeypatch.setattr("beacon_localizer.facemap.DENSE_ADJACENCY_FACES", dense_faces)
    scene = log_distance_scene(3.0)
    sbl = build_estimator("sbl", scene, resolution=0.1, calibration_samples=0)
    points = scene.plan.sample_free(300, np.random.default_rng(8))
    rss = readings(scene, points, seed=8)
    masks = np.random.default_rng(9).random(rss.shape) < 0.5
    masks[np.arange(len(masks)), np.argmax(rss, 1)] = True
    centroid, covariance = sbl.face_map.match_partial(rss, masks)
    for b in range(len(rss)):
        sub = sbl.face_map.subset(masks[b])
        face, _ = sub.match(rss[b:b + 1])
        np.testing.assert_allclose(centroid[b], sub.centroids[face[0]], atol=1e-9)
        np.testing.assert_allclose(covariance[b], sub.covariances[face[0]], atol=1e-9)
    assert len(sbl._subsets) == 0
    sbl.estimate(rss[:1], masks[:1])
    assert len(sbl._subsets) == 0  # once: no map; a subset that keeps coming gets one
    from beacon_localizer.sbl import SUBSET_REPEATS
    for _ in range(SUBSET_REPEATS):
        again = sbl.estimate(rss[:1], masks[:1])
    assert len(sbl._subsets) == 1
    np.testing.assert_allclose(again.position[0], centroid[0], atol=1e-9)


def test_knn_answers_a_recurring_subset_from_its_own_tree_as_by_brute_force():
    from beacon_localizer.knn import SUBSET_REPEATS
    scene = log_distance_scene(3.0)
    knn = build_estimator("knn", scene, survey_step=0.5, calibration_samples=0)
    rss = readings(scene, POINTS)
    mask = np.broadcast_to(PRESENT, rss.shape)
    first = knn.estimate(rss, mask)  # one pattern, five readings: brute force
    assert not knn._trees
    for _ in range(SUBSET_REPEATS):
        again = knn.estimate(rss, mask)
    assert len(knn._trees) == 1
    np.testing.assert_allclose(again.position, first.position, atol=1e-9)
    np.testing.assert_allclose(again.covariance, first.covariance, atol=1e-9)


def test_info_shows_a_layouts_ids_and_heights(tmp_path, capsys):
    from beacon_cli.main import main
    path = tmp_path / "lay.yaml"
    path.write_text("floorplan: office\npropagation: log_distance\nchannels: 1\nbeacons:\n"
                    "  - {id: 'aa:bb', x: 2, y: 2, z: 2.5}\n  - {id: gate, x: 10, y: 5}\n")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "ids         aa:bb, gate" in out and "heights     1 of 2 beacons have a z" in out
