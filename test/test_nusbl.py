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
Tests of the NU-SBL planner.

NU-SBL planner: grid Max-Area against exact face polygons (bisectors, Apollonius circles, a wall), the incremental
rank-vector hash against a full recomputation, the annealing schedule, optimisation and ZOOM on toy cases, the
mean-error objective against the ``sbl`` estimator, and bad input.
"""
from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import shapely
from shapely.ops import polygonize, unary_union

from beacon_cli.main import main
from beacon_localizer.base import build_estimator
from beacon_localizer.facemap import FaceMapBuilder
from beacon_localizer.grids import position_grid
from beacon_planner.annealing import Schedule, anneal, initial_temperature
from beacon_planner.base import PlanRequest, run_planner
from beacon_planner.nusbl import (BeaconState, FaceAreaObjective, MeanErrorObjective, MoveSet, NusblConfig,
                                  PolishConfig, SiteColumns, optimise, polish, rank_hash, reflect, soft_face_area)
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import floorplan_from_dict
from beacon_sim.layout import Layout, load_layout
from beacon_sim.propagation import LogDistanceModel, Profile
from beacon_sim.scene import Scene, find_profile

from localizer_toys import room

SBL = LogDistanceModel(eta=2.0, sigma_db=4.0)
PROFILE = Profile("toy_sbl", SBL, source="toy_sbl.yaml")


def plan_with_wall(width=20.0, height=10.0, wall=(10.0, 0.0, 10.0, 10.0)):
    return floorplan_from_dict({"name": "split", "extent": {"width": width, "height": height}, "walls": [list(wall)],
                                "candidates": {"spacing": 1.0}}, "split")


def exact_faces(pos, power, eta, box, walls=()) -> list:
    """
    Cut the exact faces out of ``box`` by the equal-RSS loci and the walls.

    Faces cut out of ``box`` by every pair's equal-RSS locus, |v - b_i| / |v - b_j| = 10^((P_i - P_j) / (10 eta))
    (the perpendicular bisector for equal powers, else the Apollonius circle), and by the ``walls``; shapely
    polygonize. Slivers of concurrent loci (< 1e-6) are not faces.
    """
    region = shapely.box(*box)
    curves = [region.boundary]
    for i, j in itertools.combinations(range(len(pos)), 2):
        k = 10 ** ((power[i] - power[j]) / (10 * eta))
        if abs(k - 1) < 1e-12:
            mid, d = (pos[i] + pos[j]) / 2, pos[j] - pos[i]
            u = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            curves.append(shapely.LineString([mid - 1e3 * u, mid + 1e3 * u]).intersection(region))
        else:
            centre = (pos[i] - k * k * pos[j]) / (1 - k * k)
            radius = k * np.linalg.norm(pos[i] - pos[j]) / abs(1 - k * k)
            curves.append(shapely.Point(centre).buffer(radius, quad_segs=512).boundary.intersection(region))
    curves += [shapely.LineString([w[:2], w[2:]]) for w in walls]
    return [p for p in polygonize(unary_union(curves)) if p.area > 1e-6]


def grid_max_area(plan, pos, power, resolution, box=None) -> float:
    objective = FaceAreaObjective(plan, SBL, resolution, box, smoothing=0)
    return objective.reset(BeaconState(np.asarray(pos, float), np.asarray(power, float)))


# ---- Max-Area against the exact arrangement -----------------------------------------------------------------------
@pytest.mark.parametrize("n", [3, 4, 5])
def test_equal_power_max_area_matches_the_bisector_arrangement(n):
    rng = np.random.default_rng(n)
    pos = rng.uniform(1, 9, (n, 2))
    faces = exact_faces(pos, np.zeros(n), SBL.eta, (0, 0, 10, 10))
    exact = max(p.area for p in faces)
    assert math.isclose(sum(p.area for p in faces), 100.0, rel_tol=1e-9)
    assert grid_max_area(room(walls=False), pos, np.zeros(n), 0.05) == pytest.approx(exact, rel=0.02)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unequal_power_max_area_matches_the_apollonius_arrangement(seed):
    rng = np.random.default_rng(10 + seed)
    pos, power = rng.uniform(1, 9, (4, 2)), rng.uniform(-10, 10, 4)
    exact = max(p.area for p in exact_faces(pos, power, SBL.eta, (0, 0, 10, 10)))
    equal = max(p.area for p in exact_faces(pos, np.zeros(4), SBL.eta, (0, 0, 10, 10)))
    assert abs(exact - equal) > 0.05 * equal  # the powers matter for this layout: circles, not bisectors
    assert grid_max_area(room(walls=False), pos, power, 0.05) == pytest.approx(exact, rel=0.03)


def test_two_beacons_6db_apart_split_the_floor_at_the_apollonius_circle():
    """
    Two beacons 6 dB apart split the floor at the Apollonius circle.

    Hand-derived: k = 10^(6/20) ~ 1.995; the weaker beacon at (6, 5) owns the disc of centre
    (b0 - k^2 b1)/(1 - k^2) and radius k |b0 - b1| / (k^2 - 1), wholly inside the 10 m room.
    """
    pos, power = np.array([[3.0, 5.0], [6.0, 5.0]]), np.array([6.0, 0.0])
    k = 10 ** (6 / 20)
    radius = k * 3.0 / (k * k - 1)
    centre_x = (3.0 - k * k * 6.0) / (1 - k * k)
    assert 0 < centre_x - radius and centre_x + radius < 10 and radius < 5
    disc = math.pi * radius ** 2
    assert grid_max_area(room(walls=False), pos, power, 0.05) == pytest.approx(100 - disc, rel=0.01)


def test_a_wall_cuts_faces_and_the_wall_free_case_does_not():
    """
    A wall cuts faces and the wall-free case does not.

    Two equal beacons in the left half of a 20 x 10 floor. Without a wall the face of the right beacon runs from
    x = 5 to the far end (150 m^2); a full-height wall at x = 10 cuts it into 50 + 100 m^2 (both paths into the
    right half cross the wall, so the ranking there is unchanged, but the face stops at the wall).
    """
    pos, power = np.array([[2.0, 5.0], [8.0, 5.0]]), np.zeros(2)
    open_floor = floorplan_from_dict({"name": "open", "extent": {"width": 20, "height": 10}, "walls": [],
                                      "candidates": {"spacing": 1.0}}, "open")
    assert grid_max_area(open_floor, pos, power, 0.1) == pytest.approx(150.0, rel=1e-9)
    assert grid_max_area(plan_with_wall(), pos, power, 0.1) == pytest.approx(100.0, rel=1e-9)


def test_unequal_powers_behind_a_wall_match_the_arrangement_cut_by_the_wall():
    rng = np.random.default_rng(5)
    pos = np.column_stack([rng.uniform(1, 9, 3), rng.uniform(1, 9, 3)])  # all left of the wall at x = 10
    power = np.array([4.0, -3.0, 0.0])
    wall = (10.0, 0.0, 10.0, 10.0)
    faces = exact_faces(pos, power, SBL.eta, (0, 0, 20, 10), walls=[np.array(wall)])
    exact = max(p.area for p in faces)
    assert exact < max(p.area for p in exact_faces(pos, power, SBL.eta, (0, 0, 20, 10)))  # the wall matters
    assert grid_max_area(plan_with_wall(wall=wall), pos, power, 0.05) == pytest.approx(exact, rel=0.03)


# ---- incremental updates ------------------------------------------------------------------------------------------
def test_incremental_hash_and_max_area_equal_a_full_recomputation_with_walls():
    plan = room(walls=True)  # a wall from (5, 0) up to (5, 6)
    objective = FaceAreaObjective(plan, SBL, 0.1, smoothing=0)
    builder = FaceMapBuilder(plan, SBL, 0.1)
    rng = np.random.default_rng(0)
    state = BeaconState(rng.uniform(0.5, 9.5, (6, 2)), rng.uniform(-10, 10, 6))
    objective.reset(state)
    moves = MoveSet(plan, "joint", (-10.0, 10.0), position_step=3.0, power_step=5.0)
    for step in range(40):
        candidate = moves.propose(state, rng, 1.0)
        if step % 7 == 0:  # two beacons at once
            candidate = moves.propose(candidate, rng, 1.0)
        cost = objective.trial(candidate)
        if step % 3 != 2:  # accept most, reject some: rejected trials must leave the state untouched
            objective.accept()
            state = candidate
        full = objective.grid_columns.matrix(state)
        assert np.array_equal(objective.values, full)
        assert np.array_equal(objective.hash, rank_hash(full, objective.keys))
        if step % 3 != 2:
            assert cost == objective.face_map(state).max_area
    assert objective.face_map(state).max_area == pytest.approx(builder.build(state.tensors()).max_area, abs=0.02)


@pytest.mark.parametrize("walls", [False, True])
def test_largest_face_is_the_face_maps_largest_face(walls):
    plan = room(walls=walls)
    objective = FaceAreaObjective(plan, SBL, 0.1, smoothing=0)
    rng = np.random.default_rng(4)
    state = BeaconState(rng.uniform(0.5, 9.5, (5, 2)), rng.uniform(-10, 10, 5))
    objective.reset(state)
    cells = objective.largest_face()
    faces = objective.face_map(state)
    assert len(set(faces.cell_face[cells].tolist())) == 1  # one face ...
    assert len(cells) * faces.grid.cell_area == pytest.approx(faces.max_area)  # ... the largest, whole
    assert objective.largest_face() is cells  # kept until the layout changes
    moved = MoveSet(plan, "joint", (-10.0, 10.0), position_step=3.0, power_step=5.0).propose(state, rng, 1.0)
    objective.trial(moved)
    assert objective.largest_face() is cells  # a trial is not the current layout
    objective.accept()
    assert len(objective.largest_face()) * faces.grid.cell_area == pytest.approx(objective.face_map(moved).max_area)


@pytest.mark.parametrize("optimize", ["power", "position"])
def test_a_targeted_move_puts_an_equal_rss_locus_through_the_point(optimize):
    """
    A targeted move puts an equal-RSS locus through the point.

    Without walls, after the move the changed beacon and a beacon next to it in the ranking at the point receive
    equal RSS there; a power move changes one power, a position move slides one beacon along the ray from the
    point.
    """
    plan = room(walls=False)
    rng = np.random.default_rng(2)
    state = BeaconState(rng.uniform(1, 9, (6, 2)), rng.uniform(-3, 3, 6))
    moves = MoveSet(plan, optimize, (-10.0, 10.0), position_step=3.0, power_step=5.0, eta=SBL.eta)
    point = np.array([4.1, 6.3])
    at_point = SiteColumns(plan, SBL, point[None])

    def rss(s):
        return np.array([at_point.column(p, w)[0] for p, w in zip(s.positions, s.power_db)])

    before = rss(state)
    rank = np.argsort(np.argsort(-before, kind="stable"))
    for _ in range(10):
        moved = moves.toward(state, rng, point, before, 1.0)
        (k,) = state.changed(moved)
        after = rss(moved)
        ties = [j for j in range(6) if j != k and after[j] == pytest.approx(after[k], abs=1e-9)]
        assert any(abs(rank[j] - rank[k]) == 1 for j in ties)
        if optimize == "power":
            assert np.array_equal(moved.positions, state.positions)
        else:
            assert np.array_equal(moved.power_db, state.power_db)
            d0, d1 = state.positions[k] - point, moved.positions[k] - point
            assert d0[0] * d1[1] - d0[1] * d1[0] == pytest.approx(0.0, abs=1e-9) and d0 @ d1 > 0


# ---- annealing --------------------------------------------------------------------------------------------------
def test_schedule_is_geometric_in_temperature_and_step():
    s = Schedule(iterations=101, restarts=1, final_ratio=1e-2, min_step=0.1)
    assert s.temperature(5.0, 0) == 5.0
    assert s.temperature(5.0, 50) == pytest.approx(0.5)
    assert s.temperature(5.0, 100) == pytest.approx(0.05)
    assert s.step(0) == 1.0 and s.step(50) == pytest.approx(math.sqrt(0.1)) and s.step(100) == pytest.approx(0.1)
    refine = Schedule(iterations=101, restarts=1, first_step=0.1, min_step=0.01)
    assert refine.step(0) == pytest.approx(0.1) and refine.step(50) == pytest.approx(math.sqrt(1e-3))
    assert refine.step(100) == pytest.approx(0.01)
    with pytest.raises(ConfigError, match="first_step"):
        Schedule(first_step=0.01, min_step=0.03)
    # T0: the mean uphill change is accepted with probability chi0
    t0 = initial_temperature(np.array([-3.0, 1.0, 2.0, 0.0, 3.0]), 10.0, 0.8)
    assert math.exp(-2.0 / t0) == pytest.approx(0.8)
    assert initial_temperature(np.zeros(4), 10.0, 0.8) == pytest.approx(1.1e-8)


def test_reflect_folds_moves_back_into_the_bounds():
    assert reflect(11.0, -10.0, 10.0) == 9.0
    assert reflect(-13.0, -10.0, 10.0) == -7.0
    assert reflect(52.0, -10.0, 10.0) == 8.0  # two folds
    assert reflect(3.0, 5.0, 5.0) == 5.0


def test_anneal_minimises_a_quadratic_and_keeps_the_best_state():
    class Bowl:
        def __init__(self):
            self.pending = None

        def reset(self, x):
            return float(x @ x)

        def trial(self, x):
            self.pending = x
            return float(x @ x)

        def accept(self):
            pass

        def propose(self, x, rng, step):
            return x + rng.normal(size=x.shape) * step

    result = anneal(Bowl(), lambda r, rng: np.full(3, 4.0), Schedule(iterations=2000, restarts=2),
                    np.random.default_rng(1))
    assert result.start_cost == 48.0
    assert result.cost < 0.05 and result.cost == min(result.restart_costs)
    assert result.cost == pytest.approx(float(result.state @ result.state))


@pytest.mark.parametrize("optimize", ["power", "position", "joint"])
def test_annealing_reduces_max_area_and_the_same_seed_gives_the_same_layout(optimize):
    plan = room(walls=False)
    start = BeaconState(np.array([[1.0, 5.0], [3.5, 5.0], [6.0, 5.0], [8.5, 5.0]]), np.zeros(4))
    config = NusblConfig(optimize=optimize, iterations=400, restarts=1, resolution=0.25, polish_steps=0)
    start_area = grid_max_area(plan, start.positions, start.power_db, 0.25)
    assert start_area == pytest.approx(27.5)  # collinear: strips between the bisectors x = 2.25, 4.75, 7.25
    runs = [optimise(plan, SBL, start, config, rng=np.random.default_rng(7)) for _ in range(2)]
    final = FaceAreaObjective(plan, SBL, 0.25).face_map(runs[0].state).max_area
    assert final < 0.8 * start_area
    assert np.array_equal(runs[0].state.positions, runs[1].state.positions)
    assert np.array_equal(runs[0].state.power_db, runs[1].state.power_db)
    if optimize == "power":
        assert np.array_equal(runs[0].state.positions, start.positions)
    if optimize == "position":
        assert np.array_equal(runs[0].state.power_db, start.power_db)
    assert np.all(np.abs(runs[0].state.power_db) <= 10.0)


def test_targeted_moves_shrink_max_area_further_on_a_toy_case():
    """
    Targeted moves shrink Max-Area further on a toy case.

    Eight beacons on a 10 m floor, powers only from a collinear start: with half the moves aimed at the largest
    face, the same number of moves ends lower, for each of three seeds, and a seed reproduces its layout.
    """
    plan = room(walls=False)
    start = BeaconState(np.column_stack([np.linspace(1, 9, 8), np.full(8, 5.0)]), np.zeros(8))
    areas = {}
    for target in (0.0, 0.5):
        config = NusblConfig(optimize="power", iterations=300, restarts=1, resolution=0.25, target_moves=target,
                             polish_steps=0)
        areas[target] = [FaceAreaObjective(plan, SBL, 0.25).face_map(
            optimise(plan, SBL, start, config, rng=np.random.default_rng(seed)).state).max_area for seed in range(3)]
        again = optimise(plan, SBL, start, config, rng=np.random.default_rng(0)).state
        assert FaceAreaObjective(plan, SBL, 0.25).face_map(again).max_area == areas[target][0]
    assert all(a < b for a, b in zip(areas[0.5], areas[0.0])), areas


def test_refinement_anneals_the_best_layout_on_a_grid_twice_as_fine():
    plan = room(walls=False)
    start = BeaconState(np.array([[1.0, 5.0], [3.5, 5.0], [6.0, 5.0], [8.5, 5.0]]), np.zeros(4))
    config = NusblConfig(optimize="joint", iterations=300, restarts=1, resolution=0.5, polish_steps=0)
    plain = optimise(plan, SBL, start, config, rng=np.random.default_rng(3))
    refined = optimise(plan, SBL, start, replace(config, refine_iterations=200), rng=np.random.default_rng(3))
    fine = FaceAreaObjective(plan, SBL, 0.25, smoothing=0)
    # the refinement starts from the plain run's layout (same generator draws up to there) and keeps the best
    assert refined.score == fine.reset(refined.state) <= fine.reset(plain.state)
    assert refined.evaluations > plain.evaluations and len(refined.restart_costs) == 2
    again = optimise(plan, SBL, start, replace(config, refine_iterations=200), rng=np.random.default_rng(3))
    assert np.array_equal(again.state.positions, refined.state.positions)
    assert np.array_equal(again.state.power_db, refined.state.power_db)


# ---- minimax polish ----------------------------------------------------------------------------------------------
def test_soft_face_area_and_its_gradient_match_the_bisector_by_hand():
    """
    The soft face area and its gradient match the bisector by hand.

    Beacons at (3, 5) and (7, 5) in the 10 m room, equal power: beacon 0's face is x < 5, area 50. Moving either
    beacon by dx along x moves the bisector by dx / 2: dA/dx_0 = dA/dx_1 = 10 / 2 = 5, and dA/dy = 0 (the bisector
    turns about (5, 5)). Raising P_0 by dP shifts the locus at (5, y), where d_0 = d_1 = D, D^2 = 4 + (y - 5)^2, by
    dx = ln(10) D^2 / (40 eta) dP (from RSS_0 - RSS_1 = dP - 10 eta log10(d_0 / d_1)), so
    dA/dP_0 = ln(10) / (40 eta) * int_0^10 (4 + (y - 5)^2) dy = ln(10) / (40 eta) * (40 + 250 / 3) = -dA/dP_1.
    """
    plan = room(walls=False)
    state = BeaconState(np.array([[3.0, 5.0], [7.0, 5.0]]), np.zeros(2))
    step = 0.05
    points = position_grid(plan, step).points
    area, d_pos, d_power = soft_face_area(plan, SBL, state, np.array([0, 1]), points, step)
    assert area == pytest.approx(50.0, rel=1e-3)
    assert d_pos[:, 0] == pytest.approx([5.0, 5.0], rel=1e-2)
    assert np.abs(d_pos[:, 1]).max() < 1e-2
    by_hand = math.log(10) / (40 * SBL.eta) * (40 + 250 / 3)
    assert d_power == pytest.approx([by_hand, -by_hand], rel=1e-2)
    # the other order is the rest of the room
    other, _, _ = soft_face_area(plan, SBL, state, np.array([1, 0]), points, step)
    assert area + other == pytest.approx(100.0, rel=1e-6)


@pytest.mark.parametrize("optimize", ["position", "power", "joint"])
def test_polish_shrinks_the_largest_face_and_is_deterministic(optimize):
    """
    The polish shrinks the largest face and is deterministic.

    Four collinear beacons: the largest faces are the strips between the bisectors (exact polygons). The polish
    moves every beacon at once and never keeps a step the grid does not confirm: Max-Area falls on its grid and on
    the exact arrangement, positions stay on the floor and powers in bounds, and a rerun gives the same layout.
    """
    plan = room(walls=False)
    start = BeaconState(np.array([[1.0, 5.0], [3.5, 5.0], [6.0, 5.0], [8.5, 5.0]]), np.zeros(4))
    config = PolishConfig(steps=8, resolution=0.1)
    runs = [polish(plan, SBL, start, optimize, (-10.0, 10.0), config) for _ in range(2)]
    result = runs[0]
    grid = FaceAreaObjective(plan, SBL, 0.1, smoothing=0)
    assert result.start_max_area == grid.reset(start) == pytest.approx(27.5, abs=0.5)  # a column of ties
    assert result.max_area == grid.reset(result.state) < 0.9 * result.start_max_area
    assert 1 <= result.accepted <= result.steps <= 8
    exact = max(p.area for p in exact_faces(result.state.positions, result.state.power_db, SBL.eta, (0, 0, 10, 10)))
    assert exact < 0.9 * 27.5 and exact == pytest.approx(result.max_area, rel=0.05)
    assert np.array_equal(runs[1].state.positions, result.state.positions)
    assert np.array_equal(runs[1].state.power_db, result.state.power_db)
    assert np.all((result.state.positions >= 0) & (result.state.positions <= 10))
    assert np.all(np.abs(result.state.power_db) <= 10.0)
    if optimize == "power":
        assert np.array_equal(result.state.positions, start.positions)
    if optimize == "position":
        assert np.array_equal(result.state.power_db, start.power_db)


def test_polish_after_annealing_keeps_beacons_in_free_space_and_stops_on_request():
    """
    With a wall the polish still only keeps grid-confirmed steps and no beacon leaves the free space.

    With a wall the polish still only keeps grid-confirmed steps (faces do not connect through the wall) and no
    beacon leaves the free space; ``report`` returning True stops it after that step, the best layout kept.
    """
    plan = plan_with_wall()
    start = BeaconState(np.array([[2.0, 5.0], [6.0, 2.0], [13.0, 8.0], [17.0, 4.0], [9.0, 7.0]]), np.zeros(5))
    annealed = optimise(plan, SBL, start, NusblConfig(optimize="joint", iterations=300, resolution=0.5,
                                                      polish_steps=0), rng=np.random.default_rng(1)).state
    result = polish(plan, SBL, annealed, "joint", (-10.0, 10.0), PolishConfig(steps=6, resolution=0.1))
    grid = FaceAreaObjective(plan, SBL, 0.1, smoothing=0)
    assert result.max_area == grid.reset(result.state) <= grid.reset(annealed)
    assert result.accepted >= 1 and result.max_area < result.start_max_area
    assert plan.is_free(result.state.positions).all()
    calls = []
    stopped = polish(plan, SBL, annealed, "joint", (-10.0, 10.0), PolishConfig(steps=6, resolution=0.1),
                     report=lambda step, area: calls.append((step, area)) or True)
    assert stopped.cancelled and stopped.steps == 1 and calls == [(1, stopped.max_area)]


def test_optimise_ends_with_the_polish():
    """
    Optimisation ends with the polish.

    ``polish_steps`` runs the polish on each restart's annealed layout: the result is the best polished layout,
    scored on the polish grid (a quarter of the anneal grid's cell), no worse there than the unpolished one.
    """
    plan = room(walls=False)
    start = BeaconState(np.array([[1.0, 5.0], [3.5, 5.0], [6.0, 5.0], [8.5, 5.0]]), np.zeros(4))
    config = NusblConfig(optimize="position", iterations=200, restarts=1, resolution=0.4, polish_steps=0)
    plain = optimise(plan, SBL, start, config, rng=np.random.default_rng(2))
    polished = optimise(plan, SBL, start, replace(config, polish_steps=5), rng=np.random.default_rng(2))
    assert replace(config, polish_steps=5).polish_config(plan).resolution == pytest.approx(0.1)
    grid = FaceAreaObjective(plan, SBL, 0.1, smoothing=0)
    assert polished.score == grid.reset(polished.state) <= grid.reset(plain.state)
    assert polished.evaluations > plain.evaluations
    # restarts: each is annealed and polished, and the best polished layout wins
    three = optimise(plan, SBL, start, replace(config, polish_steps=5, restarts=3), rng=np.random.default_rng(2))
    annealed, polished_scores = three.restart_costs[0::2], three.restart_costs[1::2]
    assert len(annealed) == len(polished_scores) == 3
    assert three.score == min(polished_scores) == grid.reset(three.state)
    assert polished_scores[0] == polished.score  # restart 0 draws what the single run drew


# ---- the planner -------------------------------------------------------------------------------------------------
def request(tmp_path, plan=None, beacons=4, profile=PROFILE, **options) -> PlanRequest:
    defaults = {"iterations": 150, "restarts": 1, "resolution": 0.25}
    return PlanRequest(plan=plan or room(walls=False), profile=profile, floorplan_ref="toy_room",
                       propagation_ref="toy_sbl", out_dir=tmp_path / "out", beacons=beacons, seed=3,
                       options={**defaults, **options})


def test_zoom_reduces_the_max_area_inside_the_box(tmp_path):
    result = run_planner("nu-sbl", request(tmp_path, optimize="position", zoom=[[0, 0, 5, 5], [5, 5, 10, 10]],
                                           iterations=200))
    meta = load_layout(tmp_path / "out" / "layout.yaml").metadata
    assert meta["max_area"] < meta["start_max_area"]
    assert meta["face_count"] >= 4 and meta["resolution"] == 0.25
    zones = meta["zones"]
    assert [z["box"] for z in zones] == [[0, 0, 5, 5], [5, 5, 10, 10]]
    layout = result.layout
    for zone in zones:
        assert zone["max_area"] < zone["start_max_area"]
        power = np.array(zone["tx_power_db"])
        assert power.shape == (4,) and np.all(np.abs(power) <= 10.0)
        # the recorded numbers are what the zone's face map gives for the recorded vector
        objective = FaceAreaObjective(room(walls=False), SBL, 0.25, tuple(zone["box"]))
        assert objective.face_map(BeaconState(layout.positions, power)).max_area == pytest.approx(zone["max_area"])
        assert objective.face_map(BeaconState(layout.positions, layout.tx_power_db)).max_area == \
            pytest.approx(zone["start_max_area"])


def test_the_planner_stops_when_cancelled_and_keeps_the_best_layout_so_far(tmp_path):
    class CancelSoon:
        def __init__(self):
            self.calls = []

        def __call__(self, fraction, message="", **values):
            self.calls.append((fraction, values))

        def cancelled(self):
            return len(self.calls) >= 3

    progress = CancelSoon()
    result = run_planner("nu-sbl", request(tmp_path, iterations=5000, restarts=3), progress)
    meta = result.layout.metadata
    assert meta["cancelled"] is True and meta["max_area"] <= meta["start_max_area"]
    assert len(progress.calls) == 4  # start, two reports, done
    fractions = [f for f, _ in progress.calls]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and fractions[2] < 0.01
    assert "best" in progress.calls[1][1]


def test_progress_runs_through_each_restart_and_its_polish_in_order(tmp_path):
    calls = []

    class Record:
        def __call__(self, fraction, message="", **values):
            calls.append((fraction, message, values))

        def cancelled(self):
            return False

    run_planner("nu-sbl", request(tmp_path, iterations=200, restarts=2, polish_steps=3), Record())
    fractions = [f for f, _, _ in calls]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    polish = [(f, v["restart"]) for f, m, v in calls if m.endswith("polish")]
    assert {r for _, r in polish} == {1, 2}  # both restarts polished, each in the last 10 % of its half
    assert all(0.45 <= f <= 0.5 for f, r in polish if r == 1) and all(0.95 <= f <= 1.0 for f, r in polish if r == 2)


def test_topology_from_a_layout_file_keeps_its_positions_for_power_optimisation(tmp_path):
    positions = np.array([[1.0, 1.0], [8.0, 2.0], [5.0, 8.5], [2.0, 6.0], [7.0, 6.0]])
    path = tmp_path / "start.yaml"
    Layout(positions, np.arange(5), np.zeros(5), 5).save(path)
    result = run_planner("nu-sbl", request(tmp_path, beacons=None, optimize="power", topology=str(path)))
    assert np.array_equal(result.layout.positions, positions)
    assert result.layout.metadata["max_area"] < result.layout.metadata["start_max_area"]
    with pytest.raises(ConfigError, match="has 5 beacons, not 4"):
        run_planner("nu-sbl", request(tmp_path, beacons=4, topology=str(path)))


def test_zones_file_with_a_grid_partition(tmp_path):
    zones = tmp_path / "zones.yaml"
    zones.write_text("zones: {grid: [2, 1]}\n")
    run_planner("nu-sbl", request(tmp_path, optimize="power", zoom=[[str(zones)]], iterations=40))
    meta = load_layout(tmp_path / "out" / "layout.yaml").metadata
    assert [z["box"] for z in meta["zones"]] == [[0, 0, 5, 10], [5, 0, 10, 10]]


def test_mean_error_objective_is_the_sbl_estimators_error_on_common_random_numbers():
    plan = room(walls=False)
    objective = MeanErrorObjective(plan, SBL, 0.25, points=60, draws=3, seed=2)
    state = BeaconState(np.array([[1.0, 1.0], [9.0, 2.0], [5.0, 9.0], [2.0, 6.0]]), np.array([0.0, 3.0, -2.0, 1.0]))
    cost = objective.reset(state)
    layout = Layout(state.positions, np.arange(4), state.power_db, 4)
    estimator = build_estimator("sbl", Scene(plan, PROFILE, layout), resolution=0.25, calibration_samples=0)
    truth = np.repeat(objective.points, 3, axis=0)
    rss = estimator.scene.mean_rss(truth) + SBL.sigma_db * objective.noise
    expected = np.linalg.norm(estimator.estimate(rss).position - truth, axis=1).mean()
    assert cost == pytest.approx(expected, rel=1e-12)
    assert objective.reset(state) == cost  # common random numbers: the same layout scores the same
    moved = BeaconState(state.positions + [[2.0, 2.0], [0, 0], [0, 0], [0, 0]], state.power_db)
    assert objective.trial(moved) != cost
    assert objective.reset(state) == cost


def test_mean_error_objective_through_the_planner(tmp_path):
    run_planner("nu-sbl", request(tmp_path, objective="mean-error", optimize="joint", iterations=40,
                                  error_points=40, error_draws=2, resolution=0.5))
    meta = load_layout(tmp_path / "out" / "layout.yaml").metadata
    assert meta["objective"] == "mean-error"
    assert 0 < meta["mean_error"] <= meta["start_mean_error"]


@pytest.mark.parametrize("options, beacons, needle", [
    ({}, 1, "at least 2 beacons"),
    ({"zoom": [[0, 0, 12, 5]]}, 4, "leaves the 10 x 10 floor"),
    ({"zoom": [[3, 3, 2, 5]]}, 4, "no area"),
    ({"zoom": [["0", "1", "2"]]}, 4, "x0 y0 x1 y1"),
    ({"power_min": 5.0, "power_max": -5.0}, 4, "above --power-max"),
    ({"optimize": "everything"}, 4, "power, position, joint"),
    ({"iterations": 0}, 4, "--iterations"),
    ({"resolution": -1.0}, 4, "--resolution"),
    ({"target_moves": 1.5}, 4, "--target-moves"),
    ({"refine_iterations": -1}, 4, "--refine-iterations"),
    ({"polish_steps": -1}, 4, "--polish-steps"),
    ({"polish_resolution": 0.0}, 4, "--polish-resolution"),
    ({"polish_resolution": 0.005}, 4, "more than 2,000,000 cells"),
])
def test_bad_input_is_a_config_error(tmp_path, options, beacons, needle):
    with pytest.raises(ConfigError, match=needle):
        run_planner("nu-sbl", request(tmp_path, beacons=beacons, **options))


def test_an_interference_profile_is_refused_with_a_hint(tmp_path):
    with pytest.raises(ConfigError, match="--propagation sbl_paper"):
        run_planner("nu-sbl", request(tmp_path, profile=find_profile("nbp_paper")))


def test_bad_zones_file(tmp_path):
    zones = tmp_path / "zones.yaml"
    zones.write_text("zones:\n  - [0, 0, 5, 5]\n  - {name: b, box: [0, 0, 50, 5]}\n")
    with pytest.raises(ConfigError, match=r"zones\.yaml: zones\[1\]\.box: .*leaves"):
        run_planner("nu-sbl", request(tmp_path, zoom=[[str(zones)]]))


def test_cli_plan_writes_the_objective_and_refuses_interference(tmp_path, capsys):
    args = ["plan", "--method", "nu-sbl", "--floorplan", "square40", "--beacons", "4", "--iterations", "60",
            "--restarts", "1", "--resolution", "1.0", "--optimize", "joint", "--zoom", "0", "0", "20", "20",
            "--seed", "5", "--quiet", "--json"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["summary"]["max_area"] <= report["summary"]["start_max_area"]
    layout = load_layout(tmp_path / "a" / "layout.yaml")
    assert layout.propagation.endswith("sbl_paper.yaml") or layout.propagation == "sbl_paper"
    assert layout.metadata["planner"] == "nu-sbl" and layout.metadata["zones"][0]["box"] == [0, 0, 20, 20]
    # polished on a quarter of the 1 m grid: its Max-Area there is what the summary reports beside the grid's
    assert layout.metadata["polish_resolution"] == 0.25 and layout.metadata["polish_steps"] == 20
    assert report["summary"]["polish_max_area"] == layout.metadata["polish_max_area"] > 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "d"), "--polish-steps", "0"]) == 0
    capsys.readouterr()
    assert "polish_max_area" not in load_layout(tmp_path / "d" / "layout.yaml").metadata
    assert (tmp_path / "a" / "layout.yaml").read_text() == (tmp_path / "b" / "layout.yaml").read_text()
    code = main(args + ["--out", str(tmp_path / "c"), "--propagation", "nbp_paper"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "--propagation sbl_paper" in err
