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
Calibrated error covariance for a point estimator: a per-cell residual table indexed by the predicted position.

The floor is cut into a coarse ``nx x ny`` grid. From held-out samples (true v, prediction v_hat) the residual
r = v - v_hat is collected per cell of v_hat, and each cell gets the second moment (bias included)::

    S_c = (sum_{i in c} r_i r_i^T + k * S_all) / (n_c + k)        (shrinkage towards the floor-wide S_all, k = prior)

Residuals of a learned localizer are heavy-tailed (rare large errors when the signal is ambiguous), so a Gaussian
ellipse from S_c alone does not hold 95 % of the errors. One global factor fixes the 95 % level::

    Sigma_c = g * S_c,   g = q_0.95(r_i^T S_c(i)^-1 r_i) / chi2_2(0.95)

after which the 95 % ellipse of Sigma_c contains 95 % of the calibration residuals (other levels are not exact).

A localizer that takes partial readings errs more the fewer entries it gets. For such a one, residuals of readings
with a fraction q of their entries present give a factor per q the same way, h(q) = q_0.95(r^T Sigma_c^-1 r) /
chi2_2(0.95) (``presence_scale`` at ``presence_fraction``, h(1) = 1), and a reading with a fraction q present gets
h(q) Sigma_c, h interpolated linearly in q.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

CHI2_2DOF_95 = -2.0 * math.log(0.05)  # 5.991: the 95 % quantile of chi-square with 2 degrees of freedom


@dataclass(frozen=True)
class CovarianceTable:
    width: float
    height: float
    table: np.ndarray  # (nx, ny, 2, 2)
    counts: np.ndarray  # (nx, ny) calibration samples per cell
    scale: float  # the global factor g (already applied to ``table``)
    presence_fraction: np.ndarray | None = None  # (M,) increasing fractions of entries present, ending at 1
    presence_scale: np.ndarray | None = None  # (M,) the factor h(q) at each

    @property
    def grid(self) -> tuple[int, int]:
        return int(self.table.shape[0]), int(self.table.shape[1])

    def cells(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell indices (ix, iy) of positions (B, 2); positions off the floor use the nearest cell."""
        nx, ny = self.grid
        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        ix = np.clip(np.floor(p[:, 0] / self.width * nx), 0, nx - 1).astype(int)
        iy = np.clip(np.floor(p[:, 1] / self.height * ny), 0, ny - 1).astype(int)
        return ix, iy

    def covariance(self, positions: np.ndarray, present_fraction: np.ndarray | None = None) -> np.ndarray:
        """
        Return the (B, 2, 2) covariance for predictions at ``positions``.

        The predictions come from readings with ``present_fraction`` (B,) of their entries (None: full readings).
        """
        ix, iy = self.cells(positions)
        out = self.table[ix, iy].copy()
        if present_fraction is not None and self.presence_scale is not None:
            out *= np.interp(np.asarray(present_fraction, float), self.presence_fraction,
                             self.presence_scale)[:, None, None]
        return out

    def with_presence_scale(self, fractions, scales) -> "CovarianceTable":
        return replace(self, presence_fraction=np.asarray(fractions, float), presence_scale=np.asarray(scales, float))

    def to_dict(self) -> dict:
        import torch
        out = {"width": float(self.width), "height": float(self.height),
               "table": torch.as_tensor(self.table, dtype=torch.float64),
               "counts": torch.as_tensor(self.counts, dtype=torch.int64), "scale": float(self.scale)}
        if self.presence_scale is not None:
            out["presence_fraction"] = torch.as_tensor(self.presence_fraction, dtype=torch.float64)
            out["presence_scale"] = torch.as_tensor(self.presence_scale, dtype=torch.float64)
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "CovarianceTable":
        fractions, scales = data.get("presence_fraction"), data.get("presence_scale")
        return cls(float(data["width"]), float(data["height"]), np.asarray(data["table"], dtype=float),
                   np.asarray(data["counts"], dtype=int), float(data["scale"]),
                   None if fractions is None else np.asarray(fractions, dtype=float),
                   None if scales is None else np.asarray(scales, dtype=float))

    def level_factor(self, truth: np.ndarray, predicted: np.ndarray, level_quantile: float = 0.95) -> float:
        """Return the factor that makes this table's ``level_quantile`` ellipses hold that share of the residuals."""
        r = np.asarray(truth, float).reshape(-1, 2) - np.asarray(predicted, float).reshape(-1, 2)
        d2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(self.covariance(predicted)), r)
        return max(float(np.quantile(d2, level_quantile) / CHI2_2DOF_95), 1e-12) if len(d2) else 1.0


def grid_shape(width: float, height: float, cells: int) -> tuple[int, int]:
    """About ``cells`` near-square cells over a ``width`` x ``height`` floor."""
    nx = max(1, int(round(math.sqrt(cells * width / height))))
    ny = max(1, int(round(cells / nx)))
    return nx, ny


def fit_covariance_table(truth: np.ndarray, predicted: np.ndarray, width: float, height: float, *,
                         cells: int = 24, prior: float = 20.0, level_quantile: float = 0.95) -> CovarianceTable:
    """Fit the table (module docstring) from held-out (truth (N, 2), predicted (N, 2)) pairs."""
    truth = np.asarray(truth, dtype=float).reshape(-1, 2)
    predicted = np.asarray(predicted, dtype=float).reshape(-1, 2)
    nx, ny = grid_shape(width, height, cells)
    r = truth - predicted
    outer = r[:, :, None] * r[:, None, :]  # (N, 2, 2)
    floor = 1e-8 * max(width, height) ** 2 * np.eye(2)  # keeps a cell of perfect predictions invertible
    overall = outer.mean(0) + floor
    probe = CovarianceTable(width, height, np.zeros((nx, ny, 2, 2)), np.zeros((nx, ny), int), 1.0)
    ix, iy = probe.cells(predicted)
    flat = ix * ny + iy
    counts = np.bincount(flat, minlength=nx * ny)
    sums = np.zeros((nx * ny, 2, 2))
    np.add.at(sums, flat, outer)
    table = (sums + prior * overall) / (counts + prior)[:, None, None] + floor
    table = table.reshape(nx, ny, 2, 2)
    d2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(table[ix, iy]), r)
    scale = float(np.quantile(d2, level_quantile) / CHI2_2DOF_95) if len(d2) else 1.0
    scale = max(scale, 1e-12)
    return CovarianceTable(width, height, table * scale, counts.reshape(nx, ny), scale)


def ellipse_coverage(truth: np.ndarray, predicted: np.ndarray, covariance: np.ndarray,
                     threshold: float = CHI2_2DOF_95) -> float:
    """Fraction of residuals inside the ellipse r^T Sigma^-1 r <= threshold (default: the 95 % ellipse)."""
    r = np.asarray(truth, float).reshape(-1, 2) - np.asarray(predicted, float).reshape(-1, 2)
    d2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(covariance), r)
    return float(np.mean(d2 <= threshold))
