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
Calibrating the log-distance model from a survey: maximum likelihood in torch, then a residual map per beacon.

Observations are readings v of beacon k at surveyed receiver points x_i (with a weight: a histogram bin's share of
a point's readings, or 1 for a single reading). The model (:class:`~beacon_sim.propagation.LogDistanceModel`)::

    v ~ N(mu_ik, sigma^2),   mu_ik = a_k - 10 eta_k log10(max(d_ik, d_min) / d0) - w * walls_ik

with a_k the beacon's reference power (P_T,k + offset_k - P_d0), eta_k its path-loss exponent (one shared eta, or
one per beacon with ``per_beacon_eta``), w the loss of a standard wall (>= 0) and d_ik the 3-D distance. Where the
survey says how often a beacon went unheard at a point (a histogram whose mass is below 1), that share is censored
at the receiver floor f: it contributes log Phi((f - mu_ik) / sigma), and f is fitted too; otherwise f is the
weakest reading heard. The negative log-likelihood is minimised by L-BFGS from the weighted least-squares start.

A textbook model misses a real building by several dB, systematically. Residual maps take that up: per beacon, the
residual of each surveyed point's mean reading, y_ik = mean(v) - mu_ik, is smoothed by a Gaussian process
(squared-exponential kernel s^2 exp(-|x - x'|^2 / (2 l^2)) plus noise n^2, one (s, l, n) for all beacons, fitted
by the summed log marginal likelihood) and its posterior mean is stored on a grid (:mod:`beacon_sim.radio_map`). The
posterior falls back to 0 (the parametric model) away from the survey. The fit is judged honestly by the
leave-one-out GP residual (the residual at a point predicted from all the other points, in closed form
y_i - mu_-i = [K^-1 y]_i / [K^-1]_ii), and sigma is re-estimated from the readings around those leave-one-out means.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_text, dump_yaml, read_npz, read_yaml
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import path_features
from beacon_sim.layout import Layout
from beacon_sim.propagation import LogDistanceModel, Profile
from beacon_sim.radio_map import MAX_CELLS, RadioMap, save_radio_map
from beacon_sim.validate import Fields

from .knn import HISTOGRAM_FORMAT, histogram_survey_from_dict, survey_points

MAX_OBSERVATIONS = 20_000_000  # (point, beacon, value) triples a survey may expand to
BAG_CELL = 0.5  # floor units: readings of a recording are pooled into survey points of this size
MAX_GP_POINTS = 4000  # surveyed points the residual GP handles exactly (K is points x points)


@dataclass(frozen=True)
class SurveyObservations:
    """
    Survey readings in layout order, as survey points and per-observation arrays.

    Points (N, 2), heights (N,) (NaN: unknown), and per observation its point, beacon (layout index), value (dBm)
    and weight. ``unheard`` (N, K): the weight of readings that never came (None: the survey does not say).
    """

    points: np.ndarray
    heights: np.ndarray
    point: np.ndarray
    beacon: np.ndarray
    value: np.ndarray
    weight: np.ndarray
    unheard: np.ndarray | None
    beacons: int
    source: str = ""

    def in_plan_frame(self, plan: FloorPlan | None) -> "SurveyObservations":
        """Return the observations with their points moved from the map frame into ``plan``'s (None: unchanged)."""
        return replace(self, points=plan.from_map(self.points)) if plan is not None and any(plan.origin) else self

    def point_means(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean reading (N, K), weight of the readings (N, K)); NaN where a beacon was never heard at a point."""
        n, k = len(self.points), self.beacons
        flat = self.point * k + self.beacon
        total = np.bincount(flat, weights=self.weight, minlength=n * k)
        summed = np.bincount(flat, weights=self.weight * self.value, minlength=n * k)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(total > 0, summed / np.where(total > 0, total, 1.0), np.nan)
        return mean.reshape(n, k), total.reshape(n, k)


# ---- reading surveys ----------------------------------------------------------------------------------------------
def load_survey_observations(path: str | Path, layout: Layout, plan: FloorPlan | None = None
                             ) -> SurveyObservations:
    """
    Load a histogram survey or a fingerprint survey as observations.

    The file is a histogram survey (``format: beacon_localization/survey_histogram``, YAML or NPZ) or a fingerprint
    survey (the knn survey file: one reading per point and beacon, NaN for unheard). The file's points are in the
    map frame; with ``plan`` they are returned in its frame.
    """
    path = Path(path)
    src = str(path)
    if path.suffix.lower() == ".npz":
        arrays = {k: v.tolist() for k, v in read_npz(path).items()}
        read = _histogram_observations if "histograms" in arrays else _fingerprint_observations
    else:
        arrays = read_yaml(path)
        read = _histogram_observations if isinstance(arrays, dict) and arrays.get("format") == HISTOGRAM_FORMAT \
            else _fingerprint_observations
    return read(arrays, src, layout).in_plan_frame(plan)


def _beacon_columns(f: Fields, layout: Layout, count: int) -> np.ndarray:
    """Return the layout index of each survey column (-1: a beacon the layout does not have)."""
    if not f.has("beacons"):
        if count != layout.count:
            raise f.error(None, f"{count} readings per point but the layout has {layout.count} beacons; name the "
                          "columns with 'beacons: [id, ...]'")
        return np.arange(count)
    names = f.sequence("beacons")
    if len(names) != count or not all(isinstance(n, str) for n in names):
        raise f.error("beacons", f"expected {count} beacon ids, one per column")
    index = {b: i for i, b in enumerate(layout.beacon_ids)}
    columns = np.array([index.get(n, -1) for n in names])
    if (columns < 0).all():
        raise f.error("beacons", f"none of the survey's beacons is in the layout (layout ids: "
                      f"{', '.join(layout.beacon_ids[:6])}{' ...' if layout.count > 6 else ''})")
    return columns


def _histogram_observations(data: object, source: str, layout: Layout) -> SurveyObservations:
    hist = histogram_survey_from_dict(data, source)
    n, k = hist.shares.shape[:2]
    columns = _beacon_columns(Fields(data, source), layout, k)
    keep = columns >= 0
    shares, counts, columns = hist.shares[:, keep], hist.counts[:, keep], columns[keep]
    i, c, j = np.nonzero(shares > 0)
    unheard = np.zeros((n, layout.count))
    unheard[:, columns] = np.clip(1.0 - shares.sum(-1), 0.0, 1.0) * counts
    return SurveyObservations(hist.points, hist.heights, i, columns[c], hist.bins[j], shares[i, c, j] * counts[i, c],
                              unheard if unheard.any() else None, layout.count, source)


def _fingerprint_observations(data: object, source: str, layout: Layout) -> SurveyObservations:
    f = Fields(data, source)
    f.unknown_keys(["format", "floorplan", "floorplan_hash", "propagation", "layout", "points", "rss", "labels",
                    "beacons", "metadata"])
    points, heights = survey_points(f, source)
    if not f.has("rss"):
        raise f.error("rss", "a survey to calibrate from needs measured readings (rss: one row per point)")
    raw = f.raw("rss")
    k = len(raw[0]) if isinstance(raw, list) and raw and isinstance(raw[0], list) else 0
    rows = np.array([[np.nan if v is None else v for v in r] for r in raw], dtype=object) if k else None
    try:
        rss = np.asarray(rows, dtype=np.float64) if rows is not None else None
    except (TypeError, ValueError):
        rss = None
    if rss is None or rss.shape != (len(points), k):
        raise f.error("rss", f"expected {len(points)} rows of numbers (NaN or null: not heard)")
    columns = _beacon_columns(f, layout, k)
    keep = columns >= 0
    rss, columns = rss[:, keep], columns[keep]
    if np.isinf(rss).any():
        raise f.error("rss", "readings must be finite (NaN or null: not heard)")
    i, c = np.nonzero(np.isfinite(rss))
    if len(i) == 0:
        raise f.error("rss", "no beacon was heard anywhere")
    return SurveyObservations(points, heights, i, columns[c], rss[i, c], np.ones(len(i)), None, layout.count, source)


def bag_observations(bag_path: str | Path, layout: Layout, plan: FloorPlan | None = None, *, rss_topic: str = "rss",
                     truth_topic: str = "ground_truth", max_gap_s: float = 1.0,
                     cell: float = BAG_CELL) -> SurveyObservations:
    """
    Read survey observations from a recording with ground truth.

    Each reading is placed at the truth interpolated at its stamp (readings farther than ``max_gap_s`` from a truth pose
    are left out). Readings are pooled into survey points by ``cell`` (floor units): a point is the mean true position
    of the readings in one cell, so an hour of walking gives a survey of the cells visited, not one point per reading
    (the residual GP's cost grows with points cubed). The bag's poses are in the map frame; with ``plan`` the points are
    returned in its frame.
    """
    from .bagio import open_bag
    from .replay import read_recording

    with open_bag(bag_path) as bag:
        rec = read_recording(bag, rss_topic=rss_topic, truth_topic=truth_topic)
    if rec.truth_stamp is None:
        raise ConfigError(str(bag_path), truth_topic, "the bag has no ground-truth poses to calibrate against")
    index = {b: i for i, b in enumerate(layout.beacon_ids)}
    order = np.argsort(rec.truth_stamp, kind="stable")
    t_stamp, t_pos = rec.truth_stamp[order], rec.truth_position[order]
    rows = []
    for stamp, names, values in zip(rec.stamp, rec.names, rec.values):
        j = int(np.searchsorted(t_stamp, stamp))
        near = min(abs(int(t_stamp[min(j, len(t_stamp) - 1)]) - int(stamp)),
                   abs(int(t_stamp[max(j - 1, 0)]) - int(stamp)))
        if near > max_gap_s * 1e9:
            continue
        x, y = np.interp(stamp, t_stamp, t_pos[:, 0]), np.interp(stamp, t_stamp, t_pos[:, 1])
        labels = names or list(layout.beacon_ids)
        for name, value in zip(labels, values):
            k = index.get(name)
            if k is not None and math.isfinite(value):
                rows.append((x, y, k, value))
    if not rows:
        raise ConfigError(str(bag_path), rss_topic, "no reading of a layout beacon lies within "
                          f"{max_gap_s:g} s of a ground-truth pose")
    arr = np.array(rows, dtype=np.float64)
    n = len(arr)
    keys = np.floor(arr[:, :2] / cell).astype(np.int64)
    _, point, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    point = point.reshape(-1)
    centres = np.stack([np.bincount(point, weights=arr[:, j]) / counts for j in (0, 1)], 1)
    return SurveyObservations(centres, np.full(len(centres), np.nan), point, arr[:, 2].astype(np.int64), arr[:, 3],
                              np.ones(n), None, layout.count, str(bag_path)).in_plan_frame(plan)


# ---- the fit ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationConfig:
    """
    What to fit and how.

    ``map_step`` is the residual grid's cell (floor units); ``residual_maps`` False fits the parametric model only.
    """

    per_beacon_eta: bool = False
    residual_maps: bool = True
    map_step: float = 0.25
    receiver_z: float | None = None  # None: the median surveyed height (or the base profile's)
    iterations: int = 200


@dataclass(frozen=True)
class BeaconFit:
    id: str
    points: int  # surveyed points where the beacon was heard
    reference_db: float  # a_k: mean reading at d0 through no wall
    eta: float
    rms_before_db: float  # RMS over points of the parametric model's residual of the point mean
    rms_after_db: float  # the same with the residual map, leave-one-out (what an unsurveyed point sees)


@dataclass(frozen=True)
class Calibration:
    profile: Profile
    radio_map: RadioMap | None
    beacons: tuple[BeaconFit, ...]
    sigma_parametric_db: float  # shadowing sigma of the parametric fit alone
    observations: int
    gp: dict = field(default_factory=dict)  # fitted kernel: signal_db, length, noise_db

    def summary(self) -> dict:
        m = self.profile.model
        rms = lambda key: float(np.sqrt(np.mean([getattr(b, key) ** 2 for b in self.beacons])))  # noqa: E731
        return {"eta": m.eta, "p_d0_db": m.p_d0_db, "wall_loss_db": m.wall_loss_db, "sigma_db": m.sigma_db,
                "sigma_parametric_db": self.sigma_parametric_db, "sensitivity_db": m.sensitivity_db,
                "receiver_z": m.receiver_z, "observations": self.observations,
                "rms_before_db": rms("rms_before_db"), "rms_after_db": rms("rms_after_db"), "gp": self.gp,
                "beacons": [b.__dict__ for b in self.beacons]}


def calibrate(plan: FloorPlan, layout: Layout, base: Profile, survey: SurveyObservations,
              config: CalibrationConfig = CalibrationConfig()) -> Calibration:
    """
    Fit the log-distance model and (optionally) the residual maps to ``survey`` (see the module docstring).

    ``survey`` is in the plan's frame (:meth:`SurveyObservations.in_plan_frame`); the radio map comes out in it.
    """
    layout = layout.in_plan_frame(plan)
    if base.kind != "log_distance":
        raise ConfigError(base.source or base.name, "model", "calibration fits a log_distance profile; "
                          f"{base.name!r} is {base.kind!r}")
    if len(survey.value) > MAX_OBSERVATIONS:
        raise ConfigError(survey.source, None, f"{len(survey.value)} observations exceed {MAX_OBSERVATIONS}")
    model: LogDistanceModel = base.model
    heard = np.bincount(survey.beacon, minlength=layout.count)
    if (heard == 0).all():
        raise ConfigError(survey.source, None, "the survey heard none of the layout's beacons")
    known_z = survey.heights[np.isfinite(survey.heights)]
    receiver_z = (config.receiver_z if config.receiver_z is not None
                  else float(np.median(known_z)) if len(known_z) else model.receiver_z)
    z = np.where(np.isfinite(survey.heights), survey.heights, receiver_z)

    feats = path_features(plan, survey.points, layout.positions, dtype=torch.float64)
    dz = np.nan_to_num((layout.heights if layout.has_heights else np.full(layout.count, np.nan))[None] - z[:, None])
    d = np.maximum(np.sqrt(feats.distance.numpy() ** 2 + dz ** 2), model.d_min)  # (N, K)
    log_d = np.log10(d / model.d0)
    walls = feats.wall_loss.numpy()

    p, k = survey.point, survey.beacon
    v = torch.as_tensor(survey.value)
    w = torch.as_tensor(survey.weight)
    ld = torch.as_tensor(log_d[p, k])
    wl = torch.as_tensor(walls[p, k])
    kk = torch.as_tensor(k)
    n_beacons = layout.count
    start = _least_squares_start(log_d[p, k], walls[p, k], k, survey.value, survey.weight, n_beacons,
                                 config.per_beacon_eta)
    floor_seen = float(survey.value.min())

    a = torch.tensor(start["reference"], dtype=torch.float64, requires_grad=True)
    eta_raw = torch.tensor(_inv_softplus(start["eta"]), dtype=torch.float64, requires_grad=True)
    wall_raw = torch.tensor(_inv_softplus(max(start["wall"], 0.05)), dtype=torch.float64, requires_grad=True)
    log_sigma = torch.tensor(math.log(max(start["sigma"], 0.5)), dtype=torch.float64, requires_grad=True)
    floor = torch.tensor(floor_seen - 1.0, dtype=torch.float64, requires_grad=survey.unheard is not None)
    params = [a, eta_raw, wall_raw, log_sigma] + ([floor] if survey.unheard is not None else [])
    un_i, un_k = (np.nonzero(survey.unheard) if survey.unheard is not None else (np.zeros(0, int),) * 2)
    un_w = torch.as_tensor(survey.unheard[un_i, un_k] if survey.unheard is not None else np.zeros(0))
    un_ld, un_wl, un_kk = (torch.as_tensor(log_d[un_i, un_k]), torch.as_tensor(walls[un_i, un_k]),
                           torch.as_tensor(un_k))
    total_w = float(w.sum() + un_w.sum())

    def nll() -> torch.Tensor:
        eta = torch.nn.functional.softplus(eta_raw)
        wall = torch.nn.functional.softplus(wall_raw)
        sigma = log_sigma.exp()
        eta_k = eta[kk] if config.per_beacon_eta else eta
        mu = a[kk] - 10.0 * eta_k * ld - wall * wl
        out = (w * (0.5 * ((v - mu) / sigma) ** 2 + log_sigma)).sum()
        if len(un_w):
            eta_u = eta[un_kk] if config.per_beacon_eta else eta
            mu_u = a[un_kk] - 10.0 * eta_u * un_ld - wall * un_wl
            z_u = torch.clamp((floor - mu_u) / sigma, min=-30.0)
            out = out - (un_w * torch.special.log_ndtr(z_u)).sum()
        return out / total_w

    optimizer = torch.optim.LBFGS(params, max_iter=config.iterations, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-9, tolerance_change=1e-12)

    def closure():
        optimizer.zero_grad()
        loss = nll()
        loss.backward()
        return loss

    optimizer.step(closure)
    with torch.no_grad():
        eta = torch.nn.functional.softplus(eta_raw).numpy().reshape(-1)
        wall_db = float(torch.nn.functional.softplus(wall_raw))
        sigma_param = float(log_sigma.exp())
        reference = a.detach().numpy().copy()
        sensitivity = float(floor) if survey.unheard is not None else floor_seen
    eta_k = eta if config.per_beacon_eta else np.full(n_beacons, eta[0])
    unheard_beacons = heard == 0
    reference[unheard_beacons] = np.nan
    mu_grid = reference[None] - 10.0 * eta_k[None] * log_d - wall_db * walls  # (N, K) parametric mean per point
    means, mean_w = survey.point_means()
    resid = means - mu_grid  # (N, K), NaN where unheard

    shared_eta = float(np.median(eta_k[~unheard_beacons]))
    p_d0 = -float(np.nanmean(reference - layout.tx_power_db))
    offsets = np.nan_to_num(reference - layout.tx_power_db + p_d0)
    gp_info: dict = {}
    residual_maps = None
    loo = np.where(np.isfinite(resid), resid, np.nan)
    if config.residual_maps:
        if len(survey.points) > MAX_GP_POINTS:
            raise ConfigError(survey.source, "points", f"{len(survey.points)} surveyed points exceed the residual "
                              f"map's {MAX_GP_POINTS}; thin the survey or pass --no-residual-maps")
        grid_x, grid_y = _grid_axes(plan, config.map_step)
        if n_beacons * len(grid_x) * len(grid_y) > MAX_CELLS:
            raise ConfigError("--map-step", None, f"a {config.map_step:g} grid over {n_beacons} beacons exceeds "
                              f"{MAX_CELLS} cells")
        signal, length, noise = _fit_kernel(survey.points, resid)
        gp_info = {"signal_db": float(np.sqrt(np.mean(signal ** 2))), "length": length, "noise_db": noise}
        cells = np.stack(np.meshgrid(grid_x, grid_y, indexing="ij"), -1).reshape(-1, 2)
        residual_maps = np.zeros((n_beacons, len(grid_x), len(grid_y)))
        for b in range(n_beacons):
            ok = np.isfinite(resid[:, b])
            if ok.sum() < 2:
                continue
            surface, loo_b = _gp_posterior(survey.points[ok], resid[ok, b], cells, float(signal[b]), length, noise)
            residual_maps[b] = surface.reshape(len(grid_x), len(grid_y))
            loo[ok, b] = loo_b
    # sigma about the means the calibrated model predicts at unsurveyed points: the leave-one-out ones.
    centre = mu_grid + (resid - loo if config.residual_maps else 0.0)
    dev = survey.value - centre[p, k]
    ok = np.isfinite(dev)
    sigma = float(np.sqrt(np.sum(survey.weight[ok] * dev[ok] ** 2) / np.sum(survey.weight[ok])))

    radio_map = None
    if config.residual_maps or config.per_beacon_eta or np.any(np.abs(offsets) > 1e-9):
        radio_map = RadioMap(layout.beacon_ids, offsets, eta_k if config.per_beacon_eta else
                             np.full(n_beacons, np.nan), np.array([grid_x[0], grid_y[0]]) if config.residual_maps
                             else np.zeros(2), config.map_step if config.residual_maps else 1.0,
                             residual_maps if residual_maps is not None else np.zeros((n_beacons, 1, 1)))
    fitted = replace(model, p_d0_db=p_d0, eta=shared_eta, wall_loss_db=wall_db, sigma_db=sigma,
                     sensitivity_db=sensitivity, receiver_z=receiver_z, radio_map=radio_map)
    fits = []
    for b, bid in enumerate(layout.beacon_ids):
        ok = np.isfinite(resid[:, b])
        fits.append(BeaconFit(bid, int(ok.sum()), float(reference[b]), float(eta_k[b]),
                              _rms(resid[ok, b]), _rms(loo[ok, b])))
    profile = Profile(name=f"{base.name}_calibrated", model=fitted, source="",
                      description=f"calibrated from {survey.source}")
    return Calibration(profile, radio_map, tuple(fits), sigma_param, int(len(survey.value)), gp_info)


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values ** 2))) if len(values) else float("nan")


def _inv_softplus(x):
    x = np.maximum(np.asarray(x, dtype=np.float64), 1e-6)
    return x + np.log(-np.expm1(-x))


def _least_squares_start(log_d, walls, beacon, value, weight, n_beacons: int, per_beacon_eta: bool) -> dict:
    """Weighted linear least squares of v = a_k - 10 eta log_d - w walls (the Gaussian MLE without censoring)."""
    m = len(value)
    cols = [np.eye(n_beacons)[beacon]]
    cols.append((-10.0 * log_d)[:, None] * (np.eye(n_beacons)[beacon] if per_beacon_eta else np.ones((m, 1))))
    cols.append(-walls[:, None])
    x = np.concatenate(cols, 1)
    sw = np.sqrt(weight)[:, None]
    sol, *_ = np.linalg.lstsq(x * sw, value * sw[:, 0], rcond=None)
    ne = n_beacons if per_beacon_eta else 1
    eta = np.clip(sol[n_beacons:n_beacons + ne], 0.3, 8.0)
    wall = float(max(sol[-1], 0.0))
    resid = value - x @ np.concatenate([sol[:n_beacons], eta, [wall]])
    return {"reference": sol[:n_beacons], "eta": eta, "wall": wall,
            "sigma": float(np.sqrt(np.sum(weight * resid ** 2) / np.sum(weight)))}


def _grid_axes(plan: FloorPlan, step: float) -> tuple[np.ndarray, np.ndarray]:
    nx = max(2, int(math.ceil(plan.width / step)) + 1)
    ny = max(2, int(math.ceil(plan.height / step)) + 1)
    return np.arange(nx) * step, np.arange(ny) * step


def _sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


def _fit_kernel(points: np.ndarray, resid: np.ndarray) -> tuple[np.ndarray, float, float]:
    """
    Fit the squared-exponential GP kernel of the beacons' residuals.

    Return (signal s_b per beacon, length l, noise n) of the squared-exponential GP maximising the summed log
    marginal likelihood over the beacons' residuals (each beacon's own surveyed points). One length and one noise
    for all (they describe the building and the receiver), a signal amplitude per beacon (one beacon can be far off
    the textbook model where another is not). l is kept within [0.5, 20] floor units.
    """
    x = torch.as_tensor(points, dtype=torch.float64)
    d2 = _sq_dist(x, x)
    n_b = resid.shape[1]
    columns = [(b, torch.as_tensor(np.flatnonzero(np.isfinite(resid[:, b]))),
                torch.as_tensor(resid[np.isfinite(resid[:, b]), b])) for b in range(n_b)]
    columns = [(b, i, y) for b, i, y in columns if len(i) >= 2]
    spread = float(np.nanstd(resid)) if np.isfinite(resid).any() else 1.0
    raw = torch.tensor([math.log(max(spread, 0.1))] * n_b + [math.log(2.0), math.log(max(spread / 2, 0.1))],
                       dtype=torch.float64, requires_grad=True)

    def hyper():
        return raw[:n_b].exp(), 0.5 + 19.5 * torch.sigmoid(raw[n_b] - 1.0), raw[n_b + 1].exp() + 0.05

    def neg_mll():
        s, length, noise = hyper()
        total = torch.zeros((), dtype=torch.float64)
        for b, idx, y in columns:
            k = s[b] * s[b] * torch.exp(-0.5 * d2[idx][:, idx] / (length * length))
            k = k + (noise * noise) * torch.eye(len(idx), dtype=torch.float64)
            chol = torch.linalg.cholesky(k)
            alpha = torch.cholesky_solve(y[:, None], chol)
            total = total + 0.5 * (y[:, None] * alpha).sum() + torch.log(torch.diagonal(chol)).sum()
        return total

    opt = torch.optim.LBFGS([raw], max_iter=100, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = neg_mll()
        loss.backward()
        return loss

    if columns:
        opt.step(closure)
    s, length, noise = (t.detach() for t in hyper())
    return s.numpy().copy(), float(length), float(noise)


def _gp_posterior(points: np.ndarray, y: np.ndarray, cells: np.ndarray, s: float, length: float, noise: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(posterior mean at ``cells`` (C,), leave-one-out residual y_i - mu_-i (N,)) of the zero-mean GP."""
    x = torch.as_tensor(points, dtype=torch.float64)
    yt = torch.as_tensor(y, dtype=torch.float64)
    k = s * s * torch.exp(-0.5 * _sq_dist(x, x) / (length * length)) + noise * noise * torch.eye(len(x),
                                                                                                 dtype=torch.float64)
    k_inv = torch.cholesky_inverse(torch.linalg.cholesky(k))
    alpha = k_inv @ yt
    loo = (alpha / torch.diagonal(k_inv)).numpy()
    out = np.empty(len(cells))
    c = torch.as_tensor(cells, dtype=torch.float64)
    for s0 in range(0, len(cells), 65536):
        ks = s * s * torch.exp(-0.5 * _sq_dist(c[s0:s0 + 65536], x) / (length * length))
        out[s0:s0 + 65536] = (ks @ alpha).numpy()
    return out, loo


# ---- writing ------------------------------------------------------------------------------------------------------
def save_calibration(calibration: Calibration, out: Path) -> dict:
    """Write the profile YAML (``out``), its radio map (``out`` with ``.npz``) atomically; returns the paths."""
    model: LogDistanceModel = calibration.profile.model
    npz = out.with_suffix(".npz")
    data = {"name": out.stem, "description": calibration.profile.description, "model": "log_distance",
            "p_d0_db": round(model.p_d0_db, 4), "d0": model.d0, "eta": round(model.eta, 5),
            "sigma_db": round(model.sigma_db, 4), "wall_loss_db": round(model.wall_loss_db, 4),
            "tx_power_db": model.tx_power_db, "tx_power_bounds_db": list(model.tx_power_bounds_db),
            "sensitivity_db": round(model.sensitivity_db, 3), "d_min": model.d_min,
            "receiver_z": round(model.receiver_z, 4)}
    if calibration.radio_map is not None:
        save_radio_map(npz, calibration.radio_map)
        data["radio_map"] = npz.name
    text = ("# Calibrated by `beacon calibrate` from a survey: the log-distance fit, with per-beacon corrections\n"
            f"# (reference power, residual map) in {npz.name if calibration.radio_map is not None else '-'}.\n"
            + dump_yaml(data))
    atomic_write_text(out, text)
    return {"profile": str(out), "radio_map": str(npz) if calibration.radio_map is not None else None}


def histogram_survey_dict(points: np.ndarray, beacons: list[str], bins: np.ndarray, histograms: np.ndarray,
                          heights: np.ndarray | None = None, metadata: dict | None = None) -> dict:
    """Return a histogram survey as a mapping (YAML) for :func:`load_survey_observations`."""
    pts = np.asarray(points, float)
    if heights is not None:
        pts = np.concatenate([pts, np.asarray(heights, float)[:, None]], 1)
    out = {"format": HISTOGRAM_FORMAT, "beacons": list(beacons), "bins": np.asarray(bins, float).tolist(),
           "points": pts.tolist(), "histograms": np.asarray(histograms, float).round(6).tolist()}
    if metadata:
        out["metadata"] = metadata
    return out
