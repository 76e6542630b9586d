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
Tests of the grid filter (tracking: grid), an exact Bayes filter on the estimator's grid.

Its random walk against hand-derived variances and walls, its belief against the filter equations written out, and
its track against single readings and the particle filter on the toy room.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from beacon_localizer.base import build_estimator
from beacon_localizer.grid_filter import STAY_Q, GridFilter, walk_matrix
from beacon_localizer.pipeline import EstimatorConfig, build_pipeline
from beacon_localizer.stream import Incoming, StreamLocalizer
from beacon_localizer.tracking import ParticleFilter, ReadingMeasurement
from beacon_sim.errors import ConfigError

from localizer_toys import single_torch_thread  # noqa: F401 (autouse fixture)
from localizer_toys import log_distance_scene, mahalanobis2

DT = 0.2
SPEED = 0.5  # m/s along the loop


def loop_track(steps: int) -> np.ndarray:
    """Return positions (T, 2) on a circle of radius 1.4 m round (5, 7.8), above the end of the toy wall."""
    angle = SPEED * DT * np.arange(steps) / 1.4
    return np.column_stack([5 + 1.4 * np.cos(angle), 7.8 + 1.4 * np.sin(angle)])


@pytest.fixture(scope="module")
def bayes():
    scene = log_distance_scene(sigma_db=4.0)
    return scene, build_estimator("bayes", scene, grid_step=0.25)


def test_the_walk_is_symmetric_stochastic_and_stops_at_walls(bayes):
    scene, est = bayes
    walk = walk_matrix(est.grid, scene.plan)
    assert np.allclose(np.asarray(walk.sum(axis=1)).reshape(-1), 1.0)
    assert abs(walk - walk.T).max() < 1e-15 and walk.min() >= 0.0
    # No move between two cells whose centres lie on both sides of the wall (x = 5, y < 6).
    pts = est.grid.points
    rows, cols = walk.nonzero()
    off = rows != cols
    a, b = pts[rows[off]], pts[cols[off]]
    across = ((a[:, 0] - 5.0) * (b[:, 0] - 5.0) < 0) & (np.maximum(a[:, 1], b[:, 1]) < 6.0)
    assert not across.any()
    assert np.isclose(np.abs(a - b).sum(1), 0.25).all()  # 4-neighbours only


def test_one_predict_step_has_the_random_walks_variance():
    """In open space a point belief spreads to the variance of a uniform disc of radius max_speed dt, per axis."""
    scene = log_distance_scene(sigma_db=4.0, walls=False)
    gf = GridFilter(build_estimator("bayes", scene, grid_step=0.1), max_speed=1.5, relocalize_s=1e9)
    start = np.zeros(gf.grid.count)
    centre = int(np.argmin(np.linalg.norm(gf.grid.points - 5.0, axis=1)))
    start[centre] = 1.0
    dt = 0.8
    n = gf.walk_steps(dt)
    assert n == round((1.5 * dt / 2) ** 2 / (2 * STAY_Q * 0.1 * 0.1))  # sigma^2 / (2 q h^2) = 90
    spread = gf._predict(start, dt)
    d = gf.grid.points - gf.grid.points[centre]
    var = (spread[:, None] * d ** 2).sum(0)
    np.testing.assert_allclose(var, n * 2 * STAY_Q * 0.01, rtol=1e-6)  # each step adds 2 q h^2 (eps: ~1e-9)
    assert abs(spread.sum() - 1.0) < 1e-12


