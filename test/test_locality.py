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
``lse``'s capped block tables give the dense least-squares fit, ``sbl``'s tiled faces of the beacons that can be heard
give the dense face map where every beacon is near and keep its accuracy where many are not.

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
from beacon_localizer.facemap_tiles import count_greater
from beacon_localizer.grids import DENSE_PAIRS, physical_step
from beacon_localizer.knn import FingerprintEstimator, Survey, fingerprint_features
from beacon_localizer.lse import LeastSquaresEstimator
from beacon_localizer.sbl import SequenceEstimator
from beacon_sim.buildings import density_grid_target, office_building
from beacon_sim.errors import ConfigError
from beacon_sim.scene import Scene, default_layout, find_profile, load_scene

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
    assert GridBayesEstimator(big).tiled is not None  # 2.1M pairs: past bayes's own switch (1M), local is faster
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


def test_locality_is_an_option_of_every_grid_method():
    from beacon_localizer.evaluation import estimator_options
    from beacon_localizer.pipeline import EstimatorConfig
    assert estimator_options("bayes", locality="true") == {"locality": "true"}
    assert estimator_options("lse", locality="false") == {"locality": "false"}
    assert estimator_options("sbl", locality="true") == {"locality": "true"}
    assert estimator_options("knn", locality="auto") == {"locality": "auto"}
    with pytest.raises(ConfigError, match="--locality.*bayes, knn, lse, sbl"):
        estimator_options("net", strict=True, locality="true")
    assert EstimatorConfig(method="bayes", locality="true").options()["locality"] == "true"
    scene = building_scene(30.0, 15.0)
    assert GridBayesEstimator(scene, locality="true").tiled is not None  # as the node and the CLI pass it
    assert not LeastSquaresEstimator(scene, locality="false").local


# ---- sbl: faces of the beacons that can be heard, by tile ----------------------------------------------------------

@pytest.fixture(scope="module")
def sbl_pair():
    scene = building_scene(60.0, 30.0)  # 20 dB walls: about half of the 18 beacons are far in a tile
    dense = SequenceEstimator(scene, locality=False, calibration_samples=0)
    tiled = SequenceEstimator(scene, locality=True, calibration_samples=0)
    return scene, dense, tiled


def reading_kinds(scene: Scene, n: int, seed: int):
    """Positions and three kinds of readings: full vectors, a random half of the entries, the heard entries only."""
    pts, rss = readings(scene, n, seed)
    half = np.random.default_rng(seed).random(rss.shape) < 0.5
    heard = rss > scene.model.sensitivity_db
    return pts, [(rss, None), (np.where(half, rss, np.nan), half), (np.where(heard, rss, np.nan), heard)]


def pairwise_distance(near_ranking: np.ndarray, values: np.ndarray, present: np.ndarray, floor: float) -> int:
    """Doubled distance of one reading to a face whose near beacons rank ``near_ranking``, pair by pair."""
    place = {int(b): r for r, b in enumerate(near_ranking)}
    total = 0
    for i in range(len(values)):
        for j in range(i + 1, len(values)):
            if not (present[i] and present[j]):
                continue
            if i not in place and j not in place:  # both far: 1/2 where one of them is heard
                total += int(values[i] > floor or values[j] > floor)
                continue
            if values[i] == values[j]:
                continue
            i_first = values[i] > values[j]
            if i in place and j in place:
                total += 2 * ((place[i] < place[j]) != i_first)
            else:  # the near one is ranked above the far one
                total += 2 * (i_first != (i in place))
    return total


def test_count_greater_by_hand():
    got = count_greater(np.array([[3.0, 1.0, 3.0, -np.inf, 2.0]]))
    assert got.tolist() == [[0, 3, 0, 4, 2]]


