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
Path geometry between receiver positions and beacon sites: distances, wall crossings, summed wall attenuation.

Crossing rule: the straight path from ``p`` to ``s`` crosses wall ``a-b`` when ``p`` and ``s`` lie strictly on opposite
sides of the wall's line and the ray from the site towards ``p`` points into the wedge spanned by ``a`` and ``b``
(``lo <= atan2(p - s) < hi``, the shorter arc from ``a`` to ``b``). So a path with an end on a wall's line (a beacon
mounted on a wall or on an obstacle's face) never crosses that wall, and one through a wall's endpoint counts once.

Kernel (:func:`crossing_matrix`, exact, numpy). For P points, L sites and W walls the brute-force test costs P*L*W
segment intersections. Here the smaller of the two sets is the *centre* set (the rule is symmetric in the path's two
ends, up to which end the wedge's boundary convention refers to) and the other set is binned around each
centre ``s`` into a polar grid of ``nb`` distance bands (width ``reach / nb``) by ``na`` angular bins (``2 pi / na``),
then counting-sorted by cell. Seen from ``s``, wall ``w`` (distance ``h`` to its line, normal direction ``theta_n``,
distances ``rmin`` to the nearest point of the segment and ``rmax`` to its farther endpoint) splits the cells into:

* *empty* -- bins outside the wedge, bands closer than ``rmin``, and, in a band ``[R_k, R_k+1)``, the directions where
  the line is farther than ``R_k+1``: the line is within reach ``R`` only for ``|theta - theta_n| < arccos(h / R)``;
* *full* -- bins inside the wedge where even the band's inner radius ``R_k`` lies beyond the line
  (``|theta - theta_n| < arccos(h / R_k)``; for bands beyond ``rmax`` that is the whole wedge). Every point there is
  strictly behind the wall, so it crosses. Full cells form one bin interval per band; they are written to a per-centre
  difference grid (+1/-1 at the interval ends, undone one band further, except the open-ended rectangle beyond
  ``rmax``), turned into counts by prefix sums along bins then bands and read back with one gather per pair;
* *partial* -- the cells the wall's line or the wedge's two boundary rays pass through (at most two bin intervals per
  band). Their points are contiguous ranges of the counting-sort order and get the exact test (wedge, and side unless
  the band is beyond ``rmax``).

Margins (relative ``1e-9`` on radii, ``1e-12`` on ``h / R``, ``1e-6`` bins on angles, all far above float64 rounding)
only move cells from full or empty to partial, so the result is exactly the rule above: identical to the brute-force
angular sweep, and equal to a shapely ``intersects`` test except for measure-zero degenerate configurations. The work
is O(C*O) for binning and sorting, plus O(C*W*nb) ranges, plus the points in partial cells (about the points within
one band of a wall and one bin of its wedge's edges), instead of O(C*O*W); chunks of centres run on up to two threads.
Shapely (GEOS) remains the reference the tests check this kernel against.
"""
from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
import torch

from . import path_cache
from .floorplan import FloorPlan

_BIN_MARGIN = 1e-6  # in angular-bin units (bins are >= 6e-3 rad wide; atan2 and binning round at ~1e-13 bins)
_RADIAL_MARGIN = 1e-9  # relative (distances round at ~1e-16)
_CHUNK_PAIRS = 1 << 17  # centre x other pairs per chunk: keeps the per-chunk arrays in L2 cache
# Sides on demand (see _Sweep) for at most this many centres, or fewer than one per LAZY_SIDES_PER_WALL walls. Measured
# (2-core CPU, 20k others): 1 centre 2x faster on 85 walls, 10x on 1291; even at 8-16 centres on ~90 walls, and at 32
# on 1291; the table wins beyond.
LAZY_SIDES_CENTRES = 4
LAZY_SIDES_PER_WALL = 40


@dataclass(frozen=True)
class PathFeatures:
    """Per (point, site) path features, each a (P, L) tensor, and the receiver points they were computed at."""

    distance: torch.Tensor  # Euclidean distance (floor-plan units)
    walls: torch.Tensor  # number of wall/obstacle-edge crossings
    wall_loss: torch.Tensor  # summed attenuation weight of the crossed segments
    points: torch.Tensor | None = None  # (P, 2) receiver positions (a radio map's residuals are read there)

    def to(self, device=None, dtype=None) -> "PathFeatures":
        return PathFeatures(*(None if t is None else t.to(device=device, dtype=dtype)
                              for t in (self.distance, self.walls, self.wall_loss, self.points)))

    def select(self, index) -> "PathFeatures":
        """Rows (points) ``index``."""
        return PathFeatures(self.distance[index], self.walls[index], self.wall_loss[index],
                            None if self.points is None else self.points[index])

    def columns(self, index) -> "PathFeatures":
        """Columns (sites) ``index``."""
        return PathFeatures(self.distance[:, index], self.walls[:, index], self.wall_loss[:, index], self.points)


def path_features(plan: FloorPlan, points, sites, *, dtype: torch.dtype = torch.float32,
                  device: torch.device | str | None = None, cache: bool = False) -> PathFeatures:
    """
    Distances, wall counts and summed wall attenuation from every point (P, 2) to every site (L, 2).

    With ``cache``, a sweep of the same points, sites and walls is read from the on-disk cache
    (:mod:`beacon_sim.path_cache`) if an earlier one was kept: for tables that every start of a node rebuilds.
    """
    dist, count, loss = _path_tables(points, sites, plan.segments, plan.segment_attenuation, dtype, cache=cache)
    return PathFeatures(dist, count, loss, torch.from_numpy(_as_xy(points, 2)).to(dtype)).to(device=device)


def crossing_matrix(points, sites, segments, weights=None, *, dtype: torch.dtype = torch.float64,
                    chunk_pairs: int = _CHUNK_PAIRS, grid: tuple[int, int] | None = None,
                    workers: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """
    Count the ``segments`` (W, 4) crossed by the straight path from each point (P, 2) to each site (L, 2).

    See the module docstring for the rule and the algorithm. Returns (count (P, L), summed ``weights`` (P, L)), both
    ``dtype``. ``grid`` = (bands, angular bins) overrides the polar grid (bands * bins <= 65536); ``workers`` threads
    share the chunks (default: ``torch.get_num_threads()``, at most 2).
    """
    _, count, loss = _path_tables(points, sites, segments, weights, dtype, chunk_pairs=chunk_pairs, grid=grid,
                                  workers=workers)
    return count, loss


def _as_xy(values, cols: int) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64).reshape(-1, cols))


def _path_tables(points, sites, segments, weights, dtype: torch.dtype, *, chunk_pairs: int = _CHUNK_PAIRS,
                 grid: tuple[int, int] | None = None, workers: int | None = None, cache: bool = False
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(distance, crossing count, summed weight), each (P, L) ``dtype``, from one sweep (or the cache's copy)."""
    pts, st, seg = _as_xy(points, 2), _as_xy(sites, 2), _as_xy(segments, 4)
    wts = np.ones(len(seg)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(len(seg))
    proper = (seg[:, :2] != seg[:, 2:]).any(1)  # a zero-length segment (repeated polygon vertex) crosses nothing
    seg, wts = seg[proper], wts[proper]
    n_w, n_p, n_s = len(seg), len(pts), len(st)
    if n_w == 0 or n_p == 0 or n_s == 0:
        dist = np.hypot(pts[:, None, 0] - st[None, :, 0], pts[:, None, 1] - st[None, :, 1])
        zeros = torch.zeros((n_p, n_s), dtype=dtype)
        return torch.from_numpy(dist).to(dtype), zeros, zeros.clone()
    transposed = n_s <= n_p  # centres = the smaller set
    centres, others = (st, pts) if transposed else (pts, st)
    dist_dtype = np.float32 if dtype == torch.float32 else np.float64
    key = (path_cache.key_of(pts, st, seg, wts, tag=np.dtype(dist_dtype).str)
           if cache and n_w * n_p * n_s >= path_cache.MIN_WORK else None)
    tables = None if key is None else path_cache.load(key)
    if tables is not None and "count" in tables and tables["count"].shape == (len(centres), len(others)):
        tables["dist"] = _distance_table(centres, others, dist_dtype)
    else:
        start = time.perf_counter()
        sweep = _Sweep(centres, others, seg, wts, grid=grid, dist_dtype=dist_dtype)
        sweep.run(chunk_pairs, workers)
        tables = {"count": sweep.count} if sweep.loss is None else {"count": sweep.count, "loss": sweep.loss}
        if key is not None and time.perf_counter() - start >= path_cache.MIN_SECONDS:
            path_cache.store(key, tables)  # crossings only: distances cost a fraction of a sweep
        tables["dist"] = sweep.dist

    def table(buf: np.ndarray) -> torch.Tensor:
        src = torch.from_numpy(buf)
        if not transposed:
            return src.to(dtype)
        return torch.empty((n_p, n_s), dtype=dtype).copy_(src.T)

    dist, count = table(tables["dist"]), table(tables["count"])
    if "loss" not in tables:  # all weights equal
        loss = count.clone() if wts[0] == 1 else count * float(wts[0])
    else:
        loss = table(tables["loss"])
    return dist, count, loss


def _distance_into(dx: np.ndarray, dy: np.ndarray, out: np.ndarray) -> np.ndarray:
    """
    Write sqrt(dx^2 + dy^2) into ``out`` (float64) and return the dy^2 scratch.

    The one formula of sweeps and cache reads alike, so that a distance read back from the cache is the sweep's to
    the bit.
    """
    np.multiply(dx, dx, out=out)
    tmp = dy * dy
    out += tmp
    np.sqrt(out, out=out)
    return tmp


def _distance_table(centres: np.ndarray, others: np.ndarray, dtype) -> np.ndarray:
    """(C, O) distances of a sweep's centres to its others, as the sweep computes them (the cache keeps none)."""
    out = np.empty((len(centres), len(others)), dtype)
    step = max(1, _CHUNK_PAIRS // max(1, len(others)))
    for c0 in range(0, len(centres), step):
        s = centres[c0:c0 + step]
        r = np.empty((len(s), len(others)))
        _distance_into(others[None, :, 0] - s[:, None, 0], others[None, :, 1] - s[:, None, 1], r)
        out[c0:c0 + step] = r
    return out


def _extent(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the points (N, 2), column by column: numpy's ``min(0)`` on two columns took 11 ms for 320k points."""
    return (np.array([xy[:, 0].min(), xy[:, 1].min()]), np.array([xy[:, 0].max(), xy[:, 1].max()]))


def grid_shape(others: int) -> tuple[int, int]:
    """Polar grid (bands, angular bins) for ``others`` points around each centre: about one point per cell."""
    bands = int(min(32, max(4, round(math.sqrt(others / 32)))))
    bins = int(min(1024, max(16, 2 ** round(math.log2(max(1.0, others / bands))))))
    return bands, bins


def _line_side(d: np.ndarray, a: np.ndarray, p: np.ndarray) -> np.ndarray:
    """
    Return d x (p - a) (broadcast over leading axes): > 0 left of the line through ``a`` along ``d``, < 0 right.

    One expression for the side table and the sides on demand, so both round alike.
    """
    return d[..., 0] * (p[..., 1] - a[..., 1]) - d[..., 1] * (p[..., 0] - a[..., 0])


def expand_ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of ``range(start, start + length)`` for every range (all lengths > 0)."""
    step = np.ones(int(lengths.sum()), np.int64)
    first = np.cumsum(lengths) - lengths
    step[0] = starts[0]
    step[first[1:]] = starts[1:] - (starts[:-1] + lengths[:-1] - 1)
    return np.cumsum(step)


class _Sweep:
    """One crossing-matrix computation: shared tables, per-chunk work, (centres, others) output buffers."""

    def __init__(self, centres: np.ndarray, others: np.ndarray, segments: np.ndarray, weights: np.ndarray,
                 grid: tuple[int, int] | None = None, dist_dtype=np.float64):
        self.centres, self.others, self.weights = centres, others, weights
        n_c, n_o, n_w = len(centres), len(others), len(segments)
        self.a, self.b = segments[:, :2], segments[:, 2:]
        self.d = self.b - self.a
        self.len2 = (self.d * self.d).sum(1)
        # The side of every other point of every wall's line, (W, O), pays off when many centres share it. For a few
        # centres (a planner moving one beacon: 1 centre, 20k-320k points) it cost up to 10x the sweep itself: then
        # only the pairs the sweep tests exactly get their side (the same arithmetic, so the same result).
        if n_c * LAZY_SIDES_PER_WALL < n_w or n_c <= LAZY_SIDES_CENTRES:
            lo, hi = _extent(others)
            corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
            # The side is affine in the point, so its extremes over the box of the others are at the box's corners
            # (a margin far above rounding keeps a point that rounds to the far side).
            value = _line_side(self.d[:, None], self.a[:, None], corners[None])  # (W, 4)
            tol = 1e-9 * np.sqrt(self.len2) * (np.abs(corners).max() + np.abs(self.a).max(1) + 1.0)
            self.has_pos, self.has_neg = value.max(1) > -tol, value.min(1) < tol
            self.far_side = None
        else:
            side = np.empty((n_w, n_o), np.int8)  # (W, O), in slices of walls: float64 temporaries were ~4x its size
            step = max(1, _CHUNK_PAIRS // max(n_o, 1))
            for w0 in range(0, n_w, step):
                side[w0:w0 + step] = np.sign(_line_side(self.d[w0:w0 + step, None], self.a[w0:w0 + step, None],
                                                        others[None]))
            self.has_pos, self.has_neg = (side > 0).any(1), (side < 0).any(1)
            # far_side[(centre side < 0) * W*O + w*O + o]: is `o` on the other side of wall w than the centre
            self.far_side = np.stack([side < 0, side > 0]).reshape(-1)
        self.nb, self.na = grid if grid is not None else grid_shape(n_o)
        if self.nb * self.na > 65536 or self.nb < 1 or self.na < 1:
            raise ValueError(f"polar grid {self.nb} x {self.na} must have 1..65536 cells")
        (lo_o, hi_o), (lo_c, hi_c) = _extent(others), _extent(centres)
        lo, hi = np.minimum(lo_o, lo_c), np.maximum(hi_o, hi_c)
        reach = float(np.hypot(*(hi - lo)))
        self.inv_band = self.nb / reach if reach > 0 else 1.0
        self.bin_scale = self.na / (2 * math.pi)
        self.uniform = bool(np.all(weights == weights[0]))
        self.dist = np.empty((n_c, n_o), dist_dtype)
        self.count = np.empty((n_c, n_o), np.int16 if n_w < 2 ** 15 else np.int32)
        self.loss = None if self.uniform else np.empty((n_c, n_o))

    def run(self, chunk_pairs: int, workers: int | None) -> None:
        n_c, n_o, n_w = len(self.centres), len(self.others), len(self.a)
        chunk = max(1, chunk_pairs // max(n_o, self.nb * self.na, 8 * n_w))
        starts = range(0, n_c, chunk)
        workers = min(2, torch.get_num_threads()) if workers is None else workers
        if workers <= 1 or len(starts) < 2:
            for c0 in starts:
                self.chunk(c0, min(c0 + chunk, n_c))
            return
        with ThreadPoolExecutor(workers) as pool:  # numpy releases the GIL in the heavy loops
            list(pool.map(lambda c0: self.chunk(c0, min(c0 + chunk, n_c)), starts))

    def chunk(self, c0: int, c1: int) -> None:
        s, o = self.centres[c0:c1], self.others
        n, n_o, n_w, nb, na = c1 - c0, len(o), len(self.a), self.nb, self.na
        ncell = nb * na
        rows = np.arange(n)[:, None]
        # ---- polar binning of the others around each centre, counting sort by (band, bin)
        dx = o[None, :, 0] - s[:, None, 0]
        dy = o[None, :, 1] - s[:, None, 1]
        theta = np.arctan2(dy, dx)
        in_place = self.dist.dtype == np.float64
        r = self.dist[c0:c1] if in_place else np.empty((n, n_o))
        tmp = _distance_into(dx, dy, r)
        if not in_place:
            self.dist[c0:c1] = r
        np.multiply(r, self.inv_band, out=tmp)
        np.minimum(tmp, nb - 1, out=tmp)
        cell = tmp.astype(np.int32) * na
        np.multiply(theta, self.bin_scale, out=tmp)
        tmp += math.pi * self.bin_scale
        np.minimum(tmp, na - 1, out=tmp)
        cell += tmp.astype(np.int32)
        order = np.argsort(cell.astype(np.uint16), axis=1, kind="stable")  # radix sort
        order += rows * n_o
        order = order.reshape(-1)
        flat_cell = (cell + rows * ncell).reshape(-1)
        cell_start = np.zeros((n, ncell + 1), np.int32)
        np.cumsum(np.bincount(flat_cell, minlength=n * ncell).reshape(n, ncell), axis=1, out=cell_start[:, 1:],
                  dtype=np.int32)
        cell_start += rows * n_o
        cell_start = cell_start.reshape(-1)
        # ---- each (centre, wall): side, wedge [lo, hi), radial extent [rmin, rmax]
        sa = self.a[None] - s[:, None]
        sb = self.b[None] - s[:, None]
        ta = np.arctan2(sa[..., 1], sa[..., 0])
        tb = np.arctan2(sb[..., 1], sb[..., 0])
        ccw = np.remainder(tb - ta, 2 * math.pi) < math.pi
        lo = np.where(ccw, ta, tb).reshape(-1)
        hi = np.where(ccw, tb, ta).reshape(-1)
        wrap = hi < lo
        cross = self.d[:, 0] * -sa[..., 1] - self.d[:, 1] * -sa[..., 0]  # d x (s - a)
        side_c = np.sign(cross).astype(np.int8)
        useful = ((side_c > 0) & self.has_neg) | ((side_c < 0) & self.has_pos)  # some point is behind the wall
        t = np.clip(-(sa * self.d).sum(-1) / self.len2, 0.0, 1.0)
        foot = sa + t[..., None] * self.d
        rmin = np.sqrt((foot * foot).sum(-1))
        rmax = np.sqrt(np.maximum((sa * sa).sum(-1), (sb * sb).sum(-1)))
        kmin = np.clip(np.floor(rmin * (1 - _RADIAL_MARGIN) * self.inv_band), 0, nb).astype(np.int64)
        kfull = np.clip(np.floor(rmax * (1 + _RADIAL_MARGIN) * self.inv_band) + 1, 0, nb).astype(np.int64)
        # angular bins [touch_lo, full_lo, full_hi, touch_hi) per wedge piece (a wedge across +-pi has two pieces)
        u_lo = (lo.reshape(n, n_w) + math.pi) * self.bin_scale
        u_hi = (hi.reshape(n, n_w) + math.pi) * self.bin_scale
        wr = wrap.reshape(n, n_w)
        zero = np.zeros_like(u_lo)
        hi_full, hi_touch = np.floor(u_hi - _BIN_MARGIN), np.floor(u_hi + _BIN_MARGIN) + 1
        bins = np.stack([
            np.stack([np.floor(u_lo - _BIN_MARGIN), np.ceil(u_lo + _BIN_MARGIN), np.where(wr, na, hi_full),
                      np.where(wr, na, hi_touch)], -1),
            np.stack([zero, zero, np.where(wr, hi_full, 0), np.where(wr, hi_touch, 0)], -1)], 2)
        bins = np.clip(bins, 0, na).astype(np.int64)  # (n, W, piece, 4)
        # the pieces must not share bins (the exact test covers the whole wedge): on coarse grids, cut the second
        bins[:, :, 1, 1:] = np.minimum(bins[:, :, 1, 1:], bins[:, :, 0, :1])
        thin = bins[..., 1] >= bins[..., 2]  # no bin fully inside: all touched bins are boundary bins
        bins[..., 1] = np.where(thin, bins[..., 3], bins[..., 1])
        bins[..., 2] = np.where(thin, bins[..., 3], bins[..., 2])
        gr, gw, gp = np.nonzero(useful[..., None] & (bins[..., 3] > bins[..., 0]))
        jt0, jf0, jf1, jt1 = (bins[gr, gw, gp, i] for i in range(4))
        g_kmin, g_kfull, g_sw = kmin[gr, gw], kfull[gr, gw], gr * n_w + gw
        # ---- bands [kmin, kfull) ("staircase"): the wall's line is within reach R along directions
        # |theta - theta_n| < arccos(h / R) (h: distance to the line, theta_n: direction of its normal foot)
        nk = np.maximum(np.minimum(g_kfull, nb) - g_kmin, 0)
        sg = np.repeat(np.arange(len(gr)), nk)  # group of each (group, band)
        band = np.arange(len(sg)) - np.repeat(np.cumsum(nk) - nk, nk) + g_kmin[sg]
        sw = g_sw[sg]
        h = np.abs(cross.reshape(-1)[sw]) / np.sqrt(self.len2[gw[sg]])
        sgn = side_c.reshape(-1)[sw]
        normal = np.arctan2(-sgn * self.d[gw[sg], 0], sgn * self.d[gw[sg], 1])  # from the centre towards the line
        centre = (normal + math.pi) * self.bin_scale
        mid = 0.5 * (jt0[sg] + jt1[sg])
        centre += na * np.round((mid - centre) / na)  # the copy of the normal's bin coordinate nearest the piece
        r_in = band * ((1 - _RADIAL_MARGIN) / self.inv_band)
        r_out = np.where(band + 1 < nb, (band + 1) * ((1 + _RADIAL_MARGIN) / self.inv_band), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio_in = np.where(r_in > 0, h * (1 + 1e-12) / r_in, np.inf)
            ratio_out = h * (1 - 1e-12) / r_out
        half_full = np.arccos(np.minimum(ratio_in, 1.0)) * self.bin_scale
        half_touch = np.arccos(np.minimum(ratio_out, 1.0)) * self.bin_scale
        f0 = np.maximum(jf0[sg], np.ceil(centre - half_full + _BIN_MARGIN))
        f1 = np.minimum(jf1[sg], np.floor(centre + half_full - _BIN_MARGIN))
        t0 = np.clip(np.floor(centre - half_touch - _BIN_MARGIN), jt0[sg], jt1[sg])
        t1 = np.where(ratio_out < 1, np.minimum(jt1[sg], np.floor(centre + half_touch + _BIN_MARGIN) + 1), t0)
        t0, t1 = t0.astype(np.int64), np.maximum(t1.astype(np.int64), t0.astype(np.int64))
        has_full = f1 > f0
        f0 = np.where(has_full, f0, t1).astype(np.int64)
        f1 = np.where(has_full, f1, t1).astype(np.int64)
        # ---- full cells: 2-D difference grid (prefix sums along bins, then bands), one gather per pair
        fm = (g_kfull < nb) & (jf1 > jf0)  # bands >= kfull x bins [jf0, jf1)
        base = gr[fm] * ncell + g_kfull[fm] * na
        sub = has_full & (f1 < na)
        nxt = band + 1 < nb
        row_base = gr[sg] * ncell + band * na
        # +1: rectangle start, band-k interval start, its end one band further; -1: the mirror image
        plus = [base + jf0[fm], (row_base + f0)[has_full], (row_base + na + f1)[sub & nxt]]
        minus = [(base + jf1[fm])[jf1[fm] < na], (row_base + f1)[sub], (row_base + na + f0)[has_full & nxt]]
        count = self._prefix_grid(np.concatenate(plus), np.concatenate(minus), None, n)[flat_cell]
        if not self.uniform:
            wg = self.weights[gw]
            wsg = wg[sg]
            pv = np.concatenate([wg[fm], wsg[has_full], wsg[sub & nxt]])
            mv = np.concatenate([wg[fm][jf1[fm] < na], wsg[sub], wsg[has_full & nxt]])
            loss = self._prefix_grid(np.concatenate(plus), np.concatenate(minus), (pv, mv), n)[flat_cell]
        # ---- partial cells: ranges of the counting-sort order, tested exactly
        hit_q, hit_ok, hit_w = [], [], []  # tested pairs, whether each crosses, with what weight
        far_off = (side_c.reshape(-1)[g_sw] < 0) * (n_w * n_o) + (gw - gr) * n_o  # q + far_off: far_side index

        def test(starts, stops, group, behind_for_sure):
            length = stops - starts
            keep = length > 0
            if not keep.any():
                return
            starts, length, group = starts[keep], length[keep], group[keep]
            q = order[expand_ranges(starts, length)]  # row * O + other
            ge = np.repeat(group, length)
            th = theta.reshape(-1)[q]
            gsw = g_sw[ge]
            ok = (th >= lo[gsw]) ^ (th >= hi[gsw]) ^ wrap[gsw]  # lo <= th < hi, or th outside [hi, lo) if wrapped
            if not behind_for_sure:
                if self.far_side is None:
                    w, other = gw[ge], o[q - gr[ge] * n_o]
                    ok &= np.sign(_line_side(self.d[w], self.a[w], other)) * side_c.reshape(-1)[gsw] < 0
                else:
                    ok &= self.far_side[q + far_off[ge]]
            hit_q.append(q)
            hit_ok.append(ok)
            if not self.uniform:
                hit_w.append(ok * self.weights[gw[ge]])

        # bands [kmin, kfull): the touched bins on either side of the full ones
        at = gr[sg] * (ncell + 1) + band * na
        test(np.concatenate([cell_start[at + t0], cell_start[at + f1]]),
             np.concatenate([cell_start[at + f0], cell_start[at + t1]]), np.concatenate([sg, sg]), False)
        # bands >= kfull, boundary bins of the wedge: certainly behind the wall, the wedge test decides
        nk = np.maximum(nb - g_kfull, 0)
        bg = np.repeat(np.arange(len(gr)), nk)
        band = np.arange(len(bg)) - np.repeat(np.cumsum(nk) - nk, nk) + g_kfull[bg]
        at = gr[bg] * (ncell + 1) + band * na
        test(np.concatenate([cell_start[at + jt0[bg]], cell_start[at + jf1[bg]]]),
             np.concatenate([cell_start[at + jf0[bg]], cell_start[at + jt1[bg]]]), np.concatenate([bg, bg]), True)
        if hit_q:
            q = np.concatenate(hit_q)
            count = count + np.bincount(q, weights=np.concatenate(hit_ok), minlength=n * n_o)
            if not self.uniform:
                loss = loss + np.bincount(q, weights=np.concatenate(hit_w), minlength=n * n_o)
        count = count.reshape(n, n_o)
        self.count[c0:c1] = count
        if not self.uniform:
            self.loss[c0:c1] = np.where(count == 0, 0.0, loss.reshape(n, n_o))  # no round-off residue

    def _prefix_grid(self, plus, minus, values, n: int) -> np.ndarray:
        """Per centre (band, bin) grid: +value at ``plus``, -value at ``minus``, prefix sums along bins then bands."""
        nb, na = self.nb, self.na
        grid = np.zeros(n * nb * na, np.int32 if values is None else np.float64)
        np.add.at(grid, plus, 1 if values is None else values[0])
        np.add.at(grid, minus, -1 if values is None else -values[1])
        grid = grid.reshape(n, nb, na)
        np.cumsum(grid, axis=2, out=grid)
        np.cumsum(grid, axis=1, out=grid)
        return grid.reshape(-1)


def segment_box_tree(segments) -> shapely.STRtree:
    """Build a shapely STRtree of the bounding boxes of ``segments`` (W, 4), for :func:`segments_cross_walls`."""
    seg = np.asarray(segments, dtype=float).reshape(-1, 4)
    lo, hi = np.minimum(seg[:, :2], seg[:, 2:]), np.maximum(seg[:, :2], seg[:, 2:])
    return shapely.STRtree(shapely.box(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]))


class SegmentGrid:
    """
    Segments binned into square cells of side ``cell``, for the short paths of a particle filter.

    Segments binned into square cells of side ``cell``: each segment is listed in every cell whose square, grown
    by ``cell`` / 2 on every side, meets the segment's bounding box. A path shorter than ``cell`` / 2 per axis lies
    inside its start's grown cell, so the segments it can cross are all listed there (a conservative test: the exact
    one follows). For a particle filter's short moves that is a few candidates per path, found with array indexing
    (no geometry objects per path, which shapely's boxes needed: 1.1 ms of a 2000-particle step on 1291 walls).
    """

    def __init__(self, segments, cell: float):
        seg = np.asarray(segments, dtype=float).reshape(-1, 4)
        self.segments = seg
        self.cell = float(cell)
        lo, hi = np.minimum(seg[:, :2], seg[:, 2:]), np.maximum(seg[:, :2], seg[:, 2:])
        self.origin = lo.min(0) - self.cell if len(seg) else np.zeros(2)
        top = hi.max(0) + self.cell if len(seg) else np.ones(2)
        self.shape = tuple(int(v) for v in np.ceil((top - self.origin) / self.cell) + 1)
        first = np.floor((lo - 0.5 * self.cell - self.origin) / self.cell).astype(np.int64)
        last = np.floor((hi + 0.5 * self.cell - self.origin) / self.cell).astype(np.int64)
        first = np.clip(first, 0, np.array(self.shape) - 1)
        last = np.clip(last, 0, np.array(self.shape) - 1)
        span = last - first + 1
        counts = span[:, 0] * span[:, 1]
        wall = np.repeat(np.arange(len(seg)), counts)
        k = expand_ranges(np.zeros(len(seg), np.int64), counts) if len(seg) else np.zeros(0, np.int64)
        ix = first[wall, 0] + k // span[wall, 1]
        iy = first[wall, 1] + k % span[wall, 1]
        key = ix * self.shape[1] + iy
        order = np.argsort(key, kind="stable")
        self.walls = wall[order]
        self.starts = np.searchsorted(key[order], np.arange(self.shape[0] * self.shape[1] + 1))

    def candidates(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return the (path index, segment index) pairs to test for the short paths p -> q, and the long paths.

        The long paths are the indices of the paths too long (or starting outside the grid) for this index.
        """
        cell = np.floor((p - self.origin) / self.cell).astype(np.int64)
        short = (np.abs(q - p).max(1) <= 0.5 * self.cell) & (cell >= 0).all(1) & (cell[:, 0] < self.shape[0]) \
            & (cell[:, 1] < self.shape[1])
        paths = np.flatnonzero(short)
        key = cell[paths, 0] * self.shape[1] + cell[paths, 1]
        begin, counts = self.starts[key], self.starts[key + 1] - self.starts[key]
        listed = counts > 0
        begin, counts, paths = begin[listed], counts[listed], paths[listed]
        wall = self.walls[expand_ranges(begin, counts)] if len(paths) else np.zeros(0, np.int64)
        return np.repeat(paths, counts), wall, np.flatnonzero(~short)

    @cached_property
    def tree(self) -> shapely.STRtree:
        """Return the STRtree of :func:`segment_box_tree` that the paths too long for the grid are tested with."""
        return segment_box_tree(self.segments)


def segments_cross_walls(starts, ends, segments, index: "shapely.STRtree | SegmentGrid | None" = None
                         ) -> np.ndarray:
    """
    For paired paths ``starts[i] -> ends[i]`` (N, 2), whether each crosses any of ``segments`` (W, 4).

    Used for motion: a step that would pass through a wall is rejected. Same crossing rule as
    :func:`crossing_matrix`. Small problems test every pair (N*W); large ones first pair each path only with the
    segments that can meet it: from ``index``, a :class:`SegmentGrid` of these segments (short paths; longer ones go to
    its STRtree) or an STRtree of their bounding boxes (:func:`segment_box_tree`, built here if not given), so short
    steps (a particle filter's motion between readings) cost about N + W instead of N*W. A 1291-wall floor: building
    the tree took 1.7 ms of a 2000-particle step, so a filter passes its plan's index (``FloorPlan.segment_grid``).
    """
    p = np.asarray(starts, dtype=float).reshape(-1, 2)
    q = np.asarray(ends, dtype=float).reshape(-1, 2)
    seg = np.asarray(segments, dtype=float).reshape(-1, 4)
    if len(seg) == 0 or len(p) == 0:
        return np.zeros(len(p), dtype=bool)
    if len(p) * len(seg) <= _BRUTE_PAIRS:
        return _pairs_cross(p[:, None, :], q[:, None, :], seg[None, :, :2], seg[None, :, 2:]).any(axis=1)
    out = np.zeros(len(p), dtype=bool)
    rest = np.arange(len(p))
    if isinstance(index, SegmentGrid):
        path, wall, rest = index.candidates(p, q)
        if len(path):
            hit = _pairs_cross(p[path], q[path], seg[wall, :2], seg[wall, 2:])
            out[path[hit]] = True
        if len(rest) == 0:
            return out
        index = index.tree
    tree = segment_box_tree(seg) if index is None else index
    pr, qr = p[rest], q[rest]
    plo, phi = np.minimum(pr, qr), np.maximum(pr, qr)
    path, wall = tree.query(shapely.box(plo[:, 0], plo[:, 1], phi[:, 0], phi[:, 1]))
    if len(path):
        hit = _pairs_cross(pr[path], qr[path], seg[wall, :2], seg[wall, 2:])
        out[rest[path[hit]]] = True
    return out


_BRUTE_PAIRS = 20_000  # path x segment pairs below which the plain all-pairs test is faster than a tree


def _pairs_cross(p, q, a, b) -> np.ndarray:
    """Element-wise (broadcast): does path p -> q cross segment a -> b (strictly, the rule of crossing_matrix)."""
    def cross(o, u, v):
        return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])

    d1 = np.sign(cross(a, b, p))
    d2 = np.sign(cross(a, b, q))
    d3 = np.sign(cross(p, q, a))
    d4 = np.sign(cross(p, q, b))
    return (d1 * d2 < 0) & (d3 * d4 <= 0) & ~((d3 == 0) & (d4 == 0))
