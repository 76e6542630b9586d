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
A point estimator as a sensor: the distribution of its output given the true position, for tracking.

A network (or any point estimator) errs systematically: at a true position v its estimates z scatter around
v + b(v), not around v (an ambiguous reading is answered by an average of the places it could come from). A filter
that takes z ~ N(v, Sigma(z)) then averages the bias into its track: measured on the demo office, a trained net's
bias is about as large as half its error, and the track stays at half the net's RMSE however many readings it
averages. Simulating the estimator on its own model at known positions gives the sensor model instead::

    z | v  ~  N(v + b(c(v)), Sigma(c(v)))        c(v): the cell of a grid over the floor that v falls in

fitted per cell from ``samples`` noisy readings at the cell's centre (b: the mean of z - v, Sigma: the spread of z,
shrunk towards the floor-wide one; cells with no free centre use the floor-wide values). The particle filter weighs
a particle at v by this density of the estimate it was given (:mod:`beacon_localizer.tracking`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .grids import position_grid

SHRINK = 8.0  # pseudo-samples of the floor-wide covariance in each cell's
READING_BUDGET = 400_000  # readings a fit may simulate in all: fewer per cell on a large floor (at least 8)
CHUNK_READINGS = 50_000  # readings simulated at once


@dataclass(frozen=True)
class SensorModel:
    box: tuple[float, float, float, float]
    bias: np.ndarray  # (nx, ny, 2) mean of z - v per cell
    covariance: np.ndarray  # (nx, ny, 2, 2) covariance of z per cell
    samples: int  # readings per cell it was fitted from

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.bias.shape[0]), int(self.bias.shape[1])

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.box
        nx, ny = self.shape
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        ix = np.clip(np.floor((p[:, 0] - x0) / (x1 - x0) * nx), 0, nx - 1).astype(int)
        iy = np.clip(np.floor((p[:, 1] - y0) / (y1 - y0) * ny), 0, ny - 1).astype(int)
        return ix, iy

    def log_density(self, estimate: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Log N(estimate; v + b(v), Sigma(v)) at every v in ``points`` (P, 2): (P,)."""
        ix, iy = self.cells(points)
        cov = self.covariance[ix, iy]
        r = np.asarray(estimate, float).reshape(1, 2) - np.asarray(points, float) - self.bias[ix, iy]
        det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
        inv00, inv11, inv01 = cov[:, 1, 1] / det, cov[:, 0, 0] / det, -cov[:, 0, 1] / det
        d2 = inv00 * r[:, 0] ** 2 + 2 * inv01 * r[:, 0] * r[:, 1] + inv11 * r[:, 1] ** 2
        return -0.5 * d2 - math.log(2 * math.pi) - 0.5 * np.log(np.maximum(det, 1e-300))

    def to_dict(self) -> dict:
        import torch
        return {"box": [float(v) for v in self.box], "bias": torch.as_tensor(self.bias, dtype=torch.float64),
                "covariance": torch.as_tensor(self.covariance, dtype=torch.float64), "samples": int(self.samples)}

    @classmethod
    def from_dict(cls, data: dict) -> "SensorModel":
        return cls(tuple(float(v) for v in data["box"]), np.asarray(data["bias"], dtype=float),
                   np.asarray(data["covariance"], dtype=float), int(data["samples"]))


def fit_sensor_model(estimate, scene, step: float, samples: int, seed: int) -> SensorModel:
    """
    Fit b and Sigma per cell of a ``step`` grid over the floor.

    The fit uses ``samples`` seeded readings at every free cell centre (fewer where READING_BUDGET says so);
    ``estimate`` maps readings (B, K) to an Estimate.
    """
    import torch  # local: the rest of this module is numpy only
    grid = position_grid(scene.plan, step)
    samples = int(max(8, min(samples, READING_BUDGET // max(1, grid.count))))
    generator = torch.Generator().manual_seed(seed)
    bias, cov = np.empty((grid.count, 2)), np.empty((grid.count, 2, 2))
    chunk = max(1, CHUNK_READINGS // samples)
    for start in range(0, grid.count, chunk):  # a bounded number of readings in memory at once
        centres = grid.points[start:start + chunk]
        rss = scene.sample_rss(np.repeat(centres, samples, axis=0), generator)
        z = np.asarray(estimate(rss).position, float).reshape(len(centres), samples, 2)
        bias[start:start + chunk] = z.mean(1) - centres
        d = z - z.mean(1, keepdims=True)
        cov[start:start + chunk] = np.einsum("gsi,gsj->gij", d, d) / max(samples - 1, 1)
    overall = cov.mean(0) + (1e-3 * min(grid.cell)) ** 2 * np.eye(2)
    cov = (samples * cov + SHRINK * overall) / (samples + SHRINK)
    # Dense per-cell arrays; cells without a free centre take the floor-wide values (no bias).
    dense_bias = np.zeros(grid.shape + (2,))
    dense_cov = np.broadcast_to(overall, grid.shape + (2, 2)).copy()
    ix, iy = grid.cell_index[:, 0], grid.cell_index[:, 1]
    dense_bias[ix, iy] = bias
    dense_cov[ix, iy] = cov
    return SensorModel(grid.box, dense_bias, dense_cov, int(samples))
