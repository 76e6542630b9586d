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
Handcrafted layouts: a regular grid of N beacons (``grid``) and Schaff et al.'s two baselines (``grid-a``, ``grid-b``).

``grid-a`` / ``grid-b`` are fixed patterns on the floor plan's candidate grid (NX x NY). On the paper's 25 x 25 grid
they are exactly the authors' layouts (``handcrafted_a.txt``: 544 beacons, ``handcrafted_b.txt``: 180 beacons); on other
grids they scale the same way. Both are defined for C = 8 channels; with another channel count channel ``c`` becomes
``c mod C`` (recorded in the layout metadata as ``channel_rule``).

``grid`` spreads N beacons over the free space on a regular lattice, snaps them to candidate sites and colours them
with channels so that beacons sharing a channel are far apart (:func:`assign_channels`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist, pdist, squareform

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout

from .base import PlanRequest, PlanResult, Progress, register
from .nbp_text import floorplan_hash, layout_from_cells
from .options import option, options_from

PATTERN_CHANNELS = 8  # the handcrafted patterns use channels 0..7
_WEIGHT_CAP = 1e6  # co-channel energy weight of a pair much closer than the current bottleneck
_MIN_GAIN = 1e-9  # energy steps smaller than this (the bottleneck pair weighs 1) are rounding noise


def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


# ---- the paper's patterns --------------------------------------------------------------------------------------
def pattern_a(nx: int, ny: int) -> np.ndarray:
    """
    Handcrafted A (dense): a 3 x 3 block partition of the grid, centre block empty, one channel per block.

    Block boundaries are at ``round(N/3)`` and ``N - round(N/3)`` along each axis (25 -> 8, 17). Channels: 0, 1, 2 for
    the bottom row of blocks (left to right), 3 and 4 for the middle row's left and right blocks, 5, 6, 7 for the top
    row. Returns cells (K, 3) = (ix, iy, channel).
    """
    if nx < 3 or ny < 3:
        raise ConfigError("floorplan", "candidates",
                          f"grid-a needs a candidate grid of at least 3 x 3, got {nx} x {ny}")

    def bounds(n: int) -> list[int]:
        edge = _round_half_up(n / 3)
        return [0, edge, n - edge, n]

    bx, by = bounds(nx), bounds(ny)
    block_channel = {(0, 0): 0, (1, 0): 1, (2, 0): 2, (0, 1): 3, (2, 1): 4, (0, 2): 5, (1, 2): 6, (2, 2): 7}
    cells = [(ix, iy, ch)
             for (col, row), ch in block_channel.items()
             for ix in range(bx[col], bx[col + 1])
             for iy in range(by[row], by[row + 1])]
    return np.array(sorted(cells), dtype=int).reshape(-1, 3)


def pattern_b(nx: int, ny: int) -> np.ndarray:
    """
    Handcrafted B (sparse): the perimeter as a pinwheel plus two vertical and two horizontal interior lines.

    Perimeter: left column ``ix=0, iy=0..NY-2`` -> 0; bottom row ``iy=0, ix=1..NX-1`` -> 2; right column
    ``ix=NX-1, iy=1..NY-1`` -> 1; top row ``iy=NY-1, ix=0..NX-2`` -> 3. Interior: vertical lines at
    ``ix = round(k (NX-1)/3)``, k = 1, 2 (channels 6, 7) for ``iy = 1..NY-2``, horizontal lines at
    ``iy = round(k (NY-1)/3)`` (channels 4, 5) for ``ix = 1..NX-2``; the four crossings stay empty.
    """
    if nx < 4 or ny < 4:
        raise ConfigError("floorplan", "candidates",
                          f"grid-b needs a candidate grid of at least 4 x 4, got {nx} x {ny}")
    cell: dict[tuple[int, int], int] = {}
    cell.update({(0, iy): 0 for iy in range(0, ny - 1)})
    cell.update({(ix, 0): 2 for ix in range(1, nx)})
    cell.update({(nx - 1, iy): 1 for iy in range(1, ny)})
    cell.update({(ix, ny - 1): 3 for ix in range(0, nx - 1)})
    columns = [_round_half_up(k * (nx - 1) / 3) for k in (1, 2)]
    rows = [_round_half_up(k * (ny - 1) / 3) for k in (1, 2)]
    for k, ix in enumerate(columns):
        cell.update({(ix, iy): 6 + k for iy in range(1, ny - 1) if iy not in rows})
    for k, iy in enumerate(rows):
        cell.update({(ix, iy): 4 + k for ix in range(1, nx - 1) if ix not in columns})
    return np.array(sorted((ix, iy, ch) for (ix, iy), ch in cell.items()), dtype=int).reshape(-1, 3)


PATTERNS = {"grid-a": pattern_a, "grid-b": pattern_b}


# ---- the regular grid -----------------------------------------------------------------------------------------
def regular_grid(plan: FloorPlan, n: int, *, max_cell_aspect: float = 1.5) -> np.ndarray:
    """
    ``n`` points of a regular lattice over the free space, shape (n, 2).

    Among the lattices of ``nx x ny`` cell centres whose cells are nearly square (aspect within ``max_cell_aspect``)
    the one with the fewest free centres that is still >= n is taken (ties: squarer cells); when it has more than n
    free centres, farthest-point sampling keeps n of them, which drops points evenly rather than a whole row.
    """
    if n < 1:
        raise ConfigError("--beacons", None, f"must be >= 1, got {n}")
    free_fraction = max(plan.free_area / (plan.width * plan.height), 1e-3)
    best = None  # (count, aspect penalty, points)
    nx_max = int(math.ceil(3 * math.sqrt(n / free_fraction * plan.width / plan.height))) + 2
    for nx in range(1, nx_max + 1):
        cell_w = plan.width / nx
        ny_lo = max(1, int(math.floor(plan.height / (cell_w * max_cell_aspect))))
        ny_hi = max(1, int(math.ceil(plan.height * max_cell_aspect / cell_w)))
        for ny in range(ny_lo, ny_hi + 1):
            penalty = abs(math.log(cell_w / (plan.height / ny)))
            if penalty > math.log(max_cell_aspect) + 1e-12 and not (nx == 1 or ny == 1):
                continue
            if nx * ny < n or (best is not None and nx * ny > best[0] * 4):
                continue
            xs = (np.arange(nx) + 0.5) * plan.width / nx
            ys = (np.arange(ny) + 0.5) * plan.height / ny
            pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
            pts = pts[plan.is_free(pts)]
            key = (len(pts), penalty)
            if len(pts) >= n and (best is None or key < best[:2]):
                best = (len(pts), penalty, pts)
    if best is None:
        raise ConfigError("--beacons", None, f"cannot fit {n} grid points into the free space of {plan.name}")
    pts = best[2]
    return pts if len(pts) == n else pts[farthest_point_order(pts)[:n]]


def farthest_point_order(points: np.ndarray) -> np.ndarray:
    """Greedy farthest-point order from the first point: each next point is the farthest from those before it."""
    n = len(points)
    order = np.empty(n, dtype=int)
    order[0] = 0
    gap = np.linalg.norm(points - points[0], axis=1)
    gap[0] = -1.0
    for k in range(1, n):
        order[k] = int(gap.argmax())
        gap = np.minimum(gap, np.linalg.norm(points - points[order[k]], axis=1))
        gap[order[:k + 1]] = -1.0
    return order


def snap_to_candidates(points: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Row of ``candidates`` for each point, all distinct, minimising the summed squared displacement (assignment)."""
    if len(points) > len(candidates):
        raise ConfigError("--beacons", None, f"{len(points)} beacons but only {len(candidates)} candidate sites "
                                             "(use --snap free)")
    rows, cols = linear_sum_assignment(cdist(points, candidates, "sqeuclidean"))
    return cols[np.argsort(rows)]


def assign_channels(points: np.ndarray, channels: int, *, exponents: tuple[float, ...] = (4.0, 16.0, 64.0),
                    max_steps: int | None = None) -> np.ndarray:
    """
    Channels (N,) for beacons at ``points`` so that beacons sharing a channel are as far apart as possible.

    The target is max-min: maximise the smallest distance between two beacons on the same channel, with at most
    ceil(N/C) beacons per channel.

    1. Threshold colouring: the largest pairwise distance t for which the "closer than t" conflict graph can be
       coloured with C channels (binary search over the sorted distances; each test is a DSatur greedy colouring,
       exact for two channels on bipartite graphs such as lattice neighbours).
    2. Local descent on the co-channel energy ``E_p = sum_{i<j, c_i = c_j} (t / d_ij)^p`` by the best swap of two
       beacons' channels or move of one beacon to a channel below capacity, for each p in ``exponents`` in turn.
       E_p weighs pairs by an inverse power of distance like co-channel interference; as p grows it is dominated
       by the closest co-channel pairs, a smooth form of max-min that also thins out the pairs at the bottleneck.
    A descent result is kept only if its smallest co-channel distance is no worse, so 2 never undoes 1.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    n = len(points)
    if channels <= 1 or n <= 1:
        return np.zeros(n, dtype=int)
    dist = squareform(pdist(points))
    capacity = int(math.ceil(n / channels))
    levels = np.unique(dist[np.triu_indices(n, 1)])
    lo, hi = 0, len(levels) - 1  # colourable with no co-channel pair closer than levels[lo]; levels[0]: no conflicts
    best_channel = _dsatur(dist < levels[0], channels, capacity)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        attempt = _dsatur(dist < levels[mid], channels, capacity)
        if attempt is None:
            hi = mid - 1
        else:
            lo, best_channel = mid, attempt

    channel, best_gap = best_channel.copy(), min_cochannel_distance(points, best_channel)
    for p in exponents:
        # Scale so the closest co-channel pair weighs 1; cap the weight of closer (other-channel) pairs so that
        # sums of huge and tiny terms keep their precision. A capped pair is simply "never on one channel".
        scale = min_cochannel_distance(points, channel)
        with np.errstate(divide="ignore"):
            weight = np.minimum((scale / dist) ** p, _WEIGHT_CAP)
        np.fill_diagonal(weight, 0.0)
        channel = _energy_descent(weight, channel, channels, capacity, max_steps or 20 * n)
        gap = min_cochannel_distance(points, channel)
        if gap >= best_gap:
            best_channel, best_gap = channel.copy(), gap
    return best_channel


def _dsatur(conflict: np.ndarray, channels: int, capacity: int) -> np.ndarray | None:
    """
    Dsatur greedy colouring of the graph ``conflict`` (N, N bool) with at most ``capacity`` vertices per colour.

    Repeatedly colours the uncoloured vertex with the most distinct colours among its neighbours (ties: most
    neighbours, then lowest index) with the least-used colour it may take. None if some vertex has no colour left.
    """
    n = len(conflict)
    np.fill_diagonal(conflict, False)
    degree = conflict.sum(1)
    forbidden = np.zeros((n, channels), dtype=bool)
    members = np.zeros(channels, dtype=int)
    channel = np.full(n, -1, dtype=int)
    for _ in range(n):
        saturation = np.where(channel < 0, forbidden.sum(1), -1)
        top = np.flatnonzero(saturation == saturation.max())
        v = int(top[np.argmax(degree[top])])
        allowed = np.flatnonzero(~forbidden[v] & (members < capacity))
        if allowed.size == 0:
            return None
        c = int(allowed[np.argmin(members[allowed])])
        channel[v] = c
        members[c] += 1
        forbidden[conflict[v], c] = True
    return channel


def _energy_descent(weight: np.ndarray, channel: np.ndarray, channels: int, capacity: int, max_steps: int
                    ) -> np.ndarray:
    """Steepest descent of ``E = sum_{i<j, c_i = c_j} weight_ij`` over single swaps and capacity-respecting moves."""
    n = len(channel)
    channel = channel.copy()
    rows = np.arange(n)
    for step in range(max_steps):
        if step % 64 == 0:  # exact recomputation bounds the drift of the incremental updates below
            field = weight @ np.eye(channels)[channel]  # field[j, c] = sum of weights from j to members of c
        own = field[rows, channel]
        # Swap i (channel a) and k (channel b): i joins b without k, k joins a without i:
        #   dE = field[i, b] - w_ik + field[k, a] - w_ik - field[i, a] - field[k, b].
        cross = field[:, channel]  # cross[i, k] = field[i, channel[k]]
        swap = cross + cross.T - 2.0 * weight - own[:, None] - own[None, :]
        swap[channel[:, None] == channel[None, :]] = 0.0
        # Move i to channel c (if c has room): dE = field[i, c] - field[i, a].
        move = field - own[:, None]
        move[:, np.bincount(channel, minlength=channels) >= capacity] = 0.0
        i, k = np.unravel_index(int(swap.argmin()), swap.shape)
        j, c = np.unravel_index(int(move.argmin()), move.shape)
        gain = min(swap[i, k], move[j, c])
        if gain >= -_MIN_GAIN:
            break
        if move[j, c] <= swap[i, k]:
            field[:, c] += weight[:, j]
            field[:, channel[j]] -= weight[:, j]
            channel[j] = c
        else:
            a, b = channel[i], channel[k]
            field[:, a] += weight[:, k] - weight[:, i]
            field[:, b] += weight[:, i] - weight[:, k]
            channel[i], channel[k] = b, a
    return channel


def min_cochannel_distance(points: np.ndarray, channel: np.ndarray) -> float:
    """Smallest distance between two beacons on the same channel (inf when no channel is shared)."""
    dist = squareform(pdist(points))
    same = (channel[:, None] == channel[None, :]) & ~np.eye(len(points), dtype=bool)
    return float(dist[same].min()) if same.any() else math.inf


# ---- planners -------------------------------------------------------------------------------------------------
def _layout_fields(request: PlanRequest) -> dict:
    return dict(floorplan=request.floorplan_ref, propagation=request.propagation_ref,
                floorplan_hash=floorplan_hash(request.plan), origin=request.plan.origin)


@dataclass(frozen=True)
class GridOptions:
    snap: str = option("candidates", "put the grid points on distinct candidate sites (candidates) or leave them "
                       "where the lattice puts them in free space (free)", choices=("candidates", "free"))


@register("grid", "regular grid of --beacons N over the free space, channels spread apart", GridOptions)
def plan_grid(request: PlanRequest, progress: Progress) -> PlanResult:
    if request.beacons is None:
        raise ConfigError("--beacons", None, "the grid method needs a beacon count")
    plan, channels = request.plan, request.channel_count
    snap = options_from(GridOptions, request.options).snap
    progress(0.0, "lattice")
    points = regular_grid(plan, request.beacons)
    if snap == "candidates":
        points = plan.candidates[snap_to_candidates(points, plan.candidates)]
    progress(0.5, "channels")
    channel = assign_channels(points, channels)
    layout = Layout(positions=points, channel=channel, tx_power_db=np.zeros(len(points)), channels=channels,
                    metadata={"snap": snap, "channel_rule": "greedy max-min + co-channel energy swaps"},
                    **_layout_fields(request))
    separation = min_cochannel_distance(points, channel)
    progress(1.0, "done", beacons=len(points))
    return PlanResult(layout, summary={"beacons": len(points), "min_cochannel_distance": separation})


def _pattern_planner(method: str):
    def plan_pattern(request: PlanRequest, progress: Progress) -> PlanResult:
        plan, channels = request.plan, request.channel_count
        if plan.candidate_grid is None:
            raise ConfigError(plan.source or plan.name, "candidates",
                              f"{method} needs a candidate grid (candidates: {{grid: [nx, ny]}} or {{spacing: s}}, "
                              "or an NBP map)")
        cells = PATTERNS[method](*plan.candidate_grid)
        rule = "as in the paper" if channels == PATTERN_CHANNELS else f"paper channel mod {channels}"
        cells[:, 2] %= channels
        layout = layout_from_cells(plan, cells, channels, source=method, skip_missing=True,
                                   metadata={"pattern": method, "candidate_grid": list(plan.candidate_grid),
                                             "channel_rule": rule},
                                   **_layout_fields(request))
        if request.beacons is not None and request.beacons != layout.count:
            raise ConfigError("--beacons", None, f"{method} is a fixed pattern of {layout.count} beacons on this "
                                                 f"floor plan, not {request.beacons} (leave --beacons out)")
        progress(1.0, "done", beacons=layout.count)
        return PlanResult(layout, summary={"beacons": layout.count, "skipped_sites": int(len(cells) - layout.count),
                                           "channel_rule": rule})
    plan_pattern.__name__ = f"plan_{method.replace('-', '_')}"
    plan_pattern.__doc__ = f"The paper's handcrafted layout {method[-1].upper()} on the plan's candidate grid."
    return plan_pattern


register("grid-a", "Schaff et al. handcrafted layout A: dense 3 x 3 blocks (544 beacons on 25 x 25)")(
    _pattern_planner("grid-a"))
register("grid-b", "Schaff et al. handcrafted layout B: sparse pinwheel perimeter + lines (180 beacons on 25 x 25)")(
    _pattern_planner("grid-b"))
