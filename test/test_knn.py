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
Tests of the ``knn`` estimator.

``knn``: noise-free recovery on a model survey grid, the log-power feature domain, survey files (YAML, NPZ, the
APEC planner's survey plan), seeded noisy databases, option errors and the calibrated covariance.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from beacon_localizer.base import build_estimator
from beacon_localizer.knn import Survey, fingerprint_features, load_survey, save_survey
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import dump_yaml

from localizer_toys import single_torch_thread  # noqa: F401 (autouse fixture)
from localizer_toys import interference_scene, log_distance_scene


@pytest.mark.parametrize("make", [lambda: log_distance_scene(), lambda: interference_scene(shared=False,
                                                                                           noise_var=1e-8)],
                         ids=["log_distance", "interference"])
def test_noise_free_positions_are_recovered(make):
    scene = make()
    one = build_estimator("knn", scene, k=1, survey_step=0.1, calibration_samples=0)
    survey_pts = one.survey.points[np.random.default_rng(0).choice(len(one.survey.points), 200, replace=False)]
    out = one.estimate(scene.mean_rss(survey_pts))
    assert np.array_equal(out.position, survey_pts)
    assert np.allclose(out.covariance, np.diag([0.1 ** 2 / 12] * 2))  # no spread, the cell term only
    off_grid = scene.plan.sample_free(300, np.random.default_rng(1))
    err = np.linalg.norm(one.estimate(scene.mean_rss(off_grid)).position - off_grid, axis=1)
    assert np.median(err) < 0.06
    four = build_estimator("knn", scene, k=4, survey_step=0.1, calibration_samples=0)
    out4 = four.estimate(scene.mean_rss(off_grid))
    assert np.median(np.linalg.norm(out4.position - off_grid, axis=1)) < 0.1
    assert np.all(np.trace(out4.covariance, axis1=1, axis2=2) > 2 * 0.1 ** 2 / 12)  # the neighbours' spread


def test_interference_powers_are_compared_in_decibels():
    scene = interference_scene()
    rss = np.array([[1e-2, 1e-3, 1e-4, 0.0]])
    floor = 0.02 * scene.model.noise_var
    assert np.allclose(fingerprint_features(scene, rss), [[-20.0, -30.0, -40.0, 10 * np.log10(floor)]])
    assert np.array_equal(fingerprint_features(log_distance_scene(), rss), rss)  # dBm as they are


@pytest.mark.parametrize("suffix", [".npz", ".yaml"])
def test_survey_files_round_trip(tmp_path, suffix):
    scene = log_distance_scene(sigma_db=3.0)
    pts = scene.plan.sample_free(150, np.random.default_rng(2))
    rss = scene.sample_rss(pts, torch.Generator().manual_seed(2))
    survey = Survey(pts, rss, tuple(f"p{i}" for i in range(len(pts))))
    path = tmp_path / f"survey{suffix}"
    save_survey(path, survey)
    back = load_survey(path)
    assert np.allclose(back.points, pts) and np.allclose(back.rss, rss) and back.labels == survey.labels
    query = scene.sample_rss(pts[:20], torch.Generator().manual_seed(3))
    from_file = build_estimator("knn", scene, survey=path, k=3, calibration_samples=0).estimate(query)
    in_memory = build_estimator("knn", scene, survey=survey, k=3, calibration_samples=0).estimate(query)
    assert np.allclose(from_file.position, in_memory.position)


def test_apec_survey_plan_is_a_usable_database(tmp_path):
    scene = log_distance_scene()
    regions = [{"name": "left", "count": 3, "points": [[1.0, 2.0], [2.5, 4.0], [3.5, 1.5]]},
               {"name": "right", "count": 2, "priority": "HIGH", "points": [[7.0, 2.0], [8.0, 8.0]]}]
    path = tmp_path / "survey.yaml"
    path.write_text(dump_yaml({"format": "beacon_localization/survey_plan", "floorplan": "toy", "fingerprints": 5,
                               "regions": regions}))
    est = build_estimator("knn", scene, survey=path, k=1, calibration_samples=0)
    assert est.survey.labels == ("left", "left", "left", "right", "right")
    assert np.allclose(est.survey.rss, scene.mean_rss(est.survey.points))
    out = est.estimate(scene.mean_rss(np.array([[7.2, 2.1], [2.4, 3.8]])))
    assert np.allclose(out.position, [[7.0, 2.0], [2.5, 4.0]])
    noisy = [build_estimator("knn", with_noise, survey=path, k=1, samples_per_point=4, seed=s,
                             calibration_samples=0).survey for s, with_noise in
             ((0, log_distance_scene(sigma_db=4.0)), (0, log_distance_scene(sigma_db=4.0)),
              (1, log_distance_scene(sigma_db=4.0)))]
    assert len(noisy[0].points) == 20 and noisy[0].labels[:4] == ("left",) * 4
    assert np.array_equal(noisy[0].rss, noisy[1].rss) and not np.array_equal(noisy[0].rss, noisy[2].rss)


def test_bad_surveys_and_options_raise_config_errors(tmp_path):
    scene = log_distance_scene()
    missing = tmp_path / "missing.yaml"
    missing.write_text("format: beacon_localization/survey\nrss: [[1, 2]]\n")
    with pytest.raises(ConfigError, match="points"):
        build_estimator("knn", scene, survey=missing)
    short = tmp_path / "short.npz"
    save_survey(short, Survey(np.array([[1.0, 1.0], [2.0, 2.0]]), np.zeros((2, 3))))
    with pytest.raises(ConfigError, match="rss.*3 entries"):
        build_estimator("knn", scene, survey=short)
    with pytest.raises(ConfigError, match="not found"):
        build_estimator("knn", scene, survey=tmp_path / "nope.yaml")
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("format: something_else\npoints: [[1, 1]]\n")
    with pytest.raises(ConfigError, match="format"):
        load_survey(wrong)
    columns = tmp_path / "columns.yaml"  # named rss columns: one id per column, as calibration reads them
    columns.write_text("format: beacon_localization/survey\npoints: [[1, 1]]\nrss: [[-60, -70]]\nbeacons: [b0]\n")
    with pytest.raises(ConfigError, match=r"columns.yaml: beacons: expected one beacon id per rss column \(2\)"):
        load_survey(columns)
    with pytest.raises(ConfigError, match="k = 9"):
        build_estimator("knn", scene, survey=Survey(np.full((4, 2), 1.0)), k=9)
    with pytest.raises(ConfigError, match="k"):
        build_estimator("knn", scene, k=0)


def test_calibrated_covariance_matches_the_error_on_fresh_noisy_data():
    scene = log_distance_scene(sigma_db=3.0)
    est = build_estimator("knn", scene, k=5, survey_step=0.25, samples_per_point=2, calibration_samples=1500, seed=5)
    pts = scene.plan.sample_free(1500, np.random.default_rng(6))
    out = est.estimate(scene.sample_rss(pts, torch.Generator().manual_seed(6)))
    err = pts - out.position
    ratio = np.trace(err.T @ err / len(pts)) / np.trace(out.covariance.mean(0))
    assert 0.8 < ratio < 1.25
