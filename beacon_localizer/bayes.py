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
``bayes``: grid posterior with the propagation model's own measurement likelihood (beyond the papers).

The prior is uniform over the free-space cells of a grid (``grid_step``); the posterior mean and covariance (plus
the cell's uniform spread) are the estimate. The likelihood of a reading vector s at position v, per entry k:

* ``log_distance`` (one entry per beacon): s_k ~ N(mu_k(v), sigma^2) in dB with sigma^2 = sigma_db^2 +
  model_error_db^2 (the second term stands for the mean varying inside a cell; it keeps sigma_db = 0 usable).
  A reading at the sensitivity floor f is censored: P(s_k = f) = Phi((f - mu_k) / sigma).
* ``interference`` (one entry per channel): s_k ~ Gamma(shape a, scale t) matched to the unclipped moments
  m = sum_l I_lk^2 P_l + 2 sigma_z^2 and v = m^2 - sum_l I_lk^4 P_l^2 (:meth:`InterferenceModel.moments`):
  a = m^2 / v, t = v / m. A reading at the clip value tau is censored: P(s_k = tau) = Q(a, tau / t), the gamma
  survival function (regularised upper incomplete gamma).

Both log-likelihoods are linear in a few per-point parameter tables, so a batch (B, K) against G points is a handful
of (B, K) x (K, G) matrix products (:class:`MeasurementModel`). :meth:`GridBayesEstimator.log_likelihood_at`
evaluates the same model at arbitrary points (path features computed for them): the particle filter uses it.
On a fine metric grid (cells at most ``LOOKUP_MAX_CELL`` = 0.5 m, the default cell of a metre plan) a point in a
free cell takes that cell's likelihood instead (``particle_lookup``): the mean at a point within half a cell
(<= 0.25 m) of the centre differs from the centre's by at most ~1 dB 2 m from a beacon (10 eta log10(2.25 / 2) with
eta = 2.2), far below indoor shadowing (4-8 dB), except for a point across a wall passing through the cell; and
path features for 2000 particles per reading are what made tracking cost 10-25 ms a reading on a real map and
66 ms on a 120 m floor (a lookup: < 1 ms). A tiled grid (below) always looks particles up.

Large floors (``locality``): the tables are kept per tile of cells for the beacons that can matter there, and the
posterior is found by a branch and bound over tiles, exact to a stated tolerance (:mod:`beacon_localizer.bayes_tiles`):
on 240 m x 120 m with 288 beacons at 0.5 m, 0.4 ms an estimate instead of 19 ms, and 0.4 GB of tables instead of 3.8.

Partial readings: the entries are independent given the position, so the likelihood of a reading with entries
absent is the product over the present ones only (an absent entry is marginalised out, never imputed):
log p(s_present | v) = sum_{k present} log p(s_k | v). At arbitrary points only the present entries' beacons get
path features (:meth:`MeasurementModel.subset`), so one beacon's reading costs one beacon's geometry.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import PathFeatures, path_features
from beacon_sim.propagation import BeaconTensors, PropagationModel
from beacon_sim.scene import Scene

from .base import Estimate, Estimator, presence_mask, register
from .bayes_tiles import TiledLikelihood
from .grids import (PositionGrid, box_from_map, check_device, check_positive, locality_option, physical_step,
                    position_grid)