def test_belief_is_the_filter_equations_written_out(bayes):
    scene, est = bayes
    gf = GridFilter(est, max_speed=2.0, relocalize_s=30.0)
    truth = loop_track(4)
    rss = scene.sample_rss(truth, torch.Generator().manual_seed(1))
    walk = walk_matrix(est.grid, scene.plan).toarray()
    belief = None
    for k, reading in enumerate(rss):
        like = np.exp(est.log_likelihood(reading[None])[0].numpy().astype(np.float64))
        if belief is None:
            belief = like / like.sum()
        else:
            steps = int(round((2.0 * DT / 2) ** 2 / (2 * STAY_Q * 0.25 ** 2)))
            prior = np.linalg.matrix_power(walk, steps) @ belief
            eps = 1 - math.exp(-DT / 30.0)
            prior = (1 - eps) * prior + eps / len(prior)
            belief = prior * like / (prior * like).sum()
        got = gf.update(ReadingMeasurement(reading, None), k * DT)
        np.testing.assert_allclose(gf.belief, belief, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(got.position[0], belief @ est.grid.points, atol=1e-9)


def test_a_belief_left_of_the_wall_goes_round_it_not_through(bayes):
    scene, est = bayes
    open_scene = log_distance_scene(sigma_db=4.0, walls=False)
    rss = scene.mean_rss(np.array([[3.0, 2.0]]))[0]
    x, y = est.grid.points.T
    right_low = (x > 5.0) & (y < 3.0)  # behind the wall, far (> 3 m) from its open end at y = 6
    mass = {}
    for name, sc in (("walled", scene), ("open", open_scene)):
        gf = GridFilter(build_estimator("bayes", sc, grid_step=0.25), max_speed=20.0, relocalize_s=1e9)
        gf.update(gf.measurement(rss), 0.0)
        gf.belief = np.zeros_like(gf.belief)
        gf.belief[int(np.argmin(np.linalg.norm(gf.grid.points - [3.0, 2.0], axis=1)))] = 1.0
        mass[name] = []
        for _ in range(3):  # 0.2 s at 20 m/s: a 2 m standard deviation per step
            gf.belief = gf._predict(gf.belief, DT)
            mass[name].append(gf.belief[right_low].sum())
    assert mass["open"][0] > 0.05  # without the wall a good part of the belief crosses x = 5 at once
    assert mass["walled"][0] < 1e-3 * mass["open"][0]  # with it, only what went round its end (9 m of path)
    assert mass["walled"][-1] > mass["walled"][0]  # and more of it later


def test_track_beats_single_readings_matches_the_particle_filter_and_repeats(bayes):
    scene, est = bayes
    steps, burn_in = 250, 10
    truth = loop_track(steps)
    errs, errs_pf, errs_single, hits = [], [], [], []
    for seed in range(3):
        rss = scene.sample_rss(truth, torch.Generator().manual_seed(seed))
        gf = GridFilter(est, max_speed=4 * SPEED)
        pf = ParticleFilter(est, particles=1000, seed=seed, max_speed=4 * SPEED)
        out = [gf.update(gf.measurement(r), k * DT) for k, r in enumerate(rss)]
        pos = np.concatenate([o.position for o in out])
        cov = np.concatenate([o.covariance for o in out])
        pos_pf = np.concatenate([pf.update(pf.measurement(r), k * DT).position for k, r in enumerate(rss)])
        errs.append(((pos - truth)[burn_in:] ** 2).sum(1))
        errs_pf.append(((pos_pf - truth)[burn_in:] ** 2).sum(1))
        errs_single.append(((est.estimate(rss).position - truth)[burn_in:] ** 2).sum(1))
        hits.append(mahalanobis2(truth[burn_in:], pos[burn_in:], cov[burn_in:]) < 5.991)
        again = GridFilter(est, max_speed=4 * SPEED)
        np.testing.assert_array_equal(again.update(again.measurement(rss[0]), 0.0).position, out[0].position)
    rmse, rmse_pf, rmse_single = (np.sqrt(np.concatenate(e).mean()) for e in (errs, errs_pf, errs_single))
    assert rmse < 0.7 * rmse_single, (rmse, rmse_single)
    assert rmse < 1.15 * rmse_pf, (rmse, rmse_pf)
    assert abs(np.concatenate(hits).mean() - 0.95) < 0.08  # honest ellipses (see test_tracking)


def test_any_estimator_feeds_the_grid_filter_through_its_pose():
    scene = log_distance_scene(sigma_db=4.0)
    est = build_estimator("lse", scene, grid_step=0.25)
    gf = GridFilter(est, max_speed=4 * SPEED, grid_step=0.25)
    assert not gf.by_likelihood
    truth = loop_track(150)
    rss = scene.sample_rss(truth, torch.Generator().manual_seed(3))
    pos = np.concatenate([gf.update(gf.measurement(r), k * DT).position for k, r in enumerate(rss)])
    single = est.estimate(rss).position
    err = np.sqrt(((pos - truth)[10:] ** 2).sum(1).mean())
    assert err < 0.8 * np.sqrt(((single - truth)[10:] ** 2).sum(1).mean())


def test_the_pipeline_builds_it_and_per_beacon_messages_give_the_vector_track(bayes):
    scene, _ = bayes
    config = EstimatorConfig(method="bayes", tracking=True, tracker="grid", grid_step=0.25, max_speed=2.0)
    truth = loop_track(15)
    rss = scene.sample_rss(truth, torch.Generator().manual_seed(5))
    whole = StreamLocalizer(build_pipeline(scene, config), window_s=0.0)
    split = StreamLocalizer(build_pipeline(scene, config), window_s=0.0)
    assert isinstance(whole.tracker, GridFilter) and "grid filter" in config.describe()
    names = list(scene.layout.beacon_ids)
    for k, reading in enumerate(rss):
        stamp = 10**9 + int(k * DT * 1e9)
        want = whole.process([Incoming(names, reading, stamp, 0.0)])[-1]
        for j in np.random.default_rng(k).permutation(len(names)):
            got = split.process([Incoming([names[j]], reading[j:j + 1], stamp, 0.0)])
        np.testing.assert_allclose(got[-1].position, want.position, atol=1e-9)
    with pytest.raises(ConfigError, match="parameter tracker"):
        build_pipeline(scene, EstimatorConfig(method="bayes", tracking=True, tracker="kalman"))
