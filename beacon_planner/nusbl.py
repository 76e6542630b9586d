"""``nu-sbl``: beacon positions and non-uniform transmit powers for sequence-based localization (Deora &
Krishnamachari, "Harnessing Non-Uniform Transmit Power Levels for Improved Sequence Based Localization").

SBL locates a receiver to a *face*: a connected region of the floor where the order of the mean RSS values of the n
beacons is the same (:mod:`beacon_localizer.facemap`). The planner shrinks the faces:

* **Max-Area** objective: the area of the largest face under the ``log_distance`` mean model
  RSS_l(v) = P_l - P_d0 - 10 eta log10(d_lv / d0) - wall_loss_db * walls_lv. Equal powers give the bisector
  arrangement, unequal powers Apollonius circles |v - b_i| / |v - b_j| = 10^((P_i - P_j) / (10 eta)); walls enter
  through the path features and cut faces (a face never connects through a wall), the paper's stated future work.
* **mean-error** objective: the expected SBL error E||v - c(face(rss))|| under Gaussian fading, by Monte Carlo over a
  fixed, seeded set of sample points and standard-normal draws (common random numbers: every layout sees the same
  draws, so the annealer compares layouts, not noise).
* **Simulated annealing** (:mod:`beacon_planner.annealing`) over the powers of a fixed topology (``power``), the
  positions at equal power (``position``) or both (``joint``), powers within [--power-min, --power-max]. Besides
  random moves of one beacon, a share ``--target-moves`` of the moves (max-area) aims at the largest face: a beacon
  and its rank neighbour at a random cell of that face are made equal there, by power or by sliding the beacon
  along the ray from the cell, so their equal-RSS locus cuts the face (:meth:`MoveSet.toward`). With
  ``--refine-iterations`` the best layout is annealed further, with small moves, on a grid twice as fine.
* **Minimax polish** (:func:`polish`, ``--polish-steps``): annealed optima have many faces of nearly the largest
  area, which no one-beacon move shrinks together; trust-region linear programs over smoothed, differentiable face
  areas (:func:`soft_face_area`) move all beacons at once to shrink them all, each step confirmed on a fine grid.
* **ZOOM**: for each zone box, the powers alone are re-optimised so that Max-Area *inside the box* is minimal; the
  layout records one power vector per zone (a receiver known to be in a zone asks the beacons for its vector).

Faces are computed on a grid of cell size ``resolution`` (:class:`FaceAreaObjective`); moving one beacon only
recomputes that beacon's column of mean RSS and its n - 1 pairwise orders. A cell's rank vector is hashed as the XOR
of one random 64-bit key per pair (i, j), i < j, with RSS_i >= RSS_j, so a move XORs in the keys of the pairs whose
order flipped; cells sharing a hash are grouped with one sort and only the largest groups are split into connected
faces (8-neighbours not separated by a wall, as in the face map), largest first until no group can beat the best face.
"""
from __future__ import annotations

import argparse
import math
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage
from scipy.optimize import linprog
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from beacon_localizer.facemap import FaceMap, FaceMapBuilder, faces_from_values
from beacon_localizer.grids import Box, check_box
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import read_yaml
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import PathFeatures, path_features
from beacon_sim.layout import Layout
from beacon_sim.propagation import BeaconTensors, LogDistanceModel, Profile
from beacon_sim.scene import find_layout
from beacon_sim.validate import Fields

from .annealing import AnnealResult, Schedule, anneal
from .base import PlanRequest, PlanResult, Progress, register
from .handcrafted import regular_grid
from .nbp_text import floorplan_hash

OPTIMIZE = ("power", "position", "joint")
POLISH_MAX_CELLS = 2_000_000  # the polish finds every face on its grid each step: 2e6 cells take ~1 s
OBJECTIVES = ("max-area", "mean-error")
_PAIR_KEY_SEED = 0x5B1  # fixed: the hash keys are an implementation detail, not part of the user's seed


# ---- layouts being annealed ----------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class BeaconState:
    """Positions (n, 2) and transmit powers (n,) dBm of the n beacons."""

    positions: np.ndarray
    power_db: np.ndarray

    @property
    def count(self) -> int:
        return int(len(self.power_db))

    def changed(self, other: "BeaconState") -> np.ndarray:
        """Indices of the beacons whose position or power differs from ``other``."""
        moved = np.any(self.positions != other.positions, axis=1) | (self.power_db != other.power_db)
        return np.flatnonzero(moved)

    def tensors(self) -> BeaconTensors:
        n = self.count
        return BeaconTensors(torch.as_tensor(self.positions, dtype=torch.float64), torch.eye(n, dtype=torch.float64),
                             torch.as_tensor(self.power_db, dtype=torch.float64))


@dataclass(frozen=True)
class MoveSet:
    """Random moves of one beacon: its position (Gaussian, std ``step * position_step``, resampled until it lands in
    the free space), its power (Gaussian, std ``step * power_step``, reflected into ``bounds``), or either (joint)."""

    plan: FloorPlan
    optimize: str
    bounds: tuple[float, float]
    position_step: float
    power_step: float
    eta: float = 2.0  # path-loss exponent: how far a beacon moves for a given change of its RSS (targeted moves)

    def propose(self, state: BeaconState, rng: np.random.Generator, step: float) -> BeaconState:
        k = int(rng.integers(state.count))
        move_power = self._move_power(rng)
        if move_power:
            power = state.power_db.copy()
            power[k] = reflect(power[k] + rng.normal() * step * self.power_step, *self.bounds)
            return BeaconState(state.positions, power)
        positions = state.positions.copy()
        for _ in range(32):
            trial = positions[k] + rng.normal(size=2) * step * self.position_step
            trial = np.array([reflect(trial[0], 0.0, self.plan.width), reflect(trial[1], 0.0, self.plan.height)])
            if self.plan.is_free(trial[None])[0]:
                positions[k] = trial
                break
        return BeaconState(positions, state.power_db)

    def _move_power(self, rng: np.random.Generator) -> bool:
        return self.optimize == "power" or (self.optimize == "joint" and rng.random() < 0.5)

    def toward(self, state: BeaconState, rng: np.random.Generator, point: np.ndarray, rss: np.ndarray,
               step: float) -> BeaconState:
        """A move that cuts the face around ``point`` (mean dB ``rss`` (n,) there): a random beacon k and a beacon
        j next to it in the ranking at ``point`` are made equal there, so their equal-RSS locus passes through it.
        k gains d = rss_j - rss_k dB at ``point``: its power rises by d (else j's falls by d, if k's would leave the
        bounds), or it moves along the ray from ``point`` to distance |b_k - point| 10^(-d / (10 eta)) (exact without
        walls). A move that would leave the bounds or the free space is a random move instead."""
        n = state.count
        k = int(rng.integers(n))
        order = np.argsort(-rss, kind="stable")
        rank = int(np.flatnonzero(order == k)[0])
        neighbours = [int(order[r]) for r in (rank - 1, rank + 1) if 0 <= r < n]
        j = neighbours[int(rng.integers(len(neighbours)))]
        gain = float(rss[j] - rss[k])
        low, high = self.bounds
        if self._move_power(rng):
            power = state.power_db.copy()
            for beacon, change in ((k, gain), (j, -gain)):
                if low <= power[beacon] + change <= high:
                    power[beacon] += change
                    return BeaconState(state.positions, power)
            return self.propose(state, rng, step)
        offset = state.positions[k] - point
        distance = float(np.hypot(*offset))
        if distance > 0:
            trial = point + offset * 10.0 ** (-gain / (10.0 * self.eta))
            if 0 <= trial[0] <= self.plan.width and 0 <= trial[1] <= self.plan.height \
                    and self.plan.is_free(trial[None])[0]:
                positions = state.positions.copy()
                positions[k] = trial
                return BeaconState(positions, state.power_db)
        return self.propose(state, rng, step)


