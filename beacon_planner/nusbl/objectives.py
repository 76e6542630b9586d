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
The annealer's objectives on a face-map grid and the problem it solves.

:class:`FaceAreaObjective` (Max-Area, updated incrementally through the rank hashes, plus a p-norm of the face areas)
and :class:`MeanErrorObjective` (the Monte Carlo SBL error under fading, with common random numbers) work over the
shared grid state of ``_GridObjective``; :class:`NusblProblem` joins an objective and a
:class:`~beacon_planner.nusbl.moves.MoveSet` into the problem :func:`beacon_planner.annealing.anneal` solves.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from beacon_localizer.facemap import FaceMap, FaceMapBuilder, faces_from_values
from beacon_localizer.grids import Box
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.propagation import LogDistanceModel

from .moves import BeaconState, MoveSet
from .ranks import SiteColumns, hash_change, pair_keys, rank_hash


class _GridObjective:
    """
    Shared state of the face-map objectives.

    It holds the grid (and its wall-free neighbour pairs) of the face map, the mean RSS rows (n, G) of the current
    layout, and the trial bookkeeping of :class:`AnnealingProblem`.
    """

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
        """Return the full face map of ``state`` on this grid (for reporting)."""
        return faces_from_values(self.grid, self.pairs, self.grid_columns.matrix(state).T)


class FaceAreaObjective(_GridObjective):
    """
    Max-Area of a layout on a grid, updated incrementally (module docstring).

    The grid has cell size ``resolution`` and covers ``box`` (ZOOM) or the whole floor.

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
        """
        Set :attr:`max_area` to the largest face area of hashes ``h``.

        The faces are the groups of equal hash, split into connected faces largest group first. Returns the cells per
        group.
        """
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
        """Return the largest connected face among ``cells`` (grid points of one rank vector), as a subset of them."""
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
    """
    Expected SBL localization error (floor units) under the profile's fading, by Monte Carlo.

    The Monte Carlo uses common random numbers: ``points`` sample positions uniform over the free space of the box and
    ``draws`` standard-normal RSS draws each, fixed by ``seed``. Each layout's estimate of a draw is the centroid of
    the Kendall-nearest face (:meth:`FaceMap.match`); the cost is the mean distance to the true position.
    """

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
        """Return the mean error of the last reset or trial (the cost itself)."""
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
        """Return a random move, or (a share ``target`` of them) one aimed at a random cell of the largest face."""
        if self.target and rng.random() < self.target:
            cells = self.objective.largest_face()
            cell = int(cells[rng.integers(len(cells))])
            return self.moves.toward(state, rng, self.objective.grid.points[cell], self.objective.values[:, cell],
                                     step)
        return self.moves.propose(state, rng, step)

    def score(self) -> float:
        return self.objective.score()
