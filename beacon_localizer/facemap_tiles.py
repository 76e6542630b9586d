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
Locality for ``sbl`` face maps on large floors: faces of the beacons that can be heard, stored by tile.

The dense face map (:mod:`beacon_localizer.facemap`) ranks every beacon everywhere: on a 240 m x 120 m floor with
288 beacons every cell ranks 288 values, most of them far below the receiver floor, so nearly every cell is its own
face, a code holds 41,328 pairs, and an estimate compares with every face (21.6-25.5 ms and 4.6 GB at 1.2 m cells).
The order of two beacons that nobody can hear there says nothing. Here a cell ranks only its *near* beacons, those
whose mean reaches mu_far = f - m sigma (f the sensitivity floor, m = ``far_sigmas``; a far beacon is heard with
probability below Phi(-m)), and every far beacon is tied below every near one: the ranking is a top-k list.

**Distance** (discordant pairs, Kendall tau for top-k lists with Fagin et al.'s penalty p = 1/2). For an observation
with present entries P (heard: above the floor), a pair (i, j) of present entries with o_i != o_j counts

* 1 if both are near in the face and ranked the other way, or one is near (so ranked above the far one) and the
  observation has the far one above it;
* 1/2 if both are far in the face and at least one is heard: the face cannot order them, and 1/2 is the expected
  discordance of an unknown order (a heard beacon far in a face also loses against the face's near beacons below it;
  two heard far beacons count even when their readings tie, so that counts of far beacons give these terms);
* 0 if both are far and neither is heard (at the floor, tied: what far beacons give).

Where every beacon is near everywhere (small floors) this is exactly the dense map's distance, and its faces are the
dense faces. Distances are kept doubled, as integers.

**Storage by tile.** Faces are labelled on the whole grid (a face never breaks at a tile edge) and each belongs to
the tile of its first cell (``tile`` x ``tile`` cells). A tile lists U_t, the beacons near in any of its faces, and
codes its faces over U_t's pairs only (order and known bits); pairs with a beacon outside U_t take closed forms:
near i against outside j is discordant exactly when o_j > o_i, so a face's count is its near set dotted with a
per-reading vector, and the 1/2 terms need only the counts of heard and unheard beacons far in the face.

**Branch and bound.** Two lower bounds of every face's distance in a tile: a quick one from beacon counts (a heard
beacon outside U_t against each unheard beacon near in every face, and the 1/2 terms of the beacons outside U_t),
and where that one leaves the tile in the running, a pair bound that adds the pairs all the tile's faces rank
against the reading (an agreement matrix per tile: +1 / -1 where every face ranks a above / below b). Each reading
first takes the tile of least quick bound, then tiles in order of bound until the bound passes the best distance
found; ties go to the largest face (the lowest face number, as in the dense map), so the answer is the exhaustive
search's. A partial reading's answer is, as in the dense map, the largest connected union
of its nearest faces that rank its present beacons alike.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import path_features
from beacon_sim.propagation import BeaconTensors, PropagationModel

from .facemap import FaceViews, _kendall_words_first, _pack, _pairs, encode_ranking, label_faces, ranking_values
from .grids import PositionGrid

FAR_SIGMAS = 3.0  # a far beacon is heard with probability below Phi(-3) = 0.13 %
TILE_CELLS = 16  # cells per tile side (8 m at 0.5 m)
_FEATURE_CHUNK = 4096  # cells whose values to all beacons are held at once while labelling


@dataclass(frozen=True)
class _FaceTile:
    """The faces of one tile, coded over the pairs of its listed beacons ``items`` (U_t, ascending)."""

    faces: np.ndarray  # (F_t,) global face numbers, ascending
    items: np.ndarray  # (U_t,) beacons near in any of these faces
    order_t: np.ndarray  # (W_t, F_t) uint64: bit (a, b) = item a ranked above item b
    known_t: np.ndarray  # (W_t, F_t) uint64: bit (a, b) = at least one of a, b near
    near: np.ndarray  # (F_t, U_t) float32: 1 where the item is near in the face


