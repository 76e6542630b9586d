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
Tests of the estimators on large floors.

Estimators on large floors: ``bayes``'s tiled tables and branch and bound over tiles give the dense posterior,
``lse``'s capped block tables give the dense least-squares fit.

On synthetic office buildings (:mod:`beacon_sim.buildings`) with walls lossy enough that many (cell, beacon) pairs
are far below the receiver floor, so the far-pair closed forms and the pruning are all exercised, the local
estimators' means, covariances, posterior weights and particle likelihoods are compared with the dense ones.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from beacon_localizer.bayes import GridBayesEstimator
from beacon_localizer.grids import DENSE_PAIRS, physical_step
from beacon_localizer.lse import LeastSquaresEstimator
from beacon_sim.buildings import density_grid_target, office_building
from beacon_sim.errors import ConfigError
from beacon_sim.scene import Scene, default_layout, find_profile

from localizer_toys import single_torch_thread  # noqa: F401 (autouse fixture)


def building_scene(width: float, height: float, *, wall_loss_db: float = 20.0) -> Scene:
    profile = find_profile("log_distance")
    profile = dataclasses.replace(profile, model=dataclasses.replace(profile.model, wall_loss_db=wall_loss_db))
    plan = office_building(width, height)
    return Scene(plan, profile, default_layout(plan, profile, density_grid_target(plan)))


