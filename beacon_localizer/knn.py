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
``knn``: fingerprint k-nearest-neighbours over a survey database.

The database is either generated from the propagation model on a survey grid (the mean reading, or a seeded number
of noisy readings per point) or read from a survey file (:func:`load_survey`). Readings are compared in the log-power
domain, where shadowing is additive: dB as they are for ``log_distance``, 10 log10(s) for ``interference`` powers
(floored at 1 % of the noise power 2 sigma_z^2). The estimate is the mean (or inverse-distance weighted mean) of
the k nearest fingerprints' positions (scipy cKDTree); the covariance is their weighted spread plus the survey
spacing's uniform-cell term plus a term calibrated on the model's own noise at construction
(:func:`~beacon_localizer.grids.calibration_covariance`; the neighbours' spread alone says nothing about noise).

Partial readings: the distance runs over the present entries only, normalised by their count,
d = sqrt(sum_{k present} (x_k - f_k)^2 / n), by brute force over the database in matrix products
(d^2 n = m . f^2 - 2 (m x) . f + m . x^2 with the presence mask m: no tree per subset to build, so a subset seen once
costs about what a full reading does), and in a tree over the present dimensions for a subset that keeps coming;
the calibrated term is the one fitted on readings with n entries (:class:`PresenceCalibration`).

Large floors (``locality``): where most fingerprint entries read one "not heard" value, the database is stored by tile
and searched by an exact branch and bound (:mod:`~beacon_localizer.knn_tiles`), full and partial readings alike.

Survey files:

* ``format: beacon_localization/survey`` (YAML): ``points: [[x, y], ...]`` and, optionally, ``rss: [[...], ...]``
  (one row per point, the entries of the ``rss`` topic) and ``labels: [name, ...]``. Without ``rss`` the readings
  are generated from the model at the points.
* ``format: beacon_localization/survey_plan`` (YAML, the APEC planner's output): its per-region survey spots, one
  fingerprint per spot, readings generated from the model (:func:`beacon_localizer.survey_plan.load_survey_plan`).
* ``.npz`` with arrays ``points`` (N, 2) and ``rss`` (N, K) (and optionally ``labels``): measured fingerprints.
* ``format: beacon_localization/survey_histogram`` (YAML, what ``beacon calibrate`` also reads): per point and
  beacon a histogram of readings; the fingerprint is each histogram's mean (a beacon never heard at a point: the
  lowest bin). Its ``beacons`` list names the columns, which are matched to the layout's beacon ids.
"""
from __future__ import annotations

import io
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_bytes, atomic_write_text, dump_yaml, read_npz, read_yaml
from beacon_sim.scene import Scene
from beacon_sim.validate import Fields, number_array

from .base import Estimate, Estimator, group_rows, presence_mask, register
from .grids import PresenceCalibration, check_positive, locality_option, physical_step, position_grid
from .knn_tiles import TiledFingerprints
from .survey_plan import survey_plan_from_dict

_CHUNK = 1 << 22  # (readings x fingerprints) distances materialised at once
SUBSET_TREES = 128  # search trees of subsets kept
SUBSET_REPEATS = 16  # a subset gets its own tree once it has come this often (a build costs ~10 queries)

SURVEY_FORMAT = "beacon_localization/survey"
SURVEY_PLAN_FORMAT = "beacon_localization/survey_plan"
HISTOGRAM_FORMAT = "beacon_localization/survey_histogram"
MAX_HISTOGRAM_VALUES = 20_000_000  # points x beacons x bins a histogram survey may hold


@dataclass(frozen=True)
class Survey:
    """Fingerprint positions (N, 2), their readings (N, K) or None (to be generated), optional labels."""

    points: np.ndarray
    rss: np.ndarray | None = None
    labels: tuple[str, ...] | None = None
    source: str = ""
    beacons: tuple[str, ...] | None = None  # the beacon id of each rss column (None: layout order)

    def in_plan_frame(self, plan) -> "Survey":
        """Return the survey with its points moved from the map frame (as files give them) into ``plan``'s frame."""
        return replace(self, points=plan.from_map(self.points)) if any(plan.origin) else self

    def in_layout_order(self, beacon_ids: tuple[str, ...]) -> "Survey":
        """Return the fingerprints with columns in layout order (named columns only; every layout beacon needed)."""
        if self.beacons is None or self.rss is None or tuple(self.beacons) == tuple(beacon_ids):
            return self
        index = {b: i for i, b in enumerate(self.beacons)}
        missing = [b for b in beacon_ids if b not in index]
        if missing:
            raise ConfigError(self.source, "beacons", f"the survey has no readings of layout beacon(s) "
                              f"{', '.join(missing[:4])}")
        rss = self.rss[:, [index[b] for b in beacon_ids]]
        return Survey(self.points, rss, self.labels, self.source, tuple(beacon_ids))


def load_survey(path: str | Path) -> Survey:
    """Read a survey file (YAML survey, APEC survey plan or NPZ). Bad files raise :class:`ConfigError`."""
    path = Path(path)
    src = str(path)
    if path.suffix.lower() == ".npz":
        arrays = read_npz(path)
        if "points" not in arrays:
            raise ConfigError(src, "points", "missing array")
        points = number_array(arrays["points"].tolist(), src, "points", (None, 2))
        rss = number_array(arrays["rss"].tolist(), src, "rss", (len(points), None)) if "rss" in arrays else None
        labels = tuple(str(v) for v in arrays["labels"]) if "labels" in arrays else None
        return _checked(Survey(points, rss, labels, src))
    return survey_from_dict(read_yaml(path), src)


def survey_from_dict(data: object, source: str) -> Survey:
    f = Fields(data, source)
    fmt = f.string("format", SURVEY_FORMAT)
    if fmt == SURVEY_PLAN_FORMAT:
        plan = survey_plan_from_dict(data, source)
        return _checked(Survey(plan.points, None, tuple(plan.labels()), source))
    if fmt == HISTOGRAM_FORMAT:
        hist = histogram_survey_from_dict(data, source)
        return _checked(Survey(hist.points, hist.means(), None, source, hist.beacons))
    if fmt != SURVEY_FORMAT:
        raise f.error("format", f"expected {SURVEY_FORMAT!r} or {SURVEY_PLAN_FORMAT!r}, got {fmt!r}")
    f.unknown_keys(["format", "floorplan", "floorplan_hash", "propagation", "layout", "points", "rss", "labels",
                    "beacons", "metadata"])
    points = number_array(f.raw("points"), source, "points", (None, 2))
    rss = number_array(f.raw("rss"), source, "rss", (len(points), None)) if f.has("rss") else None
    beacons = None
    if f.has("beacons"):  # the beacon id of each rss column (as calibration reads the same file)
        raw = f.sequence("beacons")
        if rss is None or len(raw) != rss.shape[1] or not all(isinstance(v, str) for v in raw):
            raise f.error("beacons", f"expected one beacon id per rss column ({0 if rss is None else rss.shape[1]})")
        beacons = tuple(raw)
    labels = None
    if f.has("labels"):
        raw = f.sequence("labels")
        if len(raw) != len(points) or not all(isinstance(v, str) for v in raw):
            raise f.error("labels", f"expected {len(points)} strings, one per point")
        labels = tuple(raw)
    return _checked(Survey(points, rss, labels, source, beacons))


@dataclass(frozen=True)
class HistogramSurvey:
    """
    A histogram survey (``format: beacon_localization/survey_histogram``).

    At each surveyed point, for each beacon column, the shares of the scans whose reading fell in each RSS bin.
    Shares sum to at most 1 per point and beacon:
    the rest of the scans did not hear that beacon. ``counts`` is how many scans the shares stand for (1 if not
    given). The one reader of the format (knn takes the means, calibration the full histograms).
    """

    points: np.ndarray  # (N, 2)
    heights: np.ndarray  # (N,) receiver height of each point; NaN where the survey gives none
    beacons: tuple[str, ...] | None  # the beacon id of each column (None: layout order)
    bins: np.ndarray  # (B,) bin values (dBm)
    shares: np.ndarray  # (N, K, B)
    counts: np.ndarray  # (N, K)
    source: str = ""

    def means(self) -> np.ndarray:
        """
        Return the mean reading of each point and beacon over the scans that heard it, (N, K).

        Where none did, it is the lowest bin (as weak as the survey could see).
        """
        total = self.shares.sum(-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(total > 0, (self.shares * self.bins).sum(-1) / np.where(total > 0, total, 1.0),
                            self.bins.min())


def survey_points(f: Fields, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Read a survey's ``points`` as (N, 2) positions and (N,) receiver heights (NaN where a point gives only x, y)."""
    raw = f.raw("points")
    if not isinstance(raw, list) or not raw:
        raise f.error("points", "expected a non-empty list of [x, y] or [x, y, z]")
    width = len(raw[0]) if isinstance(raw[0], list) else 0
    if width not in (2, 3):
        raise f.error("points", "expected [x, y] or [x, y, z] per point")
    pts = number_array(raw, source, "points", (None, width))
    return pts[:, :2], pts[:, 2] if width == 3 else np.full(len(pts), np.nan)


def histogram_survey_from_dict(data: object, source: str) -> HistogramSurvey:
    """Parse and check a histogram survey mapping (YAML, or an NPZ's arrays as lists); ConfigError names the field."""
    f = Fields(data, source)
    f.unknown_keys(["format", "points", "beacons", "bins", "histograms", "counts", "metadata"])
    points, heights = survey_points(f, source)
    bins = number_array(f.raw("bins"), source, "bins", (None,))
    n, b = len(points), len(bins)
    rows = f.raw("histograms")
    if not isinstance(rows, list) or len(rows) != n or not isinstance(rows[0], list):
        raise f.error("histograms", f"expected {n} rows (one per point) of per-beacon histograms")
    k = len(rows[0])
    if n * k * b > MAX_HISTOGRAM_VALUES:  # before the values are read into an array
        raise f.error("histograms", f"{n} x {k} x {b} values exceed the budget of {MAX_HISTOGRAM_VALUES:,}")
    shares = number_array(rows, source, "histograms", (n, k, b))
    if (shares < 0).any() or (shares.sum(-1) > 1 + 1e-3).any():
        raise f.error("histograms", "each histogram holds shares in [0, 1] that sum to at most 1")
    total = shares.sum(-1, keepdims=True)
    shares = np.where(total > 1, shares / np.where(total > 1, total, 1), shares)  # rounding of written shares
    beacons = None
    if f.has("beacons"):
        names = f.sequence("beacons")
        if len(names) != k or not all(isinstance(v, str) for v in names):
            raise f.error("beacons", f"expected {k} beacon ids, one per histogram column")
        beacons = tuple(names)
    counts = number_array(f.raw("counts"), source, "counts", (n, k)) if f.has("counts") else np.ones((n, k))
    if (counts < 0).any():
        raise f.error("counts", "scan counts must be non-negative")
    return HistogramSurvey(points, heights, beacons, bins, shares, counts, source)


def _checked(survey: Survey) -> Survey:
    if len(survey.points) == 0:
        raise ConfigError(survey.source, "points", "the survey has no fingerprints")
    if survey.labels is not None and len(survey.labels) != len(survey.points):
        raise ConfigError(survey.source, "labels", f"expected {len(survey.points)} labels, got {len(survey.labels)}")
    return survey


def save_survey(path: str | Path, survey: Survey) -> None:
    """Write a survey atomically: ``.npz`` (arrays) or YAML (``format: beacon_localization/survey``)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        buf = io.BytesIO()
        arrays = {"points": survey.points}
        if survey.rss is not None:
            arrays["rss"] = survey.rss
        if survey.labels is not None:
            arrays["labels"] = np.array(survey.labels, dtype=str)
        np.savez(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())
        return
    out: dict = {"format": SURVEY_FORMAT, "points": np.asarray(survey.points, float).tolist()}
    if survey.rss is not None:
        out["rss"] = np.asarray(survey.rss, float).tolist()
    if survey.labels is not None:
        out["labels"] = list(survey.labels)
    atomic_write_text(path, dump_yaml(out))


def fingerprint_features(scene: Scene, rss: np.ndarray) -> np.ndarray:
    """Read in the log-power domain the neighbours are searched in, (B, K)."""
    rss = np.asarray(rss, dtype=np.float64)
    model = scene.model
    if model.kind == "log_distance":
        return rss
    floor = 0.02 * model.noise_var if model.noise_var > 0 else 1e-30
    return 10.0 * np.log10(np.maximum(rss, floor))


@register("knn")
class FingerprintEstimator(Estimator):
    """
    Fingerprint k-nearest-neighbours over a survey database (method ``knn``).

    Options: ``k`` (neighbours), ``survey`` (file; default: a model-generated grid), ``survey_step`` (grid
    spacing, default 1/100 of the longer side, at most 0.5 m on metre plans), ``samples_per_point`` (0 = the mean
    reading, else that many seeded noisy readings per point, also for survey files without readings), ``weighted``
    (inverse-distance weights), ``calibration_samples`` (noisy model readings fitting the calibrated covariance term,
    0 = none), ``locality`` (auto: fingerprints by tile with an exact branch and bound,
    :mod:`~beacon_localizer.knn_tiles`, past ``DENSE_PAIRS`` fingerprint x beacon values where most of them read
    "not heard"), ``seed``.
    """

    def __init__(self, scene: Scene, *, k: int = 4, survey: str | Path | Survey | None = None,
                 survey_step: float | None = None, samples_per_point: int = 0, weighted: bool = False,
                 calibration_samples: int = 500, locality: str | bool = "auto", seed: int = 0):
        super().__init__(scene)
        self.k = check_positive("k", k, integer=True)
        samples = check_positive("samples_per_point", samples_per_point, integer=True, allow_zero=True)
        self.weighted = bool(weighted)
        if survey is None:
            step = check_positive("survey_step", survey_step or physical_step(scene.plan))
            grid = position_grid(scene.plan, step)
            db = Survey(grid.points, source="model grid")
            self.cell_covariance = grid.cell_covariance
            spacing = float(np.mean(grid.cell))
        else:
            # A survey file is in the map frame; a Survey object is already in the plan frame.
            db = survey if isinstance(survey, Survey) else load_survey(survey).in_plan_frame(scene.plan)
            if scene.profile.kind == "log_distance":
                db = db.in_layout_order(scene.layout.beacon_ids)
            spacing = survey_spacing(db.points)
            self.cell_covariance = np.eye(2) * spacing * spacing / 12.0
        if db.rss is not None and db.rss.shape[1] != self.input_length:
            raise ConfigError(db.source, "rss", f"fingerprints have {db.rss.shape[1]} entries, the layout needs "
                                                f"{self.input_length}")
        if db.rss is None and samples:
            db = self._repeated(db, samples)
        if self.k > len(db.points):
            raise ConfigError("option", "k", f"k = {self.k} exceeds the {len(db.points)} fingerprints")
        features = None if db.rss is None else fingerprint_features(scene, db.rss)
        floor = self._not_heard(features)
        self.tiled = None
        if locality_option(locality, usable=floor is not None, pairs=len(db.points) * self.input_length,
                           needs="fingerprints that mostly read one 'not heard' value (a log_distance profile with "
                                 "a sensitivity floor, or such a survey)"):
            self.tiled = TiledFingerprints(db.points, self._features_of(db, features, samples, int(seed)), floor,
                                           self.input_length, spacing)
        else:
            if features is None:
                db = Survey(db.points, self._generate(db.points, samples, int(seed)), db.labels, db.source)
                features = fingerprint_features(scene, db.rss)
            self._features = features
            self.tree = cKDTree(features)
            # [f^2; f] (2K, N): a partial reading's distances are one product with [m, -2 m x] (two cost 2x).
            self._stacked = np.ascontiguousarray(np.concatenate([features ** 2, features], 1).T)
            self._trees: OrderedDict[bytes, cKDTree] = OrderedDict()
            self._seen: dict[bytes, int] = {}
        self.survey = db  # fingerprints generated by tile are not kept whole: ``rss`` stays None there
        samples = check_positive("calibration_samples", calibration_samples, integer=True, allow_zero=True)
        self.calibrations = PresenceCalibration(self._estimate, scene, samples, int(seed) + 1)

    @property
    def calibration(self) -> np.ndarray:
        """Return the calibrated term of full readings."""
        return self.calibrations.full

    @staticmethod
    def _repeated(db: Survey, samples: int) -> Survey:
        """Repeat the survey's points ``samples`` times each (one noisy fingerprint each, generated later)."""
        labels = tuple(np.repeat(np.array(db.labels, dtype=object), samples)) if db.labels is not None else None
        return Survey(np.repeat(db.points, samples, axis=0), None, labels, db.source)

    def _generate(self, points: np.ndarray, samples: int, seed: int) -> np.ndarray:
        """Model fingerprints at ``points``: the mean reading, or one seeded noisy reading each (``samples`` > 0)."""
        if samples == 0:
            return self.scene.mean_rss(points)
        return self.scene.sample_rss(points, torch.Generator().manual_seed(seed))

    def _not_heard(self, features: np.ndarray | None) -> float | None:
        """
        Return the feature value f0 of a beacon not heard, where most fingerprint entries take it; else None.

        Model fingerprints: the log_distance sensitivity floor (means and draws are clamped to it). A survey's: its
        smallest value, if at least half of its entries read it.
        """
        if features is None:
            model = self.scene.model
            floor = getattr(model, "sensitivity_db", None) if model.kind == "log_distance" else None
            return None if floor is None else float(floor)
        low = float(features.min())
        return low if (features == low).mean() >= 0.5 else None

    def _features_of(self, db: Survey, features: np.ndarray | None, samples: int, seed: int):
        """Return the features of fingerprints by index, for the tiled database (model ones generated when asked)."""
        if features is not None:
            return lambda idx: features[idx]
        generator = torch.Generator().manual_seed(seed)  # one seeded stream over the tiles, in the tiles' order

        def generate(idx: np.ndarray) -> np.ndarray:
            points = db.points[idx]
            rss = self.scene.mean_rss(points) if samples == 0 else self.scene.sample_rss(points, generator)
            return fingerprint_features(self.scene, rss)
        return generate

    def neighbours(self, rss: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """
        Return the feature distances and survey indices of the k nearest fingerprints, each (B, k).

        The distances run over the present entries, normalised by their count.
        """
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        if self.tiled is not None:
            m = np.ones(rss.shape) if mask is None else mask.astype(np.float64)
            y = np.where(m > 0, fingerprint_features(self.scene, np.where(m > 0, rss, 0.0)) - self.tiled.floor, 0.0)
            d2, idx = self.tiled.nearest(y, m, self.k)
            return np.sqrt(d2 / np.maximum(m.sum(1, keepdims=True), 1.0)), idx
        if mask is None:
            dist, idx = self.tree.query(fingerprint_features(self.scene, rss), k=self.k)
            return dist.reshape(len(idx), -1) / np.sqrt(self.input_length), idx.reshape(len(idx), -1)
        x = np.where(mask, fingerprint_features(self.scene, np.where(mask, rss, 0.0)), 0.0)
        dist, idx = np.empty((len(rss), self.k)), np.empty((len(rss), self.k), dtype=np.int64)
        brute = np.ones(len(rss), dtype=bool)
        for pattern, rows in ([(mask[0], np.zeros(1, dtype=np.int64))] if len(rss) == 1 else group_rows(mask)):
            tree = self._subset_tree(pattern)
            if tree is not None:
                d, i = tree.query(x[rows][:, pattern], k=self.k)
                dist[rows], idx[rows] = d.reshape(len(rows), -1) / np.sqrt(pattern.sum()), i.reshape(len(rows), -1)
                brute[rows] = False
        if brute.any():
            rows = np.flatnonzero(brute)
            dist[rows], idx[rows] = self._brute_force(x[rows], mask[rows])
        return dist, idx

    def _subset_tree(self, pattern: np.ndarray) -> cKDTree | None:
        """Return the tree over the dimensions ``pattern`` once that subset has come SUBSET_REPEATS times, else None."""
        key = pattern.tobytes()
        tree = self._trees.get(key)
        if tree is not None:
            self._trees.move_to_end(key)
            return tree
        self._seen[key] = self._seen.get(key, 0) + 1
        if self._seen[key] < SUBSET_REPEATS:
            if len(self._seen) > 16 * SUBSET_TREES:
                self._seen.clear()
            return None
        tree = self._trees[key] = cKDTree(self._features[:, pattern])
        if len(self._trees) > SUBSET_TREES:
            self._trees.popitem(last=False)
        return tree

    def _brute_force(self, x: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact k nearest over the present dimensions by matrix products: (distances, indices), each (B, k)."""
        m = mask.astype(np.float64)
        dist, idx = np.empty((len(x), self.k)), np.empty((len(x), self.k), dtype=np.int64)
        step = max(1, _CHUNK // max(1, len(self._features)))
        for s in range(0, len(x), step):
            ms, xs = m[s:s + step], x[s:s + step]
            d2 = np.concatenate([ms, -2.0 * ms * xs], 1) @ self._stacked + (xs * xs).sum(1, keepdims=True)
            near = np.argpartition(d2, self.k - 1, axis=1)[:, :self.k] if self.k < d2.shape[1] else \
                np.broadcast_to(np.arange(d2.shape[1]), d2.shape).copy()
            part = np.take_along_axis(d2, near, 1)
            order = np.argsort(part, axis=1, kind="stable")
            idx[s:s + step] = np.take_along_axis(near, order, 1)
            count = np.maximum(ms.sum(1)[:, None], 1.0)  # a reading with nothing present: distances 0, not NaN
            dist[s:s + step] = np.sqrt(np.maximum(np.take_along_axis(part, order, 1), 0.0) / count)
        return dist, idx

    def estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        raw = self._estimate(rss, mask)
        return Estimate(raw.position, raw.covariance + self.calibrations(mask, len(rss)))

    def _estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        """Neighbours' mean and spread plus the survey cell term, without the calibrated term."""
        dist, idx = self.neighbours(rss, mask)
        if self.weighted:
            w = 1.0 / np.maximum(dist, 1e-9 * (1.0 + dist.max(1, keepdims=True)))
        else:
            w = np.ones_like(dist)
        w /= w.sum(1, keepdims=True)
        pts = self.survey.points[idx]  # (B, k, 2)
        mean = np.einsum("bk,bki->bi", w, pts)
        d = pts - mean[:, None]
        cov = np.einsum("bk,bki,bkj->bij", w, d, d) + self.cell_covariance
        return Estimate(mean, cov)


def survey_spacing(points: np.ndarray) -> float:
    """Spacing of a survey of scattered points: the median nearest-neighbour distance (0 for a single point)."""
    unique = np.unique(np.asarray(points, float), axis=0)
    if len(unique) < 2:
        return 0.0
    dist, _ = cKDTree(unique).query(unique, k=2)
    return float(np.median(dist[:, 1]))
