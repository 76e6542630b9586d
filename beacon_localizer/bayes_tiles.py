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
Locality for the ``bayes`` grid posterior on large floors: tiled tables and a branch-and-bound over tiles.

The dense posterior costs cells x beacons per reading (240 m x 120 m at 0.5 m, 288 beacons: 33 M table entries, about
19 ms and 3.8 GB a batch). Two facts about the log-distance likelihood with a sensitivity floor f make it local:

* **Far pairs.** Where beacon k's mean is far below the floor, mu_k(v) < mu_far = f - m sigma (``far_sigmas`` = m),
  a censored ("not heard") reading has log Phi((f - mu) / sigma) > log Phi(m) ~ 0, and a heard reading s >= f costs
  at least m^2 / 2 nats against any near cell. The tables keep only near pairs; a far pair takes its closed form:
  0 for a censored reading, log N(s; mu_far, sigma) (an upper bound of the exact term) for a heard one. Stored per
  tile of ``tile`` x ``tile`` cells, for the beacons near any of its cells, and relative to the far value::

      heard:     log N(s; mu, sigma) - log N(s; mu_far, sigma)
                   = s (mu - mu_far) / sigma^2 - (mu^2 - mu_far^2) / (2 sigma^2)
      censored:  log Phi((f - mu) / sigma)

  so log p(s | v) = sum_{k heard} log N(s_k; mu_far, sigma) + sum_{k listed in v's tile} (term of k at v): the first
  sum is one constant per reading, the second a small matrix product per tile.
* **Branch and bound.** Per tile and listed beacon the tables also keep the range [lo, hi] of mu over the tile's near
  cells, which bounds every term over the whole tile: a heard s gives at most
  -((s - clamp(s, lo, hi))^2 - (s - mu_far)^2) / (2 sigma^2) (and at most 0 where the tile also has far cells), a
  censored one at most log Phi((f - lo) / sigma) (0 with far cells). Per reading: the bound of every tile, the exact
  log-likelihood L* of the best-bounded tile, then the exact log-likelihood of every tile whose bound is within
  ``prune_nats`` (= delta) of L*. A pruned tile's cells are all below L* - delta, so the posterior mass left out is at
  most (cells) * e^-delta relative to the best cell: with the defaults (delta = 30) under 1e-8 on a 240 m floor.

With m = ``far_sigmas`` = 8 the far closed form moves a pair's term only where it is already at least 32 nats below
any near cell's; the tests compare this posterior with the dense one on small floors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from beacon_sim.machine import release_free_memory

from .grids import PositionGrid

FAR_SIGMAS = 8.0
PRUNE_NATS = 30.0
TILE_CELLS = 16  # cells per tile side: 8 m tiles at 0.5 m (measured on 240 m: 8 gave 1.6 ms an estimate, 16 0.7)
TABLE_DTYPE = torch.float64  # float32 halves the tables but moves posterior means by ~1e-3 m (terms reach ~1e3 nats)
_FEATURE_CHUNK = 4096  # cells whose path features to all beacons are held at once while building


@dataclass(frozen=True)
class _Tile:
    """
    One tile's tables of its L listed beacons, stacked (3L, C) so that a reading's terms are one product.

    Rows 0..L-1 heard: coefficient of s - f relative to the far value; L..2L-1 heard: the rest; 2L..3L-1 censored:
    log Phi((f - mu) / sigma). Every entry of a far pair is 0.
    """

    cells: torch.Tensor  # (C,) grid point indices of the tile's free cells
    beacons: torch.Tensor  # (L,) the beacons near any of its cells
    columns: torch.Tensor  # (3L,) columns of the stacked reading features [(s - f) heard, heard, censored] (B, 3K)
    tables: torch.Tensor  # (3L, C)


class TiledLikelihood:
    """
    The log-distance grid likelihood of :class:`beacon_localizer.bayes.MeasurementModel` stored by tile.

    ``features(points)`` gives the path features of points (P, 2) to every beacon (the scene's own, so a radio map's
    residuals are in). Building costs the dense tables' compute once, chunked, but keeps only near pairs.
    """

    def __init__(self, measurement, grid: PositionGrid, features, *, tile: int = TILE_CELLS,
                 far_sigmas: float = FAR_SIGMAS, prune_nats: float = PRUNE_NATS):
        self.measurement = measurement
        self.grid = grid
        self.device = measurement.device
        self.sigma = measurement.sigma
        self.floor = float(measurement.threshold)
        self.mu_far = self.floor - far_sigmas * self.sigma
        self.prune_nats = float(prune_nats)
        var = self.sigma ** 2
        self._far_linear = self.mu_far / var
        self._far_constant = -0.5 * self.mu_far ** 2 / var - math.log(self.sigma) - 0.5 * math.log(2 * math.pi)
        k = measurement.entries
        tx, ty = -(-grid.shape[0] // tile), -(-grid.shape[1] // tile)
        tile_of = (grid.cell_index[:, 0] // tile) * ty + grid.cell_index[:, 1] // tile
        order = np.argsort(tile_of, kind="stable")
        bounds = np.searchsorted(tile_of[order], np.arange(tx * ty + 1))
        self.tiles: list[_Tile] = []
        self.cell_tile = np.empty(grid.count, dtype=np.int64)  # tile of each grid point
        self.cell_slot = np.empty(grid.count, dtype=np.int64)  # its column in the tile's tables
        rows = []  # per tile: (lo, hi, any_far, cens_ub), each (K,)
        # Tiles in groups of about _FEATURE_CHUNK cells: features and tables of the group at once.
        start = 0
        while start < tx * ty:
            stop = start
            while stop < tx * ty and bounds[stop + 1] - bounds[start] <= _FEATURE_CHUNK:
                stop += 1
            stop = max(stop, start + 1)  # a tile holds at most tile^2 cells, far below the chunk
            idx = order[bounds[start]:bounds[stop]]
            tables = mu = None  # the previous group's, freed before the next features
            release_free_memory()
            if len(idx):
                tables = measurement.tables(features(grid.points[idx]))
                mu = tables.linear * var
            for t in range(start, stop):
                a, b = bounds[t] - bounds[start], bounds[t + 1] - bounds[start]
                if a < b:
                    rows.append(self._add_tile(idx[a:b], tables.select(slice(a, b)), mu[a:b], k))
            start = stop
        self._lo, self._hi, self._any_far, self._cens_ub = (torch.stack(r) for r in zip(*rows))  # (T, K) each
        self._points = torch.as_tensor(grid.points, dtype=torch.float64, device=self.device)

    def _add_tile(self, cells: np.ndarray, tables, mu: torch.Tensor, k: int):
        """
        Keep the tables of one tile's near pairs and return its bound rows.

        The inputs are ``tables`` and ``mu`` (C, K) of its cells ``cells``; the bound rows are (lo, hi, any_far,
        cens_ub), each (K,): see the module docstring.
        """
        near = mu >= self.mu_far
        listed = torch.nonzero(near.any(0)).reshape(-1)
        near_l = near[:, listed].T  # (L, C)
        mu_l = mu[:, listed].T
        zero = torch.zeros((), dtype=mu_l.dtype, device=mu_l.device)
        linear = torch.where(near_l, tables.linear[:, listed].T - self._far_linear, zero)
        # Readings enter as s - f (0..~100 dB), so the terms cancel less: the constant takes f * linear.
        constant = torch.where(near_l, tables.constant[:, listed].T - self._far_constant, zero) + self.floor * linear
        censored = torch.where(near_l, tables.censored[:, listed].T, zero)
        self.cell_tile[cells] = len(self.tiles)
        self.cell_slot[cells] = np.arange(len(cells))
        self.tiles.append(_Tile(torch.as_tensor(cells, device=self.device), listed,
                                torch.cat([listed, listed + k, listed + 2 * k]),
                                torch.cat([linear, constant, censored]).to(TABLE_DTYPE).contiguous()))
        inf = torch.tensor(math.inf, dtype=mu_l.dtype, device=mu_l.device)
        lo = torch.full((k,), self.mu_far, dtype=mu_l.dtype, device=mu_l.device)
        hi = lo.clone()
        lo[listed] = torch.where(near_l, mu_l, inf).min(1).values
        hi[listed] = torch.where(near_l, mu_l, -inf).max(1).values
        any_far = torch.ones(k, dtype=torch.bool, device=mu_l.device)
        any_far[listed] = ~near_l.all(1)
        cens_ub = torch.zeros(k, dtype=mu_l.dtype, device=mu_l.device)
        cens_ub[listed] = torch.where(any_far[listed], zero, censored.max(1).values)
        return lo, hi, any_far, cens_ub

    @property
    def tile_count(self) -> int:
        return len(self.tiles)

    @property
    def stored_pairs(self) -> int:
        """(cell, beacon) pairs kept: the dense tables would hold cells x beacons."""
        return int(sum(t.tables.numel() // 3 for t in self.tiles))

    @property
    def nbytes(self) -> int:
        per_tile = sum(t.tables.numel() * t.tables.element_size() + 8 * (t.cells.numel() + 4 * t.beacons.numel())
                       for t in self.tiles)
        return int(per_tile + 4 * self._lo.numel() * self._lo.element_size())

    # ---- per reading ---------------------------------------------------------------------------------------------
    def split(self, s: torch.Tensor, present: torch.Tensor | None):
        """
        Prepare a batch of readings for the tile products.

        Return the readings with absent entries zeroed, heard and censored indicators (B, K) as float64, the stacked
        reading features [(s - f) heard, heard, censored] (B, 3K) and each row's far constant: the sum over its heard
        entries of log N(s_k; mu_far, sigma).
        """
        cens = self.measurement.censored_mask(s)
        if present is None:
            present = torch.ones_like(s, dtype=torch.bool)
        s = torch.where(present, s, torch.zeros((), dtype=s.dtype, device=s.device))
        heard = (present & ~cens).to(torch.float64)
        cens = (cens & present).to(torch.float64)
        row = (heard * (s * self._far_linear + self._far_constant - 0.5 * s * s / self.sigma ** 2)).sum(1)
        return s, heard, cens, torch.cat([heard * (s - self.floor), heard, cens], 1).to(TABLE_DTYPE), row

    def tile_log_likelihood(self, t: int, stacked: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """(len(rows), C): the listed beacons' terms at tile ``t``'s cells for readings ``rows`` (no row constant)."""
        tile = self.tiles[t]
        return (stacked[rows[:, None], tile.columns] @ tile.tables).to(torch.float64)

    def upper_bounds(self, s: torch.Tensor, heard: torch.Tensor, cens: torch.Tensor) -> torch.Tensor:
        """(B, T): a bound of the listed terms over every cell of every tile (see the module docstring)."""
        out = cens @ self._cens_ub.T
        var2 = 2 * self.sigma ** 2
        counts = heard.sum(1).to(torch.long)
        width = int(counts.max()) if len(counts) else 0
        if width == 0:
            return out
        # Heard entries of each row, padded (padding is weighted 0).
        order = torch.argsort(heard, dim=1, descending=True, stable=True)[:, :width]
        valid = torch.gather(heard, 1, order)
        sh = torch.gather(s, 1, order)
        rows_per_chunk = max(1, (1 << 20) // max(1, width * self._lo.shape[0]))  # ~8 MB per temporary
        for r0 in range(0, len(s), rows_per_chunk):
            sl = slice(r0, r0 + rows_per_chunk)
            idx = order[sl]  # (b, w)
            lo, hi, far = self._lo.T[idx], self._hi.T[idx], self._any_far.T[idx]  # (b, w, T)
            x = sh[sl].unsqueeze(-1)
            near_best = torch.minimum(torch.maximum(x, lo), hi)
            term = ((x - self.mu_far) ** 2 - (x - near_best) ** 2) / var2
            term = torch.where(far, term.clamp(min=0.0), term)
            out[sl] += (term * valid[sl].unsqueeze(-1)).sum(1)
        return out

    def open_tiles(self, s: torch.Tensor, heard: torch.Tensor, cens: torch.Tensor,
                   stacked: torch.Tensor) -> torch.Tensor:
        """(B, T) bool: the tiles whose bound is within ``prune_nats`` of the exact best of the best-bounded tile."""
        bound = self.upper_bounds(s, heard, cens)
        best_ll = torch.full((len(s),), -math.inf, dtype=torch.float64, device=self.device)
        for t, rows in _group(bound.argmax(1)):
            best_ll[rows] = self.tile_log_likelihood(t, stacked, rows).max(1).values
        return bound >= (best_ll - self.prune_nats).unsqueeze(1)

    def _open_pairs(self, s: torch.Tensor, present: torch.Tensor | None):
        """(tile, its readings, their log-likelihoods without row constants (rows, C)) over the open tiles."""
        s, heard, cens, stacked, _ = self.split(s, present)
        pair_rows, pair_tiles = torch.nonzero(self.open_tiles(s, heard, cens, stacked), as_tuple=True)
        for t, rows in _group(pair_tiles, pair_rows):
            yield t, rows, self.tile_log_likelihood(t, stacked, rows)

    def moments(self, s: torch.Tensor, present: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Return the posterior mean (B, 2) and second moments xx, xy, yy (B, 3) over the grid, by branch and bound."""
        b = len(s)
        # Per (reading, tile): the tile's largest log-likelihood m and its sums relative to it; then each reading's
        # sums rescaled to its overall largest (a log-sum-exp across tiles, safe however loose the bounds are).
        row_parts, top_parts, sum_parts = [], [], []
        for t, rows, ll in self._open_pairs(s, present):
            top = ll.max(1, keepdim=True).values
            w = torch.exp(ll - top)
            p = self._points[self.tiles[t].cells]
            px, py = p[:, 0], p[:, 1]
            row_parts.append(rows)
            top_parts.append(top[:, 0])
            sum_parts.append(torch.stack([w.sum(1), w @ px, w @ py, w @ (px * px), w @ (px * py), w @ (py * py)], 1))
        rows, top, sums = torch.cat(row_parts), torch.cat(top_parts), torch.cat(sum_parts)
        peak = torch.full((b,), -math.inf, dtype=torch.float64, device=self.device).scatter_reduce(
            0, rows, top, reduce="amax")
        acc = torch.zeros((b, 6), dtype=torch.float64, device=self.device)  # sum w, w x, w y, w xx, w xy, w yy
        acc.index_add_(0, rows, sums * torch.exp(top - peak[rows]).unsqueeze(1))
        total = acc[:, :1]
        return acc[:, 1:3] / total, acc[:, 3:] / total

    def posterior_support(self, s: torch.Tensor, present: torch.Tensor | None) -> tuple[np.ndarray, np.ndarray]:
        """One reading's posterior where it is not pruned: grid point indices (P,) and their normalised weights."""
        cells, parts = [], []
        for t, _, part in self._open_pairs(s.reshape(1, -1), None if present is None else present.reshape(1, -1)):
            cells.append(self.tiles[t].cells)
            parts.append(part[0])
        return torch.cat(cells).cpu().numpy(), torch.softmax(torch.cat(parts), 0).cpu().numpy()

    def posterior(self, s: torch.Tensor, present: torch.Tensor | None) -> torch.Tensor:
        """Normalised posterior weights over the grid points (B, G); 0 on the pruned tiles."""
        ll = torch.full((len(s), self.grid.count), -math.inf, dtype=torch.float64, device=self.device)
        for t, rows, part in self._open_pairs(s, present):
            ll[rows[:, None], self.tiles[t].cells[None, :]] = part
        return torch.softmax(ll, dim=1)

    def log_likelihood_cells(self, s: torch.Tensor, present: torch.Tensor | None, cells: np.ndarray) -> torch.Tensor:
        """Log p(s | grid point) at grid point indices ``cells`` (P,): (B, P), row constants included."""
        s, _, _, stacked, row = self.split(s, present)
        cells = np.asarray(cells, dtype=np.int64)
        out = torch.empty((len(s), len(cells)), dtype=torch.float64, device=self.device)
        rows = torch.arange(len(s), device=self.device)
        tiles = self.cell_tile[cells]
        for t in np.unique(tiles).tolist():
            where = np.flatnonzero(tiles == t)
            ll = self.tile_log_likelihood(t, stacked, rows)
            out[:, torch.as_tensor(where, device=self.device)] = ll[:, torch.as_tensor(self.cell_slot[cells[where]],
                                                                                       device=self.device)]
        return out + row.unsqueeze(1)


def _group(keys: torch.Tensor, values: torch.Tensor | None = None):
    """(key, values with that key) for each distinct key; ``values`` default to the positions 0..n-1."""
    if values is None:
        values = torch.arange(len(keys), device=keys.device)
    order = torch.argsort(keys, stable=True)
    keys, values = keys[order], values[order]
    uniq, counts = torch.unique_consecutive(keys, return_counts=True)
    for key, part in zip(uniq.tolist(), torch.split(values, counts.tolist())):
        yield key, part