def readings(scene: Scene, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pts = rng.uniform((0, 0), (scene.plan.width, scene.plan.height), (4 * n, 2))
    pts = pts[scene.plan.is_free(pts)][:n]
    return pts, scene.sample_rss(pts, torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def pair():
    scene = building_scene(60.0, 30.0)
    dense = GridBayesEstimator(scene, grid_step=0.5, locality=False)
    tiled = GridBayesEstimator(scene, grid_step=0.5, locality=True)
    return scene, dense, tiled


def test_the_far_pairs_and_the_pruning_are_both_exercised(pair):
    scene, dense, tiled = pair
    t = tiled.tiled
    assert dense.tiled is None and t is not None
    assert t.stored_pairs < 0.8 * tiled.grid.count * scene.rss_length  # far pairs are left out of the tables
    _, rss = readings(scene, 64, 1)
    s, heard, cens, stacked, _ = t.split(torch.as_tensor(rss), None)
    opened = t.open_tiles(s, heard, cens, stacked).sum(1)
    assert (opened >= 1).all() and opened.float().mean() < 0.5 * t.tile_count  # most tiles are pruned


def test_tiled_posterior_equals_the_dense_one(pair):
    scene, dense, tiled = pair
    _, rss = readings(scene, 200, 2)
    a, b = tiled.estimate(rss), dense.estimate(rss)
    assert np.abs(a.position - b.position).max() < 1e-6
    assert np.abs(a.covariance - b.covariance).max() < 1e-6


def test_tiled_posterior_equals_the_dense_one_on_partial_readings(pair):
    scene, dense, tiled = pair
    _, rss = readings(scene, 120, 3)
    mask = np.random.default_rng(3).random(rss.shape) < 0.6
    mask[:, 0] = True  # every row keeps an entry
    a, b = tiled.estimate(rss, mask), dense.estimate(rss, mask)
    assert np.abs(a.position - b.position).max() < 1e-6
    assert np.abs(a.covariance - b.covariance).max() < 1e-6


def test_tiled_weights_and_particle_likelihoods_match_the_dense_ones(pair):
    scene, dense, tiled = pair
    _, rss = readings(scene, 16, 4)
    w_dense = dense.posterior(rss).numpy()
    w_tiled = tiled.posterior(rss).numpy()
    assert np.abs(w_dense - w_tiled).max() < 1e-9
    # The far closed form is an upper bound of the exact term; where every pair is near it is the exact term.
    got, want = tiled.log_likelihood(rss).numpy(), dense.log_likelihood(rss).numpy()
    assert (got >= want - 1e-6).all()
    near = dense.tables.linear.numpy() * dense.measurement.sigma ** 2 >= tiled.tiled.mu_far  # (G, K)
    heard = rss > scene.model.sensitivity_db
    approximated = 0
    for r in range(len(rss)):  # a far censored term is log Phi(> 8) ~ -1e-15: exact too
        exact = near[:, heard[r]].all(1)
        assert exact.any()
        assert np.allclose(got[r, exact], want[r, exact], rtol=1e-9, atol=1e-6)
        approximated += int((~exact).sum())
    assert approximated > 0
    cells = np.flatnonzero(w_dense.max(0) > 1e-6)
    assert tiled.particle_lookup  # a tiled floor looks particles up
    particles = tiled.points[cells[:50]] + 0.1
    looked_up = tiled.log_likelihood(rss, tiled._cells_of(particles))
    assert torch.allclose(tiled.log_likelihood_at(rss, particles), looked_up)


def test_a_reading_with_nothing_heard_keeps_the_whole_unheard_region(pair):
    scene, dense, tiled = pair
    rss = np.full((1, scene.rss_length), scene.model.sensitivity_db)  # every beacon at the floor
    a, b = tiled.estimate(rss), dense.estimate(rss)
    assert np.abs(a.position - b.position).max() < 1e-6
    assert np.abs(a.covariance - b.covariance).max() < 1e-4


def test_auto_locality_and_its_errors():
    small = building_scene(30.0, 15.0)
    assert GridBayesEstimator(small).tiled is None  # the office-sized floor keeps dense tables
    big = building_scene(120.0, 60.0)
    step = physical_step(big.plan)
    assert step == 0.5 and (120 / step) * (60 / step) * big.rss_length > DENSE_PAIRS * 0.45
    with pytest.raises(ConfigError, match="locality"):
        GridBayesEstimator(small, locality="sometimes")
    from localizer_toys import interference_scene
    with pytest.raises(ConfigError, match="locality.*log_distance"):
        GridBayesEstimator(interference_scene(), locality=True)
    assert GridBayesEstimator(interference_scene(), locality="auto").tiled is None


def test_physical_step_caps_metre_grids_only():
    assert physical_step(office_building(240.0, 120.0)) == 0.5  # 1/100 would be 2.4 m cells
    assert physical_step(office_building(30.0, 15.0)) == pytest.approx(0.3)  # small floors: unchanged


def test_posterior_support_holds_the_dense_posterior_and_a_filter_tracks_on_it(pair):
    from beacon_localizer.tracking import ParticleFilter
    scene, dense, tiled = pair
    _, rss = readings(scene, 1, 5)
    cells, w = tiled.posterior_support(rss)
    full = dense.posterior(rss)[0].numpy()
    assert len(cells) < tiled.grid.count and abs(w.sum() - 1) < 1e-12
    assert full[cells].sum() > 1 - 1e-9 and np.abs(full[cells] - w).max() < 1e-9
    walk = np.stack([np.linspace(2.0, 30.0, 57), np.full(57, 7.5)], 1)  # down the first corridor (6..9 m)
    walk_rss = scene.sample_rss(walk, torch.Generator().manual_seed(6))
    pf = ParticleFilter(tiled, seed=1, particles=1000)
    track = np.concatenate([pf.step(r, 0.5).position for r in walk_rss])
    dense_pf = ParticleFilter(dense, seed=1, particles=1000)
    dense_track = np.concatenate([dense_pf.step(r, 0.5).position for r in walk_rss])
    rmse = np.sqrt(((track[10:] - walk[10:]) ** 2).sum(1).mean())
    dense_rmse = np.sqrt(((dense_track[10:] - walk[10:]) ** 2).sum(1).mean())
    assert rmse < 1.5 * dense_rmse + 0.2, (rmse, dense_rmse)


@pytest.fixture(scope="module")
def lse_pair():
    scene = building_scene(60.0, 30.0)
    return (scene, LeastSquaresEstimator(scene, grid_step=0.5, locality=False),
            LeastSquaresEstimator(scene, grid_step=0.5, locality=True))


def test_lse_block_tables_give_the_dense_fit(lse_pair):
    scene, dense, local = lse_pair
    assert not dense.local and local.local
    assert local._store.stored_pairs < 0.8 * local.grid.count * scene.rss_length  # capped pairs are left out
    _, rss = readings(scene, 150, 7)
    a, b = local.estimate(rss), dense.estimate(rss)
    assert np.abs(a.position - b.position).max() < 1e-9
    assert np.abs(a.covariance - b.covariance).max() < 1e-9
    mask = np.random.default_rng(7).random(rss.shape) < 0.7
    mask[:, 0] = True
    a, b = local.estimate(rss, mask), dense.estimate(rss, mask)
    assert np.abs(a.position - b.position).max() < 1e-9


def test_lse_capped_cost_is_a_lower_bound_that_keeps_the_best_cells(lse_pair):
    scene, dense, local = lse_pair
    _, rss = readings(scene, 8, 8)
    got, want = local.grid_cost(rss), dense.grid_cost(rss)
    assert (got <= want + 1e-6).all()  # a capped range is below the true one: the cost can only drop
    best = want.argmin(1)
    assert np.allclose(got[np.arange(len(rss)), best], want[np.arange(len(rss)), best])
    assert (got.argmin(1) == best).all()
    assert all(set(x) == set(y) for x, y in zip(local.best_cells(rss, 4), dense.best_cells(rss, 4)))


def test_lse_locality_options():
    small = building_scene(30.0, 15.0)
    assert not LeastSquaresEstimator(small).local
    with pytest.raises(ConfigError, match="locality"):
        LeastSquaresEstimator(small, locality="maybe")
    no_floor = dataclasses.replace(small.profile, model=dataclasses.replace(small.model, sensitivity_db=None))
    with pytest.raises(ConfigError, match="locality.*sensitivity_db"):
        LeastSquaresEstimator(Scene(small.plan, no_floor, small.layout), locality=True)


def test_locality_is_an_option_of_bayes_and_lse_only():
    from beacon_localizer.evaluation import estimator_options
    from beacon_localizer.pipeline import EstimatorConfig
    assert estimator_options("bayes", locality="true") == {"locality": "true"}
    assert estimator_options("lse", locality="false") == {"locality": "false"}
    with pytest.raises(ConfigError, match="--locality.*bayes, lse"):
        estimator_options("sbl", strict=True, locality="true")
    assert EstimatorConfig(method="bayes", locality="true").options()["locality"] == "true"
    scene = building_scene(30.0, 15.0)
    assert GridBayesEstimator(scene, locality="true").tiled is not None  # as the node and the CLI pass it
    assert not LeastSquaresEstimator(scene, locality="false").local
