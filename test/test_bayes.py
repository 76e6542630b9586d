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
Tests of the ``bayes`` estimator.

``bayes``: the measurement likelihood against scipy's densities (Gaussian with a censored floor, moment-matched
gamma with a censored clip), grid vs arbitrary-point evaluation, noise-free recovery, 95 % ellipse coverage on noisy
data, and the paper's Map 1 / handcrafted B benchmark.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from beacon_localizer.base import build_estimator
from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout
from beacon_sim.scene import Scene, find_floorplan, find_profile

from localizer_toys import single_torch_thread  # noqa: F401 (autouse fixture)
from localizer_toys import coverage_tolerance, interference_scene, log_distance_scene, mahalanobis2

POINTS = np.array([[2.0, 3.0], [7.5, 2.5], [6.0, 8.0]])


def test_log_distance_likelihood_is_gaussian_with_a_censored_floor():
    scene = log_distance_scene(sigma_db=4.0, sensitivity_db=-60.0)
    est = build_estimator("bayes", scene, grid_step=0.5, model_error_db=1.0, particle_lookup=False)
    rss = scene.sample_rss(POINTS, torch.Generator().manual_seed(0))
    floored = rss <= -60.0
    assert floored.any() and (~floored).any()
    mu = scene.model.mean_db(scene.features(POINTS), scene.beacons).numpy()  # (P, L)
    sigma = np.hypot(4.0, 1.0)
    expected = np.where(floored[:, None], stats.norm.logcdf((-60.0 - mu[None]) / sigma),
                        stats.norm.logpdf(rss[:, None], mu[None], sigma)).sum(-1)
    got = est.log_likelihood_at(rss, POINTS).numpy()
    assert np.allclose(got, expected, rtol=1e-10, atol=1e-8)


def test_interference_likelihood_is_the_moment_matched_gamma_with_a_censored_clip():
    scene = interference_scene(clip=0.01)
    est = build_estimator("bayes", scene, grid_step=0.5, particle_lookup=False)  # exact at arbitrary points
    rss = scene.sample_rss(POINTS, torch.Generator().manual_seed(1))
    clipped = rss >= 0.01
    assert clipped.any() and (~clipped).any()
    m, v = (t.numpy() for t in scene.model.moments(scene.features(POINTS), scene.beacons))
    shape, scale = m * m / v, v / m
    expected = np.where(clipped[:, None], stats.gamma.logsf(0.01, shape[None], scale=scale[None]),
                        stats.gamma.logpdf(rss[:, None], shape[None], scale=scale[None])).sum(-1)
    assert np.allclose(est.log_likelihood_at(rss, POINTS).numpy(), expected, rtol=1e-9, atol=1e-7)


def test_grid_likelihood_equals_the_pointwise_one():
    scene = log_distance_scene(sigma_db=3.0)
    est = build_estimator("bayes", scene, grid_step=0.25)
    rss = scene.sample_rss(POINTS, torch.Generator().manual_seed(2))
    grid = est.log_likelihood(rss)
    assert grid.shape == (3, est.grid.count)
    assert torch.allclose(grid, est.log_likelihood_at(rss, est.points))
    subset = np.array([5, 17, 400])
    assert torch.allclose(est.log_likelihood(rss, subset), grid[:, subset])


@pytest.mark.parametrize("make", [lambda: log_distance_scene(), lambda: interference_scene(shared=False,
                                                                                           noise_var=1e-8)],
                         ids=["log_distance", "interference"])
def test_noise_free_positions_are_recovered_within_a_cell(make):
    scene = make()
    est = build_estimator("bayes", scene, grid_step=0.1)
    cells = np.random.default_rng(0).choice(est.grid.count, 300, replace=False)
    pts = est.points[cells]
    err = np.linalg.norm(est.estimate(scene.mean_rss(pts)).position - pts, axis=1)
    assert np.median(err) < 0.02 and np.quantile(err, 0.9) < 0.1
    off_grid = scene.plan.sample_free(300, np.random.default_rng(1))
    err = np.linalg.norm(est.estimate(scene.mean_rss(off_grid)).position - off_grid, axis=1)
    assert np.median(err) < 0.06
    if scene.model.kind == "log_distance":
        # (near-deterministic interference readings are not: between cell centres a sharp likelihood may prefer a
        # cell at the same range from the nearest beacon over the nearest cell, and within 0.25 m of a beacon the
        # receiver saturates)
        assert np.quantile(err, 0.9) < 0.1 * np.sqrt(2)  # a cell's diagonal


@pytest.mark.parametrize("make", [lambda: log_distance_scene(sigma_db=4.0, sensitivity_db=-55.0),
                                  lambda: interference_scene(shared=False, clip=0.02)],
                         ids=["log_distance_floor", "interference_clip"])
