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
Tests of the particle filter on the bayes likelihood.

Particle filter on the bayes likelihood: consistency along a noisy track (odometry and random walk), walls stop
particles, seeded replay, resampling, and the estimator check.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from beacon_localizer.base import build_estimator
from beacon_localizer.tracking import ParticleFilter
from beacon_sim.geometry import segments_cross_walls

from localizer_toys import single_torch_thread  # noqa: F401 (autouse fixture)
from localizer_toys import log_distance_scene, mahalanobis2

DT = 0.2
SPEED = 0.5  # m/s along the loop


def loop_track(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Return a circle of radius 1.4 m round (5, 7.8), above the end of the toy wall.

    Positions (T, 2), headings (T,).
    """
    angle = SPEED * DT * np.arange(steps) / 1.4
    return np.column_stack([5 + 1.4 * np.cos(angle), 7.8 + 1.4 * np.sin(angle)]), angle + math.pi / 2


def odometry(truth, heading, rng, rel_noise=0.05, abs_noise=0.01):
    """Robot-frame (dx, dy, dtheta) between consecutive poses, with translation noise."""
    out = []
    for k in range(1, len(truth)):
        c, s = math.cos(heading[k - 1]), math.sin(heading[k - 1])
        d = truth[k] - truth[k - 1]
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        local += rng.normal(0, abs_noise + rel_noise * np.linalg.norm(local), 2)
        out.append([local[0], local[1], heading[k] - heading[k - 1]])
    return np.array(out)


@pytest.fixture(scope="module")
def bayes():
    scene = log_distance_scene(sigma_db=4.0)
    return scene, build_estimator("bayes", scene, grid_step=0.1)


def run(pf, rss, odom=None):
    out = [pf.step(rss[0], DT)]
    for k in range(1, len(rss)):
        out.append(pf.step(rss[k], DT, None if odom is None else odom[k - 1]))
    return np.concatenate([e.position for e in out]), np.concatenate([e.covariance for e in out])


@pytest.mark.parametrize("use_odometry", [True, False], ids=["odometry", "random_walk"])
def test_track_is_consistent_and_beats_single_readings(bayes, use_odometry):
    scene, est = bayes
    steps, burn_in = 250, 10
    truth, heading = loop_track(steps)
    hits, sq_err, sq_single = [], [], []
    for seed in range(3):
        rss = scene.sample_rss(truth, torch.Generator().manual_seed(seed))
        odom = odometry(truth, heading, np.random.default_rng(seed)) if use_odometry else None
        # without odometry the random walk's speed bound must cover the robot's speed with room to spare
        pf = ParticleFilter(est, particles=1000, seed=seed, max_speed=4 * SPEED)
        pos, cov = run(pf, rss, odom)
        hits.append(mahalanobis2(truth[burn_in:], pos[burn_in:], cov[burn_in:]) < 5.991)
        sq_err.append(((pos[burn_in:] - truth[burn_in:]) ** 2).sum(1))
        sq_single.append(((est.estimate(rss).position[burn_in:] - truth[burn_in:]) ** 2).sum(1))
    hit = np.concatenate(hits).mean()
    # consecutive steps are correlated over ~10 steps, so 720 steps are worth ~70 independent trials:
    # 3 binomial standard deviations of 70 trials at p = 0.95 are 0.08
    assert abs(hit - 0.95) < 0.08
    rmse, rmse_single = np.sqrt(np.concatenate(sq_err).mean()), np.sqrt(np.concatenate(sq_single).mean())
    assert rmse < (0.4 if use_odometry else 0.7) * rmse_single


def test_particles_never_pass_through_the_wall(bayes):
    scene, est = bayes
    rss = scene.mean_rss(np.array([[3.0, 3.0]]))[0]  # the robot stays left of the wall
    pf = ParticleFilter(est, particles=500, seed=1, max_speed=10.0, resample_below=0.0)  # keep particle identity
    pf.step(rss, DT)
    segments = scene.plan.segments
    for _ in range(30):
        before = pf.state[:, :2].copy()
        pf.step(rss, DT)
        after = pf.state[:, :2]
        assert not segments_cross_walls(before, after, segments).any()
        assert scene.plan.is_free(after).all()
    assert (np.linalg.norm(after - before, axis=1) > 0).mean() > 0.3  # the walk does move them


def test_seeded_replay_and_reset(bayes):
    scene, est = bayes
    truth, heading = loop_track(40)
    rss = scene.sample_rss(truth, torch.Generator().manual_seed(7))
    odom = odometry(truth, heading, np.random.default_rng(7))
    a = ParticleFilter(est, particles=300, seed=11)
    first = run(a, rss, odom)
    a.reset()
    assert np.array_equal(run(a, rss, odom)[0], first[0])
    assert np.array_equal(run(ParticleFilter(est, particles=300, seed=11), rss, odom)[0], first[0])
    assert not np.array_equal(run(ParticleFilter(est, particles=300, seed=12), rss, odom)[0], first[0])
    # a body velocity times dt is the same odometry
    b = ParticleFilter(est, particles=300, seed=11)
    out = [b.step(rss[0], DT)] + [b.step(rss[k], DT, velocity=odom[k - 1] / DT) for k in range(1, len(rss))]
    assert np.allclose(np.concatenate([e.position for e in out]), first[0])


def test_systematic_resampling_below_half_the_particles(bayes):
    scene, est = bayes
    rss = scene.sample_rss(np.array([[2.0, 8.0]] * 4), torch.Generator().manual_seed(0))
    keep = ParticleFilter(est, particles=1000, seed=0, resample_below=0.0)
    resample = ParticleFilter(est, particles=1000, seed=0)
    for k in range(4):
        keep.step(rss[k], DT)
        resample.step(rss[k], DT)
        if k:
            assert keep.effective_sample_size() < 500  # each reading sharpens the weights below N / 2 here ...
            assert not keep.resample_if_needed(None)  # (never, with resample_below 0)
            assert resample.resample_if_needed(None)  # ... so the default filter resamples (at the next scan)
            assert np.allclose(resample.weights, 1e-3)  # to equal weights
    # systematic: every particle with weight w gets floor(N w) or ceil(N w) copies
    w = keep.weights
    before = keep.state.copy()
    keep._resample(w)
    copies = np.array([np.sum(np.all(keep.state == p, axis=1)) for p in before])
    assert np.all((copies >= np.floor(1000 * w) - 1e-9) & (copies <= np.ceil(1000 * w) + 1e-9))


@pytest.mark.parametrize("method, options", [("lse", {"grid_step": 0.25}), ("knn", {"survey_step": 0.5}),
                                             ("sbl", {"resolution": 0.1})])
def test_any_estimator_tracks_through_its_pose_and_covariance(method, options):
    """
    An estimator without a likelihood feeds its estimate and calibrated covariance in as a pose measurement.

    With odometry the track beats the single estimates, and its ellipses stay honest.
    """
    scene = log_distance_scene(sigma_db=4.0)
    est = build_estimator(method, scene, **options)
    steps, burn_in = 150, 10
    truth, heading = loop_track(steps)
    rss = scene.sample_rss(truth, torch.Generator().manual_seed(3))
    pf = ParticleFilter(est, particles=1000, seed=3)
    assert not pf.by_likelihood
    pos, cov = run(pf, rss, odometry(truth, heading, np.random.default_rng(3)))
    single = est.estimate(rss).position
    err = np.sqrt(((pos[burn_in:] - truth[burn_in:]) ** 2).sum(1).mean())
    err_single = np.sqrt(((single[burn_in:] - truth[burn_in:]) ** 2).sum(1).mean())
    assert err < 0.6 * err_single, (err, err_single)
    assert np.mean(mahalanobis2(truth[burn_in:], pos[burn_in:], cov[burn_in:]) < 5.991) > 0.8


def test_readings_one_beacon_at_a_time_give_the_track_of_whole_vectors(bayes):
    """
    The likelihood of a vector is the product of its entries'.

    One-beacon measurements sharing a stamp, then the next stamp, weigh the particles as the vectors do (the first
    scan starts the same, split or not).
    """
    scene, est = bayes
    truth, heading = loop_track(20)
    rss = scene.sample_rss(truth, torch.Generator().manual_seed(5))
    odom = odometry(truth, heading, np.random.default_rng(5))
    whole = ParticleFilter(est, particles=400, seed=2)
    split = ParticleFilter(est, particles=400, seed=2)
    order = np.random.default_rng(0).permutation(rss.shape[1])
    for k in range(len(rss)):
        motion = None if k == 0 else odom[k - 1]
        want = whole.update(whole.measurement(rss[k]), k * DT, motion)
        for j, entry in enumerate(order):
            alone = np.zeros(rss.shape[1], bool)
            alone[entry] = True
            got = split.update(split.measurement(rss[k], alone), k * DT, motion if j == 0 else None)
        np.testing.assert_allclose(got.position, want.position, atol=1e-9)
        np.testing.assert_allclose(got.covariance, want.covariance, atol=1e-9)


@pytest.mark.parametrize("inject", [0.0, 0.05])
def test_a_cloud_locked_on_a_wrong_heading_recovers_by_sensor_resetting(bayes, inject):
    """
    A cloud locked on a wrong heading recovers by sensor resetting.

    Every particle starts at the right place but facing backwards: the odometry then drives the cloud away from
    the robot. Fresh posterior draws at each resampling (inject > 0) bring the track back; without them it is lost.
    """
    scene, est = bayes
    steps = 200
    truth, heading = loop_track(steps)
    rss = scene.sample_rss(truth, torch.Generator().manual_seed(7))
    odom = odometry(truth, heading, np.random.default_rng(7))
    pf = ParticleFilter(est, particles=1000, seed=7, rot_noise=(0.0, 0.0), inject=inject)
    pf.step(rss[0], DT)
    pf.state[:, :2] = truth[0]
    pf.state[:, 2] = heading[0] + math.pi
    pos = np.concatenate([pf.step(rss[k], DT, odom[k - 1]).position for k in range(1, steps)])
    late_rmse = np.sqrt(((pos[-50:] - truth[-50:]) ** 2).sum(1).mean())
    single = np.sqrt(((est.estimate(rss).position - truth) ** 2).sum(1).mean())
    if inject:
        assert late_rmse < single
    else:
        assert late_rmse > 2 * single


class Shifted:
    """bayes with its answer moved by a constant: a point estimator with a known systematic bias."""

    name = "shifted"
    accepts_partial = True
    OFFSET = np.array([1.0, -0.6])

    def __init__(self, est):
        self.est, self.scene, self.input_length = est, est.scene, est.input_length
        self.sensor_model = None

    def estimate(self, rss, mask=None):
        from beacon_localizer.base import Estimate
        out = self.est.estimate(rss, mask)
        return Estimate(out.position + self.OFFSET, out.covariance)


def test_a_sensor_model_takes_an_estimators_bias_out_of_the_track(bayes):
    """
    A sensor model takes an estimator's bias out of the track.

    The fitted bias of a shifted estimator is its shift plus the plain one's bias (same seeded readings), and a
    filter given that sensor model tracks the robot, while one that trusts the estimates follows them off by the
    shift.
    """
    from beacon_localizer.sensor_model import fit_sensor_model
    scene, est = bayes
    shifted = Shifted(est)
    plain_model = fit_sensor_model(est.estimate, scene, 1.0, 8, seed=3)
    shifted_model = fit_sensor_model(shifted.estimate, scene, 1.0, 8, seed=3)
    np.testing.assert_allclose(shifted_model.bias - plain_model.bias,
                               np.broadcast_to(Shifted.OFFSET, plain_model.bias.shape) * (
                                   np.abs(plain_model.bias).sum(-1, keepdims=True) > 0), atol=1e-9)
    np.testing.assert_allclose(shifted_model.covariance, plain_model.covariance, atol=1e-12)
    steps = 150
    truth, heading = loop_track(steps)
    rss = scene.sample_rss(truth, torch.Generator().manual_seed(9))
    odom = odometry(truth, heading, np.random.default_rng(9))
    errors = {}
    for name, model in (("trusting", None), ("sensor", shifted_model)):
        shifted.sensor_model = model
        pf = ParticleFilter(shifted, particles=1000, seed=9)
        pos, _ = run(pf, rss, odom)
        errors[name] = np.sqrt(((pos[20:] - truth[20:]) ** 2).sum(1).mean())
    assert errors["trusting"] > 0.8 * np.linalg.norm(Shifted.OFFSET), errors
    assert errors["sensor"] < 0.5, errors