# Cells x beacons up to which ``locality: auto`` keeps the dense tables (lse and knn switch at grids.DENSE_PAIRS, 4M).
# Measured (2-core EPYC, 0.5 m, 1024 readings): 120 x 60 m, 72 beacons (2.1M): dense 0.31 ms batched, 4.8 ms a single
# reading, 7.5 ms a particle-filter step; local 0.12, 2.2 and 3.8 ms. 60 x 30 m, 18 beacons (0.13M): dense 0.05 / 0.22
# / 2.3 ms, local 0.05 / 1.1 / 2.1 ms.
DENSE_BAYES_PAIRS = 1 << 20
# Cells along the longer side of a plan without metric units (the NBP maps). There the interference model's posterior
# is often sharper than 1/100 of the map, and the mean of a posterior on too coarse cells is off by a good part of a
# cell. Measured (2000 x 20 readings, RMSE at 1/100 / 1/150 / 1/200 / 1/300 of the side): a Map 1 joint layout of 23
# beacons 0.0344 / 0.0312 / 0.0309 / 0.0309; Map 2, a regular grid of 35 beacons 0.0724 / 0.0585 / 0.0548 / 0.0537.
UNIT_PLAN_CELLS = 200
_LOG_TINY = -700.0  # log of a probability that underflowed (keeps every cell finite)
_MAX_SHAPE = 1e8  # gamma shape cap: beyond it the gamma is a Gaussian to double precision anyway


@dataclass(frozen=True)
class LikelihoodTables:
    """Per-point parameters of the log-likelihood, each (P, K): see :meth:`MeasurementModel.log_likelihood`."""

    linear: torch.Tensor  # coefficient of s (log_distance: mu / sigma^2; interference: -1 / t)
    log_term: torch.Tensor  # coefficient of log s (interference: a - 1; log_distance: unused zeros)
    constant: torch.Tensor  # terms free of s for an uncensored reading
    censored: torch.Tensor  # log-probability of a reading at the floor / clip value
    # (P, 4K): [linear | constant | censored | log_term], the fields are views of it
    stacked: torch.Tensor = dataclasses.field(init=False, repr=False, compare=False)

    def with_columns(self, columns, other: "LikelihoodTables") -> "LikelihoodTables":
        """Return these tables with entries ``columns`` replaced by ``other``'s (P, len(columns))."""
        out = []
        for mine, theirs in zip((self.linear, self.log_term, self.constant, self.censored),
                                (other.linear, other.log_term, other.constant, other.censored)):
            t = mine.clone()
            t[:, columns] = theirs
            out.append(t)
        return LikelihoodTables(*out)

    def select(self, index) -> "LikelihoodTables":
        return LikelihoodTables(self.linear[index], self.log_term[index], self.constant[index], self.censored[index])

    def __post_init__(self):
        # The four tables live side by side in one (P, 4K) tensor (the fields are views into it), so that
        # log_likelihood is one product over a prefix of its columns and the tables are stored once. log_term comes
        # last: a log_distance model (no log s term) reads only the first two or three blocks.
        order = ("linear", "constant", "censored", "log_term")
        stacked = torch.cat([getattr(self, name) for name in order], 1)
        k = self.linear.shape[1]
        object.__setattr__(self, "stacked", stacked)
        for i, name in enumerate(order):
            object.__setattr__(self, name, stacked[:, i * k:(i + 1) * k])


