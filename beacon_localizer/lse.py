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
``lse``: least-squares multilateration, the baseline of Deora & Krishnamachari (log_distance profiles only).

Each reading is inverted to a distance, d_i = d0 * 10^((P_T,i - P_d0 - RSS_i) / (10 eta))
(:meth:`LogDistanceModel.distance_from_rss`), and the position minimises, over the beacons i whose reading is
present,

    S(x) = sum_i e_i(x)^2,     e_i(x) = f_i(x) * rho_i(x) - d_i,    rho_i(x) = sqrt(||x - b_i||^2 + dz_i^2),

with dz_i the beacon's height above the receiver (0 for beacons without a height: rho_i is the plan distance),

where f_i = 10^(wall_loss_db * walls_i(x) / (10 eta)) is the wall loss expressed as apparent extra distance
(``walls=False`` gives the paper's open-space f_i = 1). A reading at the receiver floor only says d_i >= d_floor:
its term counts only where the model is stronger than the floor (e_i < 0).

Walls make f_i jump where a path starts or stops crossing a wall, so a cell centre can see other walls than a point
a few centimetres away, and its squared error would then be large. On the grid, f_i of a cell is therefore known
only up to the range [f_lo, f_hi] it takes over the cell and its neighbours on the same side of every wall, and e_i
is the distance from d_i to [f_lo r_i, f_hi r_i] (zero inside). Away from such shadow edges f_lo = f_hi and S is the
plain sum above.

Search: S on every cell of a free-space grid (``grid_step``; one matrix product plus a sparse correction for the
interval pairs and floored readings), then ``iterations`` batched Gauss-Newton steps from each of the ``starts``
best cells with that cell's factors, confined to one cell around it; the lowest S wins.
Covariance (Gauss-Newton): s^2 (J^T J)^-1 at the optimum, s^2 = S / (m - 2) over the m active terms, plus the
cell's uniform spread where the position is only known to a cell (no refinement, or wall-ambiguous factors).

Large floors (``locality``): the (cells x beacons) range tables are kept per fine block for the beacons whose
apparent distance there is below a cap of ``LOCAL_CAP`` times the beacon's floor distance d_floor,i (the d_i of a
reading at the sensitivity floor; every heard reading has d_i < d_floor,i). Every other pair takes the cap as its
range: a heard reading then costs at least ((LOCAL_CAP - 1) d_floor,i)^2 there (the exact cost is larger still, and
on the 240 m test floor that is over 10^6 m^2 against a best cell's ~10^4), a floored one nothing (as exactly: the
cell is too far to be heard). The search is the same branch and bound over the blocks, the tables built in stripes
of grid columns: on 240 m x 120 m with 288 beacons at 0.5 m, 13 % of the pairs are kept.
"""
from __future__ import annotations

import heapq

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.geometry import segments_cross_walls
from beacon_sim.machine import release_free_memory
from beacon_sim.propagation import slant_distance, vertical_offsets
from beacon_sim.scene import Scene

from .base import Estimate, Estimator, filled, presence_mask, register
from .grids import check_positive, locality_option, physical_step, position_grid

_CHUNK = 1 << 22  # (batch x grid x beacons) entries materialised at once
LOCAL_CAP = 4.0  # apparent distances capped at this many floor distances (see the module docstring)
# Grid cells whose path features are held at once while building the block tables. The sweep costs about
# beacons x walls per tile whatever its size, so smaller tiles build slower: on 240 x 120 m (288 beacons, 1291 walls)
# 1024 cells peak at 0.49 GB and build in 31 s, 2048 at 0.54 GB in 19 s.
STRIPE_CELLS = 1024
BATCH_ROWS = 256  # readings fitted at once: the fit's (rows x starts x beacons) arrays stay ~25 MB on 288 beacons


@register("lse")
class LeastSquaresEstimator(Estimator):
    """
    Least-squares multilateration estimator (``lse``; see the module docstring).

    Options: ``grid_step`` (default 1/100 of the longer side, at most 0.5 m on metre plans), ``refine``
    (Gauss-Newton below the grid step), ``iterations``, ``starts`` (best cells refined), ``walls`` (wall-aware
    apparent distances), ``block`` (cells per side of a fine branch-and-bound block; coarse blocks are 4x that),
    ``locality`` (``auto``, ``true``, ``false``: block tables of the pairs below the cap, see the module docstring;
    ``auto`` takes them with a sensitivity floor once dense tables would pass ``DENSE_PAIRS`` pairs).
    """

    def __init__(self, scene: Scene, *, grid_step: float | None = None, refine: bool = True, iterations: int = 8,
                 starts: int = 4, walls: bool = True, block: int = 4, locality="auto"):
        super().__init__(scene)
        model = scene.model
        if model.kind != "log_distance":
            raise ConfigError(scene.profile.source or scene.profile.name, "model",
                              f"the lse localizer needs a log_distance profile, {scene.profile.name!r} is "
                              f"{model.kind!r} (use bayes, knn or sbl)")
        step = check_positive("grid_step", grid_step or physical_step(scene.plan))
        self.grid = grid = position_grid(scene.plan, step)
        self.refine = bool(refine)
        self.iterations = check_positive("iterations", iterations, integer=True, allow_zero=True)
        self.starts = check_positive("starts", starts, integer=True)
        self.walls = bool(walls)
        self.beacon_xy = np.asarray(scene.layout.positions, dtype=np.float64)
        self._dz2 = vertical_offsets(scene.beacons, model.receiver_z).numpy() ** 2  # (L,)
        block = check_positive("block", block, integer=True)
        self.local = self._locality(locality, grid.count * scene.rss_length)
        if self.local:
            self._build_blocks(block)
            return
        features = scene.features(grid.points)
        self.grid_distance, factor = self._factors(features)  # rho_i and f_i, (G, L)
        self.factor_lo, self.factor_hi = _neighbourhood_range(factor, self._neighbours())
        self.grid_range = self.grid_distance * factor  # the cell's own f_i r_i
        self._range_sq_each = self.grid_range ** 2  # (G, L)
        self._range_sq = self._range_sq_each.sum(1)
        self.ambiguous = self.factor_lo < self.factor_hi  # (G, L) wall-ambiguous pairs
        self._cell_ambiguous = self.ambiguous.any(1)
        self._range_lo = self.factor_lo * self.grid_distance  # [f_lo r_i, f_hi r_i] per cell and beacon
        self._range_hi = self.factor_hi * self.grid_distance
        self._blocks = _Blocks.of_cells(grid, block, self._range_lo, self._range_hi)

    def _locality(self, value, pairs: int) -> bool:
        return locality_option(value, usable=self.scene.model.sensitivity_db is not None, pairs=pairs,
                               needs="a profile with a sensitivity_db floor (the cap is a multiple of the floor "
                                     "distance)")

    def _factors(self, features) -> tuple[np.ndarray, np.ndarray]:
        """
        rho_i (slant distance, at least d_min) and the wall factor f_i of ``features``' points, (P, L) each.

        A radio map's per-beacon offset and eta change the inversion; its residual R_i(x) is apparent distance like a
        wall: f_i = 10^((wall_loss_db walls_i(x) - R_i(x)) / (10 eta_i)).
        """
        model, scene = self.scene.model, self.scene
        distance = np.maximum(slant_distance(features, scene.beacons, model.receiver_z).numpy(), model.d_min)
        offset, eta, residual = model.beacon_terms(scene.beacons, features.points, features.distance)
        self._tx_power = torch.as_tensor(scene.layout.tx_power_db, dtype=torch.float64) + offset
        self._eta = torch.as_tensor(eta, dtype=torch.float64)
        shape = features.distance.shape
        apparent_db = model.wall_loss_db * features.wall_loss.numpy() if self.walls else np.zeros(shape)
        if residual is not None:
            apparent_db = apparent_db - residual.numpy()
        return distance, 10.0 ** (apparent_db / (10.0 * self._eta.numpy()))

    def _neighbours(self, rows: slice = slice(None), index: np.ndarray | None = None) -> np.ndarray:
        """
        Return the free 8-neighbours of grid points ``rows`` on the same side of every wall.

        (n, 8): the 8-neighbours of grid points ``rows`` that are free and on the same side of every wall (-1: none
        there). ``index``: the grid's dense point index, padded by one cell (built here if not given).
        """
        grid, plan = self.grid, self.scene.plan
        if index is None:
            index = np.pad(grid.dense(np.arange(grid.count), fill=-1), 1, constant_values=-1)
        ix, iy = grid.cell_index[rows, 0] + 1, grid.cell_index[rows, 1] + 1
        out = np.stack([index[ix + sx, iy + sy] for sx in (-1, 0, 1) for sy in (-1, 0, 1) if sx or sy], 1)
        cell, slot = np.nonzero(out >= 0)
        pts = grid.points
        crossed = segments_cross_walls(pts[rows][cell], pts[out[cell, slot]], plan.segments, plan.segment_grid)
        out[cell[crossed], slot[crossed]] = -1
        return out

    def _build_blocks(self, block: int) -> None:
        """
        Build the block tables of :class:`_BlockRanges`, in tiles of whole coarse blocks.

        Each tile has a one-cell halo, which the neighbourhood ranges of its edge cells read; the memory holds one
        tile's features at a time. A column stripe's fine blocks are stored in key order, as the dense tables are.
        """
        grid, scene = self.grid, self.scene
        nx, ny = grid.shape
        big = 4 * block
        tile_rows = big * max(1, round(STRIPE_CELLS / (big * big)))  # tiles big columns wide, whole coarse blocks
        dense = grid.dense(np.arange(grid.count), fill=-1)
        index = np.pad(dense, 1, constant_values=-1)
        col, row = grid.cell_index[:, 0], grid.cell_index[:, 1]
        key = (col // block) * (-(-ny // block)) + row // block
        store = _BlockRanges(grid.count, scene.rss_length)
        self._cell_ambiguous = np.zeros(grid.count, dtype=bool)
        local = np.full(grid.count, -1, dtype=np.int64)
        cap = None
        for a in range(0, nx, big):
            b = min(a + big, nx)
            parts = []
            for r0 in range(0, ny, tile_rows):
                r1 = min(r0 + tile_rows, ny)
                own = dense[a:b, r0:r1].reshape(-1)
                own = own[own >= 0]  # x-major, like the grid's points
                if not len(own):
                    continue
                ext = dense[max(a - 1, 0):min(b + 1, nx), max(r0 - 1, 0):min(r1 + 1, ny)].reshape(-1)
                ext = np.sort(ext[ext >= 0])
                local[ext] = np.arange(len(ext))
                distance, factor = self._factors(scene.features(grid.points[ext]))
                if cap is None:
                    floor = torch.full((scene.rss_length,), float(scene.model.sensitivity_db), dtype=torch.float64)
                    cap = LOCAL_CAP * self.scene.model.distance_from_rss(floor, self._tx_power, self._eta).numpy()
                near = self._neighbours(own, index)  # grid indices (-1: none); all inside the halo
                mine = local[own]
                lo, hi = _neighbourhood_range(factor, np.where(near >= 0, local[np.maximum(near, 0)], -1), mine)
                self._cell_ambiguous[own] = (lo < hi).any(1)
                parts.append((own, np.minimum(lo * distance[mine], cap), np.minimum(hi * distance[mine], cap)))
                local[ext] = -1
                distance = factor = lo = hi = None
            if not parts:
                continue
            own = np.concatenate([p[0] for p in parts])
            order, starts = _group(key[own])[1]
            range_lo = np.concatenate([p[1] for p in parts])[order]
            range_hi = np.concatenate([p[2] for p in parts])[order]
            store.add_blocks(np.split(own[order], starts[1:]), np.split(range_lo, starts[1:]),
                             np.split(range_hi, starts[1:]), cap)
            parts = range_lo = range_hi = None
            release_free_memory()
        self._store = store
        self._blocks = _Blocks(grid, block, store.cells, store.fine_lo(), store.fine_hi(), store.ranges)

    def distances(self, rss: np.ndarray) -> np.ndarray:
        """d_i from the readings, (B, L)."""
        return self.scene.model.distance_from_rss(torch.from_numpy(np.asarray(rss, dtype=np.float64)),
                                                  self._tx_power, self._eta).numpy()

    def _floored(self, rss: np.ndarray) -> np.ndarray:
        floor = self.scene.model.sensitivity_db
        return rss <= floor + 1e-9 if floor is not None else np.zeros(rss.shape, dtype=bool)

    def grid_cost(self, rss: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """S at every grid cell, (B, G)."""
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        d, floored, weight = self._inputs(rss, mask)
        return self._grid_cost(d, floored, weight)

    def _inputs(self, rss: np.ndarray, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(distances d (B, L), floored (B, L), weight (B, L): 1 present, 0 absent, or None when all present)."""
        mask = presence_mask(rss, mask)
        rss = filled(rss, mask, 0.0)
        floored = self._floored(rss)
        if mask is None:
            return self.distances(rss), floored, None
        return self.distances(rss), floored & mask, mask.astype(np.float64)

    def _grid_cost(self, d: np.ndarray, floored: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
        cost = np.empty((len(d), self.grid.count))
        if self.local:  # block by block (an inspection path: the estimate searches instead)
            for j, cells in enumerate(self._store.cells):
                lo, hi = self._store.ranges(j)
                e = _interval_residual(lo[None], hi[None], d[:, None], floored[:, None])
                if weight is not None:
                    e = e * weight[:, None]
                cost[:, cells] = (e * e).sum(-1)
            return cost
        step = max(1, _CHUNK // self.grid_range.size)
        if self._cell_ambiguous.any():
            for s in range(0, len(d), step):
                e = _interval_residual(self._range_lo[None], self._range_hi[None], d[s:s + step, None],
                                       floored[s:s + step, None])
                if weight is not None:
                    e = e * weight[s:s + step, None]
                cost[s:s + step] = (e * e).sum(-1)
            return cost
        if weight is None:
            cost[:] = (d * d).sum(1, keepdims=True) - 2.0 * d @ self.grid_range.T + self._range_sq[None]
        else:
            wd = weight * d
            cost[:] = (wd * d).sum(1, keepdims=True) - 2.0 * wd @ self.grid_range.T + weight @ self._range_sq_each.T
        rows = np.flatnonzero(floored.any(1))
        for s in range(0, len(rows), step):  # a floored term does not count where the cell is too far
            r = rows[s:s + step]
            too_far = np.maximum(self.grid_range[None] - d[r, None, :], 0.0)
            cost[r] -= (too_far ** 2 * floored[r, None, :]).sum(-1)
        return cost

    def best_cells(self, rss: np.ndarray, k: int, mask: np.ndarray | None = None) -> np.ndarray:
        """
        Return the k cells of lowest S for each reading, (B, k) (in no particular order).

        Open floors: S everywhere by one matrix product. With walls: best-first branch and bound over a two-level
        tree of cell blocks, whose interval [min f_lo r, max f_hi r] over the block bounds S of every cell in it
        from below; a block is opened only while its bound is below the k-th best cell cost, so the answer is
        exact.
        """
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        return self._best_cells(*self._inputs(rss, mask), k)

    def _best_cells(self, d: np.ndarray, floored: np.ndarray, weight: np.ndarray | None, k: int) -> np.ndarray:
        k = min(k, self.grid.count)
        if not self.local and not self._cell_ambiguous.any():
            cost = self._grid_cost(d, floored, weight)
            return np.argpartition(cost, k - 1, axis=1)[:, :k] if k > 1 else np.argmin(cost, axis=1)[:, None]
        return np.stack([self._blocks.search(d[b], floored[b], k, None if weight is None else weight[b])
                         for b in range(len(d))])

    def _cell_factors(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[f_lo, f_hi] per beacon at grid points ``cells``, (n, L) each (capped pairs: the cap over rho_i)."""
        if not self.local:
            return self.factor_lo[cells], self.factor_hi[cells]
        lo, hi = self._store.rows(cells)
        rho = self._slant_distance(self.grid.points[cells])
        return lo / rho, hi / rho

    def _slant_distance(self, x: np.ndarray) -> np.ndarray:
        """rho_i from points x (B, 2) to every beacon, at least d_min: (B, L)."""
        v = x[:, None, :] - self.beacon_xy[None]
        return np.maximum(np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2 + self._dz2), self.scene.model.d_min)

    def estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        if len(rss) > BATCH_ROWS:  # each row's fit is its own: chunks bound the memory, not the result
            mask = presence_mask(rss, mask)
            parts = [self.estimate(rss[s:s + BATCH_ROWS], None if mask is None else mask[s:s + BATCH_ROWS])
                     for s in range(0, len(rss), BATCH_ROWS)]
            return Estimate(np.concatenate([p.position for p in parts]), np.concatenate([p.covariance for p in parts]))
        n_b = len(rss)
        k = min(self.starts if self.refine else 1, self.grid.count)
        d, floored, weight = self._inputs(rss, mask)
        best = self._best_cells(d, floored, weight, k).reshape(-1)  # (B k,) start cells, k per observation
        d, floored = np.repeat(d, k, axis=0), np.repeat(floored, k, axis=0)
        if weight is not None:
            weight = np.repeat(weight, k, axis=0)
        lo, hi = self._cell_factors(best)
        start = self.grid.points[best]
        x = start.copy()
        e, jac, total = self._terms(x, d, floored, lo, hi, weight)
        if self.refine:
            half = np.asarray(self.grid.cell)
            box_lo = np.maximum(start - half, 0.0)
            box_hi = np.minimum(start + half, [self.scene.plan.width, self.scene.plan.height])
            for _ in range(self.iterations):
                h, g = _normal_equations(e, jac)
                trial = np.clip(x - _solve2(h, g), box_lo, box_hi)
                t_e, t_jac, t_total = self._terms(trial, d, floored, lo, hi, weight)
                better = t_total < total * (1.0 - 1e-12)
                if not better.any():
                    break
                x[better], e[better], jac[better], total[better] = (trial[better], t_e[better], t_jac[better],
                                                                    t_total[better])
            blocked = ~self.scene.plan.is_free(x)
            if blocked.any():
                x[blocked] = start[blocked]
                e[blocked], jac[blocked], total[blocked] = self._terms(
                    x[blocked], d[blocked], floored[blocked], lo[blocked], hi[blocked],
                    None if weight is None else weight[blocked])
        pick = np.arange(n_b) * k + np.argmin(total.reshape(n_b, k), axis=1)
        x, e, jac = x[pick], e[pick], jac[pick]
        h, _ = _normal_equations(e, jac)
        dof = np.maximum((jac != 0).any(-1).sum(1) - 2, 1)
        s2 = (e * e).sum(1) / dof
        eps = (1e-3 * min(self.grid.cell)) ** 2 * np.eye(2)  # keeps a noise-free fit positive definite
        with np.errstate(invalid="ignore"):  # 0 * inf where the fit is exact but underdetermined
            cov = s2[:, None, None] * _inverse2(h) + eps
        plan = self.scene.plan
        unknown = ~np.all(np.isfinite(cov), axis=(1, 2))  # fewer than two usable terms: anywhere on the floor
        cov[unknown] = np.diag([plan.width ** 2 / 12.0, plan.height ** 2 / 12.0])
        cell_only = np.full(n_b, not self.refine) | self._cell_ambiguous[best[pick]]
        cov[cell_only] += self.grid.cell_covariance
        return Estimate(x, cov)

    def _terms(self, x, d, floored, lo, hi, weight=None):
        """
        Return the residuals e_i (B, L), their Jacobian d e_i / dx (B, L, 2) and S (B,) at x.

        The factor ranges are lo, hi; absent readings (``weight`` 0) give no residual.
        """
        v = x[:, None, :] - self.beacon_xy[None]
        dist = self._slant_distance(x)
        e = _interval_residual(lo * dist, hi * dist, d, floored)
        if weight is not None:
            e = e * weight
        slope = (e > 0) * lo + (e < 0) * hi
        jac = (slope / dist)[..., None] * v
        return e, jac, np.einsum("bl,bl->b", e, e)


def _normal_equations(e: np.ndarray, jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton J^T J (B, 2, 2) and gradient J^T e (B, 2)."""
    return np.einsum("bli,blj->bij", jac, jac), np.einsum("bli,bl->bi", jac, e)


class _Blocks:
    """
    A two-level tree of square cell blocks for a best-first branch and bound.

    The blocks have ``block`` and 4 * ``block`` cells a side, with per-beacon bounds [min f_lo r, max f_hi r] on
    the apparent distance over each block. ``cells[j]``: the grid points of fine block j (in key order),
    ``fine_lo`` / ``fine_hi`` (fine blocks, L) its bounds, ``ranges(j)``: its cells' [f_lo r, f_hi r], (n_j, L) each.
    """

    def __init__(self, grid, block: int, cells: list[np.ndarray], fine_lo: np.ndarray, fine_hi: np.ndarray, ranges):
        ix, iy = grid.cell_index[:, 0], grid.cell_index[:, 1]
        self.cells, self.fine_lo, self.fine_hi, self.ranges = cells, fine_lo, fine_hi, ranges
        first = np.array([c[0] for c in self.cells])  # a cell of each fine block locates its coarse block
        big = 4 * block
        self.children, coarse = _group((ix[first] // big) * (-(-grid.shape[1] // big)) + iy[first] // big)
        self.coarse_lo = np.minimum.reduceat(self.fine_lo[coarse[0]], coarse[1], axis=0)
        self.coarse_hi = np.maximum.reduceat(self.fine_hi[coarse[0]], coarse[1], axis=0)

    @classmethod
    def of_cells(cls, grid, block: int, range_lo: np.ndarray, range_hi: np.ndarray) -> "_Blocks":
        """Build the tree over dense (G, L) range tables."""
        ix, iy = grid.cell_index[:, 0], grid.cell_index[:, 1]
        cells, fine = _group((ix // block) * (-(-grid.shape[1] // block)) + iy // block)
        fine_lo = np.minimum.reduceat(range_lo[fine[0]], fine[1], axis=0)  # (fine blocks, L)
        fine_hi = np.maximum.reduceat(range_hi[fine[0]], fine[1], axis=0)
        return cls(grid, block, cells, fine_lo, fine_hi, lambda j: (range_lo[cells[j]], range_hi[cells[j]]))

    def search(self, d, floored, k, weight=None) -> np.ndarray:
        # Block bounds from the heard readings only: a floored term is >= 0, so leaving it out keeps a lower bound,
        # and the bounds then cost (blocks x heard) instead of (blocks x beacons), which grows with the building.
        cols = np.flatnonzero(~floored if weight is None else ~floored & (weight > 0))

        def bound(lo, hi, d=d, floored=floored, weight=weight):
            e = _interval_residual(lo, hi, d[None], floored[None])
            if weight is not None:
                e = e * weight[None]
            return (e * e).sum(1)

        def block_bound(lo, hi):
            return bound(lo[:, cols], hi[:, cols], d[cols], floored[cols], None if weight is None else weight[cols])

        best_cost, best_cell = np.full(k, np.inf), np.zeros(k, dtype=np.int64)
        heap = [(b, 0, j) for j, b in enumerate(block_bound(self.coarse_lo, self.coarse_hi).tolist())]
        heapq.heapify(heap)
        kth = np.inf
        while heap and heap[0][0] < kth:
            _, level, j = heapq.heappop(heap)
            if level == 0:
                kids = self.children[j]
                for b, kid in zip(block_bound(self.fine_lo[kids], self.fine_hi[kids]).tolist(), kids.tolist()):
                    if b < kth:
                        heapq.heappush(heap, (b, 1, kid))
                continue
            cells = self.cells[j]
            cost = np.concatenate([best_cost, bound(*self.ranges(j))])
            cell = np.concatenate([best_cell, cells])
            keep = np.argpartition(cost, k - 1)[:k]
            best_cost, best_cell = cost[keep], cell[keep]
            kth = float(best_cost.max())
        return best_cell


def _group(key: np.ndarray) -> tuple[list[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Indicate grouped by ``key``: (list of index arrays, (indices sorted by key, start of each group))."""
    order = np.argsort(key, kind="stable")
    starts = np.flatnonzero(np.diff(key[order], prepend=-1))
    return np.split(order, starts[1:]), (order, starts)


def _interval_residual(lo, hi, d, floored):
    """Signed distance from d to [lo, hi]; a floored reading (d is a lower bound) only counts when hi < d."""
    e = np.maximum(lo - d, 0.0) + np.minimum(hi - d, 0.0)
    return np.where(floored, np.minimum(e, 0.0), e)


def _neighbourhood_range(factor: np.ndarray, neighbours: np.ndarray, rows: slice = slice(None)
                         ) -> tuple[np.ndarray, np.ndarray]:
    """
    Return the min and max of each cell's per-beacon factor over its neighbourhood.

    The neighbourhood is the cell itself and its 8 neighbours on the same side of every wall, for the cells ``rows``
    of ``factor`` (P, L); ``neighbours`` (rows, 8): their neighbours' rows of ``factor`` (-1: none).

    A neighbour across a wall is left out: it sees (nearly) every beacon through one wall more or less, and would
    make the interval tolerate anything along walls.
    """
    own = factor[rows]
    lo, hi = own.copy(), own.copy()
    for slot in range(neighbours.shape[1]):  # one direction at a time: (rows, L) temporaries, no ufunc.at
        nb = neighbours[:, slot]
        has = np.flatnonzero(nb >= 0)
        other = factor[nb[has]]
        lo[has] = np.minimum(lo[has], other)
        hi[has] = np.maximum(hi[has], other)
    return lo, hi


class _BlockRanges:
    """
    Range tables kept per fine block for the beacons below the cap.

    Per fine block: its cells and, for the beacons below the cap anywhere in it, their capped [f_lo r, f_hi r]
    (n_j, L_j); every other pair's range is the cap.
    """

    def __init__(self, cells: int, beacons: int):
        self.cells: list[np.ndarray] = []
        self.beacons: list[np.ndarray] = []
        self.lo: list[np.ndarray] = []
        self.hi: list[np.ndarray] = []
        self._fine_lo: list[np.ndarray] = []
        self._fine_hi: list[np.ndarray] = []
        self.block_of = np.zeros(cells, dtype=np.int64)
        self.slot_of = np.zeros(cells, dtype=np.int64)
        self.cap = np.full(beacons, np.inf)

    def add_blocks(self, cells, lo, hi, cap: np.ndarray) -> None:
        self.cap = cap
        for c, l, h in zip(cells, lo, hi):
            listed = np.flatnonzero((l < cap).any(0))
            self.block_of[c] = len(self.cells)
            self.slot_of[c] = np.arange(len(c))
            self.cells.append(c)
            self.beacons.append(listed)
            self.lo.append(np.ascontiguousarray(l[:, listed]))
            self.hi.append(np.ascontiguousarray(h[:, listed]))
            self._fine_lo.append(l.min(0))
            self._fine_hi.append(h.max(0))

    def fine_lo(self) -> np.ndarray:
        """Return the fine blocks' lower bounds (blocks, L); the per-block pieces are released (taken once)."""
        out, self._fine_lo = np.stack(self._fine_lo), []
        return out

    def fine_hi(self) -> np.ndarray:
        """Return the fine blocks' upper bounds (blocks, L); the per-block pieces are released (taken once)."""
        out, self._fine_hi = np.stack(self._fine_hi), []
        return out

    @property
    def stored_pairs(self) -> int:
        return int(sum(a.size for a in self.lo))

    def ranges(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.cells[j])
        lo, hi = np.tile(self.cap, (n, 1)), np.tile(self.cap, (n, 1))
        lo[:, self.beacons[j]] = self.lo[j]
        hi[:, self.beacons[j]] = self.hi[j]
        return lo, hi

    def rows(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the ranges of arbitrary grid points, (n, L) each."""
        lo, hi = np.tile(self.cap, (len(cells), 1)), np.tile(self.cap, (len(cells), 1))
        for i, c in enumerate(np.asarray(cells).tolist()):
            j, slot = self.block_of[c], self.slot_of[c]
            lo[i, self.beacons[j]] = self.lo[j][slot]
            hi[i, self.beacons[j]] = self.hi[j][slot]
        return lo, hi


def _inverse2(m: np.ndarray) -> np.ndarray:
    """Batched inverse of 2x2 matrices (B, 2, 2)."""
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    inv = np.stack([np.stack([m[:, 1, 1], -m[:, 0, 1]], -1), np.stack([-m[:, 1, 0], m[:, 0, 0]], -1)], -2)
    scale = np.abs(m).max(axis=(1, 2))
    singular = ~(np.abs(det) > 1e-12 * scale ** 2)
    return np.where(singular[:, None, None], np.inf, inv / np.where(singular, 1.0, det)[:, None, None])


def _solve2(m: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Batched m^-1 g for 2x2 systems; a singular system gives no step."""
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    ok = np.abs(det) > 1e-300
    safe = np.where(ok, det, 1.0)
    step = np.stack([m[:, 1, 1] * g[:, 0] - m[:, 0, 1] * g[:, 1], m[:, 0, 0] * g[:, 1] - m[:, 1, 0] * g[:, 0]], -1)
    return np.where(ok[:, None], step / safe[:, None], 0.0)
