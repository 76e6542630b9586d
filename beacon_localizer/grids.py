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
Shared numerics of the grid-based estimators: position grids over the free floor, option checks, weighted moments.

A :class:`PositionGrid` is the set of free-space cell centres of a regular grid over the floor (or over a sub-box of
it). ``sbl`` builds its face map on one, ``lse``/``bayes`` search/integrate over one, ``knn`` surveys on one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the annotation only: the numpy helpers of this module work without torch
    import torch

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan

Box = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax


def default_step(plan: FloorPlan) -> float:
    """About 100 cells along the longer side (NBP maps: 0.01 units, square40: 0.4 m)."""
    return max(plan.width, plan.height) / 100.0


MAX_METRIC_CELL = 0.5  # metres: the coarsest default cell of a metre plan (a 240 m floor at 1/100 had 2.4 m cells)


def physical_step(plan: FloorPlan, per_side: float = 100.0) -> float:
    """
    Return the default cell of grids that scale with locality.

    That is 1/``per_side`` of the longer side (:func:`default_step` at 100), at most ``MAX_METRIC_CELL`` on a metre
    plan (so accuracy does not fall apart with the building's size).
    """
    step = max(plan.width, plan.height) / per_side
    return min(step, MAX_METRIC_CELL) if plan.units == "m" else step


DENSE_PAIRS = 1 << 22  # (cell, beacon) pairs up to which ``locality: auto`` keeps an estimator's dense tables


def locality_option(value, *, usable: bool, pairs: int, needs: str, dense_limit: int | None = None) -> bool:
    """
    Resolve an estimator's ``locality`` option: ``auto``, ``true`` or ``false``.

    ``auto`` takes the local tables where they are ``usable`` and the dense ones would pass ``dense_limit`` (default
    ``DENSE_PAIRS``) entries, ``pairs`` of them; ``true`` where they are not usable is a ConfigError that says what
    they ``need``.
    """
    if value not in ("auto", True, False, "true", "false"):
        raise ConfigError("option", "locality", f"expected auto, true or false, got {value!r}")
    if value in (True, "true"):
        if not usable:
            raise ConfigError("option", "locality", f"needs {needs}")
        return True
    return usable and value == "auto" and pairs > (DENSE_PAIRS if dense_limit is None else dense_limit)