class MeasurementModel:
    """The per-entry measurement likelihood of a propagation model for one layout, batched over points."""

    def __init__(self, model: PropagationModel, beacons: BeaconTensors, *, model_error_db: float = 0.5,
                 device: torch.device | str = "cpu"):
        self.model = model
        self.kind = model.kind
        self.device = torch.device(device)
        self.beacons = beacons.to(device=self.device, dtype=torch.float64)
        self._model_error_db = model_error_db
        if self.kind == "log_distance":
            self.sigma = math.sqrt(model.sigma_db ** 2 + model_error_db ** 2)
            if self.sigma <= 0:
                raise ConfigError("option", "model_error_db",
                                  "must be > 0 when the profile's sigma_db is 0 (the likelihood would be a delta)")
            self.threshold = model.sensitivity_db
        else:
            self.threshold = model.clip

    def tables(self, features: PathFeatures) -> LikelihoodTables:
        features = features.to(device=self.device, dtype=torch.float64)
        if self.kind == "log_distance":
            mu = self.model.mean_db(features, self.beacons)
            var = self.sigma ** 2
            constant = -0.5 * mu * mu / var - math.log(self.sigma) - 0.5 * math.log(2 * math.pi)
            if self.threshold is None:
                censored = torch.zeros_like(mu)
            else:
                z = (self.threshold - mu) / self.sigma
                censored = torch.special.log_ndtr(z)
            return LikelihoodTables(mu / var, torch.zeros_like(mu), constant, censored.clamp(min=_LOG_TINY))
        m, v = self.model.moments(features, self.beacons)
        return self._gamma_tables(m, v)

    def cell_tables(self, features: PathFeatures, subpoints: int) -> LikelihoodTables:
        """
        Interference tables of cells, each averaged over its ``subpoints`` points (rows p * S .. p * S + S - 1).

        A receiver anywhere in the cell reads a mixture over its points; the gamma takes that mixture's moments
        (the law of total variance): mean E_s[m_s], variance E_s[v_s] + Var_s[m_s]. Where the mean changes a lot
        within a cell (near a beacon, at a wall) the cell's likelihood widens accordingly instead of being that of
        its centre, which a reading a little off the centre misfits by many nats.
        """
        if self.kind != "interference":
            raise ValueError("cell_tables: interference profiles only")
        features = features.to(device=self.device, dtype=torch.float64)
        m, v = self.model.moments(features, self.beacons)
        m, v = m.reshape(-1, subpoints, m.shape[1]), v.reshape(-1, subpoints, v.shape[1])
        return self._gamma_tables(m.mean(1), v.mean(1) + m.var(1, unbiased=False))

    def _gamma_tables(self, m: torch.Tensor, v: torch.Tensor) -> LikelihoodTables:
        """Return the moment-matched gamma tables of readings with mean ``m`` and variance ``v`` (P, K)."""
        m = m.clamp(min=1e-300)
        v = torch.maximum(v, (m * 1e-4) ** 2)
        shape = (m * m / v).clamp(max=_MAX_SHAPE)
        scale = v / m
        constant = -shape * torch.log(scale) - torch.lgamma(shape)
        survival = torch.special.gammaincc(shape, self.threshold / scale)
        censored = torch.log(survival.clamp(min=1e-300)).clamp(min=_LOG_TINY)
        return LikelihoodTables(-1.0 / scale, shape - 1.0, constant, censored)

    @property
    def entries(self) -> int:
        return self.model.num_channels(self.beacons)

    def subset(self, entries: np.ndarray) -> tuple["MeasurementModel", np.ndarray]:
        """
        Return the model of RSS entries ``entries`` alone and the indices of the beacons it needs.

        Those are the same beacons (log-distance: entry = beacon), or the beacons on those channels (interference).
        """
        entries = np.asarray(entries, dtype=np.int64)
        b = self.beacons
        if self.kind == "log_distance":
            sites = entries
            sub = b.select(torch.as_tensor(sites, device=self.device))
        else:
            assign = b.assignment[:, torch.as_tensor(entries, device=self.device)]
            sites = np.flatnonzero((assign != 0).any(1).cpu().numpy())
            index = torch.as_tensor(sites, device=self.device)
            sub = BeaconTensors(b.positions[index], assign[index], b.tx_power_db[index],
                                None if b.heights is None else b.heights[index],
                                None if b.ids is None else tuple(b.ids[i] for i in sites))
        return MeasurementModel(self.model, sub, model_error_db=self._model_error_db, device=self.device), sites

    def censored_mask(self, rss: torch.Tensor) -> torch.Tensor:
        """Read at the sensitivity floor (log_distance) or the clip value (interference)."""
        if self.threshold is None:
            return torch.zeros_like(rss, dtype=torch.bool)
        tol = 1e-9 * max(1.0, abs(self.threshold))
        return rss <= self.threshold + tol if self.kind == "log_distance" else rss >= self.threshold - tol

    def log_likelihood(self, rss, tables: LikelihoodTables, mask=None) -> torch.Tensor:
        """
        Log p(rss_b | point p), (B, P), for rss (B, K) with presence ``mask`` (B, K) (None: all present).

        Uncensored entries contribute  linear * s + log_term * log s + constant  (+ the Gaussian's -s^2 / (2 sigma^2)),
        censored ones the tabled log-probability, absent ones nothing: one product with the stacked tables
        (:meth:`design`).
        """
        x, row = self.design(rss, tables, mask)
        out = x @ tables.stacked[:, :x.shape[1]].T
        if row is not None:
            out += row
        return out

    def design(self, rss, tables: LikelihoodTables, mask=None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """
        Return (X, row): log p(rss_b | p) = (X @ tables.stacked[:, :X.shape[1]].T)[b, p] + row[b].

        X (B, nK) holds the blocks [keep * s | keep | censored | keep * log s] that the model needs (keep: present and
        uncensored); ``row`` (B, 1), the log-distance Gaussian's -sum s^2 / (2 sigma^2), is free of the point (None
        for interference), so a posterior over points needs the product alone.
        """
        s = torch.as_tensor(rss, dtype=torch.float64, device=self.device)
        entries = tables.linear.shape[1]  # 0 for a layout with no beacon at all: every point equally likely
        s = s.reshape(-1, entries) if entries or s.dim() < 2 else s.reshape(s.shape[0], 0)
        cens = self.censored_mask(s)
        if mask is None:
            keep = (~cens).to(torch.float64)
        else:
            present = torch.as_tensor(np.array(mask, dtype=bool), device=self.device).reshape(s.shape)
            s = torch.where(present, s, torch.zeros((), dtype=s.dtype, device=s.device))
            cens = cens & present
            keep = (present & ~cens).to(torch.float64)
        # One product over the stacked tables instead of up to four: the (B, P) result is written once (the cost when
        # K << P), and the censored block is read only when a reading is censored.
        parts = [keep * s, keep]
        if bool(cens.any()) or self.kind != "log_distance":
            parts.append(cens.to(torch.float64))
        if self.kind != "log_distance":
            parts.append(keep * torch.log(s.clamp(min=1e-300)))
        row = None
        if self.kind == "log_distance":
            row = -(0.5 / self.sigma ** 2) * (keep * s * s).sum(1, keepdim=True)
        return torch.cat(parts, 1), row


def _nearest_cell_index(grid: PositionGrid) -> np.ndarray:
    """
    Return the (nx, ny) grid point index of every cell.

    It is the cell's own if free, else that of the nearest free cell (a point in free space can lie in a cell whose
    centre is not free).
    """
    from scipy.ndimage import distance_transform_edt

    dense = grid.dense(np.arange(grid.count), fill=-1)
    _, (near_x, near_y) = distance_transform_edt(dense < 0, return_indices=True)
    return dense[near_x, near_y]


LOOKUP_MAX_CELL = 0.5  # metres: grids this fine give particles their cell's likelihood (see the module docstring)


def default_grid_step(plan: FloorPlan) -> float:
    """Return the bayes grid's default cell: :func:`physical_step` on a metre plan, 1/``UNIT_PLAN_CELLS`` else."""
    if plan.units == "m":
        return physical_step(plan)
    return physical_step(plan, per_side=UNIT_PLAN_CELLS)


@register("bayes")
class GridBayesEstimator(Estimator):
    """
    Grid posterior with the propagation model's own measurement likelihood (method ``bayes``).

    Options: ``grid_step`` (default: 1/100 of the longer side, at most 0.5 m, on metre plans; 1/``UNIT_PLAN_CELLS``
    of it on plans without units), ``box`` (restrict the grid; map frame), ``model_error_db`` (log_distance: added
    to sigma_db in quadrature), ``device`` (torch device, default CPU), ``locality`` (``auto``, ``true``, ``false``:
    tiled tables and a branch and bound over tiles instead of dense cells x beacons tables,
    :mod:`beacon_localizer.bayes_tiles`; ``auto`` takes them for a log_distance profile with a sensitivity floor
    once the dense tables would pass ``DENSE_BAYES_PAIRS`` pairs).
    """

    batch_rows = 256
    tiled_batch_rows = 2048

    def __init__(self, scene: Scene, *, grid_step: float | None = None, box=None, model_error_db: float = 0.5,
                 device: torch.device | str = "cpu", particle_lookup: bool | None = None, locality="auto"):
        super().__init__(scene)
        step = check_positive("grid_step", grid_step if grid_step is not None else default_grid_step(scene.plan))
        self.grid: PositionGrid = position_grid(scene.plan, step, box_from_map(scene.plan, box))
        self.device = check_device(device)
        self.measurement = MeasurementModel(scene.model, scene.beacons, device=self.device,
                                            model_error_db=check_positive("model_error_db", model_error_db,
                                                                          allow_zero=True))
        local = self._locality(locality)
        self.tiled: TiledLikelihood | None = None
        self.tables: LikelihoodTables | None = None
        if local:
            self.tiled = TiledLikelihood(self.measurement, self.grid, scene.features)
        else:
            self.tables = self.measurement.tables(scene.features(self.grid.points))
        pts = torch.as_tensor(self.grid.points, dtype=torch.float64, device=self.device)
        self._points = pts
        self._outer = torch.stack([pts[:, 0] ** 2, pts[:, 0] * pts[:, 1], pts[:, 1] ** 2], 1)
        self._cell_cov = torch.as_tensor(self.grid.cell_covariance, dtype=torch.float64, device=self.device)
        self._subsets: dict[bytes, tuple[MeasurementModel, np.ndarray]] = {}  # entries -> model of them alone
        # A tiled (large) floor looks particles up at any cell size: exact path features for 2000 particles to its
        # hundreds of beacons would cost ~0.1 s a reading.
        fine = scene.plan.units == "m" and (max(self.grid.cell) <= LOOKUP_MAX_CELL or self.tiled is not None)
        self.particle_lookup = fine if particle_lookup is None else bool(particle_lookup)
        self._dense_index: np.ndarray | None = None  # made on the first lookup: untracked use never needs it

    def _tiled_inputs(self, rss, mask) -> tuple[torch.Tensor, torch.Tensor | None]:
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        return (torch.as_tensor(rss, device=self.device),
                None if mask is None else torch.as_tensor(mask, device=self.device))

    def _locality(self, value) -> bool:
        return locality_option(value, usable=self.measurement.kind == "log_distance"
                               and self.measurement.threshold is not None,
                               pairs=self.grid.count * self.measurement.entries, dense_limit=DENSE_BAYES_PAIRS,
                               needs="a log_distance profile with a sensitivity_db floor (the far-pair closed form "
                                     "is the 'not heard' reading)")

    @property
    def points(self) -> np.ndarray:
        """Return the (G, 2) grid points the posterior lives on."""
        return self.grid.points

    def log_likelihood(self, rss, points_index=None, mask=None) -> torch.Tensor:
        """Log p(rss | grid point), (B, G) over all grid points, or (B, len(points_index)) over a subset."""
        mask = presence_mask(rss, mask)
        if self.tiled is not None:
            cells = np.arange(self.grid.count) if points_index is None else np.asarray(points_index)
            return self.tiled.log_likelihood_cells(*self._tiled_inputs(rss, mask), cells)
        tables = self.tables if points_index is None else self.tables.select(
            torch.as_tensor(points_index, dtype=torch.long, device=self.device))
        return self.measurement.log_likelihood(rss, tables, mask)

    def log_likelihood_at(self, rss, points: np.ndarray, mask=None) -> torch.Tensor:
        """
        Log p(rss | v) at arbitrary free-space points (P, 2): (B, P).

        Path features are computed for them, for the beacons of the present entries only when every row has the same
        ``mask``.
        """
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        if self.particle_lookup:
            return self.log_likelihood(rss, self._cells_of(points), mask)
        return self._exact_at(rss, points, mask)

    def _cells_of(self, points: np.ndarray) -> np.ndarray:
        """Return the grid index of the cell holding each point: its own where free, else the nearest free cell."""
        x0, y0 = self.grid.box[:2]
        nx, ny = self.grid.shape
        ix = np.clip(np.floor((points[:, 0] - x0) / self.grid.cell[0]).astype(np.int64), 0, nx - 1)
        iy = np.clip(np.floor((points[:, 1] - y0) / self.grid.cell[1]).astype(np.int64), 0, ny - 1)
        if self._dense_index is None:  # scipy.ndimage's import alone is 0.6 s: not at start, only when tracking
            self._dense_index = _nearest_cell_index(self.grid)
        return self._dense_index[ix, iy]

    def _exact_at(self, rss: np.ndarray, points: np.ndarray, mask) -> torch.Tensor:
        if mask is not None and (mask == mask[0]).all():
            entries = np.flatnonzero(mask[0])
            sub, sites = self._subset(entries)
            features = path_features(self.scene.plan, points, self.scene.layout.positions[sites],
                                     dtype=torch.float64)
            return sub.log_likelihood(rss[:, entries], sub.tables(features))
        features = path_features(self.scene.plan, points, self.scene.layout.positions, dtype=torch.float64)
        return self.measurement.log_likelihood(rss, self.measurement.tables(features), mask)

    def _subset(self, entries: np.ndarray) -> tuple[MeasurementModel, np.ndarray]:
        key = entries.tobytes()
        found = self._subsets.get(key)
        if found is None:
            if len(self._subsets) >= 256:
                self._subsets.pop(next(iter(self._subsets)))
            found = self._subsets[key] = self.measurement.subset(entries)
        return found

    def posterior(self, rss, mask=None) -> torch.Tensor:
        """Normalised posterior weights over the grid points, (B, G)."""
        if self.tiled is not None:
            return self.tiled.posterior(*self._tiled_inputs(rss, mask))
        return torch.softmax(self.log_likelihood(rss, mask=mask), dim=1)

    def posterior_support(self, rss, mask=None) -> tuple[np.ndarray, np.ndarray]:
        """
        Return one reading's posterior as (grid point indices (P,), normalised weights (P,)).

        The points are every point on a dense grid, the unpruned ones on a tiled grid (what a particle filter draws
        from).
        """
        if self.tiled is not None:
            return self.tiled.posterior_support(*self._tiled_inputs(rss, mask))
        return np.arange(self.grid.count), self.posterior(rss, mask)[0].cpu().numpy().astype(np.float64)

    def estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        batch = self.tiled_batch_rows if self.tiled is not None else self.batch_rows
        if len(rss) > batch:  # dense: keep the (rows, G) tables in cache; tiled: rows per tile amortise its loop
            parts = [self.estimate(rss[s:s + batch], None if mask is None else mask[s:s + batch])
                     for s in range(0, len(rss), batch)]
            return Estimate(np.concatenate([p.position for p in parts]), np.concatenate([p.covariance for p in parts]))
        if self.tiled is not None:
            mean, second = self.tiled.moments(*self._tiled_inputs(rss, mask))
        else:
            w = self.posterior(rss, mask)
            mean = w @ self._points
            second = w @ self._outer
        cxx = second[:, 0] - mean[:, 0] ** 2
        cxy = second[:, 1] - mean[:, 0] * mean[:, 1]
        cyy = second[:, 2] - mean[:, 1] ** 2
        cov = torch.stack([torch.stack([cxx, cxy], -1), torch.stack([cxy, cyy], -1)], -2) + self._cell_cov
        return Estimate(mean.cpu().numpy(), cov.cpu().numpy())