def count_greater(values: np.ndarray) -> np.ndarray:
    """(B, n) -> (B, n) int: per row, how many entries are strictly greater than each entry (-inf: absent)."""
    order = np.argsort(values, axis=1, kind="stable")
    s = np.take_along_axis(values, order, 1)
    n = values.shape[1]
    idx = np.broadcast_to(np.arange(n), s.shape)
    last = np.where(np.concatenate([s[:, 1:] != s[:, :-1], np.ones((len(s), 1), dtype=bool)], 1), idx, n)
    last = np.minimum.accumulate(last[:, ::-1], axis=1)[:, ::-1]  # last index of each run of equal values
    out = np.empty_like(order)
    np.put_along_axis(out, order, n - 1 - last, 1)
    return out


def _far_pairs(heard: np.ndarray, unheard: np.ndarray) -> np.ndarray:
    """Doubled 1/2 terms: pairs of present beacons far in a face of which at least one is heard."""
    return heard * unheard + heard * (heard - 1) // 2


def _lex_argmin(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Per row, the column of least ``first``, ties broken by least ``second`` (then the lowest column)."""
    low = first == first.min(1, keepdims=True)
    return np.argmin(np.where(low, second, np.inf), axis=1)


class TiledFaceMap(FaceViews):
    """
    The face map of one layout on one grid, with local rankings stored by tile (see the module docstring).

    ``values_of(points)`` gives the ranking values (P, K) of points (mean dB before the floor); ``floor`` is the
    sensitivity floor, ``sigma`` the shadowing. Faces are numbered by decreasing area like :class:`FaceMap`.
    """

    def __init__(self, grid: PositionGrid, pairs: np.ndarray, values_of, items: int, floor: float, sigma: float, *,
                 far_sigmas: float = FAR_SIGMAS, tile: int = TILE_CELLS):
        self.grid = grid
        self.items = int(items)
        self.floor = float(floor)
        self.mu_far = self.floor - float(far_sigmas) * float(sigma)
        self.pairs = pairs
        rank_id, sequences = self._rank_cells(values_of)
        faces = label_faces(grid, pairs, rank_id)
        self.cell_face, self.counts = faces.cell_face, faces.counts
        self.centroids, self.covariances = faces.centroids, faces.covariances
        self.areas = self.counts * grid.cell_area
        face_seq = [sequences[i] for i in rank_id[faces.first]]  # near beacons of each face, strongest first
        self._seq_start = np.concatenate([[0], np.cumsum([len(q) for q in face_seq])]).astype(np.int64)
        self._seq_items = (np.concatenate(face_seq) if face_seq else np.zeros(0)).astype(np.int32)
        ty = -(-grid.shape[1] // tile)
        face_tile = (grid.cell_index[faces.first, 0] // tile) * ty + grid.cell_index[faces.first, 1] // tile
        n = self.items
        tiles = np.unique(face_tile)
        coded = [self._code_tile(members, [face_seq[f] for f in members])
                 for members in (np.flatnonzero(face_tile == t) for t in tiles)]  # members ascend
        self.tiles = [tile_ for tile_, _ in coded]
        self._min_face = np.array([tile_.faces[0] for tile_ in self.tiles])
        width = max(len(tile_.items) for tile_ in self.tiles)
        self._local = np.full((len(tiles), n), -1, dtype=np.int64)  # (T, K) each beacon's place in that list
        self._outside = np.ones((len(tiles), n), dtype=np.float32)  # (T, K) 1: beacon far in every face of the tile
        self._sure = np.zeros((len(tiles), n), dtype=np.float32)  # (T, K) 1: beacon near in every face of the tile
        self._above = np.zeros((len(tiles), width, width), dtype=np.float32)  # [t, i, j]: all faces rank i above j
        for k, (tile_, above) in enumerate(coded):
            u = len(tile_.items)
            self._local[k, tile_.items] = np.arange(u)
            self._outside[k, tile_.items] = 0
            self._sure[k, tile_.items] = tile_.near.all(0)
            self._above[k, :u, :u] = above
        self._column_sums = self._above.sum(1)  # (T, U) [t, j]: listed items that all faces rank above j

    # ---- building ------------------------------------------------------------------------------------------------
    def _rank_cells(self, values_of) -> tuple[np.ndarray, list[np.ndarray]]:
        """Each cell's top-k ranking as an id (G,), and the near beacons of each id, strongest first."""
        ids: dict[bytes, int] = {}
        sequences: list[np.ndarray] = []
        rank_id = np.empty(self.grid.count, dtype=np.int64)
        dtype = np.int16 if self.items < 2 ** 15 else np.int32
        for s in range(0, self.grid.count, _FEATURE_CHUNK):
            values = values_of(self.grid.points[s:s + _FEATURE_CHUNK])
            near = values >= self.mu_far
            ranking = np.argsort(np.where(near, -values, np.inf), axis=1, kind="stable").astype(dtype)
            counts = near.sum(1)
            width = int(counts.max()) if len(counts) else 0
            # Far entries (and their order) are blanked: cells with the same near ranking get the same row.
            if width:
                rows = np.where(np.arange(width)[None] < counts[:, None], ranking[:, :width], -1).astype(dtype)
                rows = np.ascontiguousarray(rows).view(np.dtype((np.void, rows.itemsize * width)))[:, 0]
            else:  # nothing near anywhere in the chunk
                rows = np.zeros(len(values), dtype="V1")
            unique, inverse = np.unique(rows, return_inverse=True)
            local = np.empty(len(unique), dtype=np.int64)
            for u, row in enumerate(unique):
                seq = np.frombuffer(row.tobytes(), dtype=dtype) if width else np.zeros(0, dtype=dtype)
                seq = seq[seq >= 0]
                key = seq.tobytes()  # unpadded: the same ranking whatever the chunk's width
                found = ids.get(key)
                if found is None:
                    found = ids[key] = len(sequences)
                    sequences.append(seq.astype(np.int64))
                local[u] = found
            rank_id[s:s + _FEATURE_CHUNK] = local[inverse.reshape(-1)]
        return rank_id, sequences

    def _code_tile(self, members: np.ndarray, seqs: list[np.ndarray]) -> tuple[_FaceTile, np.ndarray]:
        """One tile's codes over its listed beacons, and (U_t, U_t) where all its faces rank one above another."""
        items = np.unique(np.concatenate(seqs)) if seqs else np.zeros(0, dtype=np.int64)
        u = len(items)
        local = np.full(self.items, -1, dtype=np.int64)
        local[items] = np.arange(u)
        place = np.full((len(members), u), np.iinfo(np.int64).max, dtype=np.int64)  # far: after every near item
        for f, seq in enumerate(seqs):
            place[f, local[seq]] = np.arange(len(seq))
        near = place < np.iinfo(np.int64).max
        a, b, words = _pairs(u)
        order = place[:, a] < place[:, b]
        known = near[:, a] | near[:, b]
        agree = known.all(0) & (order.all(0) | ~order.any(0))  # known to every face, ordered alike
        above = np.zeros((u, u), dtype=bool)  # [i, j]: every face ranks item i above item j
        first = order[0, agree]
        above[a[agree][first], b[agree][first]] = True
        above[b[agree][~first], a[agree][~first]] = True
        return _FaceTile(members, items, np.ascontiguousarray(_pack(order, words).T),
                         np.ascontiguousarray(_pack(known, words).T), near.astype(np.float32)), above

    @property
    def tile_count(self) -> int:
        return len(self.tiles)

    @property
    def nbytes(self) -> int:
        per_tile = sum(t.order_t.nbytes + t.known_t.nbytes + t.near.nbytes + 8 * (len(t.faces) + len(t.items))
                       for t in self.tiles)
        return int(per_tile + self.cell_face.nbytes + 2 * self._outside.nbytes + self._local.nbytes
                   + self._above.nbytes + self._column_sums.nbytes)

    # ---- matching ------------------------------------------------------------------------------------------------
    def _prepare(self, values: np.ndarray, present: np.ndarray | None):
        values = np.asarray(values, dtype=np.float64).reshape(-1, self.items)
        present = np.isfinite(values) if present is None else np.asarray(present, bool).reshape(values.shape)
        present = present & np.isfinite(values)
        filled = np.where(present, values, -np.inf)
        heard = present & (filled > self.floor)
        return filled, present, heard

    def pair_terms(self, values: np.ndarray, present: np.ndarray, heard: np.ndarray,
                   tiles: np.ndarray) -> np.ndarray:
        """
        (len(tiles),) what one reading's pairs add to its quick bounds (:meth:`quick_bounds`) in ``tiles``, doubled.

        A pair (a, b) with o_a > o_b costs 1 where all faces of a tile rank it the other way: both listed and
        agreed, or b near in every face and a far in all; and 1/2 where both are far in all (with a heard, as
        o_a > o_b). The quick bound holds the terms of a heard beacon far in all faces against an unheard one; these
        are the rest: the pairs of heard beacons and, for heard against unheard, sums over the agreement matrices.
        """
        tiles = np.asarray(tiles)
        h = np.flatnonzero(heard)
        if not len(h):
            return np.zeros(len(tiles), dtype=np.int64)
        t = tiles[:, None]
        local = self._local[t, h[None]]  # (C, H) each heard beacon's place in a tile's list, -1: not listed
        listed = local >= 0
        slot = np.maximum(local, 0)
        # agree[c, i, j] = 1: every face of tile c ranks heard beacon i above heard beacon j (both listed). One gather
        # serves the heard pairs and, for a full reading, the heard-against-unheard sums below.
        both = listed[:, :, None] & listed[:, None, :]
        agree = self._above[t[:, :, None], slot[:, :, None], slot[:, None, :]] * both
        above = (values[h][:, None] > values[h][None, :]).astype(np.float32)  # [a, b]: o_a > o_b
        # Heard pairs against the reading: ranked b above a by every face, or a far in all faces and b sure near.
        terms = (agree * above.T[None]).sum((1, 2)) + (((~listed).astype(np.float32) @ above)
                                                       * self._sure[t, h[None]]).sum(1)
        unheard = present & ~heard
        if unheard.any():
            # Heard a against unheard b: sum of [every face ranks b above a], over the unheard b directly or (a full
            # reading: most of a list unheard) as the column sums less the heard and absent b, the fewer.
            u_idx, absent = np.flatnonzero(unheard), np.flatnonzero(~present)
            direct = len(u_idx) <= len(h) + len(absent)
            others = u_idx if direct else absent
            cross = np.zeros(len(tiles), dtype=np.float32)
            if len(others):
                lb = self._local[t, others[None]]  # (C, B)
                picked = self._above[t[:, :, None], np.maximum(lb, 0)[:, :, None], slot[:, None, :]]
                cross = (picked * ((lb >= 0)[:, :, None] & listed[:, None, :])).sum((1, 2))
            if not direct:
                cross = (self._column_sums[t, slot] * listed).sum(1) - agree.sum((1, 2)) - cross
            terms = terms + cross
        return 2 * np.rint(terms).astype(np.int64)

    def distances(self, t: int, filled: np.ndarray, present: np.ndarray, heard: np.ndarray,
                  greater: np.ndarray) -> np.ndarray:
        """
        (B, F_t) doubled distances of readings to tile ``t``'s faces.

        Inputs from :meth:`_prepare`, and ``greater`` = count_greater(filled).
        """
        tile = self.tiles[t]
        vals, pres = filled[:, tile.items], present[:, tile.items]
        a, b, words = _pairs(len(tile.items))
        order, known = encode_ranking(np.where(pres, vals, 0.0))
        if not pres.all():
            known &= _pack(pres[:, a] & pres[:, b], words)
        inside = _kendall_words_first(tile.order_t, order, known, tile.known_t).astype(np.int64)
        # Listed item i against a beacon j outside the list: discordant when o_j > o_i (both present).
        cross = ((greater[:, tile.items] - count_greater(vals)) * pres).astype(np.float32)
        inside += np.rint(cross @ tile.near.T).astype(np.int64)
        heard_l = heard[:, tile.items]
        h_far = heard.sum(1)[:, None] - np.rint(heard_l.astype(np.float32) @ tile.near.T).astype(np.int64)
        u_far = (present & ~heard).sum(1)[:, None] - np.rint((pres & ~heard_l).astype(np.float32)
                                                             @ tile.near.T).astype(np.int64)
        return 2 * inside + _far_pairs(h_far, u_far)

    def bounds(self, filled: np.ndarray, present: np.ndarray, heard: np.ndarray) -> np.ndarray:
        """(B, T) doubled lower bounds of every tile's face distances: the quick bounds plus the pair terms."""
        every = np.arange(self.tile_count)
        return self.quick_bounds(present, heard) + np.stack(
            [self.pair_terms(filled[r], present[r], heard[r], every) for r in range(len(filled))])

    def quick_bounds(self, present: np.ndarray, heard: np.ndarray) -> np.ndarray:
        """
        (B, T) doubled lower bounds from beacon counts alone (three small products, no pair codes).

        A heard beacon far in every face of a tile is discordant with each beacon near in every face that reads at
        the floor, and a pair of beacons far in every face with one of them heard costs 1/2.
        """
        h_out = np.rint(heard.astype(np.float32) @ self._outside.T).astype(np.int64)
        unheard = (present & ~heard).astype(np.float32)
        u_out = np.rint(unheard @ self._outside.T).astype(np.int64)
        unheard_sure = np.rint(unheard @ self._sure.T).astype(np.int64)
        return 2 * h_out * unheard_sure + _far_pairs(h_out, u_out)

    def match(self, values: np.ndarray, present: np.ndarray | None = None, *,
              exhaustive: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """
        Return the nearest face of each observation (B, K): (face (B,), doubled distance (B,)).

        ``present`` (B, K) marks the entries read (default: the finite ones). Ties go to the lowest face number
        (the largest face). ``exhaustive`` searches every tile (for tests of the bound).
        """
        best, best_face, _ = self._search(*self._prepare(values, present), exhaustive=exhaustive, ties=False)
        return best_face, best

    def _search(self, filled, present, heard, *, exhaustive: bool, ties: bool):
        """
        Branch and bound over tiles: (best doubled distance (B,), its lowest face (B,), tied faces or None).

        Each row first takes its tile of least quick bound (the one where most of its heard beacons are sure to be
        near: its likely tile); where the quick bound then leaves a tile in the running, the pair terms are added,
        and tiles are searched in order of bound while it can still hold the answer. With ``ties`` every face at
        the best distance is collected (a list of arrays per row), so every tile whose bound reaches the best is
        searched. ``exhaustive`` compares every face.
        """
        n_b, n_t = len(filled), self.tile_count
        greater = count_greater(filled)
        best = np.full(n_b, np.iinfo(np.int64).max, dtype=np.int64)
        best_face = np.full(n_b, self.face_count, dtype=np.int64)
        tied: list[list[np.ndarray]] | None = [[] for _ in range(n_b)] if ties else None

        def worth(bound, rows, t):
            """Whether tile t can still hold a row's answer (or, with ties, one of its tied faces)."""
            if ties:
                return bound <= best[rows]
            return (bound < best[rows]) | ((bound == best[rows]) & (self._min_face[t] < best_face[rows]))

        def visit(t: int, rows: np.ndarray):
            d = self.distances(t, filled[rows], present[rows], heard[rows], greater[rows])
            k = np.argmin(d, axis=1)  # faces ascend: the first minimum is the lowest number
            dist, face = d[np.arange(len(rows)), k], self.tiles[t].faces[k]
            if tied is not None:
                for row, r in enumerate(rows.tolist()):
                    if dist[row] < best[r]:
                        tied[r] = []
                    if dist[row] <= best[r]:
                        tied[r].append(self.tiles[t].faces[d[row] == dist[row]])
            better = (dist < best[rows]) | ((dist == best[rows]) & (face < best_face[rows]))
            best[rows[better]], best_face[rows[better]] = dist[better], face[better]

        if exhaustive:
            for t in range(n_t):
                visit(t, np.arange(n_b))
            return best, best_face, tied
        quick = self.quick_bounds(present, heard)
        seed = _lex_argmin(quick, -(heard.astype(np.float32) @ self._sure.T))
        for t in np.unique(seed).tolist():
            visit(t, np.flatnonzero(seed == t))
        big = np.iinfo(np.int64).max
        quick[np.arange(n_b), seed] = big
        every = np.arange(n_b)
        bounds = np.full((n_b, n_t), big, dtype=np.int64)
        live = worth(quick, every[:, None], np.arange(n_t)[None])
        for r in range(n_b):  # the pair terms where the quick bound leaves a tile in the running
            tiles = np.flatnonzero(live[r])
            if len(tiles):
                bounds[r, tiles] = quick[r, tiles] + self.pair_terms(filled[r], present[r], heard[r], tiles)
        if n_b == 1:  # one reading (a node's): tiles by bound, up to the first that cannot hold the answer
            for t in np.argsort(bounds[0], kind="stable").tolist():
                if bounds[0, t] > best[0] or bounds[0, t] == big:
                    break
                if worth(bounds[:, t], every, t)[0]:
                    visit(t, every)
            return best, best_face, tied
        tiles = np.flatnonzero((bounds < big).any(0))
        for t in tiles[np.argsort(bounds[:, tiles].min(0), kind="stable")].tolist():  # likeliest first
            rows = np.flatnonzero(worth(bounds[:, t], every, t) & (bounds[:, t] < big))
            if len(rows):
                visit(t, rows)
        return best, best_face, tied

    def _restricted(self, cand: np.ndarray, present: np.ndarray) -> np.ndarray:
        """Keys of faces ``cand``: each one's ranking of the present beacons (its near ones, strongest first)."""
        rows = []
        for face in cand.tolist():
            seq = self._seq_items[self._seq_start[face]:self._seq_start[face + 1]]
            rows.append(seq[present[seq]])
        keys = np.full((len(rows), max(len(r) for r in rows) + 1), -1, dtype=np.int32)  # -1 pads, never an item
        for k, row in enumerate(rows):
            keys[k, :len(row)] = row
        return keys

    def estimate(self, values: np.ndarray, present: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """
        (centroid (B, 2), covariance (B, 2, 2)) of each observation's face.

        Full readings take the nearest face; a partial reading the face of its present beacons alone: the largest
        connected union of the nearest faces that rank its present beacons alike (:meth:`tie_union`).
        """
        filled, present, heard = self._prepare(values, present)
        if present.all():
            _, face, _ = self._search(filled, present, heard, exhaustive=False, ties=False)
            return self.centroids[face].copy(), self.covariances[face].copy()
        _, face, tied = self._search(filled, present, heard, exhaustive=False, ties=True)
        centroids, covariances = self.centroids[face].copy(), self.covariances[face].copy()
        for b, found in enumerate(tied):
            cand = np.unique(np.concatenate(found))
            if len(cand) > 1:
                centroids[b], covariances[b] = self.tie_union(cand, self._restricted(cand, present[b]))
        return centroids, covariances


def build_tiled_face_map(plan: FloorPlan, model: PropagationModel, beacons: BeaconTensors, grid: PositionGrid,
                         pairs: np.ndarray, *, far_sigmas: float = FAR_SIGMAS, tile: int = TILE_CELLS) -> TiledFaceMap:
    """Make the tiled face map of ``beacons`` (log_distance with a sensitivity floor) on ``grid``."""
    beacons = beacons.to(device="cpu", dtype=torch.float64)
    positions = beacons.positions.numpy()

    def values_of(points: np.ndarray) -> np.ndarray:
        return ranking_values(model, path_features(plan, points, positions, dtype=torch.float64, cache=True),
                              beacons)

    return TiledFaceMap(grid, pairs, values_of, beacons.positions.shape[0], model.sensitivity_db, model.sigma_db,
                        far_sigmas=far_sigmas, tile=tile)
