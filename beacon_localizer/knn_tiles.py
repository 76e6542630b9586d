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
Locality for ``knn`` on large floors: fingerprints stored by tile, and an exact k-nearest search by branch and bound.

On a large floor a fingerprint hears a few of its beacons; the others read the "not heard" value f0 exactly (the
sensitivity floor the model's mean is clamped to, or a survey's value for a beacon it never heard). With g = f - f0
and a reading's y = x - f0 on its present entries (mask m; absent entries y = 0), the squared distance over the
present entries is

    d^2(i) = sum_k m_k (y_k - g_ik)^2 = Y + sum_{k listed at i} m_k (g_ik^2 - 2 y_k g_ik),    Y = sum_k m_k y_k^2,

exactly, where a tile (a square of ``tile_points`` survey spacings) lists the beacons with g != 0 at any of its
fingerprints: one small product per tile. Per tile and beacon the range [lo, hi] of g over the tile bounds every
term, (y_k - g_ik)^2 >= dist(y_k, [lo_tk, hi_tk])^2, so

    LB(t) = Y + sum_k m_k (dist(y_k, [lo_tk, hi_tk])^2 - y_k^2)

is at most the distance of every fingerprint of tile t (an unlisted beacon has lo = hi = 0 and adds nothing). Per
reading: the bound of every tile; the exact distances of the best-bounded tiles until they hold k fingerprints, whose
k-th smallest distance is D_k; then those of every other tile with LB(t) <= D_k. No fingerprint of a tile left out
can be nearer than D_k, so the k nearest are the exhaustive search's.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

TILE_POINTS = 16  # survey spacings per tile side (8 m tiles at 0.5 m, as bayes's tiles)
_BUILD_POINTS = 4096  # fingerprints whose features are held at once while building
_BOUND_ENTRIES = 1 << 20  # (reading, heard entry, tile) bound terms materialised at once
_SLACK = 1e-9  # relative slack of the pruning test against rounding of the bound


@dataclass(frozen=True)
class _Tile:
    """One tile: its fingerprints, its listed beacons and their table [g^2; g] (2L, C)."""

    members: np.ndarray  # (C,) survey indices
    beacons: np.ndarray  # (L,) beacons with g != 0 at any member
    table: np.ndarray  # (2L, C)


