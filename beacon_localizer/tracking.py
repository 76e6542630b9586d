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
Tracking over time: a particle filter around any estimator, updated by each reading at its own stamp.

State: N particles (x, y, heading) with log-weights. Measurements come in *scans*: consecutive measurements with the
same stamp (a full RSS vector, or a burst of one-beacon messages sharing a stamp). :meth:`ParticleFilter.update`
takes one measurement at its stamp:

1. A measurement with a newer stamp than the current scan starts a new one. First, if the effective sample size
   1 / sum w^2 < ``resample_below`` N, the particles are resampled systematically (one uniform offset, N evenly
   spaced pointers into the weight CDF), and a fraction ``inject`` of them is replaced by fresh draws from what the
   previous scan measured, with a random heading (sensor resetting, as in augmented MCL: the heading is never
   measured, and without fresh particles a cloud that locked onto a wrong heading early follows the odometry away
   from the robot and never comes back). Then they are predicted to the new stamp. With odometry (dx, dy, dtheta) in
   the robot frame of the previous pose (or a body velocity (vx, vy, omega) times dt), every particle moves by its
   own noisy copy of it: translation noise std ``trans_noise[0] * sqrt(dt) + trans_noise[1] * |d|`` per axis,
   rotation noise std ``rot_noise[0] * sqrt(dt) + rot_noise[1] * |dtheta|``. Without odometry: a bounded-speed
   random walk, a displacement uniform in the disc of radius ``max_speed * dt``. A move whose straight path
   crosses a wall or ends outside the free space is rejected (the particle stays).
2. Update: log w += log p(measurement | particle position), by one of two kinds of measurement:

   * a reading (:class:`ReadingMeasurement`: values and presence mask, any subset of entries) for an estimator
     with a measurement likelihood (``bayes``: :meth:`GridBayesEstimator.log_likelihood_at`). The entries are
     independent given the position, so one beacon's reading, then another's at the same stamp, weigh the
     particles exactly as the two in one vector would: per-beacon and vector input give the same track.
   * a pose (:class:`PoseMeasurement`: an estimate and its calibrated covariance) for every other estimator
     (net, lse, sbl, knn), as a Gaussian with a floor for outliers:
     p(v) = (1 - eps) N(v; mu, Sigma) + eps / A_free, eps = ``outlier``; for an estimator with a sensor model (a
     trained net: :mod:`beacon_localizer.sensor_model`) N(mu; v + b(v), Sigma(v)) in place of the Gaussian, which
     takes the estimator's bias out of the track.
3. Report the weighted mean and covariance.

The filter starts from its first scan: particles drawn from the estimator's grid posterior of that scan (a
uniformly jittered point in each drawn cell), from the Gaussian of a pose measurement, or uniformly over the free
space and weighted by the likelihood (an estimator without a grid). Measurements of the first scan that arrive one
by one restart that draw from the same generator state, so the start does not depend on how the scan was split.
Seeded: the same seed and inputs give the same estimates.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from beacon_sim.errors import ConfigError
from beacon_sim.geometry import segments_cross_walls

from .base import Estimate, Estimator
from .grids import check_positive, weighted_moments
from .sensor_model import SensorModel

CHI2_SAFE = 1e-12  # covariance regulariser of pose measurements (floor units^2)


@dataclass(frozen=True)
class ReadingMeasurement:
    """An RSS reading: ``rss`` (K,) and ``mask`` (K,) bool (None: every entry present)."""

    rss: np.ndarray
    mask: np.ndarray | None = None

    def merged(self, later: "ReadingMeasurement") -> "ReadingMeasurement":
        """Return this reading with ``later``'s entries added (they replace this one's where both have them)."""
        mine = np.ones(len(self.rss), bool) if self.mask is None else self.mask
        theirs = np.ones(len(later.rss), bool) if later.mask is None else later.mask
        rss = np.where(theirs, later.rss, self.rss)
        mask = mine | theirs
        return ReadingMeasurement(rss, None if mask.all() else mask)


@dataclass(frozen=True)
class PoseMeasurement:
    """
    A position estimate ``mean`` (2,) with its covariance (2, 2), and the estimator's sensor model when it has one.

    With a sensor model (:class:`~beacon_localizer.sensor_model.SensorModel`) the likelihood of a particle at v is
    the density of this estimate given v, bias included, instead of N(v; mean, covariance).
    """

    mean: np.ndarray
    covariance: np.ndarray
    sensor: SensorModel | None = None

    def merged(self, later: "PoseMeasurement") -> "PoseMeasurement":
        return later


