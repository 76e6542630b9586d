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
Tracking by an exact Bayes filter on the estimator's grid: a hidden Markov model over its free cells.

The belief b over the G free cells of the grid (the ``bayes`` estimator's, else a grid of ``grid_step``) is carried
from reading to reading::

    predict:  b <- (1 - eps) P^n b + eps / G,      n = round(sigma^2 / (2 q h^2)),  sigma = max_speed dt / 2
    update:   b(i) <- b(i) p(z | cell i) / sum_j b(j) p(z | cell j)

P is a lazy random walk between 4-neighbouring free cells whose centre-to-centre segment crosses no wall (each
allowed neighbour with probability q = 0.2, stay otherwise), so walls block the motion as they block the particle
filter's moves; one step adds a variance of 2 q h^2 per axis (h the cell size), and n steps match the variance of
the particle filter's random walk (a displacement uniform in the disc of radius ``max_speed`` dt has per-axis
variance (max_speed dt)^2 / 4). P is symmetric, so the uniform belief stays uniform. ``eps = 1 - exp(-dt /
relocalize_s)`` lets a belief that an outlier misled recover (the grid filter's counterpart of the particle
filter's fresh draws). Readings within ``scan_merge`` of the current scan join it without a motion step, as in
:class:`~beacon_localizer.tracking.ParticleFilter`, and the measurements are the same two kinds: a reading for an
estimator with a likelihood on its grid (``bayes``), a pose and its covariance for any other.

There is no heading state, so odometry (a robot-frame motion) cannot be applied: the motion model is the random
walk, with or without odometry; use the particle filter to follow odometry. No randomness: the same inputs give
the same track.
"""
from __future__ import annotations

import math

import numpy as np

from beacon_sim.geometry import segments_cross_walls

from .base import Estimate, Estimator
from .grids import PositionGrid, check_positive, physical_step, position_grid
from .tracking import SCAN_MERGE_S, ReadingMeasurement, measurement_of, pose_log_likelihood

STAY_Q = 0.2  # probability of moving to each allowed neighbour in one walk step (4 neighbours: 0.2 stays)
MAX_WALK_STEPS = 400  # a longer gap is well mixed anyway (about 20 cells of standard deviation)


def walk_matrix(grid: PositionGrid, plan, q: float = STAY_Q):
    """
    Build the lazy random walk P between 4-neighbouring free cells of ``grid`` (G x G, symmetric, rows sum to 1).

    A move is allowed when both cells are free and the segment between their centres crosses no wall. Returns a
    scipy.sparse CSR matrix (imported here: the localizer node's start-up does not pay for it).
    """
    import scipy.sparse as sp

    dense = grid.dense(np.arange(grid.count), fill=-1)
    rows, cols = [], []
    for di, dj in ((1, 0), (0, 1)):
        a = dense[: dense.shape[0] - di, : dense.shape[1] - dj]
        b = dense[di:, dj:]
        keep = (a >= 0) & (b >= 0)
        i, j = a[keep], b[keep]
        if len(i):
            ok = ~segments_cross_walls(grid.points[i], grid.points[j], plan.segments, plan.segment_grid)
            rows.append(i[ok])
            cols.append(j[ok])
    i = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    j = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
    moves = sp.coo_matrix((np.full(len(i), q), (i, j)), shape=(grid.count, grid.count)).tocsr()
    moves = moves + moves.T
    stay = 1.0 - np.asarray(moves.sum(axis=1)).reshape(-1)
    return (moves + sp.diags(stay)).tocsr()


class GridFilter:
    """
    Exact Bayes filter over the free cells of a grid (see the module docstring).

    Options: ``max_speed`` (floor units / s), ``grid_step`` (the grid when the estimator has none; default its
    default step), ``relocalize_s`` (seconds: the time scale on which the belief forgets towards uniform),
    ``outlier`` (eps of a pose measurement, as the particle filter's), ``scan_merge`` (seconds).
    """

    def __init__(self, estimator: Estimator, *, max_speed: float = 1.0, grid_step: float | None = None,
                 relocalize_s: float = 60.0, outlier: float = 0.05, scan_merge: float = SCAN_MERGE_S):
        self.estimator = estimator
        self.plan = estimator.scene.plan
        self.by_likelihood = hasattr(estimator, "log_likelihood") and hasattr(estimator, "grid")
        self.max_speed = check_positive("max_speed", max_speed)
        self.relocalize_s = check_positive("relocalize_s", relocalize_s)
        self.outlier = check_positive("outlier", outlier, allow_zero=True)
        self.scan_merge = check_positive("scan_merge", scan_merge, allow_zero=True)
        if self.by_likelihood:
            self.grid: PositionGrid = estimator.grid
        else:
            self.grid = position_grid(self.plan, check_positive("grid_step", grid_step or physical_step(self.plan)))
        self.walk = walk_matrix(self.grid, self.plan)
        self.step_variance = 2.0 * STAY_Q * self.grid.cell[0] * self.grid.cell[1]
        self._points = self.grid.points
        self._log_uniform = -math.log(max(self.plan.free_area, 1e-300))
        self.reset()

    def reset(self) -> None:
        """Forget the track: the next measurement starts it afresh."""
        self.belief: np.ndarray | None = None  # (G,) sums to 1
        self.scan_stamp: float | None = None

    @property
    def state(self):
        """Return the belief, None before the first measurement (the stream's test for a started track)."""
        return self.belief

    def measurement(self, rss, mask=None):
        """Return the measurement this filter takes from a reading (:func:`.tracking.measurement_of`)."""
        return measurement_of(self.estimator, self.by_likelihood, rss, mask)

    def update(self, measurement, stamp: float, odom=None, *, context=None) -> Estimate:
        """
        Take ``measurement`` made at ``stamp`` (seconds); return the (1, 2) mean and (1, 2, 2) covariance.

        ``odom`` and ``context`` are accepted for the particle filter's interface and not used.
        """
        stamp = float(stamp)
        log_like = self._log_likelihood(measurement)
        if self.belief is None:
            self.scan_stamp = stamp
            self.belief = self._normalised(np.zeros(self.grid.count), log_like)
        else:
            if stamp > self.scan_stamp + self.scan_merge:
                self.belief = self._predict(self.belief, stamp - self.scan_stamp)
                self.scan_stamp = stamp
            self.belief = self._normalised(np.log(np.maximum(self.belief, 1e-300)), log_like)
        return self.estimate()

    def estimate(self) -> Estimate:
        """Return the belief's mean (1, 2) and covariance (1, 2, 2), the cell's own spread included."""
        b = self.belief
        mean = b @ self._points
        d = self._points - mean
        cov = (d * b[:, None]).T @ d + self.grid.cell_covariance
        return Estimate(mean[None], cov[None])

    def walk_steps(self, dt: float) -> int:
        """Return the walk steps whose variance matches the motion model over ``dt`` seconds."""
        sigma2 = (self.max_speed * max(dt, 0.0) / 2.0) ** 2
        return int(min(MAX_WALK_STEPS, round(sigma2 / self.step_variance)))

    def _predict(self, belief: np.ndarray, dt: float) -> np.ndarray:
        for _ in range(self.walk_steps(dt)):
            belief = self.walk @ belief
        eps = -math.expm1(-max(dt, 0.0) / self.relocalize_s)
        return (1.0 - eps) * belief + eps / self.grid.count

    def _normalised(self, log_prior: np.ndarray, log_like: np.ndarray) -> np.ndarray:
        log_post = log_prior + log_like
        log_post -= log_post.max()
        post = np.exp(log_post)
        return post / post.sum()

    def _log_likelihood(self, measurement) -> np.ndarray:
        if isinstance(measurement, ReadingMeasurement):
            mask = None if measurement.mask is None else measurement.mask[None]
            return self.estimator.log_likelihood(measurement.rss[None], mask=mask)[0].cpu().numpy().astype(np.float64)
        return pose_log_likelihood(measurement, self._points, self.outlier, self._log_uniform)
