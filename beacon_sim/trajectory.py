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
A seeded, wall-respecting robot trajectory: random waypoints in free space joined by straight, clear legs.

The path is a closed polyline ``v_0, v_1, ..., v_N = v_0`` walked at constant speed, so the pose is a pure function of
time. With leg lengths ``l_k = |v_{k+1} - v_k|``, cumulative arc length ``S_k = l_0 + ... + l_{k-1}`` and unit
directions ``u_k = (v_{k+1} - v_k) / l_k``::

    s(t) = (speed * t) mod S_N,   k = max{k : S_k <= s(t)}
    p(t) = v_k + (s(t) - S_k) u_k,   heading(t) = atan2(u_k),   velocity(t) = speed * u_k

Planning (:func:`plan_trajectory`): the *clear region* is the free space eroded by ``clearance`` minus every wall
buffered by ``clearance``. A lattice of clear points (8-connected, an edge kept only when its straight segment lies in
the clear region) is the routing graph; scipy's Dijkstra finds the route between consecutive random goals (so doors
are found however the rooms are arranged), and greedy string pulling replaces the lattice zig-zag by the longest clear
straight legs. Every leg therefore keeps ``clearance`` from walls and obstacles and never crosses one.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from .errors import ConfigError
from .floorplan import FloorPlan
from .geometry import segments_cross_walls

# Defaults relative to the larger extent, so metre plans and the 1.0 x 0.7 NBP maps both work unchanged.
DEFAULT_GRID_FRACTION = 0.01  # lattice step: 0.3 m on a 30 m floor
DEFAULT_CLEARANCE_FRACTION = 0.005  # distance kept from walls: 0.15 m on a 30 m floor (1 m doors stay 0.7 m open)


@dataclass(frozen=True)
class TrajectoryConfig:
    """How the built-in trajectory is made. ``None`` values scale with the floor (see the module constants)."""

    speed: float = 1.0  # floor-plan units per second
    waypoints: int = 20  # random goals visited in a loop
    seed: int = 0
    clearance: float | None = None
    grid_step: float | None = None


@dataclass(frozen=True)
class TrajectoryState:
    position: np.ndarray  # (..., 2)
    heading: np.ndarray  # (...,) radians, direction of travel
    velocity: np.ndarray  # (..., 2) floor-plan units per second


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A closed polyline walked at constant ``speed``; ``vertices[-1] == vertices[0]``."""

    vertices: np.ndarray  # (N + 1, 2)
    speed: float
    goals: np.ndarray | None = None  # (K, 2) the random waypoints the path visits, in order

    def __post_init__(self):
        v = np.asarray(self.vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 2:
            raise ValueError(f"vertices must be (N + 1, 2) with N >= 1, got shape {v.shape}")
        if not np.allclose(v[0], v[-1]):
            raise ValueError("a trajectory is a closed loop: the last vertex must equal the first")
        if not (self.speed > 0 and np.isfinite(self.speed)):
            raise ValueError(f"speed must be positive, got {self.speed}")
        keep = np.concatenate([[True], np.linalg.norm(np.diff(v, axis=0), axis=1) > 1e-12])
        if keep.sum() < 2:
            raise ValueError("a trajectory needs at least one leg of non-zero length")
        object.__setattr__(self, "vertices", v[keep])

    @cached_property
    def leg_lengths(self) -> np.ndarray:
        return np.linalg.norm(np.diff(self.vertices, axis=0), axis=1)

    @cached_property
    def arc_length(self) -> np.ndarray:
        """S_k, (N + 1,): arc length at each vertex; ``arc_length[-1]`` is the loop length."""
        return np.concatenate([[0.0], np.cumsum(self.leg_lengths)])

    @cached_property
    def directions(self) -> np.ndarray:
        """u_k, (N, 2) unit vectors."""
        return np.diff(self.vertices, axis=0) / self.leg_lengths[:, None]

    @property
    def length(self) -> float:
        return float(self.arc_length[-1])

    @property
    def period(self) -> float:
        """Seconds per loop."""
        return self.length / self.speed

    def legs(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (starts (N, 2), ends (N, 2)) of the straight legs."""
        return self.vertices[:-1], self.vertices[1:]

    def state(self, t) -> TrajectoryState:
        """Pose and velocity at time(s) ``t`` (seconds, any shape; the loop repeats every :attr:`period`)."""
        t = np.asarray(t, dtype=float)
        s = np.mod(self.speed * t, self.length)
        k = np.clip(np.searchsorted(self.arc_length, s, side="right") - 1, 0, len(self.leg_lengths) - 1)
        u = self.directions[k]
        pos = self.vertices[k] + (s - self.arc_length[k])[..., None] * u
        return TrajectoryState(pos, np.arctan2(u[..., 1], u[..., 0]), self.speed * u)