Measurement = ReadingMeasurement | PoseMeasurement


SCAN_MERGE_S = 0.02  # a real advertisement reaches 10-11 receivers within ~10 ms (ble_tetam): one scan


def measurement_of(estimator: Estimator, by_likelihood: bool, rss, mask=None) -> Measurement:
    """
    Return the measurement a tracker takes from a reading.

    The reading itself for an estimator with a likelihood, else the estimator's pose and covariance for it (with its
    sensor model, which is fitted on full readings, for a full reading).
    """
    rss = np.asarray(rss, dtype=np.float64).reshape(-1)
    mask = None if mask is None or np.all(mask) else np.asarray(mask, dtype=bool).reshape(-1)
    if by_likelihood:
        return ReadingMeasurement(rss, mask)
    est = estimator.estimate(rss[None], None if mask is None else mask[None])
    sensor = getattr(estimator, "sensor_model", None) if mask is None else None
    return PoseMeasurement(est.position[0], est.covariance[0], sensor)


def pose_log_likelihood(pose: PoseMeasurement, xy: np.ndarray, outlier: float, log_uniform: float) -> np.ndarray:
    """
    Return log p(pose | v) at the points ``xy`` (P, 2).

    p(v) = (1 - eps) N(v; mu, Sigma) + eps / A_free (``log_uniform`` = -log A_free), or the sensor model's density
    in place of the Gaussian.
    """
    if pose.sensor is not None:
        gauss = pose.sensor.log_density(pose.mean, xy)
    else:
        cov = 0.5 * (pose.covariance + pose.covariance.T) + CHI2_SAFE * np.eye(2)
        inv = np.linalg.inv(cov)
        d = xy - pose.mean[None]
        gauss = -0.5 * np.einsum("ni,ij,nj->n", d, inv, d) - math.log(2 * math.pi) - 0.5 * math.log(
            max(np.linalg.det(cov), 1e-300))
    if outlier <= 0:
        return gauss
    return np.logaddexp(math.log1p(-outlier) + gauss, math.log(outlier) + log_uniform)


