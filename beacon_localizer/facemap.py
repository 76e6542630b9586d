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
Sequence-based localization face maps (Yedavalli & Krishnamachari; Deora & Krishnamachari, NU-SBL).

Every position v has a *rank vector*: the order of the n mean RSS values it would receive. The floor splits into
*faces*, connected regions sharing a rank vector. With equal transmit powers and no walls the faces are the cells of
the arrangement of the n(n-1)/2 perpendicular bisectors (equal-RSS loci); with unequal powers the loci are Apollonius
circles |v - b_i| / |v - b_j| = 10^((P_i - P_j) / (10 eta)); walls bend them further. The map here is built on a
fine grid (``resolution``), so faces thinner than a cell can be missed.

A rank vector is stored as its pairwise order: bit (i, j), i < j, is 1 when RSS_i > RSS_j, packed into uint64 words.
The Kendall-tau distance between two rankings is the number of discordant pairs, i.e. popcount(code_a XOR code_b).
An observation's tied pairs (readings at the receiver floor, or several channels saturated at the clip value)
carry no order and are masked out of the count.

Partial readings rank only the items present: their faces are the faces of those items alone, each a connected
union of full faces whose rankings agree on the present items (:meth:`FaceMap.subset`: grouping F faces by their
restricted codes and joining adjacent ones of a group, O(F) instead of relabelling the grid). Matching then counts
discordant pairs among the present items only.