def plan_trajectory(plan: FloorPlan, config: TrajectoryConfig = TrajectoryConfig()) -> Trajectory:
    """Random goals in the clear region of ``plan``, visited in a loop along wall-free straight legs (seeded)."""
    src = plan.source or plan.name
    if config.waypoints < 2:
        raise ConfigError(src, "trajectory.waypoints", f"needs at least 2 waypoints, got {config.waypoints}")
    size = max(plan.width, plan.height)
    clearance = DEFAULT_CLEARANCE_FRACTION * size if config.clearance is None else float(config.clearance)
    step = DEFAULT_GRID_FRACTION * size if config.grid_step is None else float(config.grid_step)
    if not (clearance >= 0 and step > 0):
        raise ConfigError(src, "trajectory", f"clearance must be >= 0 and grid step > 0, got {clearance}, {step}")
    region = clear_region(plan, clearance)
    nodes, graph = _lattice_graph(plan, region, step)
    if len(nodes) < 2:
        raise ConfigError(src, "trajectory", f"no room to move: the free space is narrower than the clearance "
                                             f"{clearance:g} everywhere")
    _, label = connected_components(graph, directed=False)
    main = np.flatnonzero(label == np.bincount(label).argmax())
    rng = np.random.default_rng(config.seed)
    goals, goal_nodes = _sample_goals(region, nodes, main, config.waypoints, rng, src)
    _, pred = dijkstra(graph, directed=False, indices=goal_nodes, return_predecessors=True)

    route = []
    for i in range(len(goals)):
        j = (i + 1) % len(goals)
        chain = [goals[i], *nodes[_walk(pred[j], goal_nodes[i])], goals[j]]  # walks node_i back to source node_j
        route.extend(_string_pull(np.array(chain), region)[:-1])
    route.append(goals[0])
    vertices = np.array(route)
    crossed = segments_cross_walls(vertices[:-1], vertices[1:], plan.segments)
    if crossed.any():  # the clear region excludes walls, so this is a bug, not bad input
        raise RuntimeError(f"trajectory leg {int(np.flatnonzero(crossed)[0])} crosses a wall")
    return Trajectory(vertices, float(config.speed), goals)


def clear_region(plan: FloorPlan, clearance: float) -> shapely.Geometry:
    """Free space eroded by ``clearance``, minus the walls buffered by ``clearance`` (prepared for fast queries)."""
    region = plan.free_space.buffer(-clearance) if clearance > 0 else plan.free_space
    if len(plan.walls):
        walls = shapely.multilinestrings(plan.walls.reshape(-1, 2, 2))
        # A zero-width wall still splits the floor: buffer by a hair so the difference cuts it.
        region = region.difference(walls.buffer(max(clearance, 1e-9 * max(plan.width, plan.height))))
    shapely.prepare(region)
    return region


def _lattice_graph(plan: FloorPlan, region, step: float):
    """Clear lattice points and the sparse graph of their clear 8-neighbour edges (weights = lengths)."""
    nx = max(2, int(round(plan.width / step)))
    ny = max(2, int(round(plan.height / step)))
    xs = (np.arange(nx) + 0.5) * plan.width / nx
    ys = (np.arange(ny) + 0.5) * plan.height / ny
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    inside = shapely.contains_xy(region, gx, gy)
    index = np.full((nx, ny), -1)
    index[inside] = np.arange(int(inside.sum()))
    nodes = np.stack([gx[inside], gy[inside]], 1)
    pairs = []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = index[max(0, -dx):nx - max(0, dx), max(0, -dy):ny - max(0, dy)]
        b = index[max(0, dx):nx + min(0, dx), max(0, dy):ny + min(0, dy)]
        ok = (a >= 0) & (b >= 0)
        pairs.append(np.stack([a[ok], b[ok]], 1))
    pairs = np.concatenate(pairs)
    clear = _clear_segments(region, nodes[pairs[:, 0]], nodes[pairs[:, 1]])
    pairs = pairs[clear]
    weight = np.linalg.norm(nodes[pairs[:, 0]] - nodes[pairs[:, 1]], axis=1)
    graph = coo_matrix((weight, (pairs[:, 0], pairs[:, 1])), shape=(len(nodes), len(nodes))).tocsr()
    return nodes, graph


def _clear_segments(region, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Whether each straight segment starts[i] -> ends[i] lies inside the clear region."""
    if len(starts) == 0:
        return np.zeros(0, dtype=bool)
    lines = shapely.linestrings(np.stack([starts, ends], 1))
    return shapely.contains(region, lines)


def _sample_goals(region, nodes: np.ndarray, main: np.ndarray, count: int, rng: np.random.Generator, src: str):
    """``count`` uniform points of the clear region, each with a clear straight link to a main-component node."""
    tree = cKDTree(nodes[main])
    lo, hi = np.array(region.bounds[:2]), np.array(region.bounds[2:])
    goals, links = [], []
    for _ in range(200):
        batch = rng.uniform(lo, hi, size=(4 * count, 2))
        batch = batch[shapely.contains_xy(region, batch[:, 0], batch[:, 1])]
        if len(batch):
            _, near = tree.query(batch, k=min(8, len(main)))
            near = near.reshape(len(batch), -1)
            for p, cand in zip(batch, near):
                ok = _clear_segments(region, np.repeat(p[None], len(cand), 0), nodes[main[cand]])
                if ok.any():
                    goals.append(p)
                    links.append(main[cand[np.argmax(ok)]])
                    if len(goals) == count:
                        return np.array(goals), np.array(links)
    raise ConfigError(src, "trajectory", f"could not place {count} waypoints in the connected free space")


def _walk(predecessors: np.ndarray, start: int) -> list[int]:
    """Node indices from ``start`` back to the Dijkstra source along ``predecessors``."""
    out = [start]
    while predecessors[out[-1]] >= 0:
        out.append(int(predecessors[out[-1]]))
    return out


def _string_pull(chain: np.ndarray, region) -> np.ndarray:
    """Greedy shortcutting of a clear polyline: from each kept vertex jump to the farthest vertex it sees clearly."""
    out = [chain[0]]
    i = 0
    while i < len(chain) - 1:
        later = np.arange(i + 1, len(chain))
        ok = _clear_segments(region, np.repeat(chain[i][None], len(later), 0), chain[later])
        ok[0] = True  # consecutive chain vertices are joined by clear lattice edges/links already
        i = int(later[np.flatnonzero(ok)[-1]])
        out.append(chain[i])
    return np.array(out)