class ParticleFilter:
    """
    Particle filter over the receiver's position and heading.

    Options: ``particles`` (N), ``seed``, ``max_speed`` (floor units / s, random walk without odometry),
    ``trans_noise`` (floor units / sqrt(s), relative), ``rot_noise`` (rad / sqrt(s), relative), ``resample_below``
    (ESS fraction), ``inject`` (share replaced by fresh draws at a resampling), ``outlier`` (eps of a pose
    measurement), ``scan_merge`` (seconds: a reading this close after the current scan's stamp joins that scan,
    as the reports of one advertisement from several receivers do, without a motion step between them). The heading
    starts unknown (uniform); the rotation diffusion is what lets a wrong one die out.
    """

    def __init__(self, estimator: Estimator, *, particles: int = 2000, seed: int = 0, max_speed: float = 1.0,
                 trans_noise: tuple[float, float] = (0.05, 0.1), rot_noise: tuple[float, float] = (0.1, 0.1),
                 resample_below: float = 0.5, inject: float = 0.05, outlier: float = 0.05,
                 scan_merge: float = SCAN_MERGE_S):
        self.estimator = estimator
        self.plan = estimator.scene.plan
        self.by_likelihood = hasattr(estimator, "log_likelihood_at")
        self.count = check_positive("particles", particles, integer=True)
        self.seed = int(seed)
        self.max_speed = check_positive("max_speed", max_speed)
        self.trans_noise = tuple(check_positive("trans_noise", v, allow_zero=True) for v in trans_noise)
        self.rot_noise = tuple(check_positive("rot_noise", v, allow_zero=True) for v in rot_noise)
        self.resample_below = check_positive("resample_below", resample_below, allow_zero=True)
        self.inject = check_positive("inject", inject, allow_zero=True)
        if self.inject >= 1.0:
            raise ConfigError("option", "inject", f"must be below 1, got {inject}")
        self.outlier = check_positive("outlier", outlier, allow_zero=True)
        if self.outlier >= 1.0:
            raise ConfigError("option", "outlier", f"must be below 1, got {outlier}")
        self.scan_merge = check_positive("scan_merge", scan_merge, allow_zero=True)
        self._log_uniform = -math.log(max(self.plan.free_area, 1e-300))
        self.reset()

    def reset(self) -> None:
        """Forget the track: the next measurement starts it afresh. Re-seeds, so a replay repeats."""
        self.rng = np.random.default_rng(self.seed)
        self.state: np.ndarray | None = None  # (N, 3) x, y, heading
        self.log_weights: np.ndarray | None = None
        self.scan_stamp: float | None = None  # stamp of the current scan (seconds)
        self._scan: Measurement | None = None  # what the current scan measured, merged
        self._first_scan = False  # the current scan is the one the filter started from
        self._rng_at_start: dict | None = None
        self._clock = 0.0  # time of the last step() (seconds)

    @property
    def weights(self) -> np.ndarray:
        w = np.exp(self.log_weights - self.log_weights.max())
        return w / w.sum()

    def effective_sample_size(self) -> float:
        w = self.weights
        return float(1.0 / np.sum(w * w))

    # ---- the two entry points ---------------------------------------------------------------------------------
    def measurement(self, rss, mask=None) -> Measurement:
        """Return the measurement this filter takes from a reading (:func:`measurement_of`)."""
        return measurement_of(self.estimator, self.by_likelihood, rss, mask)

    def step(self, rss, dt: float, odom=None, *, velocity=None, mask=None) -> Estimate:
        """
        Take a reading ``dt`` seconds after the previous one (0: the same scan).

        With optional ``odom`` (dx, dy, dtheta) or ``velocity`` (vx, vy, omega), both in the robot frame. Returns the
        (1, 2) mean and (1, 2, 2) covariance.
        """
        if velocity is not None:
            odom = np.asarray(velocity, dtype=np.float64) * float(dt)
        self._clock += max(float(dt), 0.0)
        return self.update(self.measurement(rss, mask), self._clock, odom)

    def update(self, measurement: Measurement, stamp: float, odom=None, *, context: Measurement | None = None
               ) -> Estimate:
        """
        Take ``measurement`` made at ``stamp`` (seconds).

        ``odom``: the robot-frame motion since the current scan's stamp (used when this measurement starts a new
        scan). ``context``: what to draw fresh particles from at a resampling (default: what the current scan
        measured).
        """
        stamp = float(stamp)
        if self.state is None or (self._first_scan and stamp <= self.scan_stamp + self.scan_merge):
            self._start(measurement, stamp)
        else:
            if stamp > self.scan_stamp + self.scan_merge:
                self.resample_if_needed(context or self._scan)
                self._predict(stamp - self.scan_stamp, None if odom is None else
                              np.asarray(odom, dtype=np.float64).reshape(3))
                self.scan_stamp, self._scan, self._first_scan = stamp, measurement, False
            else:
                self._scan = self._scan.merged(measurement)
            self.log_weights = self.log_weights + self._log_likelihood(measurement)
            self.log_weights -= self.log_weights.max()
        mean, cov = weighted_moments(self.state[:, :2], self.weights[None])
        return Estimate(mean, cov)

    def resample_if_needed(self, context: Measurement | None) -> bool:
        """
        Resample (and inject fresh draws from ``context``) when the effective sample size is below the threshold.

        The threshold is ``resample_below`` N. Returns True when it did.
        """
        if self.effective_sample_size() >= self.resample_below * self.count:
            return False
        self._resample(self.weights)
        k = int(round(self.inject * self.count))
        if k and context is not None and self._can_draw(context):
            slots = self.rng.choice(self.count, size=k, replace=False)
            self.state[slots] = self._draws(context, k)
        return True

    # ---- start, draws, likelihood --------------------------------------------------------------------------------
    def _start(self, measurement: Measurement, stamp: float) -> None:
        """Start (or restart, while the first scan is still arriving) from the first scan."""
        if self.state is None:
            self._rng_at_start = self.rng.bit_generator.state
            self._scan = measurement
            self.scan_stamp = stamp
        else:
            self.rng.bit_generator.state = self._rng_at_start
            self._scan = self._scan.merged(measurement)
        self._first_scan = True
        n = self.count
        if self._can_draw(self._scan):
            self.state = self._draws(self._scan, n)
            self.log_weights = np.zeros(n)
            return
        heading = self.rng.uniform(-math.pi, math.pi, n)
        self.state = np.column_stack([self.plan.sample_free(n, self.rng), heading])
        self.log_weights = self._log_likelihood(self._scan)

    def _can_draw(self, measurement: Measurement) -> bool:
        if isinstance(measurement, PoseMeasurement):
            return True
        return hasattr(self.estimator, "posterior_support") and hasattr(self.estimator, "grid")

    def _draws(self, measurement: Measurement, n: int) -> np.ndarray:
        """
        Draw ``n`` states from what ``measurement`` says, with random headings.

        Uniform jitter in a posterior cell, or a Gaussian draw of a pose; free space only.
        """
        if isinstance(measurement, PoseMeasurement):
            pts = self._gaussian_draws(measurement, n)
        else:
            grid = self.estimator.grid
            m = None if measurement.mask is None else measurement.mask[None]
            where, w = self.estimator.posterior_support(measurement.rss[None], m)
            cells = where[self.rng.choice(len(where), size=n, p=w / w.sum())]
            pts = grid.points[cells] + (self.rng.random((n, 2)) - 0.5) * np.asarray(grid.cell)
            outside = ~self.plan.is_free(pts)
            pts[outside] = grid.points[cells[outside]]
        return np.column_stack([pts, self.rng.uniform(-math.pi, math.pi, n)])

    def _gaussian_draws(self, pose: PoseMeasurement, n: int) -> np.ndarray:
        """Draws of N(mean, cov) in free space (a few rounds of rejection; what is left, uniform in free space)."""
        cov = 0.5 * (pose.covariance + pose.covariance.T) + CHI2_SAFE * np.eye(2)
        w, v = np.linalg.eigh(cov)
        root = v * np.sqrt(np.clip(w, 0.0, None))[None, :]
        out = np.empty((0, 2))
        for _ in range(8):
            need = n - len(out)
            if need <= 0:
                break
            pts = pose.mean[None] + self.rng.standard_normal((need, 2)) @ root.T
            out = np.concatenate([out, pts[self.plan.is_free(pts)]])
        if len(out) < n:
            out = np.concatenate([out, self.plan.sample_free(n - len(out), self.rng)])
        return out[:n]

    def _log_likelihood(self, measurement: Measurement) -> np.ndarray:
        xy = self.state[:, :2]
        if isinstance(measurement, ReadingMeasurement):
            mask = None if measurement.mask is None else measurement.mask[None]
            return self.estimator.log_likelihood_at(measurement.rss[None], xy, mask)[0].cpu().numpy()
        return pose_log_likelihood(measurement, xy, self.outlier, self._log_uniform)

    # ---- prediction and resampling ----------------------------------------------------------------------------
    def _predict(self, dt: float, odom: np.ndarray | None) -> None:
        n = self.count
        xy, heading = self.state[:, :2], self.state[:, 2]
        if odom is None:
            radius = self.max_speed * max(dt, 0.0) * np.sqrt(self.rng.random(n))
            angle = self.rng.uniform(-math.pi, math.pi, n)
            move = radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
            new_heading = heading
        else:
            dx, dy, dth = odom
            root_dt = math.sqrt(max(dt, 0.0))
            t_std = self.trans_noise[0] * root_dt + self.trans_noise[1] * math.hypot(dx, dy)
            r_std = self.rot_noise[0] * root_dt + self.rot_noise[1] * abs(dth)
            local = np.array([dx, dy]) + self.rng.normal(0.0, t_std, (n, 2))
            c, s = np.cos(heading), np.sin(heading)
            move = np.column_stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]])
            new_heading = heading + dth + self.rng.normal(0.0, r_std, n)
        target = xy + move
        ok = self.plan.is_free(target) & ~segments_cross_walls(xy, target, self.plan.segments, self.plan.segment_grid)
        xy = np.where(ok[:, None], target, xy)
        self.state = np.column_stack([xy, new_heading])  # a blocked particle still turns

    def _resample(self, w: np.ndarray) -> None:
        pointers = (self.rng.random() + np.arange(self.count)) / self.count
        index = np.minimum(np.searchsorted(np.cumsum(w), pointers), self.count - 1)
        self.state = self.state[index]
        self.log_weights = np.zeros(self.count)