def test_95_percent_ellipse_holds_the_truth_at_the_nominal_rate(make):
    scene = make()
    est = build_estimator("bayes", scene, grid_step=0.1)
    n = 2000
    pts = scene.plan.sample_free(n, np.random.default_rng(3))
    rss = scene.sample_rss(pts, torch.Generator().manual_seed(3))
    assert est.measurement.censored_mask(torch.as_tensor(rss)).any()  # the floor / clip is exercised
    out = est.estimate(rss)
    hit = np.mean(mahalanobis2(pts, out.position, out.covariance) < 5.991)
    assert abs(hit - 0.95) < coverage_tolerance(n)


def test_options_are_checked():
    with pytest.raises(ConfigError, match="model_error_db"):
        build_estimator("bayes", log_distance_scene(sigma_db=0.0), model_error_db=0.0)
    with pytest.raises(ConfigError, match="device"):
        build_estimator("bayes", log_distance_scene(), device="no-such-device")
    est = build_estimator("bayes", log_distance_scene(sigma_db=2.0), grid_step=0.5, device=torch.device("cpu"))
    assert est.tables.linear.device.type == "cpu"


def _map1_layout(plan, rows) -> Layout:
    """Return a Map 1 layout from (candidate column, candidate row, channel) rows."""
    rows = np.asarray(rows, dtype=int)
    nx, ny = plan.candidate_grid
    xs = np.linspace(0, plan.width, nx + 2)[1:-1]
    ys = np.linspace(0, plan.height, ny + 2)[1:-1]
    return Layout(np.column_stack([xs[rows[:, 0]], ys[rows[:, 1]]]), rows[:, 2], np.zeros(len(rows)), 8)


@pytest.mark.slow
def test_map1_handcrafted_b_matches_the_paper(nbp_maps, nbp_layouts):
    """
    Map 1 with handcrafted B matches the paper.

    Schaff et al. Table I: handcrafted B on Map 1 has RMSE 0.0811 (their network); the model's own posterior
    mean on the default 200 x 140 grid gets about 0.08.
    """
    torch.set_num_threads(1)
    plan = find_floorplan(nbp_maps / "map1.txt")
    layout = _map1_layout(plan, np.loadtxt(nbp_layouts / "handcrafted_b.txt", dtype=int, comments="#"))
    scene = Scene(plan, find_profile("nbp_paper"), layout)
    est = build_estimator("bayes", scene)
    assert est.grid.shape == (200, 140)
    pts = plan.sample_free(1500, np.random.default_rng(0))
    out = est.estimate(scene.sample_rss(pts, torch.Generator().manual_seed(0)))
    rmse = float(np.sqrt(((out.position - pts) ** 2).sum(1).mean()))
    assert 0.065 < rmse < 0.090


# A 23-beacon Map 1 layout of the joint planner (15 minutes, AVX2, seed 0): (candidate column, row, channel).
MAP1_JOINT_LAYOUT = [(0, 4, 5), (0, 13, 5), (0, 17, 6), (0, 22, 0), (0, 23, 2), (1, 0, 2), (2, 0, 5), (3, 6, 1),
                     (4, 15, 4), (4, 21, 5), (7, 0, 3), (8, 0, 5), (15, 22, 0), (16, 4, 7), (17, 18, 3), (18, 10, 6),
                     (19, 22, 2), (21, 8, 2), (22, 2, 4), (23, 24, 2), (24, 1, 0), (24, 16, 6), (24, 17, 1)]


@pytest.mark.slow
def test_the_default_grid_of_a_unit_map_resolves_posteriors_sharper_than_a_hundredth(nbp_maps):
    """
    On a good Map 1 layout the default grid (1/200 of the side) gives the converged posterior mean.

    The same readings on 1/100 cells (the old default) lose 5-7 % of median error to the cells' quantisation; on
    1/250 cells the median moves by under 2 %.
    """
    torch.set_num_threads(1)
    plan = find_floorplan(nbp_maps / "map1.txt")
    scene = Scene(plan, find_profile("nbp_paper"), _map1_layout(plan, MAP1_JOINT_LAYOUT))
    pts = plan.sample_free(2000, np.random.default_rng(1))
    rss = scene.sample_rss(pts, torch.Generator().manual_seed(1))

    def median_error(**options) -> float:
        out = build_estimator("bayes", scene, **options).estimate(rss)
        return float(np.median(np.hypot(*(out.position - pts).T)))

    default, coarse, fine = median_error(), median_error(grid_step=0.01), median_error(grid_step=0.004)
    assert abs(default / fine - 1) < 0.025
    assert coarse > 1.04 * default


def test_build_estimator_names_unknown_options():
    from beacon_sim.scene import load_scene

    scene = load_scene(layout="config/layouts/office_demo.yaml")
    with pytest.raises(ConfigError, match=r"bayes: unknown option\(s\) grid_stepp .*grid_step"):
        build_estimator("bayes", scene, grid_stepp=0.5)
