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

"""Error metrics against hand-derived values and sampling."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from beacon_localizer.metrics import (StampedPoses, chi2_2_ppf, ellipse_coverage, evaluate_localizer,
                                      failure_rates, mahalanobis_squared, position_errors, summarize_errors)


def test_position_errors_are_euclidean():
    est = np.array([[3.0, 4.0], [1.0, 1.0], [-2.0, 0.5]])
    truth = np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 4.5]])
    assert position_errors(est, truth) == pytest.approx([5.0, 0.0, 5.0])
    with pytest.raises(ValueError):
        position_errors(est, truth[:2])


def test_summary_of_two_error_levels():
    errors = np.array([0.3] * 10 + [0.4] * 10)
    s = summarize_errors(errors, thresholds=(0.1, 0.35, 0.5))
    assert s.count == 20
    assert s.rmse == pytest.approx(math.sqrt((0.09 + 0.16) / 2))
    assert s.median == pytest.approx(0.35)  # mean of the two middle values
    assert s.p95 == pytest.approx(0.4)  # rank 0.95 * 19 = 18.05 lies between two 0.4 values
    assert s.max == pytest.approx(0.4)
    assert s.failure_rate == {0.1: 1.0, 0.35: 0.5, 0.5: 0.0}


def test_p95_interpolates_between_ranks():
    errors = np.arange(21, dtype=float)  # 0..20: rank 0.95 * 20 = 19 exactly, then 0..19 -> rank 18.05
    assert summarize_errors(errors).p95 == pytest.approx(19.0)
    assert summarize_errors(np.arange(20, dtype=float)).p95 == pytest.approx(18.05)


def test_failure_is_strictly_above_the_threshold():
    assert failure_rates(np.array([0.2, 0.2000001, 0.1, 0.3]), [0.2]) == {0.2: 0.5}


def test_empty_summary_is_nan():
    s = summarize_errors(np.array([]), thresholds=(0.5,))
    assert s.count == 0 and math.isnan(s.rmse) and math.isnan(s.failure_rate[0.5])


def test_mahalanobis_matches_explicit_inverse():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 2, 2))
    cov = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(2)
    est, truth = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    d = truth - est
    expected = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d)
    assert mahalanobis_squared(est, cov, truth) == pytest.approx(expected)
    # Axis-aligned by hand: (2^2)/4 + (1^2)/1 = 2.
    assert mahalanobis_squared(np.zeros((1, 2)), np.diag([4.0, 1.0])[None], np.array([[2.0, 1.0]]))[0] == \
        pytest.approx(2.0)


def test_degenerate_covariance_never_covers():
    cov = np.stack([np.zeros((2, 2)), np.diag([1.0, -1.0]), np.full((2, 2), np.nan)])
    d2 = mahalanobis_squared(np.zeros((3, 2)), cov, np.zeros((3, 2)))
    assert np.all(np.isinf(d2))


def test_chi2_quantile_closed_form():
    for p in (0.5, 0.9, 0.95, 0.99):
        assert chi2_2_ppf(p) == pytest.approx(chi2.ppf(p, df=2), rel=1e-12)


def test_coverage_boundary_and_calibrated_gaussian():
    r = math.sqrt(chi2_2_ppf(0.95))  # radius of the 95 % circle for an identity covariance
    est = np.zeros((2, 2))
    truth = np.array([[r * 0.999, 0.0], [0.0, r * 1.001]])
    assert ellipse_coverage(est, np.stack([np.eye(2)] * 2), truth) == 0.5
    # Truth drawn from the reported Gaussian: coverage ~ 0.95 (n = 20000, 3 sigma ~ 0.005).
    rng = np.random.default_rng(0)
    cov = np.array([[0.5, 0.3], [0.3, 0.4]])
    n = 20000
    est = rng.uniform(-5, 5, size=(n, 2))
    truth = est + rng.multivariate_normal([0, 0], cov, size=n)
    assert ellipse_coverage(est, np.broadcast_to(cov, (n, 2, 2)), truth) == pytest.approx(0.95, abs=0.005)
    # An over-confident estimator (covariance 4x too small) covers far less.
    assert ellipse_coverage(est, np.broadcast_to(cov / 4, (n, 2, 2)), truth) < 0.6


def test_evaluate_pairs_by_stamp_and_counts_drops_latency_unmatched():
    truth_stamp = np.array([30, 10, 20, 40], dtype=np.int64)  # not in time order on purpose
    truth_xy = np.array([[3.0, 0.0], [1.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    rss_stamp = np.array([10, 20, 30, 40, 50], dtype=np.int64)
    rss_received = np.array([100, 200, 300, 400, 500], dtype=np.int64) * 1_000_000
    poses = StampedPoses(
        stamp=np.array([20, 10, 99, 30, 30], dtype=np.int64),  # 99: no truth; 30 twice: the last pose counts
        position=np.array([[2.0, 0.5], [1.0, 0.0], [0.0, 0.0], [9.0, 9.0], [3.0, -1.0]]),
        covariance=np.broadcast_to(np.eye(2) * 0.01, (5, 2, 2)).copy(),
        received=np.array([204, 102, 990, 305, 306], dtype=np.int64) * 1_000_000)
    r = evaluate_localizer(poses, truth_stamp, truth_xy, rss_stamp, rss_received, thresholds=(0.25, 0.75))
    assert r.errors.count == 3 and r.unmatched == 1
    assert r.errors.rmse == pytest.approx(math.sqrt((0.25 + 0 + 1) / 3))
    assert r.errors.median == pytest.approx(0.5) and r.errors.max == pytest.approx(1.0)
    assert r.errors.failure_rate == {0.25: pytest.approx(2 / 3), 0.75: pytest.approx(1 / 3)}
    assert r.coverage95 == pytest.approx(1 / 3)  # only the exact pose lies within sqrt(5.99) * 0.1
    assert r.dropped == 2  # stamps 40 and 50 got no pose
    assert r.latency_median_ms == pytest.approx(4.0)  # latencies 4, 2, 6 ms (99 has no RSS)
    assert r.latency_p95_ms == pytest.approx(5.8)
    d = r.to_dict()
    assert d["failure_rate"] == {"0.25": pytest.approx(2 / 3), "0.75": pytest.approx(1 / 3)}
    assert d["latency_ms"] == {"median": pytest.approx(4.0), "p95": pytest.approx(5.8)}

    no_rss = evaluate_localizer(poses, truth_stamp, truth_xy)
    assert no_rss.dropped is None and no_rss.latency_median_ms is None and no_rss.to_dict()["latency_ms"] is None


def test_a_burst_sharing_a_stamp_is_scored_by_its_last_pose():
    """One-beacon messages of one scan share a stamp: a localizer answers each, the last answer has heard them all."""
    stamps = np.array([10, 10, 10, 20, 20], dtype=np.int64)
    position = np.array([[5.0, 0.0], [2.0, 0.0], [0.1, 0.0], [3.0, 0.0], [1.2, 0.0]])
    poses = StampedPoses(stamps, position, np.tile(np.eye(2), (5, 1, 1)), stamps + 1)
    report = evaluate_localizer(poses, np.array([10, 20]), np.array([[0.0, 0.0], [1.0, 0.0]]),
                                np.array([10, 10, 10, 20, 20]), np.array([10, 10, 10, 20, 20]))
    assert report.errors.count == 2 and report.unmatched == 0 and report.dropped == 0
    assert report.errors.rmse == pytest.approx(np.sqrt((0.1 ** 2 + 0.2 ** 2) / 2))