class TiledFingerprints:
    """
    A fingerprint database stored by tile, with the exact k nearest over present entries (module docstring).

    ``points`` (N, 2) are the fingerprints' positions, ``features_of(indices)`` their features (len, K) in the
    neighbours' domain (called on groups of about ``_BUILD_POINTS`` so that the dense N x K array never exists),
    ``floor`` the "not heard" value f0 and ``spacing`` the survey's spacing (the tiles' size is ``tile_points`` of it).
    """

    def __init__(self, points: np.ndarray, features_of: Callable[[np.ndarray], np.ndarray], floor: float,
                 entries: int, spacing: float, *, tile_points: int = TILE_POINTS):
        self.points = np.asarray(points, dtype=np.float64)
        self.floor = float(floor)
        self.entries = int(entries)
        size = max(float(spacing), 1e-12) * tile_points
        cell = np.floor((self.points - self.points.min(0)) / size).astype(np.int64)
        key = cell[:, 0] * (int(cell[:, 1].max()) + 1) + cell[:, 1]
        order = np.argsort(key, kind="stable")
        _, starts = np.unique(key[order], return_index=True)
        bounds = np.append(starts, len(order))
        self.tiles: list[_Tile] = []
        lo_rows, hi_rows = [], []
        first = 0
        while first < len(starts):
            stop = first + 1
            while stop < len(starts) and bounds[stop + 1] - bounds[first] <= _BUILD_POINTS:
                stop += 1
            idx = order[bounds[first]:bounds[stop]]
            g = np.asarray(features_of(idx), dtype=np.float64) - self.floor
            for t in range(first, stop):
                a, b = bounds[t] - bounds[first], bounds[t + 1] - bounds[first]
                lo, hi = self._add_tile(idx[a:b], g[a:b])
                lo_rows.append(lo)
                hi_rows.append(hi)
            first = stop
        self._lo, self._hi = np.stack(lo_rows), np.stack(hi_rows)  # (T, K)
        # The bound term of an entry at the floor (y = 0): dist(0, [lo, hi])^2.
        self._zero_term = np.maximum(self._lo, 0.0) ** 2 + np.maximum(-self._hi, 0.0) ** 2
        self._sizes = np.array([len(t.members) for t in self.tiles], dtype=np.int64)

    def _add_tile(self, members: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        listed = np.flatnonzero((g != 0.0).any(0))
        gl = g[:, listed]
        self.tiles.append(_Tile(members, listed, np.ascontiguousarray(np.concatenate([gl * gl, gl], 1).T)))
        lo, hi = np.zeros(self.entries), np.zeros(self.entries)
        if len(listed):
            lo[listed], hi[listed] = gl.min(0), gl.max(0)
        return lo, hi

    @property
    def tile_count(self) -> int:
        return len(self.tiles)

    @property
    def stored_pairs(self) -> int:
        """(fingerprint, beacon) values kept: the dense database holds N x K."""
        return int(sum(t.table.size // 2 for t in self.tiles))

    def lower_bounds(self, y: np.ndarray, m: np.ndarray) -> np.ndarray:
        """(B, T): LB(t) of every reading and tile (``y`` readings minus f0, 0 where absent; ``m`` 0/1 presence)."""
        out = (m * y * y).sum(1, keepdims=True) + (m * (y == 0.0)) @ self._zero_term.T
        heard = m * (y != 0.0)
        counts = heard.sum(1).astype(np.int64)
        width = int(counts.max()) if len(counts) else 0
        if width == 0:
            return out
        order = np.argsort(-heard, axis=1, kind="stable")[:, :width]  # heard entries first, padding weighted 0
        valid = np.take_along_axis(heard, order, 1)
        yh = np.take_along_axis(y, order, 1)
        step = max(1, _BOUND_ENTRIES // (width * len(self.tiles)))
        for r in range(0, len(y), step):
            idx, x = order[r:r + step], yh[r:r + step, :, None]  # (b, w), (b, w, 1)
            nearest = np.clip(x, self._lo.T[idx], self._hi.T[idx])  # (b, w, T)
            out[r:r + step] += np.einsum("bw,bwt->bt", valid[r:r + step], (x - nearest) ** 2 - x * x)
        return out

    def _candidates(self, rows: np.ndarray, tiles: np.ndarray, y: np.ndarray, m: np.ndarray, base: np.ndarray,
                    k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact distances of (reading, tile) pairs: each pair's up to k nearest members as (rows, d^2, indices)."""
        out_rows, out_d2, out_idx = [], [], []
        if not len(rows):
            return np.empty(0, np.int64), np.empty(0), np.empty(0, np.int64)
        order = np.argsort(tiles, kind="stable")
        tiles, rows = tiles[order], rows[order]
        uniq, starts = np.unique(tiles, return_index=True)
        my = m * y
        for t, part in zip(uniq.tolist(), np.split(rows, starts[1:])):
            tile = self.tiles[t]
            if len(tile.beacons):
                stacked = np.concatenate([m[part][:, tile.beacons], -2.0 * my[part][:, tile.beacons]], 1)
                d2 = stacked @ tile.table + base[part, None]
            else:
                d2 = np.repeat(base[part, None], len(tile.members), 1)
            if k < d2.shape[1]:
                near = np.argpartition(d2, k - 1, axis=1)[:, :k]
                d2 = np.take_along_axis(d2, near, 1)
            else:
                near = np.broadcast_to(np.arange(d2.shape[1]), d2.shape)
            out_rows.append(np.repeat(part, d2.shape[1]))
            out_d2.append(d2.ravel())
            out_idx.append(tile.members[near].ravel())
        return np.concatenate(out_rows), np.concatenate(out_d2), np.concatenate(out_idx)

    def nearest(self, y: np.ndarray, m: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """
        Return the k smallest squared distances over the present entries (B, k), ascending, and their survey indices.

        ``y`` (B, K): readings minus f0, 0 where absent; ``m`` (B, K): 1.0 where present. Needs k <= N.
        """
        y, m = np.asarray(y, dtype=np.float64), np.asarray(m, dtype=np.float64)
        b = len(y)
        base = (m * y * y).sum(1)
        bound = self.lower_bounds(y, m)
        order = np.argsort(bound, axis=1, kind="stable")
        sizes = self._sizes[order]
        first = (np.cumsum(sizes, 1) - sizes) < k  # the best-bounded tiles until they hold k fingerprints
        r1, c1 = np.nonzero(first)
        t1 = order[r1, c1]
        parts = [self._candidates(r1, t1, y, m, base, k)]
        kth = _top_k(*parts[0], b, k)[0][:, -1]
        done = np.zeros(bound.shape, dtype=bool)
        done[r1, t1] = True
        r2, t2 = np.nonzero((bound <= kth[:, None] + _SLACK * (np.abs(kth[:, None]) + 1.0)) & ~done)
        parts.append(self._candidates(r2, t2, y, m, base, k))
        d2, idx = _top_k(*(np.concatenate(p) for p in zip(*parts)), b, k)
        return np.maximum(d2, 0.0), idx


def _top_k(rows: np.ndarray, d2: np.ndarray, idx: np.ndarray, b: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row (0..b-1, each with at least k candidates) the k smallest d2, ascending, and their indices."""
    order = np.lexsort((idx, d2, rows))
    rows, d2, idx = rows[order], d2[order], idx[order]
    starts = np.searchsorted(rows, np.arange(b))
    take = starts[:, None] + np.arange(k)
    return d2[take], idx[take]