def test_tiled_face_distances_follow_the_pairwise_definition(sbl_pair):
    scene, _, tiled = sbl_pair
    t = tiled.tiled
    assert np.mean([len(tile.items) for tile in t.tiles]) < 0.7 * scene.rss_length  # far beacons are left out
    _, kinds = reading_kinds(scene, 3, 5)
    checked = 0
    for values, mask in kinds:
        filled, present, heard = t._prepare(values, mask)
        greater = count_greater(filled)
        for k in (0, t.tile_count // 3, t.tile_count - 1):
            d = t.distances(k, filled, present, heard, greater)
            for f_local, face in enumerate(t.tiles[k].faces[:25]):
                ranking = t._seq_items[t._seq_start[face]:t._seq_start[face + 1]]
                for row in range(len(values)):
                    assert d[row, f_local] == pairwise_distance(ranking, filled[row], present[row], t.floor)
                    checked += 1
    assert checked > 300


def test_tiled_bounds_hold_and_the_search_is_exhaustive(sbl_pair):
    scene, _, tiled = sbl_pair
    t = tiled.tiled
    _, kinds = reading_kinds(scene, 40, 6)
    pruned = []
    for values, mask in kinds:
        filled, present, heard = t._prepare(values, mask)
        greater = count_greater(filled)
        least = np.stack([t.distances(k, filled, present, heard, greater).min(1) for k in range(t.tile_count)], 1)
        quick = t.quick_bounds(present, heard)
        bounds = t.bounds(filled, present, heard)
        assert (quick <= least).all() and (bounds <= least).all() and (bounds >= quick).all()
        face, dist = t.match(values, mask)
        all_face, all_dist = t.match(values, mask, exhaustive=True)
        assert np.array_equal(face, all_face) and np.array_equal(dist, all_dist)
        assert np.array_equal(dist, least.min(1))
        pruned.append((bounds > dist[:, None]).mean())
    assert min(pruned) > 0.5  # most tiles never get their faces compared


def test_tiled_faces_are_the_dense_faces_where_every_beacon_is_near():
    scene = building_scene(30.0, 15.0, wall_loss_db=5.0)
    dense = SequenceEstimator(scene, locality=False, calibration_samples=0)
    tiled = SequenceEstimator(scene, locality=True, calibration_samples=0)
    assert all(len(tile.items) == scene.rss_length for tile in tiled.tiled.tiles)
    assert np.array_equal(dense.face_map.cell_face, tiled.face_map.cell_face)
    _, kinds = reading_kinds(scene, 200, 7)
    for values, mask in kinds:  # partial readings: the union of the nearest faces, as the dense map's subsets
        a, b = tiled.estimate(values, mask), dense.estimate(values, mask)
        np.testing.assert_allclose(a.position, b.position, atol=1e-9)
        np.testing.assert_allclose(a.covariance, b.covariance, atol=1e-9)


def test_tiled_sbl_keeps_the_dense_accuracy_on_a_lossy_floor(sbl_pair):
    scene, dense, tiled = sbl_pair
    pts, kinds = reading_kinds(scene, 400, 3)

    def rmse(est, values, mask):
        return float(np.sqrt(((est.estimate(values, mask).position - pts) ** 2).sum(1).mean()))

    (full, _), (half, half_mask), (heard, heard_mask) = kinds
    # Sub-floor orders carry a little on 20 dB walls (3 sigma = 18 dB, less than one wall): full vectors within 20 %.
    assert rmse(tiled, full, None) <= 1.2 * rmse(dense, full, None)
    assert rmse(tiled, half, half_mask) <= 1.1 * rmse(dense, half, half_mask)
    assert rmse(tiled, heard, heard_mask) <= 1.05 * rmse(dense, heard, heard_mask)  # what a scanner reports
    wider = SequenceEstimator(scene, locality=True, calibration_samples=0, far_sigmas=6.0)
    assert rmse(wider, full, None) <= 1.02 * rmse(dense, full, None)  # ranking one wall further: the dense figure


def test_sbl_locality_options(monkeypatch):
    small = building_scene(30.0, 15.0)
    assert SequenceEstimator(small, calibration_samples=0).tiled is None  # small floors keep the dense map
    monkeypatch.setattr("beacon_localizer.sbl.DENSE_RANK_PAIRS", 1000)
    est = SequenceEstimator(small, calibration_samples=50)
    assert est.tiled is not None and est.face_map is est.tiled
    pts, rss = readings(small, 20, 2)
    out = est.estimate(rss)
    assert out.position.shape == (20, 2) and (np.linalg.eigvalsh(out.covariance) > 0).all()
    with pytest.raises(ConfigError, match="locality"):
        SequenceEstimator(small, locality="maybe")
    with pytest.raises(ConfigError, match="far_sigmas"):
        SequenceEstimator(small, locality=True, far_sigmas=0)
    from localizer_toys import interference_scene
    with pytest.raises(ConfigError, match="locality.*log_distance"):
        SequenceEstimator(interference_scene(), locality=True)
    assert SequenceEstimator(interference_scene(), calibration_samples=0).tiled is None
    no_floor = dataclasses.replace(small.profile, model=dataclasses.replace(small.model, sensitivity_db=None))
    with pytest.raises(ConfigError, match="locality.*sensitivity_db"):
        SequenceEstimator(Scene(small.plan, no_floor, small.layout), locality=True)


def test_a_tiled_face_map_draws_like_a_dense_one(sbl_pair, tmp_path):
    from beacon_localizer import plots
    scene, dense, tiled = sbl_pair
    fig = plots.face_map_figure(scene.plan, tiled.face_map, scene.layout)
    fig.savefig(tmp_path / "faces.png")
    assert (tmp_path / "faces.png").stat().st_size > 10_000
    assert tiled.face_map.labels.shape == dense.face_map.labels.shape
    assert tiled.face_map.labels.max() == tiled.face_map.face_count - 1


def test_sbl_default_cell_is_physical():
    big = building_scene(120.0, 60.0, wall_loss_db=5.0)
    est = SequenceEstimator(big, calibration_samples=0)
    assert est.builder.grid.cell == pytest.approx((0.5, 0.5))  # not 0.6
    assert est.tiled is not None  # 28,800 cells x 2,556 beacon pairs: past DENSE_RANK_PAIRS


def test_a_dense_face_map_is_coded_in_chunks_within_a_budget(monkeypatch):
    """The (faces, beacon pairs) booleans once came at once: 24 GB on 240 x 120 m at 0.5 m (the OOM killer took it)."""
    import beacon_localizer.facemap as facemap
    monkeypatch.setenv("BEACON_PATH_CACHE", "0")  # each build labels and codes its faces (none read back)
    scene = building_scene(60.0, 30.0)
    whole = SequenceEstimator(scene, locality=False, calibration_samples=0).face_map
    monkeypatch.setattr(facemap, "_CHUNK_BITS", 1000)  # about 6 faces a chunk
    chunked = SequenceEstimator(scene, locality=False, calibration_samples=0).face_map
    assert whole.face_count > 1000 and np.array_equal(whole.codes, chunked.codes)
    monkeypatch.setattr(facemap, "MAX_CODE_BYTES", 1000)
    with pytest.raises(ConfigError, match="dense face map of .* faces.*locality auto"):
        SequenceEstimator(scene, locality=False, calibration_samples=0)


def test_a_grid_past_the_cell_budget_is_refused_before_it_is_allocated():
    from beacon_localizer.grids import MAX_GRID_CELLS, position_grid
    plan = office_building(240.0, 120.0)
    step = 0.0005  # 480,000 x 240,000 cells: the index arrays alone would be ~1.8 TB
    assert (240 / step) * (120 / step) > MAX_GRID_CELLS
    with pytest.raises(ConfigError, match="grid_step.*budget"):
        position_grid(plan, step)


# ---- knn: fingerprints by tile -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def knn_pair():
    scene = building_scene(60.0, 30.0)  # 20 dB walls: most fingerprints hear a few of the 18 beacons
    dense = FingerprintEstimator(scene, survey_step=0.5, locality=False, calibration_samples=0)
    tiled = FingerprintEstimator(scene, survey_step=0.5, locality=True, calibration_samples=0)
    return scene, dense, tiled


def test_tiled_fingerprints_keep_few_pairs_and_prune_most_tiles(knn_pair):
    scene, dense, tiled = knn_pair
    db = tiled.tiled
    assert db.stored_pairs < 0.6 * len(dense.survey.points) * scene.rss_length
    _, rss = readings(scene, 64, 5)
    y = fingerprint_features(scene, rss) - db.floor
    bound = db.lower_bounds(y, np.ones_like(y))
    d2, _ = db.nearest(y, np.ones_like(y), 4)
    assert (bound <= d2[:, -1:]).mean() < 0.5  # most tiles are never opened


def test_tiled_bounds_hold_for_every_fingerprint(knn_pair):
    scene, dense, tiled = knn_pair
    db = tiled.tiled
    for rss, mask in reading_kinds(scene, 32, 6)[1]:
        mask = np.ones(rss.shape, dtype=bool) if mask is None else mask
        m = mask.astype(float)
        y = np.where(mask, fingerprint_features(scene, np.where(mask, rss, 0.0)) - db.floor, 0.0)
        exact = ((np.where(mask, fingerprint_features(scene, np.where(mask, rss, 0.0)), 0.0)[:, None, :]
                  - dense._features[None]) ** 2 * m[:, None, :]).sum(2)  # (B, N), pair by pair
        bound = db.lower_bounds(y, m)
        for t, tile in enumerate(db.tiles):
            assert (bound[:, t] <= exact[:, tile.members].min(1) + 1e-6).all()


def test_tiled_knn_finds_the_exhaustive_neighbours(knn_pair):
    scene, dense, tiled = knn_pair
    for rss, mask in reading_kinds(scene, 200, 7)[1]:
        d_dense, i_dense = dense.neighbours(rss, mask)
        d_tiled, i_tiled = tiled.neighbours(rss, mask)
        np.testing.assert_allclose(d_tiled, d_dense, rtol=1e-9, atol=1e-6)  # d^2 = Y + terms: cancellation
        # Where the k-th and the next fingerprint tie (a heard-only reading that equally misses many), either may be
        # chosen; elsewhere the neighbours, and so the estimates, are the same.
        m = np.ones(rss.shape) if mask is None else mask.astype(float)
        x = np.where(m > 0, fingerprint_features(scene, np.where(m > 0, rss, 0.0)), 0.0)
        exact = np.sort(((x[:, None, :] - dense._features[None]) ** 2 * m[:, None, :]).sum(2), 1)
        untied = exact[:, 3] < exact[:, 4] - 1e-6
        assert untied.mean() > 0.5
        assert (np.sort(i_tiled, 1) == np.sort(i_dense, 1))[untied].all()
        np.testing.assert_allclose(tiled.estimate(rss, mask).position[untied],
                                   dense.estimate(rss, mask).position[untied], atol=1e-9)


def test_tiled_knn_on_a_measured_survey_and_on_noisy_fingerprints(knn_pair, tmp_path):
    scene, dense, _ = knn_pair
    pts = dense.survey.points[::7]
    floor = scene.model.sensitivity_db
    survey = Survey(pts, np.where(dense.survey.rss[::7] > floor, dense.survey.rss[::7], -110.0))  # "not heard"
    a = FingerprintEstimator(scene, survey=survey, locality=False, calibration_samples=0)
    b = FingerprintEstimator(scene, survey=survey, locality=True, calibration_samples=0)
    assert b.tiled.floor == -110.0
    rss = readings(scene, 100, 8)[1]
    np.testing.assert_allclose(b.neighbours(rss)[0], a.neighbours(rss)[0], rtol=1e-9, atol=1e-9)
    noisy = [FingerprintEstimator(scene, survey_step=1.0, samples_per_point=2, locality=True, calibration_samples=0,
                                  seed=s) for s in (3, 3, 4)]
    assert len(noisy[0].survey.points) == 2 * len(FingerprintEstimator(scene, survey_step=1.0, locality=False,
                                                                       calibration_samples=0).survey.points)
    same, other = (n.estimate(rss).position for n in noisy[1:])
    np.testing.assert_array_equal(noisy[0].estimate(rss).position, same)  # seeded
    assert not np.array_equal(same, other)


def test_knn_locality_options():
    small = building_scene(30.0, 15.0)
    assert FingerprintEstimator(small, calibration_samples=0).tiled is None  # 1,800 x 3: dense
    with pytest.raises(ConfigError, match="locality.*not heard"):
        FingerprintEstimator(load_scene(layout="office_demo"), locality=True, calibration_samples=0)
    dense_survey = Survey(np.array([[1.0, 1.0], [5.0, 2.0], [9.0, 3.0]]), np.array([[-60.0, -70, -80]] * 3) +
                          np.arange(3)[:, None])  # every entry heard: no value to leave out
    with pytest.raises(ConfigError, match="locality"):
        FingerprintEstimator(small, survey=dense_survey, k=1, locality=True, calibration_samples=0)
    assert physical_step(small.plan) == pytest.approx(0.3)  # knn's default survey spacing: 1/100 of 30 m