def check_positive(name: str, value, *, integer: bool = False, allow_zero: bool = False):
    """Check an estimator option that must be a positive (or non-negative) finite number; ConfigError otherwise."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if ok and integer:
        ok = float(value) == int(value)
    if ok:
        v = float(value)
        ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        kind = "integer" if integer else "number"
        raise ConfigError("option", name, f"expected a {'non-negative' if allow_zero else 'positive'} {kind}, "
                                          f"got {value!r}")
    return int(value) if integer else float(value)


def check_device(value) -> "torch.device":
    """Check a torch device option (``cpu``, ``cuda``, ``cuda:1``, a torch.device); ConfigError if torch rejects it."""
    import torch
    try:
        return torch.device(value)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ConfigError("option", "device", f"not a torch device: {value!r} ({exc})") from None


def check_box(plan: FloorPlan, box, name: str = "box") -> Box | None:
    """``None`` or [xmin, ymin, xmax, ymax] inside the floor extent with positive size."""
    if box is None:
        return None
    try:
        vals = [float(v) for v in box]
    except (TypeError, ValueError):
        raise ConfigError("option", name, f"expected [xmin, ymin, xmax, ymax], got {box!r}") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise ConfigError("option", name, f"expected four finite numbers [xmin, ymin, xmax, ymax], got {box!r}")
    x0, y0, x1, y1 = vals
    if not (x1 > x0 and y1 > y0):
        raise ConfigError("option", name, f"box {vals} has no area (need xmin < xmax and ymin < ymax)")
    eps = 1e-9 * max(plan.width, plan.height)
    if x0 < -eps or y0 < -eps or x1 > plan.width + eps or y1 > plan.height + eps:
        raise ConfigError("option", name, f"box {vals} leaves the {plan.width:g} x {plan.height:g} floor")
    return (x0, y0, x1, y1)


def box_from_map(plan: FloorPlan, box, name: str = "box") -> Box | None:
    """
    Check a box a user gave and move it into the plan frame.

    The box is [xmin, ymin, xmax, ymax] in the map frame, or None; moved, it is (xmin, ymin, xmax, ymax) -
    (ox, oy, ox, oy). Boxes the code makes itself are plan-frame already: check_box.
    """
    if box is None or not any(plan.origin):
        return check_box(plan, box, name)
    try:
        vals = [float(v) for v in box]
    except (TypeError, ValueError):
        return check_box(plan, box, name)  # its error names the field
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or not (vals[2] > vals[0] and vals[3] > vals[1]):
        return check_box(plan, vals, name)  # malformed whatever the frame: its error says how
    ox, oy = plan.origin
    try:
        return check_box(plan, [vals[0] - ox, vals[1] - oy, vals[2] - ox, vals[3] - oy], name)
    except ConfigError:
        raise ConfigError("option", name, f"box {vals} (map frame) leaves {plan.name}'s {plan.extent_text()}") \
            from None


@dataclass(frozen=True)
class PositionGrid:
    """Free-space cell centres of a regular ``nx`` x ``ny`` grid over ``box`` (x-major order)."""

    points: np.ndarray  # (G, 2) free cell centres
    cell_index: np.ndarray  # (G, 2) (ix, iy) of each point
    shape: tuple[int, int]  # (nx, ny)
    box: Box
    cell: tuple[float, float]  # (dx, dy) cell size

    @property
    def count(self) -> int:
        return int(len(self.points))

    @property
    def cell_area(self) -> float:
        return self.cell[0] * self.cell[1]

    @property
    def cell_covariance(self) -> np.ndarray:
        """Covariance of a uniform position inside one cell: diag(dx^2, dy^2) / 12."""
        return np.diag([self.cell[0] ** 2 / 12.0, self.cell[1] ** 2 / 12.0])

    def dense(self, values: np.ndarray, fill=-1) -> np.ndarray:
        """Per-point ``values`` (G,) scattered into an (nx, ny) array, ``fill`` where the cell is not free."""
        out = np.full(self.shape, fill, dtype=np.asarray(values).dtype)
        out[self.cell_index[:, 0], self.cell_index[:, 1]] = values
        return out

    def neighbour_pairs(self, *, diagonal: bool = False) -> np.ndarray:
        """(E, 2) point indices of neighbouring cell pairs that are both free (4-neighbours, or 8 with diagonal)."""
        index = self.dense(np.arange(self.count), fill=-1)
        pairs = []
        shifts = [(index[:-1, :], index[1:, :]), (index[:, :-1], index[:, 1:])]
        if diagonal:
            shifts += [(index[:-1, :-1], index[1:, 1:]), (index[:-1, 1:], index[1:, :-1])]
        for a, b in shifts:
            keep = (a >= 0) & (b >= 0)
            pairs.append(np.stack([a[keep], b[keep]], 1))
        return np.concatenate(pairs, 0)


MAX_GRID_CELLS = 25_000_000  # cells a position grid may have (500 m x 500 m at 0.1 m); its index arrays alone: 400 MB


def position_grid(plan: FloorPlan, step: float, box: Box | None = None) -> PositionGrid:
    """Cells of size close to ``step`` over ``box`` (default: the whole floor), keeping the free-space centres."""
    x0, y0, x1, y1 = box if box is not None else (0.0, 0.0, plan.width, plan.height)
    nx = max(1, int(round((x1 - x0) / step)))
    ny = max(1, int(round((y1 - y0) / step)))
    if nx * ny > MAX_GRID_CELLS:
        raise ConfigError("option", "grid_step", f"{step:g} makes a {nx:,} x {ny:,} grid, over the budget of "
                                                 f"{MAX_GRID_CELLS:,} cells (a coarser step)")
    dx, dy = (x1 - x0) / nx, (y1 - y0) / ny
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    idx = np.stack([ix.ravel(), iy.ravel()], 1)
    pts = np.stack([x0 + (idx[:, 0] + 0.5) * dx, y0 + (idx[:, 1] + 0.5) * dy], 1)
    free = plan.is_free(pts)
    if not free.any():
        raise ConfigError("option", "box" if box is not None else "grid_step",
                          f"no free-space cell centre on the {nx} x {ny} grid")
    return PositionGrid(pts[free], idx[free], (nx, ny), (x0, y0, x1, y1), (dx, dy))


def weighted_moments(points: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (B, 2) and covariance (B, 2, 2) of ``points`` (N, 2) under normalised ``weights`` (B, N)."""
    mean = weights @ points
    second = np.einsum("bn,ni,nj->bij", weights, points, points)
    return mean, second - mean[:, :, None] * mean[:, None, :]