What is ranked is one value per RSS entry: beacons for ``log_distance`` (mean dB before the sensitivity floor, the
physical order), channels for ``interference`` (the channel's mean power sum_l I_lc^2 P_l + 2 sigma_z^2 before
clipping; the papers' setting is ``log_distance``, where a channel is a beacon).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import torch

from beacon_sim import path_cache
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import PathFeatures, expand_ranges, path_features, segments_cross_walls
from beacon_sim.propagation import BeaconTensors, PropagationModel

from .grids import Box, PositionGrid, check_box, check_positive, position_grid

_CHUNK_BITS = 1 << 20  # booleans materialised at once while encoding (1 << 24 was 8x slower: 128 MB gathers)
_CHUNK_WORDS = 1 << 18  # uint64 words materialised at once while matching (2x faster than 1 << 22: cache)
MAX_CODE_BYTES = 2 << 30  # a dense face map's codes, faces x beacon pairs bits (240 m x 120 m at 0.5 m: 0.6 GiB)
_SMALL_WORDS = 1 << 16  # (B x W x F) up to which all words are compared at once (per-call overhead dominates)
SMALL_TIES = 48  # tied faces up to which a partial match unites them in plain Python (numpy calls cost more)
FACE_CACHE_TAG = "face-map-1"  # bump when the labelling or the arrays of a FaceMap change
FACE_ARRAYS = ("cell_face", "codes", "counts", "areas", "centroids", "covariances")  # what a cached face map keeps
DENSE_ADJACENCY_FACES = 4096  # faces up to which a map keeps a dense (F, F) adjacency for its ties (16 MB)


def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the n(n-1)/2 pairs (i, j), i < j, in the bit order of the codes."""
    return _pairs(n)[:2]


@lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray, int]:
    i, j = np.triu_indices(n, 1)
    return i, j, max(1, -(-len(i) // 64))


def _pack(bits: np.ndarray, words: int) -> np.ndarray:
    """(N, pairs) bool -> (N, words) uint64, bit k of the code is pair k."""
    pad = words * 64 - bits.shape[1]
    if pad:
        bits = np.concatenate([bits, np.zeros((len(bits), pad), dtype=bool)], 1)
    packed = np.ascontiguousarray(np.packbits(bits, axis=1, bitorder="little"))  # fancy-indexed bits may be F-order
    return packed.view("<u8").reshape(len(bits), words)


def encode_ranking(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Pairwise-order codes of rows of ``values`` (N, n): (order (N, W), known (N, W)) uint64.

    ``order`` bit (i, j) = values_i > values_j; ``known`` bit (i, j) = values_i != values_j (a tie has no order).
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[None]
    i, j, words = _pairs(values.shape[1])
    if len(values) * len(i) <= _CHUNK_BITS:
        vi, vj = values[:, i], values[:, j]
        return _pack(vi > vj, words), _pack(vi != vj, words)
    order = np.empty((len(values), words), dtype=np.uint64)
    known = np.empty_like(order)
    step = max(1, _CHUNK_BITS // max(1, len(i)))
    for s in range(0, len(values), step):
        vi, vj = values[s:s + step, i], values[s:s + step, j]
        order[s:s + step] = _pack(vi > vj, words)
        known[s:s + step] = _pack(vi != vj, words)
    return order, known


def kendall_distance(face_codes: np.ndarray, order: np.ndarray, known: np.ndarray) -> np.ndarray:
    """
    Discordant pairs between every observation (B, W) and every face code (F, W), over known pairs: (B, F).

    One word at a time (XOR, mask, popcount, accumulate): a reduction over the short word axis would cost more than
    the bit operations themselves.
    """
    words_first = np.ascontiguousarray(np.asarray(face_codes).T)  # (W, F)
    return _kendall_words_first(words_first, order, known)


def _kendall_words_first(codes_t: np.ndarray, order: np.ndarray, known: np.ndarray,
                         face_known_t: np.ndarray | None = None) -> np.ndarray:
    """(B, F) discordant pairs of codes (W, F) against observations (B, W), over pairs known to both sides."""
    n_w, n_f = codes_t.shape
    n_b = len(order)
    if n_b * n_w * n_f <= _SMALL_WORDS:
        diff = codes_t[None] ^ order[:, :, None]
        diff &= known[:, :, None]
        if face_known_t is not None:
            diff &= face_known_t[None]
        return np.bitwise_count(diff).sum(1, dtype=np.int32)
    out = np.zeros((n_b, n_f), dtype=np.int32)
    step = max(1, _CHUNK_WORDS // max(1, n_f))
    for s in range(0, n_b, step):
        acc = out[s:s + step]
        for w in range(n_w):
            diff = codes_t[w][None, :] ^ order[s:s + step, w, None]
            diff &= known[s:s + step, w, None]
            if face_known_t is not None:
                diff &= face_known_t[w][None, :]
            acc += np.bitwise_count(diff)
    return out


def ranking_values(model: PropagationModel, features: PathFeatures, beacons: BeaconTensors) -> np.ndarray:
    """
    Return the values whose order defines a face, (P, K).

    They are the mean dB per beacon (log_distance, before the sensitivity floor) or the mean power per channel
    (interference, before clipping).
    """
    if model.kind == "log_distance":
        return model.mean_db(features, beacons).numpy()
    return model.mean(features, beacons).numpy()


class FaceViews:
    """
    What every face map shows of itself, and its faces' unions.

    From its ``grid``, ``cell_face`` (G,), ``counts`` and ``areas`` (F,), ``centroids`` / ``covariances`` and the
    wall-free neighbour ``pairs`` that joined cells into faces.
    """

    grid: PositionGrid
    cell_face: np.ndarray
    counts: np.ndarray
    areas: np.ndarray
    centroids: np.ndarray
    covariances: np.ndarray
    pairs: np.ndarray | None

    @property
    def labels(self) -> np.ndarray:
        """(nx, ny) face id per grid cell, -1 where the cell is not mapped (not free, or outside the box)."""
        return self.grid.dense(self.cell_face, fill=-1)

    @property
    def box(self) -> Box:
        return self.grid.box

    @property
    def resolution(self) -> tuple[float, float]:
        return self.grid.cell

    @property
    def face_count(self) -> int:
        return int(len(self.counts))

    @property
    def max_area(self) -> float:
        return float(self.areas.max())

    @property
    def mean_area(self) -> float:
        return float(self.areas.mean())

    @cached_property
    def face_pairs(self) -> np.ndarray:
        """(E', 2) pairs of adjacent faces (a < b): faces with cells joined by a neighbour pair."""
        return adjacent_faces(self.cell_face, self.pairs)

    @cached_property
    def adjacency(self) -> tuple[np.ndarray, np.ndarray]:
        """Face adjacency as CSR, both directions: (start (F+1,), neighbours), from :attr:`face_pairs`."""
        fp = self.face_pairs
        both = np.concatenate([fp, fp[:, ::-1]])
        both = both[np.lexsort((both[:, 1], both[:, 0]))]
        return np.searchsorted(both[:, 0], np.arange(self.face_count + 1)), both[:, 1]

    @cached_property
    def _dense_adjacency(self) -> np.ndarray | None:
        """(F, F) bool face adjacency where the map is small enough (``DENSE_ADJACENCY_FACES``), else None."""
        if self.face_count > DENSE_ADJACENCY_FACES:
            return None
        out = np.zeros((self.face_count, self.face_count), dtype=bool)
        fp = self.face_pairs
        out[fp[:, 0], fp[:, 1]] = out[fp[:, 1], fp[:, 0]] = True
        return out

    def tie_union(self, cand: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Moments of the largest connected union of faces ``cand`` (ascending) whose ``keys`` (one row each) agree.

        The faces of a partial reading's present items alone are such unions of its nearest full faces (keys: their
        rankings of the present items); ties between unions go to the one holding the lowest face.
        """
        a, b = self._tied_links(cand, keys)
        if len(cand) <= SMALL_TIES:  # a handful (median 9 on square40): plain Python beats a dozen numpy calls
            members = cand[_largest_component(len(cand), a.tolist(), b.tolist(), self.counts[cand].tolist())]
        else:
            comp = tie_components(len(cand), a, b)  # labelled by their smallest member
            sizes = np.bincount(comp, weights=self.counts[cand], minlength=len(cand))
            members = cand[comp == int(np.flatnonzero(sizes == sizes.max())[0])]
        return self.union_moments(members)

    @cached_property
    def _moment_sums(self) -> np.ndarray:
        """(F, 6) per face: n, n x, n y, n xx, n xy, n yy of a uniform position over it, about the box's centre."""
        x0, y0, x1, y1 = self.grid.box
        c = self.centroids - np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1)])
        second = self.covariances + c[:, :, None] * c[:, None, :]
        n = self.counts.astype(np.float64)
        return np.column_stack([n, n[:, None] * c, n * second[:, 0, 0], n * second[:, 0, 1], n * second[:, 1, 1]])

    def union_moments(self, members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Centroid and covariance of a uniform position over the union of faces ``members``.

        Sums of the faces' moments: c = sum n_f c_f / N and Sigma = sum n_f (Sigma_f + c_f c_f^T) / N - c c^T
        (about the box's centre, so that the difference keeps its digits on large floors).
        """
        n, sx, sy, sxx, sxy, syy = self._moment_sums[members].sum(0).tolist()
        cx, cy = sx / n, sy / n
        x0, y0, x1, y1 = self.grid.box
        cov = np.array([[sxx / n - cx * cx, sxy / n - cx * cy], [sxy / n - cx * cy, syy / n - cy * cy]])
        return np.array([cx + 0.5 * (x0 + x1), cy + 0.5 * (y0 + y1)]), cov

    def _tied_links(self, cand: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slot pairs (a, b) of faces of ``cand`` that are adjacent and whose keys agree (either order, or both)."""
        dense = self._dense_adjacency
        if dense is not None:
            link = dense[cand[:, None], cand[None, :]]
            for word in keys.T:  # a few words: cheaper than an (n, n, W) comparison and its reduction
                link &= word[:, None] == word[None, :]
            return np.nonzero(link)
        start, nbr = self.adjacency
        degree = start[cand + 1] - start[cand]
        src = np.repeat(np.arange(len(cand)), degree)
        linked = degree > 0  # expand_ranges takes non-empty ranges
        dst = nbr[expand_ranges(start[cand][linked], degree[linked])] if linked.any() else src
        slot = np.minimum(np.searchsorted(cand, dst), len(cand) - 1)
        joined = (cand[slot] == dst) & (keys[src] == keys[slot]).all(1)
        return src[joined], slot[joined]


@dataclass(frozen=True, eq=False)
class FaceMap(FaceViews):
    """
    Faces of one layout on one grid.

    Faces are numbered by decreasing area (ties: first cell in grid order), so the first of several equally near
    faces in :meth:`match` is the largest.
    """

    grid: PositionGrid
    cell_face: np.ndarray  # (G,) face of each grid point
    codes: np.ndarray  # (F, W) uint64 pairwise-order code of each face
    counts: np.ndarray  # (F,) cells per face
    areas: np.ndarray  # (F,)
    centroids: np.ndarray  # (F, 2)
    covariances: np.ndarray  # (F, 2, 2) of a uniform position over the face (cells + within-cell term)
    items: int  # ranked entries: beacons (log_distance) or channels (interference)
    pairs: np.ndarray | None = None  # (E, 2) the wall-free neighbour pairs that joined cells into faces
    pair_mask: np.ndarray | None = None  # (W,) uint64: the item pairs these faces rank (None: all of them)

    @cached_property
    def _codes_t(self) -> np.ndarray:
        return np.ascontiguousarray(self.codes.T)

    def match(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Return the nearest face to each observation (B, K) in Kendall-tau distance: (face (B,), distance (B,)).

        A map of a subset (:meth:`subset`) compares the pairs of its present items only (the other values are
        ignored).
        """
        order, known = encode_ranking(values)
        if self.pair_mask is not None:
            known &= self.pair_mask[None]
        dist = _kendall_words_first(self._codes_t, order, known)
        face = np.argmin(dist, axis=1)
        return face, dist[np.arange(len(face)), face]

    def match_partial(self, values: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Match every row against the subset map of its own pattern, without building the subset maps.

        Return the answer of ``self.subset(present_b).match(values_b)`` for every row b (its own pattern):
        (centroid (B, 2), covariance (B, 2, 2)) of the matched subset face.

        The nearest subset face's members are exactly the full faces at the smallest masked Kendall distance; of
        those, faces joined by an adjacency whose codes agree on the present pairs form the subset faces, and the
        largest (then the one with the first face) wins, as in :meth:`match`.
        """
        present = np.asarray(present, dtype=bool).reshape(-1, self.items)
        order, known = encode_ranking(values)
        i, j, words = _pairs(self.items)
        pair_masks = _pack(present[:, i] & present[:, j], words)
        dist = _kendall_words_first(self._codes_t, order, known & pair_masks)
        centroids, covariances = np.empty((len(dist), 2)), np.empty((len(dist), 2, 2))
        for b in range(len(dist)):
            cand = np.flatnonzero(dist[b] == dist[b].min())
            if len(cand) == 1:
                centroids[b], covariances[b] = self.centroids[cand[0]], self.covariances[cand[0]]
            else:
                centroids[b], covariances[b] = self.tie_union(cand, self.codes[cand] & pair_masks[b][None])
        return centroids, covariances

    def subset(self, present: np.ndarray) -> "FaceMap":
        """
        Return the face map of the present items alone (``present`` (K,) bool).

        Its faces are the connected unions of this map's faces whose rankings agree on every pair of present items,
        numbered by decreasing area again; their centroids and covariances are those of a uniform position over the
        union.
        """
        present = np.asarray(present, dtype=bool).reshape(self.items)
        if present.all():
            return self
        i, j, words = _pairs(self.items)
        pair_mask = _pack((present[i] & present[j])[None], words)[0]
        codes = self.codes & pair_mask[None]
        _, group = np.unique(codes, axis=0, return_inverse=True)
        group = group.reshape(-1)
        fp = self.face_pairs
        same = fp[group[fp[:, 0]] == group[fp[:, 1]]]
        n = self.face_count
        from scipy.sparse import coo_matrix  # here: a node whose face map came from the cache never imports it
        from scipy.sparse.csgraph import connected_components

        graph = coo_matrix((np.ones(len(same), dtype=np.int8), (same[:, 0], same[:, 1])), shape=(n, n))
        n_sub, comp = connected_components(graph, directed=False)
        counts = np.bincount(comp, weights=self.counts, minlength=n_sub)
        first = np.full(n_sub, n, dtype=np.int64)
        np.minimum.at(first, comp, np.arange(n))  # faces are in decreasing-area order: the first is the largest
        rank = np.lexsort((first, -counts))
        relabel = np.empty(n_sub, dtype=np.int64)
        relabel[rank] = np.arange(n_sub)
        comp = relabel[comp]
        counts, first = counts[rank], first[rank]
        weights = self.counts.astype(np.float64)
        centroids = np.stack([np.bincount(comp, weights=weights * self.centroids[:, k], minlength=n_sub)
                              for k in range(2)], 1) / counts[:, None]
        cell = self.grid.cell_covariance
        d = self.centroids - centroids[comp]
        spread = self.covariances - cell + d[:, :, None] * d[:, None, :]  # about the union's centroid
        cov = np.stack([np.bincount(comp, weights=weights * spread[:, a, b], minlength=n_sub)
                        for a in range(2) for b in range(2)], 1).reshape(n_sub, 2, 2) / counts[:, None, None]
        return FaceMap(grid=self.grid, cell_face=comp[self.cell_face], codes=codes[first],
                       counts=counts.astype(np.int64), areas=counts * self.grid.cell_area, centroids=centroids,
                       covariances=cov + cell, items=self.items, pairs=self.pairs, pair_mask=pair_mask)


class FaceMapBuilder:
    """
    Builds face maps of changing layouts on one grid, reusing what does not depend on the beacons.

    The grid, its wall-free neighbour pairs and (LRU, up to ``cache_mb``) the path features of every beacon site
    seen so far are kept, so a rebuild after a power change costs one mean evaluation plus the labelling, and after
    moving a few beacons also their path features.
    """

    def __init__(self, plan: FloorPlan, model: PropagationModel, resolution: float, box: Box | None = None, *,
                 cache_mb: float = 256.0):
        self.plan = plan
        self.model = model
        self.grid = position_grid(plan, check_positive("resolution", resolution), check_box(plan, box))
        pairs = self.grid.neighbour_pairs(diagonal=True)
        pts = self.grid.points
        blocked = segments_cross_walls(pts[pairs[:, 0]], pts[pairs[:, 1]], plan.segments, plan.segment_grid)
        self._pairs = pairs[~blocked]
        self._columns: OrderedDict[tuple[float, float], tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self._max_columns = max(8, int(cache_mb * 2 ** 20 / (24 * self.grid.count)))
        self._last: tuple[list, PathFeatures] | None = None

    @property
    def neighbour_pairs(self) -> np.ndarray:
        """(E, 2) grid point pairs that are 8-neighbours not separated by a wall: what joins cells into faces."""
        return self._pairs

    def features(self, positions: np.ndarray) -> PathFeatures:
        """Path features from every grid point to ``positions`` (L, 2), from the cache where possible."""
        keys = [(float(x), float(y)) for x, y in np.asarray(positions, dtype=np.float64).reshape(-1, 2)]
        if self._last is not None and self._last[0] == keys:  # a power-only change
            return self._last[1]
        missing = list(dict.fromkeys(k for k in keys if k not in self._columns))
        if missing:
            f = path_features(self.plan, self.grid.points, np.array(missing), dtype=torch.float64)
            for c, key in enumerate(missing):
                self._columns[key] = (f.distance[:, c].numpy(), f.walls[:, c].numpy(), f.wall_loss[:, c].numpy())
        cols = []
        for key in keys:
            self._columns.move_to_end(key)
            cols.append(self._columns[key])
        while len(self._columns) > max(self._max_columns, len(keys)):
            self._columns.popitem(last=False)
        features = PathFeatures(*(torch.from_numpy(np.stack([c[k] for c in cols], 1)) for k in range(3)),
                                points=torch.from_numpy(np.asarray(self.grid.points, dtype=np.float64)))
        self._last = (keys, features)
        return features

    def build(self, beacons: BeaconTensors, *, cache: bool = False) -> FaceMap:
        """
        Return the face map of ``beacons``.

        With ``cache`` (an estimator's one build, not a planner's thousands), the labelled faces are kept on disk
        (:mod:`beacon_sim.path_cache`) keyed by the ranking values, the grid and its links, everything they depend
        on: a node restarted on the same building and layout reads them back instead of labelling the grid again.
        """
        beacons = beacons.to(device="cpu", dtype=torch.float64)
        values = ranking_values(self.model, self.features(beacons.positions.numpy()), beacons)
        key = path_cache.key_of(values, self.grid.points, self._pairs, tag=FACE_CACHE_TAG) if cache else None
        stored = path_cache.load(key) if key is not None else None
        if stored is not None and set(stored) == set(FACE_ARRAYS):
            return FaceMap(grid=self.grid, items=values.shape[1], pairs=self._pairs, **stored)
        faces = faces_from_values(self.grid, self._pairs, values)
        if key is not None:
            path_cache.store(key, {name: getattr(faces, name) for name in FACE_ARRAYS})
        return faces


def adjacent_faces(cell_face: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(E', 2) pairs of adjacent faces (a < b): faces with cells joined by a neighbour pair of ``pairs``."""
    a, b = cell_face[pairs[:, 0]], cell_face[pairs[:, 1]]
    cut = a != b
    both = np.stack([np.minimum(a[cut], b[cut]), np.maximum(a[cut], b[cut])], 1)
    return np.unique(both, axis=0) if len(both) else np.zeros((0, 2), dtype=np.int64)


def _largest_component(n: int, a: list[int], b: list[int], counts: list[int]) -> list[int]:
    """
    Members (ascending) of the component of largest total ``counts`` among n nodes joined by edges (a, b).

    Ties go to the component holding the smallest node. A union-find in plain Python, for a handful of nodes.
    """
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in zip(a, b):
        ri, rj = root(i), root(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)  # a component's root is its smallest node
    roots = [root(i) for i in range(n)]
    sizes: dict[int, int] = {}
    for r, c in zip(roots, counts):
        sizes[r] = sizes.get(r, 0) + c
    best = max(sizes.values())
    chosen = min(r for r, size in sizes.items() if size == best)
    return [i for i, r in enumerate(roots) if r == chosen]


def tie_components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """
    Label the connected components of n nodes joined by edges (a, b).

    Each node is labelled by its component's smallest node (label propagation with pointer jumping: a few rounds for
    the handful of faces a partial match ties).
    """
    label = np.arange(n)
    if not len(a):
        return label
    while True:
        new = label.copy()
        np.minimum.at(new, a, label[b])
        np.minimum.at(new, b, label[a])
        new = new[new]
        if np.array_equal(new, label):
            return label
        label = new


def faces_from_values(grid: PositionGrid, pairs: np.ndarray, values: np.ndarray) -> FaceMap:
    """
    Label the faces: grid points joined by a (wall-free) neighbour pair with equal rank vectors share a face.

    A cell's rank vector is its stable descending argsort (an exact tie ranks the lower index first), and a face's
    code is the pairwise order of that ranking; only the F face codes are bit-encoded, not every cell.
    """
    n_items = values.shape[1]
    ranking = np.argsort(-values, axis=1, kind="stable").astype(np.int16 if n_items < 2 ** 15 else np.int32)
    rows = np.ascontiguousarray(ranking).view(np.dtype((np.void, ranking.itemsize * n_items))).ravel()
    _, rank_id = np.unique(rows, return_inverse=True)
    faces = label_faces(grid, pairs, rank_id.ravel())
    i, j, words = _pairs(n_items)
    n_faces = len(faces.first)
    if n_faces * words * 8 > MAX_CODE_BYTES:
        raise ConfigError("option", "locality", f"a dense face map of {n_faces:,} faces x {len(i):,} beacon pairs "
                                                f"needs {n_faces * words * 8 / 2 ** 30:.1f} GiB of codes, over the "
                                                f"budget of {MAX_CODE_BYTES / 2 ** 30:g} GiB (locality auto or true "
                                                "ranks only the beacons that can be heard; or a coarser grid_step)")
    first = ranking[faces.first]
    position = np.empty_like(first)  # place of each item in each face's ranking
    np.put_along_axis(position, first, np.arange(n_items, dtype=position.dtype)[None], axis=1)
    codes = np.empty((n_faces, words), dtype=np.uint64)
    step = max(1, _CHUNK_BITS // max(1, len(i)))  # the (faces, pairs) booleans a chunk at a time
    for s in range(0, n_faces, step):
        codes[s:s + step] = _pack(position[s:s + step, i] < position[s:s + step, j], words)
    return FaceMap(grid=grid, cell_face=faces.cell_face, codes=codes, counts=faces.counts,
                   areas=faces.counts * grid.cell_area, centroids=faces.centroids, covariances=faces.covariances,
                   items=n_items, pairs=pairs)


@dataclass(frozen=True)
class Faces:
    """Connected faces of a grid labelling, numbered by decreasing size (ties: first cell in grid order)."""

    cell_face: np.ndarray  # (G,) face of each grid point
    first: np.ndarray  # (F,) first grid point of each face
    counts: np.ndarray  # (F,) cells per face
    centroids: np.ndarray  # (F, 2)
    covariances: np.ndarray  # (F, 2, 2) of a uniform position over the face's cells (within-cell term included)


def label_faces(grid: PositionGrid, pairs: np.ndarray, rank_id: np.ndarray) -> Faces:
    """
    Join grid points into faces: points linked by a (wall-free) neighbour pair with the same ``rank_id`` (G,).

    Each face gets the centroid and covariance of a uniform position over its cells.
    """
    same = pairs[rank_id[pairs[:, 0]] == rank_id[pairs[:, 1]]]
    n = grid.count
    from scipy.sparse import coo_matrix  # here: scipy.sparse.csgraph is 0.25-0.4 s of a node's start
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(same), dtype=np.int8), (same[:, 0], same[:, 1])), shape=(n, n))
    n_faces, comp = connected_components(graph, directed=False)
    counts = np.bincount(comp, minlength=n_faces)
    first = np.full(n_faces, n, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n))
    rank = np.lexsort((first, -counts))  # by decreasing size, then by first cell
    relabel = np.empty(n_faces, dtype=np.int64)
    relabel[rank] = np.arange(n_faces)
    cell_face = relabel[comp]
    counts = counts[rank]
    pts = grid.points
    sums = np.stack([np.bincount(cell_face, weights=pts[:, k], minlength=n_faces) for k in range(2)], 1)
    centroids = sums / counts[:, None]
    d = pts - centroids[cell_face]
    second = np.stack([np.bincount(cell_face, weights=d[:, a] * d[:, b], minlength=n_faces)
                       for a, b in ((0, 0), (0, 1), (1, 1))], 1) / counts[:, None]
    cov = np.empty((n_faces, 2, 2))
    cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1] = second[:, 0], second[:, 1], second[:, 1], second[:, 2]
    cov += grid.cell_covariance
    return Faces(cell_face, first[rank], counts, centroids, cov)


def build_face_map(plan: FloorPlan, model: PropagationModel, beacons: BeaconTensors, resolution: float,
                   box: Box | None = None) -> FaceMap:
    """Make the face map of ``beacons`` on a grid of cell size ``resolution`` over ``box`` (ZOOM) or the whole floor."""
    return FaceMapBuilder(plan, model, resolution, box).build(beacons)
