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
Localization error metrics (ROS-free).

Position errors, their summary statistics, covariance calibration and the pairing of recorded poses with the
ground truth of the measurement they came from.

Every function takes plain numpy arrays; :func:`evaluate_localizer` is what ``beacon bag-eval`` reports per pose
topic. Distances are in the units of the positions (metres for metric plans, map units otherwise).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

DEFAULT_THRESHOLDS = (0.1, 0.2, 0.5)


def position_errors(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean errors ``e_i = ||p_hat_i - p_i||_2`` of (N, 2) estimates against (N, 2) true positions."""
    estimated = np.asarray(estimated, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if estimated.shape != truth.shape or estimated.ndim != 2 or estimated.shape[1] != 2:
        raise ValueError(f"expected two (N, 2) arrays, got {estimated.shape} and {truth.shape}")
    return np.linalg.norm(estimated - truth, axis=1)


def failure_rates(errors: np.ndarray, thresholds: Sequence[float]) -> dict[float, float]:
    """Fraction of errors strictly above each threshold: ``mean(e_i > t)`` (NaN for no errors)."""
    errors = np.asarray(errors, dtype=np.float64)
    return {float(t): float(np.mean(errors > t)) if errors.size else float("nan") for t in thresholds}


def mahalanobis_squared(estimated: np.ndarray, covariance: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """
    ``d_i^2 = (p_i - p_hat_i)^T S_i^-1 (p_i - p_hat_i)`` for (N, 2) positions and (N, 2, 2) covariances.

    A covariance that is not symmetric positive definite (e.g. the all-zero "unknown" covariance) gives ``inf``:
    such an estimate claims no usable uncertainty, so it never counts as covering the truth.
    """
    diff = np.asarray(truth, dtype=np.float64) - np.asarray(estimated, dtype=np.float64)
    cov = np.asarray(covariance, dtype=np.float64)
    out = np.full(len(diff), np.inf)
    if not len(diff):
        return out
    sym = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    finite = np.all(np.isfinite(sym), axis=(1, 2))
    # A 2x2 symmetric matrix is positive definite iff its leading entry and its determinant are positive.
    det = sym[:, 0, 0] * sym[:, 1, 1] - sym[:, 0, 1] * sym[:, 1, 0]
    ok = finite & (sym[:, 0, 0] > 0) & (det > 0)
    if np.any(ok):
        solved = np.linalg.solve(sym[ok], diff[ok][:, :, None])[:, :, 0]
        out[ok] = np.einsum("ni,ni->n", diff[ok], solved)
    return out


def ellipse_coverage(estimated: np.ndarray, covariance: np.ndarray, truth: np.ndarray,
                     level: float = 0.95) -> float:
    """
    Fraction of true positions inside the ``level`` confidence ellipse: ``mean(d_i^2 <= chi2_2.ppf(level))``.

    A well calibrated Gaussian estimator scores ``level``; lower means over-confident covariances.
    """
    d2 = mahalanobis_squared(estimated, covariance, truth)
    if not d2.size:
        return float("nan")
    return float(np.mean(d2 <= chi2_2_ppf(level)))


def chi2_2_ppf(level: float) -> float:
    """
    Return the quantile of the chi-square distribution with 2 degrees of freedom.

    It is an exponential of mean 2, so ``ppf(p) = -2 ln(1 - p)`` (5.991 for p = 0.95); closed form instead of
    scipy.stats (0.7 s to import).
    """
    return float(-2.0 * np.log1p(-level))


@dataclass(frozen=True)
class ErrorSummary:
    """Summary of N position errors (all NaN when N = 0)."""

    count: int
    rmse: float  # sqrt(mean(e^2))
    median: float
    p95: float  # 95th percentile, numpy's linear interpolation
    max: float
    failure_rate: dict[float, float]  # threshold -> fraction of errors above it


def summarize_errors(errors: np.ndarray, thresholds: Sequence[float] = DEFAULT_THRESHOLDS) -> ErrorSummary:
    errors = np.asarray(errors, dtype=np.float64)
    if not errors.size:
        nan = float("nan")
        return ErrorSummary(0, nan, nan, nan, nan, failure_rates(errors, thresholds))
    return ErrorSummary(
        count=int(errors.size),
        rmse=float(np.sqrt(np.mean(errors ** 2))),
        median=float(np.median(errors)),
        p95=float(np.percentile(errors, 95)),
        max=float(np.max(errors)),
        failure_rate=failure_rates(errors, thresholds),
    )


@dataclass(frozen=True)
class StampedPoses:
    """
    Poses of one localizer topic as recorded.

    Measurement stamps (ns), positions, x/y covariances and the bag receive time (ns) of each pose.
    """

    stamp: np.ndarray  # (N,) int64
    position: np.ndarray  # (N, 2)
    covariance: np.ndarray  # (N, 2, 2)
    received: np.ndarray  # (N,) int64


@dataclass(frozen=True)
class LocalizerReport:
    errors: ErrorSummary
    coverage95: float
    latency_median_ms: float | None  # None: the bag has no RSS topic to measure against
    latency_p95_ms: float | None
    dropped: int | None  # RSS messages with no pose on this topic; None without an RSS topic
    unmatched: int  # poses whose stamp has no ground truth (not counted in the errors)

    def to_dict(self) -> dict:
        """Return the ``bag-eval --json`` entry of one topic (threshold keys written with ``%g``)."""
        e = self.errors
        latency = None if self.latency_median_ms is None else {"median": self.latency_median_ms,
                                                               "p95": self.latency_p95_ms}
        return {"count": e.count, "rmse": e.rmse, "median": e.median, "p95": e.p95, "max": e.max,
                "failure_rate": {f"{t:g}": v for t, v in e.failure_rate.items()},
                "coverage95": self.coverage95, "latency_ms": latency, "dropped": self.dropped,
                "unmatched": self.unmatched}


def _first_index(stamps: np.ndarray) -> dict[int, int]:
    """Stamp -> index of its first occurrence (a repeated stamp keeps the first message)."""
    out: dict[int, int] = {}
    for i, s in enumerate(stamps.tolist()):
        out.setdefault(int(s), i)
    return out


def _last_index(stamps: np.ndarray) -> dict[int, int]:
    """Stamp -> index of its last occurrence."""
    return {int(s): i for i, s in enumerate(stamps.tolist())}


def evaluate_localizer(poses: StampedPoses, truth_stamp: np.ndarray, truth_position: np.ndarray,
                       rss_stamp: np.ndarray | None = None, rss_received: np.ndarray | None = None,
                       thresholds: Sequence[float] = DEFAULT_THRESHOLDS) -> LocalizerReport:
    """
    Pair every pose with the ground truth of the same measurement (exact stamp match) and summarize.

    Latency is ``received(pose) - received(rss)`` for the RSS message with the pose's stamp, in ms. ``dropped``
    counts RSS stamps that no pose on this topic carries. A repeated truth or RSS stamp uses its first message; a
    repeated pose stamp its last pose (a burst of one-beacon messages sharing a stamp gets a pose after each, and
    the last one has heard the whole burst).
    """
    pose_index = _last_index(poses.stamp)
    pose_rows, truth_rows = pair_by_stamp(poses.stamp, truth_stamp)
    estimated = poses.position[pose_rows].reshape(-1, 2)
    true_xy = np.asarray(truth_position, dtype=np.float64)[truth_rows].reshape(-1, 2)
    errors = position_errors(estimated, true_xy)
    coverage = ellipse_coverage(estimated, poses.covariance[pose_rows].reshape(-1, 2, 2), true_xy)

    latency_median = latency_p95 = None
    dropped = None
    if rss_stamp is not None and rss_received is not None:
        rss_index = _first_index(np.asarray(rss_stamp))
        dropped = sum(1 for s in rss_index if s not in pose_index)
        lat = np.array([(int(poses.received[i]) - int(rss_received[rss_index[s]])) * 1e-6
                        for s, i in pose_index.items() if s in rss_index])
        if lat.size:
            latency_median, latency_p95 = float(np.median(lat)), float(np.percentile(lat, 95))
        else:
            latency_median = latency_p95 = float("nan")
    return LocalizerReport(errors=summarize_errors(errors, thresholds), coverage95=coverage,
                           latency_median_ms=latency_median, latency_p95_ms=latency_p95, dropped=dropped,
                           unmatched=len(pose_index) - len(pose_rows))


def pair_by_stamp(pose_stamp: np.ndarray, truth_stamp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Pair the poses with the ground truth of their stamps.

    Returns (pose rows, truth rows) of the poses whose stamp has a ground truth: the last pose of a repeated stamp
    (it has heard the whole burst), the first truth; in the order of the poses' stamps' first appearance.
    """
    truth_index = _first_index(np.asarray(truth_stamp))
    pairs = [(i, truth_index[s]) for s, i in _last_index(np.asarray(pose_stamp)).items() if s in truth_index]
    return (np.array([p for p, _ in pairs], dtype=np.int64).reshape(-1),
            np.array([t for _, t in pairs], dtype=np.int64).reshape(-1))


def format_table(reports: dict[str, LocalizerReport], thresholds) -> str:
    """Return the per-topic table of ``beacon bag-eval`` and the demo report: one row per pose topic."""
    def num(v, digits=3):
        return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"

    header = ["topic", "count", "rmse", "median", "p95", "max", *[f">{t:g}" for t in thresholds], "cov95",
              "lat_med_ms", "lat_p95_ms", "dropped"]
    rows = [header]
    for topic, r in reports.items():
        e = r.errors
        rows.append([topic, str(e.count), num(e.rmse), num(e.median), num(e.p95), num(e.max),
                     *[num(e.failure_rate[float(t)]) for t in thresholds], num(r.coverage95),
                     num(r.latency_median_ms, 1), num(r.latency_p95_ms, 1),
                     "-" if r.dropped is None else str(r.dropped)])
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
             for row in rows]
    notes = [f"{topic}: {r.unmatched} pose(s) without ground truth ignored"
             for topic, r in reports.items() if r.unmatched]
    return "\n".join(lines + notes)
