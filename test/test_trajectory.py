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

"""The built-in trajectory: clear straight legs, constant speed, free space only, seeded, doors found."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import floorplan_from_dict
from beacon_sim.geometry import segments_cross_walls
from beacon_sim.scene import find_floorplan
from beacon_sim.trajectory import Trajectory, TrajectoryConfig, plan_trajectory


def _wall_distance(plan, points: np.ndarray) -> np.ndarray:
    geoms = shapely.multilinestrings(plan.segments.reshape(-1, 2, 2))
    return shapely.distance(geoms, shapely.points(points))


@pytest.fixture(scope="module", params=["office", "warehouse"])
def planned(request):
    plan = find_floorplan(request.param)
    return plan, plan_trajectory(plan, TrajectoryConfig(speed=1.3, waypoints=12, seed=4))


def test_legs_never_cross_walls_or_obstacles(planned):
    plan, traj = planned
    starts, ends = traj.legs()
    assert not segments_cross_walls(starts, ends, plan.segments).any()
    # Independent check with GEOS: every leg keeps the clearance from every wall and obstacle edge.
    legs = shapely.linestrings(np.stack([starts, ends], 1))
    walls = shapely.multilinestrings(plan.segments.reshape(-1, 2, 2))
    clearance = 0.005 * max(plan.width, plan.height)
    assert shapely.distance(legs, walls).min() >= clearance * (1 - 1e-6)


def test_dense_samples_stay_in_free_space(planned):
    plan, traj = planned
    pos = traj.state(np.linspace(0.0, 2.5 * traj.period, 20_000)).position
    assert plan.is_free(pos).all()
    assert _wall_distance(plan, pos).min() > 0


def test_speed_is_constant_and_motion_continuous(planned):
    _, traj = planned
    dt = 1e-3
    t = np.arange(0.0, traj.period, dt)
    state = traj.state(t)
    np.testing.assert_allclose(np.linalg.norm(state.velocity, axis=1), 1.3)
    step = np.linalg.norm(np.diff(state.position, axis=0), axis=1)
    assert step.max() <= 1.3 * dt * (1 + 1e-9)  # never a jump
    # Away from corners a step covers exactly speed * dt; corners cut a little.
    assert np.mean(np.isclose(step, 1.3 * dt, rtol=1e-6)) > 0.99
    # Heading is the direction of travel.
    np.testing.assert_allclose(np.c_[np.cos(state.heading), np.sin(state.heading)] * 1.3, state.velocity,
                               atol=1e-12)


def test_loop_is_periodic_and_visits_every_goal(planned):
    _, traj = planned
    pos = traj.state(np.array([0.37, 0.37 + traj.period, 0.0, traj.period - 1e-9])).position
    np.testing.assert_allclose(pos[0], pos[1], atol=1e-9)
    np.testing.assert_allclose(pos[2], pos[3], atol=1e-6)  # the loop closes
    for g in traj.goals:
        assert np.min(np.linalg.norm(traj.vertices - g, axis=1)) < 1e-12


def test_seeded_determinism():
    plan = find_floorplan("office")
    a = plan_trajectory(plan, TrajectoryConfig(seed=7))
    b = plan_trajectory(plan, TrajectoryConfig(seed=7))
    c = plan_trajectory(plan, TrajectoryConfig(seed=8))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)


def test_routes_through_doors_to_many_rooms():
    """Rooms of the office connect only through 1 m doors: the routes must find them."""
    plan = find_floorplan("office")
    traj = plan_trajectory(plan, TrajectoryConfig(waypoints=40, seed=2))
    pos = traj.state(np.linspace(0.0, traj.period, 20_000)).position
    visited = [r.name for r in plan.regions if shapely.intersects_xy(r.shape, pos[:, 0], pos[:, 1]).any()]
    assert len(visited) >= 10, visited


def test_nbp_map_in_map_units(nbp_maps):
    plan = find_floorplan(nbp_maps / "map2.txt")
    traj = plan_trajectory(plan, TrajectoryConfig(speed=0.05, seed=0))
    starts, ends = traj.legs()
    assert not segments_cross_walls(starts, ends, plan.segments).any()
    assert plan.is_free(traj.state(np.linspace(0, traj.period, 5000)).position).all()


def test_hand_made_polyline_interpolates_exactly():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0], [0.0, 0.0]])
    traj = Trajectory(square, speed=0.5)
    assert traj.period == pytest.approx(12.0)
    st = traj.state(np.array([1.0, 4.0, 5.0, 7.0, 12.5]))
    np.testing.assert_allclose(st.position, [[0.5, 0], [2, 0], [2, 0.5], [1.5, 1], [0.25, 0]], atol=1e-12)
    np.testing.assert_allclose(st.heading, [0, np.pi / 2, np.pi / 2, np.pi, 0], atol=1e-12)
    with pytest.raises(ValueError, match="closed loop"):
        Trajectory(square[:-1], speed=1.0)


def test_no_room_to_move_is_a_config_error():
    corridor = floorplan_from_dict({"extent": {"width": 10, "height": 0.2}, "walls": [[0, 0.1, 10, 0.1]],
                                    "candidates": {"points": [[1, 0.05]]}}, "narrow.yaml")
    with pytest.raises(ConfigError, match="narrow.yaml: trajectory"):
        plan_trajectory(corridor, TrajectoryConfig(clearance=0.1))
