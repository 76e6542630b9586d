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
The minimax polish after annealing.

:func:`polish` shrinks the largest faces together by trust-region linear programs that move all beacons at once, over
the smoothed, differentiable face areas of :func:`soft_face_area`, each step confirmed on a fine grid;
:class:`PolishConfig` holds its settings and :class:`PolishResult` its outcome.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linprog

from beacon_localizer.facemap import faces_from_values
from beacon_localizer.grids import Box
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import PathFeatures, path_features
from beacon_sim.propagation import BeaconTensors, LogDistanceModel

from .moves import BeaconState
from .objectives import FaceAreaObjective


def soft_face_area(plan: FloorPlan, model: LogDistanceModel, state: BeaconState, ranking: np.ndarray,
                   points: np.ndarray, spacing: float, *, width: float = 0.5) -> tuple[float, np.ndarray, np.ndarray]:
    """
    Return the smoothed area of the face with beacon order ``ranking`` and its gradient.

    ``ranking`` (n,) is strongest first. The area is taken over sample ``points`` (P, 2) on a lattice of ``spacing``,
    the gradient with respect to the positions (n, 2) and powers (n,)::

        A(b, P) = h^2 sum_v prod_k s(D_k(v) / (w h |grad_v D_k(v)|)),   D_k = RSS_sigma_k - RSS_sigma_k+1

    (s the logistic function, h = ``spacing``, w = ``width``): the indicator of the face (every consecutive pair in
    order) with each pair's dB margin turned into a signed distance to its equal-RSS locus (the spatial gradient by
    central differences, held constant), so the smoothing band is w h metres wide everywhere. The RSS is the model's
    ``mean_db`` with the distances as a differentiable function of the positions; wall crossings are held constant
    (their derivative is a delta).
    """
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
    """
    Settings of the minimax polish (:func:`polish`).

    ``steps`` linear programs at most, faces down to ``face_share`` of the largest (at most ``max_faces``) in each,
    a trust region starting at ``radius`` (metres for positions, dB for powers) and ending the polish below
    ``min_radius``.
    """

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
    """
    Shrink the largest faces together by sequential linear programming (minimax with a trust region).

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
    ``report(step, max_area) -> True`` stops it (the best layout so far is kept).
    """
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
