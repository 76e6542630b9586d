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
``sbl``: sequence-based localization (Yedavalli & Krishnamachari; NU-SBL of Deora & Krishnamachari).

The observed RSS vector is reduced to its ranking; the estimate is the centroid of the face whose rank vector is
nearest in Kendall-tau distance (discordant pairs; among equally near faces the largest wins). See
:mod:`beacon_localizer.facemap` for the face map, what is ranked for each propagation model, and the matcher.

On large floors (``locality``) a cell ranks only the beacons that can be heard there, and the faces are stored and
searched by tile (:mod:`beacon_localizer.facemap_tiles`): on 240 x 120 m with 288 beacons an estimate compares
with a few tiles' faces instead of 100k faces of 41k pairs each.

A partial reading ranks its present entries only: it is matched against the faces of those entries alone
(:meth:`FaceMap.subset`, unions of full faces; a subset that comes again and again gets its own map, kept, while a
new one is matched directly on the full map with the same answer, :meth:`FaceMap.match_partial`).

Covariance: the face's own spread (uniform over its cells) plus one calibrated term Sigma_cal, fitted at
construction from ``calibration_samples`` seeded noisy readings at uniformly drawn positions::

    Sigma_cal = psd( mean(e e^T) - mean(Sigma_face) ),   e = true position - matched centroid

so the reported covariance matches the mean squared error on the model's own noise (zero for noise-free data).
Readings with n < K entries get the term fitted on readings with n entries (:class:`PresenceCalibration`).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from beacon_sim.scene import Scene

from .base import Estimate, Estimator, group_rows, presence_mask, register
from .facemap import FaceMap, FaceMapBuilder
from .facemap_tiles import FAR_SIGMAS, TiledFaceMap, build_tiled_face_map
from .grids import PresenceCalibration, box_from_map, check_positive, locality_option, physical_step

# Cells x beacon pairs up to which ``locality: auto`` keeps the dense face map. Measured (2-core EPYC, 0.5 m):
# 60 x 30 m, 18 beacons (1.1M): dense 0.03 ms an estimate, local 0.3; 120 x 60 m, 72 beacons (74M): dense 1.0 ms,
# local 0.55 (heard-only readings: 1.5 against 1.0 ms, RMSE 7.1 against 5.2 m).
DENSE_RANK_PAIRS = 1 << 24
SUBSET_CACHE = 128  # face maps of entry subsets kept
SUBSET_REPEATS = 16  # a subset gets its own face map once it has come this often (a build costs ~10 matches)
SUBSET_ROWS = 16  # ... or this many readings at once


@register("sbl")
class SequenceEstimator(Estimator):
    """
    Sequence-based localization estimator (``sbl``; see the module docstring).

    Options: ``resolution`` (face-map cell size, floor units; default 1/200 of the longer side, at most 0.5 m on
    metre plans), ``box`` ([xmin, ymin, xmax, ymax] in the map frame: ZOOM, map and estimates restricted to it),
    ``calibration_samples`` (0 = none), ``seed``, ``locality`` (``auto``, ``true``, ``false``: faces of the beacons
    that can be heard, stored by tile, :mod:`beacon_localizer.facemap_tiles`; ``auto`` takes them for a
    log_distance profile with a sensitivity floor once the dense codes, cells x beacon pairs, would pass
    ``DENSE_RANK_PAIRS``),
    ``far_sigmas`` (local faces rank the beacons whose mean comes within this many sigma of the floor).
    """

    def __init__(self, scene: Scene, *, resolution: float | None = None, box=None, calibration_samples: int = 500,
                 seed: int = 0, locality="auto", far_sigmas: float = FAR_SIGMAS):
        super().__init__(scene)
        if resolution is None:
            resolution = physical_step(scene.plan, per_side=200)
        self.builder = FaceMapBuilder(scene.plan, scene.model, resolution, box_from_map(scene.plan, box))
        model = scene.model
        usable = model.kind == "log_distance" and getattr(model, "sensitivity_db", None) is not None
        self.tiled: TiledFaceMap | None = None
        k = scene.rss_length
        if locality_option(locality, usable=usable, pairs=self.builder.grid.count * k * (k - 1) // 2,
                           dense_limit=DENSE_RANK_PAIRS,
                           needs="a log_distance profile with a sensitivity_db floor (what is heard is local)"):
            self.tiled = build_tiled_face_map(scene.plan, model, scene.beacons, self.builder.grid,
                                              self.builder.neighbour_pairs,
                                              far_sigmas=check_positive("far_sigmas", far_sigmas))
        self.face_map: FaceMap | TiledFaceMap = self.tiled or self.builder.build(scene.beacons, cache=True)
        self._subsets: OrderedDict[bytes, FaceMap] = OrderedDict()
        self._seen: dict[bytes, int] = {}  # how often each subset came
        samples = check_positive("calibration_samples", calibration_samples, integer=True, allow_zero=True)
        self.calibrations = PresenceCalibration(self._match, scene, samples, int(seed), self.face_map.box)

    @property
    def calibration(self) -> np.ndarray:
        """Return the calibrated term of full readings."""
        return self.calibrations.full

    def subset_map(self, present: np.ndarray) -> FaceMap:
        """Return the face map of the entries ``present`` (K,) alone (cached)."""
        key = np.asarray(present, dtype=bool).tobytes()
        found = self._subsets.get(key)
        if found is None:
            found = self._subsets[key] = self.face_map.subset(present)
            if len(self._subsets) > SUBSET_CACHE:
                self._subsets.popitem(last=False)
        else:
            self._subsets.move_to_end(key)
        return found

    def _match(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        """Return the matched faces' centroids and spreads, without the calibrated term."""
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        if self.tiled is not None:  # presence-aware by itself: an absent beacon's pairs are unknown
            return Estimate(*self.tiled.estimate(rss, mask))
        if mask is None:
            face, _ = self.face_map.match(rss)
            return Estimate(self.face_map.centroids[face].copy(), self.face_map.covariances[face].copy())
        position, covariance = np.empty((len(rss), 2)), np.empty((len(rss), 2, 2))
        groups = [(mask[0], np.zeros(1, dtype=np.int64))] if len(rss) == 1 else group_rows(mask)
        for pattern, rows in groups:
            key = pattern.tobytes()
            self._seen[key] = self._seen.get(key, 0) + 1
            if key in self._subsets or len(rows) >= SUBSET_ROWS or self._seen[key] >= SUBSET_REPEATS:
                faces = self.subset_map(pattern)
                face, _ = faces.match(rss[rows])
                position[rows], covariance[rows] = faces.centroids[face], faces.covariances[face]
            else:  # a subset seen once or twice: the same answer, without building its map
                position[rows], covariance[rows] = self.face_map.match_partial(rss[rows], mask[rows])
        if len(self._seen) > 4 * SUBSET_CACHE:
            self._seen.clear()
        return Estimate(position, covariance)

    def estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        raw = self._match(rss, mask)
        return Estimate(raw.position, raw.covariance + self.calibrations(mask, len(rss)))
