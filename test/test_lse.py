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
Tests of the ``lse`` estimator.

``lse``: distance inversion, the grid cost against its definition, exact noise-free recovery (open room and with a
wall), the one-sided floor term, the Gauss-Newton covariance against Monte-Carlo spread, and the profile check.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import f as f_dist

from beacon_localizer.base import build_estimator
from beacon_sim.errors import ConfigError

from localizer_toys import single_torch_thread  # noqa: F401 (autouse fixture)
from localizer_toys import interference_scene, log_distance_scene, mahalanobis2


def test_distance_inversion_of_the_wall_free_model():
    scene = log_distance_scene(walls=False, tx_power_db=np.linspace(-5, 5, 8))
    est = build_estimator("lse", scene, grid_step=0.2)
    pts = np.array([[2.0, 3.0], [7.5, 8.0]])
    d = est.distances(scene.mean_rss(pts))
    assert np.allclose(d, np.linalg.norm(pts[:, None] - scene.layout.positions[None], axis=-1))


def test_grid_cost_is_the_sum_of_squared_distance_errors():
    scene = log_distance_scene(sigma_db=4.0, walls=False)
    est = build_estimator("lse", scene, grid_step=0.5)
    rss = scene.sample_rss(np.array([[3.0, 4.0], [8.0, 2.0]]), torch.Generator().manual_seed(0))
    d = est.distances(rss)
    r = np.linalg.norm(est.grid.points[:, None] - scene.layout.positions[None], axis=-1)
    direct = ((d[:, None, :] - r[None]) ** 2).sum(-1)
    assert np.allclose(est.grid_cost(rss), direct)


@pytest.mark.parametrize("walls", [False, True], ids=["open", "wall"])
def test_noise_free_positions_are_recovered(walls):
    scene = log_distance_scene(walls=walls)
    pts = scene.plan.sample_free(400, np.random.default_rng(0))
    refined = build_estimator("lse", scene, grid_step=0.1).estimate(scene.mean_rss(pts))
    assert np.abs(refined.position - pts).max() < 1e-6  # Gauss-Newton below the grid step: exact
    coarse = build_estimator("lse", scene, grid_step=0.1, refine=False).estimate(scene.mean_rss(pts))
    err = np.abs(coarse.position - pts)
    assert err.max() <= 0.1 + 1e-9  # a cell centre next to the point's: within a cell per axis
    assert np.median(np.linalg.norm(err, axis=1)) < 0.05
    assert np.all(coarse.covariance[:, [0, 1], [0, 1]] >= 0.1 ** 2 / 12)  # at least the cell's own spread


def test_wall_factors_matter():
    scene = log_distance_scene()
    pts = np.array([[8.0, 2.0], [7.0, 3.0]])  # behind the wall from most beacons on the left
    aware = build_estimator("lse", scene, grid_step=0.1).estimate(scene.mean_rss(pts))
    naive = build_estimator("lse", scene, grid_step=0.1, walls=False).estimate(scene.mean_rss(pts))
    assert np.abs(aware.position - pts).max() < 1e-6
    assert np.linalg.norm(naive.position - pts, axis=1).min() > 0.1


def test_readings_at_the_sensitivity_floor_are_lower_bounds():
    # -55 dBm floors the beacons more than 6.5 m away
    scene = log_distance_scene(sensitivity_db=-55.0, walls=False)
    pts = np.array([[1.5, 1.5], [8.0, 8.5], [2.0, 8.0]])
    rss = scene.mean_rss(pts)
    assert (rss <= -55.0).sum(axis=1).min() >= 2
    est = build_estimator("lse", scene, grid_step=0.1).estimate(rss)
    assert np.abs(est.position - pts).max() < 1e-6
    # treating the floor as an ordinary reading pulls the fit off
    plain = log_distance_scene(walls=False)
    biased = build_estimator("lse", plain, grid_step=0.1).estimate(rss)
    assert np.linalg.norm(biased.position - pts, axis=1).max() > 0.1


def test_gauss_newton_covariance_matches_the_monte_carlo_spread():
    scene = log_distance_scene(sigma_db=1.0, walls=False)
    est = build_estimator("lse", scene, grid_step=0.1)
    truth = np.array([[4.0, 6.0]]).repeat(2000, 0)
    out = est.estimate(scene.sample_rss(truth, torch.Generator().manual_seed(0)))
    empirical = np.cov(out.position.T)
    reported = out.covariance.mean(0)
    assert np.allclose(np.linalg.eigvalsh(empirical), np.linalg.eigvalsh(reported), rtol=0.25)
    # s^2 comes from 8 - 2 = 6 residual degrees of freedom: d^2 / 2 follows F(2, 6), not chi2(2) / 2
    d2 = mahalanobis2(truth, out.position, out.covariance)
    hit = np.mean(d2 < 2 * f_dist.ppf(0.95, 2, 6))
    assert abs(hit - 0.95) < 3 * np.sqrt(0.05 * 0.95 / len(d2))


def test_lse_needs_a_log_distance_profile():
    with pytest.raises(ConfigError, match="log_distance"):
        build_estimator("lse", interference_scene())
    with pytest.raises(ConfigError, match="grid_step"):
        build_estimator("lse", log_distance_scene(), grid_step=-1.0)


def test_branch_and_bound_finds_the_exact_best_cells():
    scene = log_distance_scene(sigma_db=4.0, sensitivity_db=-60.0)
    est = build_estimator("lse", scene, grid_step=0.1, block=3)
    assert est.ambiguous.any()  # the wall makes some factors ambiguous: the tree search is used
    pts = scene.plan.sample_free(60, np.random.default_rng(4))
    rss = scene.sample_rss(pts, torch.Generator().manual_seed(4))
    assert (rss <= -60.0).any()
    cost = est.grid_cost(rss)
    found = est.best_cells(rss, 4)
    assert np.allclose(np.sort(cost[np.arange(len(rss))[:, None], found], 1), np.sort(cost, 1)[:, :4])