def reflect(value: float, low: float, high: float) -> float:
    """``value`` folded back into [low, high] (mirror at the bounds), so moves near a bound stay unbiased."""
    if high <= low:
        return float(low)
    span = high - low
    t = (value - low) % (2.0 * span)
    return float(low + (t if t <= span else 2.0 * span - t))


# ---- incremental mean RSS columns ----------------------------------------------------------------------------------
class SiteColumns:
    """Mean dB at fixed ``points`` from one beacon at a given site and power. The power-free part of the mean (path
    loss and walls, the model's ``mean_db`` at 0 dBm) of recently used sites is kept, so a power change or a
    rejected move costs no geometry: RSS_l = P_l + mean_db(site, 0 dBm)."""

    def __init__(self, plan: FloorPlan, model: LogDistanceModel, points: np.ndarray, *, cache_mb: float = 64.0):
        self.plan = plan
        self.model = model
        self.points = np.asarray(points, dtype=np.float64)
        self.keep = max(64, int(cache_mb * 2 ** 20 / (8 * max(1, len(self.points)))))  # >= 2 n: current + trial
        self._base: OrderedDict[tuple[float, float], np.ndarray] = OrderedDict()

    def base(self, position: np.ndarray) -> np.ndarray:
        key = (float(position[0]), float(position[1]))
        found = self._base.get(key)
        if found is None:
            site = np.array([key])
            features = path_features(self.plan, self.points, site, dtype=torch.float64)
            beacon = BeaconTensors(torch.from_numpy(site), torch.ones((1, 1), dtype=torch.float64),
                                   torch.zeros(1, dtype=torch.float64))
            found = self.model.mean_db(features, beacon)[:, 0].numpy()
            self._base[key] = found
            while len(self._base) > self.keep:
                self._base.popitem(last=False)
        else:
            self._base.move_to_end(key)
        return found

    def column(self, position: np.ndarray, power_db: float) -> np.ndarray:
        return self.base(position) + float(power_db)

    def matrix(self, state: BeaconState) -> np.ndarray:
        """(n, P): row l = mean dB of beacon l at every point."""
        return np.stack([self.column(p, w) for p, w in zip(state.positions, state.power_db)])


@contextmanager
def torch_threads(count: int):
    """Run with ``count`` torch intra-op threads: the annealer makes thousands of calls on small tensors, where
    the OpenMP fork/join of a second thread costs more than it saves (47x per log10 of 10^4 values, measured)."""
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def pair_keys(n: int) -> np.ndarray:
    """(n, n) symmetric random uint64 keys, one per beacon pair (fixed seed)."""
    rng = np.random.default_rng(_PAIR_KEY_SEED)
    keys = rng.integers(1, np.iinfo(np.uint64).max, size=(n, n), dtype=np.uint64, endpoint=True)
    return np.triu(keys, 1) + np.triu(keys, 1).T