def nearest_psd(matrix: np.ndarray) -> np.ndarray:
    """Symmetric positive semi-definite part (negative eigenvalues clipped to zero)."""
    sym = 0.5 * (matrix + np.swapaxes(matrix, -1, -2))
    w, v = np.linalg.eigh(sym)
    return (v * np.clip(w, 0.0, None)[..., None, :]) @ np.swapaxes(v, -1, -2)


def calibration_covariance(estimate, scene, samples: int, seed: int, box: Box | None = None, *,
                           present: int | None = None) -> np.ndarray:
    """
    Return the covariance an estimator misses on its model's own noise: psd(mean(e e^T) - mean(Sigma_reported)).

    ``samples`` positions uniform over the free space (inside ``box``), one seeded noisy reading each, are run
    through ``estimate`` (RSS (B, K), mask (B, K) or None -> Estimate); e = true - estimated position. With
    ``present`` = n < K, each reading keeps n of its K entries (one of up to 32 seeded random subsets).
    """
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = box if box is not None else (0.0, 0.0, scene.plan.width, scene.plan.height)
    points = np.empty((0, 2))
    for _ in range(1000):
        if len(points) >= samples:
            break
        draw = rng.uniform((x0, y0), (x1, y1), size=(2 * samples, 2))
        points = np.concatenate([points, draw[scene.plan.is_free(draw)]])
    points = points[:samples]
    if len(points) == 0:
        return np.zeros((2, 2))
    import torch  # local: the rest of this module is numpy only
    rss = scene.sample_rss(points, torch.Generator().manual_seed(seed))
    mask = None
    k = rss.shape[1]
    if present is not None and present < k:
        subsets = np.stack([rng.permutation(k) < present for _ in range(min(32, len(points)))])
        mask = subsets[np.arange(len(points)) % len(subsets)]
    result = estimate(rss, mask)
    err = points - result.position
    return nearest_psd(err.T @ err / len(points) - result.covariance.mean(0))


class PresenceCalibration:
    """
    Sigma_cal(n): the calibrated covariance term of readings with n of their K entries present.

    The full-reading term is fitted at construction (:func:`calibration_covariance`); the term for a smaller n the
    first time a reading with n entries comes (a partial reading localises worse, and its covariance must say so),
    then kept. ``estimate`` is the estimator's own estimate without this term.
    """

    def __init__(self, estimate, scene, samples: int, seed: int, box: Box | None = None):
        self._estimate, self._scene, self.samples, self.seed, self.box = estimate, scene, samples, seed, box
        self.entries = scene.rss_length
        self._by_count: dict[int, np.ndarray] = {}
        self.full = self.for_count(self.entries)

    def for_count(self, present: int) -> np.ndarray:
        found = self._by_count.get(present)
        if found is None:
            if not self.samples:
                found = np.zeros((2, 2))
            elif present >= self.entries:
                found = calibration_covariance(self._estimate, self._scene, self.samples, self.seed, self.box)
            else:
                found = calibration_covariance(self._estimate, self._scene, self.samples, self.seed + present,
                                               self.box, present=present)
            self._by_count[present] = found
        return found

    def __call__(self, mask: np.ndarray | None, rows: int) -> np.ndarray:
        """(rows, 2, 2): each row's term for its count of present entries (``mask`` None: all present)."""
        if mask is None:
            return np.broadcast_to(self.full, (rows, 2, 2))
        if rows == 1:
            return self.for_count(int(mask.sum()))[None]
        counts = mask.sum(1)
        out = np.empty((rows, 2, 2))
        for n in np.unique(counts).tolist():
            out[counts == n] = self.for_count(int(n))
        return out