def rank_hash(values: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Hash of each point's rank vector from ``values`` (n, P): XOR of keys[i, j] over pairs i < j with v_i >= v_j.

    ">=" ranks an exact tie with the lower index first, like the face map's stable argsort.
    """
    n, count = values.shape
    h = np.zeros(count, dtype=np.uint64)
    for i in range(n - 1):
        for j in range(i + 1, n):
            h ^= np.where(values[i] >= values[j], keys[i, j], np.uint64(0))
    return h


def hash_change(values: np.ndarray, k: int, new_row: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """What to XOR into :func:`rank_hash` when row ``k`` of ``values`` becomes ``new_row``: the keys of the pairs
    (k, j) whose order flips, (P,).

    With lo, hi the smaller and larger of the old and new value at a point, the bit v_k >= v_j (j > k) flips iff
    lo < v_j <= hi, and the bit v_j >= v_k (j < k) iff lo <= v_j < hi.
    """
    old_row = values[k]
    lo, hi = np.minimum(old_row, new_row), np.maximum(old_row, new_row)
    flipped = np.empty((len(values) - 1, values.shape[1]), dtype=bool)
    below, above = values[:k], values[k + 1:]
    np.logical_and(below >= lo, below < hi, out=flipped[:k])
    np.logical_and(above > lo, above <= hi, out=flipped[k:])
    delta = np.zeros(values.shape[1], dtype=np.uint64)
    cells = np.flatnonzero(flipped.any(0))  # a small move flips few cells: XOR only there
    if len(cells):
        other_keys = np.delete(keys[k], k)[:, None]
        delta[cells] = np.bitwise_xor.reduce(np.where(flipped[:, cells], other_keys, np.uint64(0)), axis=0)
    return delta


# ---- objectives --------------------------------------------------------------------------------------------------
class _GridObjective:
    """Shared state of the face-map objectives: the grid (and its wall-free neighbour pairs) of the face map, the mean
    RSS rows (n, G) of the current layout, and the trial bookkeeping of :class:`AnnealingProblem`."""

    def __init__(self, plan: FloorPlan, model: LogDistanceModel, resolution: float, box: Box | None = None):
        if model.kind != "log_distance":
            raise ConfigError("--propagation", None, "NU-SBL needs a log_distance profile")
        builder = FaceMapBuilder(plan, model, resolution, box)
        self.plan = plan
        self.model = model
        self.resolution = float(resolution)
        self.box = box
        self.grid = builder.grid
        self.pairs = builder.neighbour_pairs
        self.grid_columns = SiteColumns(plan, model, self.grid.points)
        self.state: BeaconState | None = None
        self.values: np.ndarray | None = None  # (n, G)
        self._pending = None

    def _updated_rows(self, state: BeaconState) -> list[tuple[int, np.ndarray]]:
        return [(int(k), self.grid_columns.column(state.positions[k], state.power_db[k]))
                for k in state.changed(self.state)]

    def face_map(self, state: BeaconState) -> FaceMap:
        """The full face map of ``state`` on this grid (for reporting)."""
        return faces_from_values(self.grid, self.pairs, self.grid_columns.matrix(state).T)


class FaceAreaObjective(_GridObjective):
    """Max-Area of a layout on a grid of cell size ``resolution`` over ``box`` (ZOOM) or the whole floor, updated
    incrementally (module docstring).

    The annealer's cost adds a smooth term to the largest face area A_max (floor units squared)::

        cost = A_max + (sum_g a_g^p)^(1/p)          (p = ``smoothing``; 0: cost = A_max)

    over the areas a_g of the rank-vector groups. A_max alone is flat for every move that leaves the largest face
    alone; the p-norm also rewards shrinking the other large faces. With p = 2 it is sqrt(A E[a]), E[a] = sum a^2 / A
    the area of the face around a uniformly drawn position. Measured on square40 (20000 moves, joint): N = 16
    reached A_max 2.8 m^2 with p = 2, 2.9 with p = 1.5, 4.0 with p = 4 and 5.0 with p = 8; N = 8: 19.3 (p = 2)
    against 20.3 (p = 4). The best layout is still chosen by A_max (:meth:`score`).
    """

    def __init__(self, plan: FloorPlan, model: LogDistanceModel, resolution: float, box: Box | None = None, *,
                 smoothing: float = 2.0):
        super().__init__(plan, model, resolution, box)
        if smoothing < 0:
            raise ConfigError("smoothing", None, f"must be >= 0, got {smoothing!r}")
        self.smoothing = float(smoothing)
        self.keys: np.ndarray | None = None
        self.hash: np.ndarray | None = None
        self.max_area = math.nan  # A_max of the layout last reset or tried
        self._open_floor = len(plan.segments) == 0
        self._largest_cells: np.ndarray | None = None  # of the current layout, computed on demand

    def reset(self, state: BeaconState) -> float:
        self.state = state
        self.values = self.grid_columns.matrix(state)
        self.keys = pair_keys(state.count)
        self.hash = rank_hash(self.values, self.keys)
        self._pending, self._largest_cells = None, None
        return self._cost(self.hash)

    def trial(self, state: BeaconState) -> float:
        rows = self._updated_rows(state)
        h = self.hash.copy()
        values = self.values
        if len(rows) > 1:
            values = values.copy()
        for k, row in rows:
            h ^= hash_change(values, k, row, self.keys)
            if len(rows) > 1:
                values[k] = row
        self._pending = (state, rows, h)
        return self._cost(h)

    def accept(self) -> None:
        state, rows, h = self._pending
        for k, row in rows:
            self.values[k] = row
        self.state, self.hash, self._pending, self._largest_cells = state, h, None, None

    def score(self) -> float:
        """Max-Area of the last reset or trial: what the best layout is chosen by (the cost is smoothed)."""
        return self.max_area

    def _cost(self, h: np.ndarray) -> float:
        counts = self.max_area_of(h)
        cost = self.max_area
        if self.smoothing:
            areas = counts * self.grid.cell_area
            top = areas.max()
            cost += top * float(np.sum((areas / top) ** self.smoothing) ** (1.0 / self.smoothing))
        return cost

    def max_area_of(self, h: np.ndarray) -> np.ndarray:
        """Sets :attr:`max_area` to the largest face area of hashes ``h``: groups of equal hash, split into connected
        faces largest group first. Returns the cells per group."""
        codes, counts = self._largest(h)
        self.max_area = len(codes) * self.grid.cell_area
        return counts

    def largest_face(self) -> np.ndarray:
        """Grid cells (indices) of the current layout's largest face (kept until the next accept or reset)."""
        if self._largest_cells is None:
            self._largest_cells = self._largest(self.hash)[0]
        return self._largest_cells

    def _largest(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(cells of the largest face of hashes ``h``, cells per hash group)."""
        codes, counts = np.unique(h, return_counts=True)
        best = np.empty(0, dtype=np.int64)
        for group in np.argsort(-counts, kind="stable"):
            if counts[group] <= len(best):
                break
            face = self._largest_component(np.flatnonzero(h == codes[group]))
            if len(face) > len(best):
                best = face
        return best, counts

    def _largest_component(self, cells: np.ndarray) -> np.ndarray:
        """The largest connected face among ``cells`` (grid points of one rank vector), as a subset of them."""
        if self._open_floor:  # no segment can separate neighbours: 8-connected labelling of the cells' bounding box
            index = self.grid.cell_index[cells]
            low = index.min(0)
            mask = np.zeros(tuple(index.max(0) - low + 1), dtype=bool)
            mask[index[:, 0] - low[0], index[:, 1] - low[1]] = True
            labels, count = ndimage.label(mask, structure=np.ones((3, 3), bool))
            if count <= 1:
                return cells
            label = labels[index[:, 0] - low[0], index[:, 1] - low[1]]
            return cells[label == np.argmax(np.bincount(label))]
        member = np.zeros(self.grid.count, dtype=bool)
        member[cells] = True
        edges = self.pairs[member[self.pairs[:, 0]] & member[self.pairs[:, 1]]]
        if len(edges) == 0:
            return cells[:1]
        local = np.searchsorted(cells, edges)
        graph = coo_matrix((np.ones(len(local), dtype=np.int8), (local[:, 0], local[:, 1])),
                           shape=(len(cells), len(cells)))
        _, comp = connected_components(graph, directed=False)
        return cells[comp == np.argmax(np.bincount(comp))]


class MeanErrorObjective(_GridObjective):
    """Expected SBL localization error (floor units) under the profile's fading, by Monte Carlo with common random
    numbers: ``points`` sample positions uniform over the free space of the box and ``draws`` standard-normal RSS
    draws each, fixed by ``seed``. Each layout's estimate of a draw is the centroid of the Kendall-nearest face
    (:meth:`FaceMap.match`); the cost is the mean distance to the true position."""

    def __init__(self, plan: FloorPlan, model: LogDistanceModel, resolution: float, box: Box | None = None, *,
                 points: int = 300, draws: int = 4, seed: int = 0):
        super().__init__(plan, model, resolution, box)
        rng = np.random.default_rng([seed, 7])
        x0, y0, x1, y1 = self.grid.box
        sample = np.empty((0, 2))
        while len(sample) < points:
            draw = rng.uniform((x0, y0), (x1, y1), size=(2 * points, 2))
            sample = np.concatenate([sample, draw[plan.is_free(draw)]])
        self.points = sample[:points]
        self.draws = int(draws)
        self._noise_rng = rng
        self.noise: np.ndarray | None = None  # (points * draws, n), drawn once the beacon count is known
        self.point_columns = SiteColumns(plan, model, self.points)
        self.point_values: np.ndarray | None = None  # (n, points)
        self.mean_error = math.nan  # of the last reset or trial

    def reset(self, state: BeaconState) -> float:
        if self.noise is None or self.noise.shape[1] != state.count:
            self.noise = self._noise_rng.standard_normal((len(self.points) * self.draws, state.count))
        self.state = state
        self.values = self.grid_columns.matrix(state)
        self.point_values = self.point_columns.matrix(state)
        self._pending = None
        return self._error(self.values, self.point_values)

    def trial(self, state: BeaconState) -> float:
        changed = state.changed(self.state)
        values, point_values = self.values.copy(), self.point_values.copy()
        for k in changed:
            values[k] = self.grid_columns.column(state.positions[k], state.power_db[k])
            point_values[k] = self.point_columns.column(state.positions[k], state.power_db[k])
        self._pending = (state, values, point_values)
        return self._error(values, point_values)

    def accept(self) -> None:
        self.state, self.values, self.point_values = self._pending
        self._pending = None

    def score(self) -> float:
        """The mean error of the last reset or trial (the cost itself)."""
        return self.mean_error

    def _error(self, values: np.ndarray, point_values: np.ndarray) -> float:
        faces = faces_from_values(self.grid, self.pairs, values.T)
        mean = np.repeat(point_values.T, self.draws, axis=0)
        rss = self.model.apply_floor(torch.from_numpy(mean + self.model.sigma_db * self.noise)).numpy()
        face, _ = faces.match(rss)
        truth = np.repeat(self.points, self.draws, axis=0)
        self.mean_error = float(np.linalg.norm(truth - faces.centroids[face], axis=1).mean())
        return self.mean_error


class NusblProblem:
    """An objective plus a move set: the :class:`AnnealingProblem` the annealer sees."""

    def __init__(self, objective: _GridObjective, moves: MoveSet, *, target: float = 0.0):
        self.objective = objective
        self.moves = moves
        # the share of moves aimed at the largest face (max-area only: the mean-error objective has no such face)
        self.target = float(target) if isinstance(objective, FaceAreaObjective) else 0.0

    def reset(self, state: BeaconState) -> float:
        return self.objective.reset(state)

    def trial(self, state: BeaconState) -> float:
        return self.objective.trial(state)

    def accept(self) -> None:
        self.objective.accept()

    def propose(self, state: BeaconState, rng: np.random.Generator, step: float) -> BeaconState:
        """A random move, or (a share ``target`` of them) one aimed at a random cell of the largest face."""
        if self.target and rng.random() < self.target:
            cells = self.objective.largest_face()
            cell = int(cells[rng.integers(len(cells))])
            return self.moves.toward(state, rng, self.objective.grid.points[cell], self.objective.values[:, cell],
                                     step)
        return self.moves.propose(state, rng, step)

    def score(self) -> float:
        return self.objective.score()


# ---- minimax polish -----------------------------------------------------------------------------------------------
def soft_face_area(plan: FloorPlan, model: LogDistanceModel, state: BeaconState, ranking: np.ndarray,
                   points: np.ndarray, spacing: float, *, width: float = 0.5) -> tuple[float, np.ndarray, np.ndarray]:
    """Smoothed area of the face with beacon order ``ranking`` (n,), strongest first, over sample ``points`` (P, 2)
    on a lattice of ``spacing``, and its gradient with respect to the positions (n, 2) and powers (n,)::

        A(b, P) = h^2 sum_v prod_k s(D_k(v) / (w h |grad_v D_k(v)|)),   D_k = RSS_sigma_k - RSS_sigma_k+1

    (s the logistic function, h = ``spacing``, w = ``width``): the indicator of the face (every consecutive pair in
    order) with each pair's dB margin turned into a signed distance to its equal-RSS locus (the spatial gradient by
    central differences, held constant), so the smoothing band is w h metres wide everywhere. The RSS is the model's
    ``mean_db`` with the distances as a differentiable function of the positions; wall crossings are held constant
    (their derivative is a delta)."""
    pts = torch.from_numpy(np.asarray(points, dtype=np.float64))
    positions = torch.tensor(state.positions, dtype=torch.float64, requires_grad=True)
    power = torch.tensor(state.power_db, dtype=torch.float64, requires_grad=True)
    walls = path_features(plan, points, state.positions, dtype=torch.float64)
    n = state.count
    beacons = BeaconTensors(positions, torch.eye(n, dtype=torch.float64), power)
    order = torch.as_tensor(np.asarray(ranking), dtype=torch.long)

    def rss(at: torch.Tensor) -> torch.Tensor:
        distance = torch.linalg.norm(at[:, None, :] - positions[None, :, :], dim=-1)
        return model.mean_db(PathFeatures(distance, walls.walls, walls.wall_loss), beacons)[:, order]

    values = rss(pts)
    with torch.no_grad():
        eps = 1e-4 * spacing
        steps = torch.tensor([[eps, 0.0], [0.0, eps]], dtype=torch.float64)
        grads = [(rss(pts + e) - rss(pts - e)) / (2 * eps) for e in steps]
        slope = torch.hypot(grads[0][:, :-1] - grads[0][:, 1:], grads[1][:, :-1] - grads[1][:, 1:]).clamp(min=1e-9)
    margin = (values[:, :-1] - values[:, 1:]) / (slope * width * spacing)
    area = torch.exp(torch.nn.functional.logsigmoid(margin).sum(1)).sum() * spacing ** 2
    area.backward()
    return float(area.detach()), positions.grad.numpy().copy(), power.grad.numpy().copy()


@dataclass(frozen=True)
class PolishConfig:
    """The minimax polish (:func:`polish`): ``steps`` linear programs at most, faces down to ``face_share`` of the
    largest (at most ``max_faces``) in each, a trust region starting at ``radius`` (metres for positions, dB for
    powers) and ending the polish below ``min_radius``."""

    steps: int = 20
    resolution: float = 0.05  # grid the faces are found and Max-Area is judged on
    face_share: float = 0.6
    max_faces: int = 150
    radius: float = 0.05
    max_radius: float = 1.0
    min_radius: float = 1e-3
    window: float = 0.3  # sample points extend this far around a face's cells (the face may grow)


@dataclass
class PolishResult:
    state: BeaconState
    max_area: float  # on the polish grid
    start_max_area: float
    steps: int = 0
    accepted: int = 0
    cancelled: bool = False


def polish(plan: FloorPlan, model: LogDistanceModel, state: BeaconState, optimize: str,
           bounds: tuple[float, float], config: PolishConfig, box: Box | None = None, report=None) -> PolishResult:
    """Shrink the largest faces together by sequential linear programming (minimax with a trust region).

    Annealing moves one beacon at a time; its optima have many faces of nearly the same largest area (N = 16 on
    square40: 10 within 10 %), and no single-beacon move shrinks them all. With F of them tied and 2n (or 3n)
    variables, a joint move that shrinks all of them exists unless the F gradients are positively dependent. Each
    step finds the connected faces of the current layout on the polish grid, takes those of at least ``face_share``
    of the largest, linearises their areas A_f(x) with :func:`soft_face_area` and solves the LP::

        min t   s.t.   A_f + g_f . dx <= t  (every such face f),   |dx_i| <= r,   x + dx within the floor / bounds

    (``scipy.optimize.linprog``, HiGHS). The step is kept unless the grid's Max-Area rises: r grows 1.5x when it
    falls, stays when it is unchanged (a step smaller than a cell may not change the count: the LP's faces still
    shrank), and halves when the step is refused; the polish ends after ``config.steps`` LPs or when
    r < ``min_radius``. So it never returns a layout worse than ``state`` on its grid. It ends in a local minimax
    optimum of the linearisation or where steps the LP predicts to help are refused: faces merging (two faces of
    one rank vector, as the face between them vanishes) are invisible to the gradients.
    ``report(step, max_area) -> True`` stops it (the best layout so far is kept)."""
    objective = FaceAreaObjective(plan, model, config.resolution, box, smoothing=0.0)
    objective.reset(state)
    grid, n = objective.grid, state.count
    move_positions, move_power = optimize in ("position", "joint"), optimize in ("power", "joint")
    low, high = bounds
    result = PolishResult(state, objective.max_area, objective.max_area)
    radius, spacing = config.radius, config.resolution

    def linearised(cells: np.ndarray) -> tuple[float, np.ndarray]:
        """Grid area of ``cells`` (one rank vector) and the gradient of its smoothed area in the LP's variables."""
        xy = grid.points[cells]
        (x0, y0), (x1, y1) = xy.min(0) - config.window, xy.max(0) + config.window
        gx, gy = np.meshgrid(np.arange(max(x0, grid.box[0]) + spacing / 2, min(x1, grid.box[2]), spacing),
                             np.arange(max(y0, grid.box[1]) + spacing / 2, min(y1, grid.box[3]), spacing),
                             indexing="ij")
        points = np.stack([gx.ravel(), gy.ravel()], 1)
        ranking = np.argsort(-objective.values[:, cells[0]], kind="stable")
        _, d_pos, d_power = soft_face_area(plan, model, result.state, ranking, points[plan.is_free(points)], spacing)
        return len(cells) * grid.cell_area, np.concatenate(([d_pos.ravel()] if move_positions else []) +
                                                            ([d_power] if move_power else []))

    for step in range(config.steps):
        faces = faces_from_values(grid, objective.pairs, objective.values.T)
        keep = min(int(np.sum(faces.counts >= config.face_share * faces.counts[0])), config.max_faces)
        constraints = [linearised(np.flatnonzero(faces.cell_face == f)) for f in range(keep)]
        areas = np.array([a for a, _ in constraints])
        gradients = np.array([g for _, g in constraints])
        count = gradients.shape[1]
        current = result.state
        limits = [(-radius, radius)] * count
        if move_positions:
            for i in range(n):
                for axis, extent in enumerate((plan.width, plan.height)):
                    x = current.positions[i, axis]
                    limits[2 * i + axis] = (max(-radius, -x), min(radius, extent - x))
        if move_power:
            for i in range(n):
                p = current.power_db[i]
                limits[count - n + i] = (max(-radius, low - p), min(radius, high - p))
        lp = linprog(np.r_[np.zeros(count), 1.0], A_ub=np.hstack([gradients, -np.ones((len(areas), 1))]),
                     b_ub=-areas, bounds=limits + [(None, None)], method="highs")
        result.steps += 1
        accepted = improved = False
        if lp.status == 0:
            dx = lp.x[:count]
            positions, power = current.positions, current.power_db
            if move_positions:
                positions = np.clip(positions + dx[:2 * n].reshape(n, 2), 0.0, (plan.width, plan.height))
            if move_power:
                power = np.clip(power + dx[count - n:], low, high)
            candidate = BeaconState(positions, power)
            if plan.is_free(candidate.positions[candidate.changed(current)]).all():
                objective.trial(candidate)
                if objective.max_area <= result.max_area:
                    improved = objective.max_area < result.max_area
                    objective.accept()
                    result.state, result.max_area, accepted = candidate, objective.max_area, True
        result.accepted += accepted
        if improved:
            radius = min(radius * 1.5, config.max_radius)
        elif not accepted:
            radius /= 2
        if report is not None and report(step + 1, result.max_area):
            result.cancelled = True
            break
        if radius < config.min_radius:
            break
    return result


# ---- configuration ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Zone:
    name: str
    box: Box


@dataclass(frozen=True)
class NusblConfig:
    optimize: str = "joint"
    objective: str = "max-area"
    power_bounds: tuple[float, float] = (-10.0, 10.0)
    iterations: int = 8000  # one long run beat several short ones at equal time (see benchmarks/reproduce_nusbl.py)
    restarts: int = 1
    resolution: float | None = None  # None: 1/200 of the floor's longer side
    topology: str = "grid"  # "grid" or a layout file whose positions (and powers) start the search
    zones: tuple[Zone, ...] = ()
    error_points: int = 300  # mean-error: Monte Carlo sample positions
    error_draws: int = 4  # mean-error: fading draws per position
    smoothing: float = 2.0  # max-area: p of the p-norm of the face areas added to the cost (0: none)
    target_moves: float = 0.5  # max-area: share of the moves aimed at the largest face (MoveSet.toward)
    refine_iterations: int = 0  # max-area: moves of a final anneal of the best layout on a grid twice as fine
    polish_steps: int = 20  # max-area: linear programs of the minimax polish (:func:`polish`) at the end (0: none)
    polish_resolution: float | None = None  # its grid; None: a quarter of the anneal grid's cell
    seed: int = 0

    def schedule(self) -> Schedule:
        return Schedule(iterations=self.iterations, restarts=self.restarts)

    def refine_schedule(self) -> Schedule:
        """The refinement from the best layout: one run, moves a tenth of full size falling to 1/100, started
        cool (the average uphill probe accepted with probability 0.2) and cooled 100-fold."""
        return Schedule(iterations=self.refine_iterations, restarts=1, initial_acceptance=0.2, final_ratio=1e-2,
                        first_step=0.1, min_step=0.01)

    def grid_resolution(self, plan: FloorPlan) -> float:
        return self.resolution if self.resolution is not None else max(plan.width, plan.height) / 200.0

    def polish_config(self, plan: FloorPlan) -> PolishConfig:
        """The polish on ``polish_resolution``, by default a quarter of the anneal grid's cell (but no finer than
        :data:`POLISH_MAX_CELLS` cells over the floor)."""
        resolution = self.polish_resolution
        if resolution is None:
            resolution = max(self.grid_resolution(plan) / 4, math.sqrt(plan.width * plan.height / POLISH_MAX_CELLS))
        return PolishConfig(steps=self.polish_steps, resolution=resolution)


def _flag(key: str) -> str:
    return f"--{key.replace('_', '-')}"


def _option(options: dict, key: str, default, kind):
    value = options.get(key)
    if value is None:
        return default
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ConfigError(_flag(key), None, f"expected an integer, got {value!r}")
        return int(value)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not math.isfinite(float(value)):
            raise ConfigError(_flag(key), None, f"expected a finite number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ConfigError(_flag(key), None, f"expected a string, got {value!r}")
    return value


def check_profile(profile: Profile) -> LogDistanceModel:
    if profile.kind != "log_distance":
        raise ConfigError(profile.source or profile.name, "model",
                          f"nu-sbl plans for sequence-based localization under a log_distance profile; "
                          f"{profile.name!r} is {profile.kind!r} (pass --propagation sbl_paper)")
    return profile.model


def config_from_request(request: PlanRequest) -> NusblConfig:
    """Validated :class:`NusblConfig` from ``request.options`` (parsed flags or node parameters; None = default)."""
    model = check_profile(request.profile)
    opts = request.options or {}
    d = NusblConfig()
    optimize = _option(opts, "optimize", d.optimize, str)
    if optimize not in OPTIMIZE:
        raise ConfigError("--optimize", None, f"expected one of {', '.join(OPTIMIZE)}, got {optimize!r}")
    objective = _option(opts, "objective", d.objective, str)
    if objective not in OBJECTIVES:
        raise ConfigError("--objective", None, f"expected one of {', '.join(OBJECTIVES)}, got {objective!r}")
    low = _option(opts, "power_min", float(model.tx_power_bounds_db[0]), float)
    high = _option(opts, "power_max", float(model.tx_power_bounds_db[1]), float)
    if low > high:
        raise ConfigError("--power-min", None, f"{low:g} dB is above --power-max {high:g} dB")
    smoothing = _option(opts, "smoothing", d.smoothing, float)
    if smoothing < 0:
        raise ConfigError("--smoothing", None, f"must be >= 0, got {smoothing:g}")
    target_moves = _option(opts, "target_moves", d.target_moves, float)
    if not 0.0 <= target_moves <= 1.0:
        raise ConfigError("--target-moves", None, f"must be in [0, 1], got {target_moves:g}")
    resolution = _option(opts, "resolution", None, float)
    if resolution is not None and resolution <= 0:
        raise ConfigError("--resolution", None, f"must be > 0, got {resolution:g}")
    polish_resolution = _option(opts, "polish_resolution", None, float)
    if polish_resolution is not None and polish_resolution <= 0:
        raise ConfigError("--polish-resolution", None, f"must be > 0, got {polish_resolution:g}")
    ints = {}
    for key, default, minimum in (("iterations", d.iterations, 1), ("restarts", d.restarts, 1),
                                  ("error_points", d.error_points, 1), ("error_draws", d.error_draws, 1),
                                  ("refine_iterations", d.refine_iterations, 0),
                                  ("polish_steps", d.polish_steps, 0)):
        ints[key] = _option(opts, key, default, int)
        if ints[key] < minimum:
            raise ConfigError(_flag(key), None, f"must be >= {minimum}, got {ints[key]}")
    config = NusblConfig(optimize=optimize, objective=objective, power_bounds=(low, high), resolution=resolution,
                         smoothing=smoothing, target_moves=target_moves, polish_resolution=polish_resolution,
                         topology=_option(opts, "topology", d.topology, str), seed=int(request.seed),
                         zones=parse_zones(request.plan, opts.get("zoom")), **ints)
    if polish_resolution is not None and request.plan.width * request.plan.height / polish_resolution ** 2 \
            > POLISH_MAX_CELLS:
        raise ConfigError("--polish-resolution", None, f"{polish_resolution:g} gives more than {POLISH_MAX_CELLS:,} "
                                                       f"cells on the {request.plan.width:g} x "
                                                       f"{request.plan.height:g} floor")
    if config.resolution is not None and config.resolution > min(request.plan.width, request.plan.height) / 4:
        raise ConfigError("--resolution", None, f"{config.resolution:g} is too coarse for the "
                                                f"{request.plan.width:g} x {request.plan.height:g} floor")
    return config


def parse_zones(plan: FloorPlan, value) -> tuple[Zone, ...]:
    """``--zoom``: boxes [x0, y0, x1, y1] (repeatable) and/or zones files; each box must lie inside the floor.

    Zones file (YAML)::

        zones:                       # a list of boxes ...
          - [0, 0, 20, 20]
          - {name: north, box: [0, 20, 40, 40]}
        # ... or a partition of the floor:  zones: {grid: [nx, ny]}
    """
    if value is None or (isinstance(value, (list, tuple)) and len(value) == 0):
        return ()
    items = [value] if isinstance(value, str) or _is_box(value) else list(value)
    zones: list[Zone] = []
    for item in items:
        if isinstance(item, (list, tuple)) and len(item) == 1 and isinstance(item[0], str) and not _is_number(item[0]):
            item = item[0]
        if isinstance(item, (str, Path)):
            zones += zones_from_file(plan, item)
            continue
        if not _is_box(item):
            raise ConfigError("--zoom", None, f"expected x0 y0 x1 y1 or a zones file, got {item!r}")
        zones.append(Zone(f"zone{len(zones)}", _zone_box(plan, item, "--zoom", None)))
    return tuple(zones)


def _is_number(text) -> bool:
    try:
        float(text)
        return True
    except (TypeError, ValueError):
        return False


def _is_box(value) -> bool:
    return isinstance(value, (list, tuple)) and len(value) == 4 and all(_is_number(v) for v in value)


def _zone_box(plan: FloorPlan, box, source: str, field: str | None) -> Box:
    try:
        return check_box(plan, [float(v) for v in box])
    except ConfigError as exc:
        raise ConfigError(source, field, exc.message) from None


def zones_from_file(plan: FloorPlan, path) -> list[Zone]:
    source = str(path)
    if not Path(source).is_file():
        raise ConfigError("--zoom", None, f"{source!r} is neither x0 y0 x1 y1 nor a zones file")
    f = Fields(read_yaml(source), source)
    f.unknown_keys(["zones"])
    raw = f.raw("zones")
    if isinstance(raw, dict):
        g = f.mapping("zones")
        g.unknown_keys(["grid"])
        shape = g.sequence("grid")
        if len(shape) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in shape):
            raise g.error("grid", f"expected two positive integers [nx, ny], got {shape!r}")
        nx, ny = shape
        dx, dy = plan.width / nx, plan.height / ny
        return [Zone(f"zone{ix}_{iy}", (ix * dx, iy * dy, (ix + 1) * dx, (iy + 1) * dy))
                for ix in range(nx) for iy in range(ny)]
    zones = []
    for i, item in enumerate(f.sequence("zones")):
        field = f"zones[{i}]"
        if isinstance(item, dict):
            zf = Fields(item, source, field)
            zf.unknown_keys(["name", "box"])
            box, name = zf.raw("box"), zf.string("name", f"zone{i}")
            field = f"{field}.box"
        else:
            box, name = item, f"zone{i}"
        if not _is_box(box):
            raise ConfigError(source, field, f"expected [x0, y0, x1, y1], got {box!r}")
        zones.append(Zone(name, _zone_box(plan, box, source, field)))
    if not zones:
        raise f.error("zones", "no zone given")
    return zones


# ---- the planner --------------------------------------------------------------------------------------------------
def start_state(request: PlanRequest, config: NusblConfig) -> BeaconState:
    """The search's first state: the ``--topology`` (a regular grid, or a layout file's beacons) at equal power (the
    profile's default power folded into the bounds), or at the layout file's powers for power/joint optimisation."""
    plan, model = request.plan, request.profile.model
    low, high = config.power_bounds
    equal = float(np.clip(model.tx_power_db, low, high))
    if config.topology == "grid":
        if request.beacons is None:
            raise ConfigError("--beacons", None, "nu-sbl needs a beacon count (or --topology LAYOUT.yaml)")
        n = int(request.beacons)
        if n < 2:
            raise ConfigError("--beacons", None, f"sequence-based localization needs at least 2 beacons, got {n}")
        # Cells up to 2:1 so that N = 8 gives the 2 x 4 lattice rather than 3 x 3 less one.
        return BeaconState(regular_grid(plan, n, max_cell_aspect=2.0), np.full(n, equal))
    layout = find_layout(config.topology, source="--topology")
    layout.validate(plan)
    n = layout.count
    if request.beacons is not None and request.beacons != n:
        raise ConfigError("--beacons", None, f"--topology {config.topology} has {n} beacons, not {request.beacons}")
    if n < 2:
        raise ConfigError("--topology", None, f"sequence-based localization needs at least 2 beacons, got {n}")
    power = np.clip(np.asarray(layout.tx_power_db, float), low, high)
    return BeaconState(np.asarray(layout.positions, float), power if config.optimize != "position"
                       else np.full(n, equal))


def random_state(plan: FloorPlan, start: BeaconState, optimize: str, bounds: tuple[float, float],
                 rng: np.random.Generator) -> BeaconState:
    """A restart's start: what is optimised drawn uniformly (free space / power bounds), the rest as in ``start``."""
    n = start.count
    positions = start.positions if optimize == "power" else plan.sample_free(n, rng)
    power = start.power_db if optimize == "position" else rng.uniform(*bounds, size=n)
    return BeaconState(positions, power)


def build_objective(plan: FloorPlan, model: LogDistanceModel, config: NusblConfig, box: Box | None = None):
    if config.objective == "mean-error":
        # The Monte Carlo matcher needs the whole face map per evaluation: a grid twice as coarse keeps it affordable.
        return MeanErrorObjective(plan, model, 2 * config.grid_resolution(plan), box, points=config.error_points,
                                  draws=config.error_draws, seed=config.seed)
    return FaceAreaObjective(plan, model, config.grid_resolution(plan), box, smoothing=config.smoothing)


def optimise(plan: FloorPlan, model: LogDistanceModel, start: BeaconState, config: NusblConfig, *,
             optimize: str | None = None, box: Box | None = None, objective=None, rng: np.random.Generator,
             report=None, polish_report=None) -> AnnealResult:
    """Anneal from ``start`` (restart 0) and random restarts; powers only, positions only or both.

    Each restart runs the whole pipeline and the best final layout wins (by its last stage's score, so every
    restart is judged on the same grid): the anneal; with ``refine_iterations`` (max-area) an anneal of its best
    layout on a grid twice as fine, with small moves (:meth:`NusblConfig.refine_schedule`: the coarse grid's
    Max-Area of a layout tuned to it understates the continuum's, the finer grid's much less so); with
    ``polish_steps`` (max-area) the minimax polish (:func:`polish`, on :meth:`NusblConfig.polish_config`'s grid;
    ``polish_report(restart, step, max_area) -> True`` stops it). The polish's optimum depends on the basin more
    than on the annealed score (N = 16 joint, five seeds: 1.85-2.27 m^2 polished from 2.2-2.6 annealed), hence per
    restart.
    The result's state is the winning layout, its score and cost its final score; ``evaluations`` counts each
    polish step once and ``restart_costs`` holds each stage's best score, restart by restart."""
    optimize = optimize or config.optimize
    low, high = config.power_bounds
    moves = MoveSet(plan, optimize, (low, high), position_step=0.25 * max(plan.width, plan.height),
                    power_step=max(0.5 * (high - low), 1e-9), eta=model.eta)
    objective = objective or build_objective(plan, model, config, box)
    problem = NusblProblem(objective, moves, target=config.target_moves)
    max_area = isinstance(objective, FaceAreaObjective)
    schedule = replace(config.schedule(), restarts=1)
    finer = FaceAreaObjective(plan, model, objective.resolution / 2, objective.box, smoothing=objective.smoothing) \
        if config.refine_iterations and max_area else None
    best: AnnealResult | None = None
    totals = AnnealResult(start, math.nan, math.nan)  # counts over every stage of every restart

    def absorb(stage: AnnealResult) -> AnnealResult:
        totals.evaluations += stage.evaluations
        totals.restart_costs += stage.restart_costs
        totals.temperatures += stage.temperatures
        return stage

    with torch_threads(1):
        for r in range(config.restarts):
            first = start if r == 0 else random_state(plan, start, optimize, (low, high), rng)
            forward = None if report is None else (lambda _r, k, b, c, r=r: report(r, k, b, c))
            result = absorb(anneal(problem, lambda _r, g: first, schedule, rng, forward))
            if r == 0:
                totals.start_cost, totals.start_score = result.start_cost, result.start_score
            if finer is not None and not result.cancelled:
                result = absorb(anneal(NusblProblem(finer, moves, target=config.target_moves),
                                       lambda _r, g, s=result.state: s, config.refine_schedule(), rng))
            if config.polish_steps and max_area and not result.cancelled:
                forward_polish = None if polish_report is None else (lambda k, a, r=r: polish_report(r, k, a))
                polished = polish(plan, model, result.state, optimize, (low, high), config.polish_config(plan),
                                  objective.box, forward_polish)
                result.state, result.score, result.cost = polished.state, polished.max_area, polished.max_area
                result.cancelled = polished.cancelled
                totals.evaluations += polished.steps
                totals.restart_costs.append(polished.max_area)
            if best is None or (result.score, result.cost) < (best.score, best.cost):
                best = result
            if result.cancelled:
                best.cancelled = True
                break
    best.start_cost, best.start_score = totals.start_cost, totals.start_score
    best.evaluations, best.restart_costs, best.temperatures = totals.evaluations, totals.restart_costs, \
        totals.temperatures
    return best


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = NusblConfig()
    parser.add_argument("--optimize", choices=OPTIMIZE, default=d.optimize,
                        help="what the annealer changes: power (of the --topology), position (equal power) or joint "
                             f"(default {d.optimize})")
    parser.add_argument("--objective", choices=OBJECTIVES, default=d.objective,
                        help="max-area (largest SBL face) or mean-error (Monte Carlo SBL error under the profile's "
                             f"fading) (default {d.objective})")
    parser.add_argument("--zoom", nargs="+", action="append", metavar=("X0|FILE", "Y0 X1 Y1"),
                        help="ZOOM zone: re-optimise the powers for Max-Area inside this box (repeatable), or a "
                             "zones YAML file (zones: [[x0, y0, x1, y1], ...] or zones: {grid: [nx, ny]})")
    parser.add_argument("--power-min", type=float, metavar="DB", help="lowest transmit power (default: the "
                                                                      "profile's tx_power_bounds_db)")
    parser.add_argument("--power-max", type=float, metavar="DB", help="highest transmit power (default: the "
                                                                      "profile's tx_power_bounds_db)")
    parser.add_argument("--iterations", type=int, default=d.iterations, help=f"annealing moves per restart "
                                                                             f"(default {d.iterations})")
    parser.add_argument("--restarts", type=int, default=d.restarts, help="annealing runs, the first from the "
                                                                         f"topology (default {d.restarts})")
    parser.add_argument("--resolution", type=float, metavar="STEP", help="face-map cell size (default 1/200 of the "
                                                                         "longer side)")
    parser.add_argument("--topology", default=d.topology, metavar="grid|LAYOUT",
                        help="start: a regular grid of --beacons N, or a layout file (fixed positions for "
                             "--optimize power)")
    parser.add_argument("--smoothing", type=float, default=d.smoothing, metavar="P",
                        help="max-area: the annealer minimises A_max + p-norm of the face areas (0: A_max alone) "
                             f"(default {d.smoothing:g})")
    parser.add_argument("--target-moves", type=float, default=d.target_moves, metavar="SHARE",
                        help="max-area: share of the moves aimed at the largest face (a beacon and its rank "
                             "neighbour made equal at a random cell of it, by power or by moving the beacon) "
                             f"(default {d.target_moves:g})")
    parser.add_argument("--refine-iterations", type=int, default=d.refine_iterations, metavar="K",
                        help="max-area: then anneal the best layout K moves more on a grid twice as fine, with small "
                             f"moves (default {d.refine_iterations})")
    parser.add_argument("--polish-steps", type=int, default=d.polish_steps, metavar="K",
                        help="max-area: then shrink the largest faces together, all beacons moving at once, by up to "
                             f"K trust-region linear programs (default {d.polish_steps}; 0: off)")
    parser.add_argument("--polish-resolution", type=float, metavar="STEP",
                        help="face grid of the polish (default: a quarter of --resolution)")
    parser.add_argument("--error-points", type=int, default=d.error_points,
                        help=f"mean-error: Monte Carlo positions (default {d.error_points})")
    parser.add_argument("--error-draws", type=int, default=d.error_draws,
                        help=f"mean-error: fading draws per position (default {d.error_draws})")


def _round(x: float) -> float:
    return float(round(float(x), 4))


@register("nu-sbl", "NU-SBL (Deora & Krishnamachari): anneal beacon positions and/or transmit powers to shrink the "
                    "largest SBL face; ZOOM power vectors per zone (log_distance profiles)",
          add_arguments, default_propagation="sbl_paper")
def plan_nusbl(request: PlanRequest, progress: Progress) -> PlanResult:
    config = config_from_request(request)
    plan, model = request.plan, request.profile.model
    start = start_state(request, config)
    seeds = np.random.SeedSequence(config.seed).spawn(1 + len(config.zones))
    runs = 1 + len(config.zones)

    # Progress: each run (the layout, then each zone) an equal share, split equally over its restarts; within a
    # restart the annealing takes the first 90 % and the polish (if any) the rest.
    anneal_share = 0.9 if config.objective == "max-area" and config.polish_steps else 1.0

    def fraction(run: int, restart: int, part: float) -> float:
        return (run + (restart + part) / config.restarts) / runs

    def reporter(run: int, label: str):
        def report(restart: int, k: int, best: float, current: float) -> bool:
            progress(fraction(run, restart, anneal_share * k / config.iterations), label, restart=restart + 1,
                     best=round(best, 3), current=round(current, 3))
            return progress.cancelled()
        return report

    def polish_reporter(run: int, label: str):
        def report(restart: int, step: int, max_area: float) -> bool:
            progress(fraction(run, restart, anneal_share + (1 - anneal_share) * step / config.polish_steps),
                     f"{label}: polish", restart=restart + 1, step=f"{step}/{config.polish_steps}",
                     max_area=round(max_area, 3))
            return progress.cancelled()
        return report

    progress(0.0, "annealing")
    result = optimise(plan, model, start, config, rng=np.random.default_rng(seeds[0]),
                      report=reporter(0, config.objective), polish_report=polish_reporter(0, config.objective))
    best: BeaconState = result.state
    resolution = config.grid_resolution(plan)
    faces = FaceAreaObjective(plan, model, resolution).face_map(best)
    finer = FaceAreaObjective(plan, model, resolution / 2).face_map(best)
    metadata = {"objective": config.objective, "optimize": config.optimize, "topology": config.topology,
                "max_area": _round(faces.max_area), "face_count": faces.face_count,
                "mean_area": _round(faces.mean_area),
                "start_max_area": _round(FaceAreaObjective(plan, model, resolution).face_map(start).max_area),
                "resolution": _round(faces.grid.cell[0]),
                # the same layout on a grid twice as fine: how far the grid's Max-Area is from the continuum's
                "max_area_check": _round(finer.max_area), "check_resolution": _round(finer.grid.cell[0]),
                "power_bounds_db": list(config.power_bounds), "iterations": config.iterations,
                "restarts": config.restarts, "evaluations": result.evaluations}
    if config.objective == "max-area" and config.polish_steps:
        # the polish judged the layout on its own, finer grid: its Max-Area there
        metadata.update(polish_max_area=_round(result.score),
                        polish_resolution=_round(config.polish_config(plan).resolution),
                        polish_steps=config.polish_steps)
    if config.objective == "mean-error":
        metadata.update(mean_error=_round(result.score), start_mean_error=_round(result.start_score))
    zones = []
    for z, zone in enumerate(config.zones):
        if progress.cancelled():
            break
        zone_config = replace(config, objective="max-area")
        objective = FaceAreaObjective(plan, model, config.grid_resolution(plan), zone.box,
                                      smoothing=config.smoothing)
        zres = optimise(plan, model, best, zone_config, optimize="power", objective=objective,
                        rng=np.random.default_rng(seeds[1 + z]), report=reporter(1 + z, f"zone {zone.name}"),
                        polish_report=polish_reporter(1 + z, f"zone {zone.name}"))
        zones.append({"name": zone.name, "box": [float(v) for v in zone.box],
                      "tx_power_db": [_round(p) for p in zres.state.power_db],
                      "max_area": _round(objective.face_map(zres.state).max_area),
                      "start_max_area": _round(objective.face_map(best).max_area)})
        result.cancelled |= zres.cancelled
    if zones:
        metadata["zones"] = zones
    metadata["cancelled"] = result.cancelled
    n = best.count
    layout = Layout(positions=best.positions.copy(), channel=np.arange(n), tx_power_db=best.power_db.copy(),
                    channels=n, floorplan=request.floorplan_ref, propagation=request.propagation_ref,
                    floorplan_hash=floorplan_hash(plan), metadata=metadata)
    progress(1.0, "done", max_area=metadata["max_area"], faces=faces.face_count)
    summary = {k: metadata[k] for k in ("max_area", "max_area_check", "polish_max_area", "start_max_area",
                                        "face_count", "mean_area", "evaluations") if k in metadata}
    if zones:
        summary["zone_max_area"] = [z["max_area"] for z in zones]
    if config.objective == "mean-error":
        summary["mean_error"] = metadata["mean_error"]
    return PlanResult(layout, summary=summary)
