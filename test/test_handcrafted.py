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

"""Handcrafted planners (grid, grid-a, grid-b), channel colouring and the ``ix iy channel`` text format."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.spatial.distance import pdist, squareform

from beacon_planner.base import PlanRequest, run_planner
from beacon_planner.handcrafted import (assign_channels, farthest_point_order, min_cochannel_distance, pattern_a,
                                        pattern_b, regular_grid)
from beacon_planner.nbp_text import cells_from_layout, layout_from_cells, parse_nbp_layout, read_nbp_layout
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import floorplan_from_dict, load_floorplan
from beacon_sim.scene import find_floorplan, find_profile


def cell_set(cells: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in row) for row in cells}


def request(plan, tmp_path, profile="nbp_paper", **kw) -> PlanRequest:
    return PlanRequest(plan=plan, profile=find_profile(profile), floorplan_ref="plan", propagation_ref=profile,
                       out_dir=tmp_path, **kw)


def lattice(nx: int, ny: int) -> np.ndarray:
    return np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2).astype(float)


def brute_force_maxmin(points: np.ndarray, channels: int) -> float:
    """Best smallest co-channel distance over every assignment with at most ceil(N/C) beacons per channel."""
    n = len(points)
    iu = np.triu_indices(n, 1)
    d = squareform(pdist(points))[iu]
    every = np.array(list(itertools.product(range(channels), repeat=n)), dtype=np.int8)
    counts = np.stack([(every == c).sum(1) for c in range(channels)], 1)
    every = every[(counts <= math.ceil(n / channels)).all(1)]
    same = every[:, iu[0]] == every[:, iu[1]]
    return float(np.where(same, d, np.inf).min(1).max())


# ---- the paper's patterns --------------------------------------------------------------------------------------
@pytest.mark.parametrize("method, name, count", [("grid-a", "handcrafted_a", 544), ("grid-b", "handcrafted_b", 180)])
def test_patterns_reproduce_the_reference_layouts(method, name, count, nbp_maps, nbp_layouts, tmp_path):
    plan = load_floorplan(nbp_maps / "map1.txt")
    result = run_planner(method, request(plan, tmp_path))
    reference, _ = read_nbp_layout(nbp_layouts / f"{name}.txt")
    got = cells_from_layout(plan, result.layout)
    assert len(got) == count == len(reference)
    assert cell_set(got) == cell_set(reference)
    assert (tmp_path / "layout.yaml").is_file()
    assert result.layout.floorplan_hash == plan.content_hash[:16]


def test_pattern_a_on_other_grids_keeps_the_block_structure():
    for nx, ny in [(31, 19), (12, 9), (3, 3)]:
        cells = pattern_a(nx, ny)
        ex, ey = round(nx / 3), round(ny / 3)
        assert len(cells) == nx * ny - (nx - 2 * ex) * (ny - 2 * ey)
        assert len(cell_set(cells)) == len(cells)
        boxes = {}
        for c in range(8):
            mine = cells[cells[:, 2] == c]
            lo, hi = mine[:, :2].min(0), mine[:, :2].max(0)
            assert len(mine) == np.prod(hi - lo + 1)  # each channel fills one rectangle
            boxes[c] = (lo, hi)
        # bottom row 0 1 2 left to right, middle row 3 _ 4, top row 5 6 7
        assert boxes[0][1][0] < boxes[1][0][0] <= boxes[1][1][0] < boxes[2][0][0]
        assert boxes[0][1][1] < boxes[3][0][1] and boxes[3][1][1] < boxes[5][0][1]
        assert boxes[3][1][0] < boxes[4][0][0] and boxes[4][0][1] == boxes[3][0][1]
        assert boxes[5][1][0] < boxes[6][0][0] <= boxes[6][1][0] < boxes[7][0][0]


def test_pattern_b_on_other_grids_is_a_pinwheel_with_empty_crossings():
    nx, ny = 19, 13
    cells = pattern_b(nx, ny)
    channel = {(ix, iy): ch for ix, iy, ch in cells}
    assert len(channel) == len(cells)
    # each perimeter side has its own channel and nx-1 or ny-1 beacons, going round like a pinwheel
    assert [channel[0, iy] for iy in range(ny - 1)] == [0] * (ny - 1)
    assert [channel[ix, 0] for ix in range(1, nx)] == [2] * (nx - 1)
    assert [channel[nx - 1, iy] for iy in range(1, ny)] == [1] * (ny - 1)
    assert [channel[ix, ny - 1] for ix in range(nx - 1)] == [3] * (nx - 1)
    columns, rows = [6, 12], [4, 8]  # round(k * 18 / 3), round(k * 12 / 3)
    for ix, iy in itertools.product(columns, rows):
        assert (ix, iy) not in channel
    for k, ix in enumerate(columns):
        assert {channel.get((ix, iy)) for iy in range(1, ny - 1) if iy not in rows} == {6 + k}
    for k, iy in enumerate(rows):
        assert {channel.get((ix, iy)) for ix in range(1, nx - 1) if ix not in columns} == {4 + k}
    perimeter, interior = 2 * (nx + ny) - 4, 2 * (ny - 2 - 2) + 2 * (nx - 2 - 2)
    assert len(cells) == perimeter + interior


def test_patterns_skip_sites_removed_by_obstacles(tmp_path):
    plan = floorplan_from_dict({
        "extent": {"width": 26, "height": 26},
        "obstacles": [{"polygon": [[0, 0], [3.5, 0], [3.5, 2.5], [0, 2.5]]}],  # covers sites x in {1,2,3}, y in {1,2}
        "candidates": {"grid": [25, 25]}}, "with_pillar.yaml")
    assert len(plan.candidates) == 625 - 6
    result = run_planner("grid-a", request(plan, tmp_path))
    expected = {c for c in cell_set(pattern_a(25, 25)) if not (c[0] <= 2 and c[1] <= 1)}
    assert cell_set(cells_from_layout(plan, result.layout)) == expected
    assert result.summary["skipped_sites"] == 6


def test_patterns_map_channels_modulo_the_channel_count(nbp_maps, nbp_layouts, tmp_path):
    plan = load_floorplan(nbp_maps / "map1.txt")
    result = run_planner("grid-b", request(plan, tmp_path, profile="nbp_4ch"))
    reference, _ = read_nbp_layout(nbp_layouts / "handcrafted_b.txt")
    reference[:, 2] %= 4
    assert result.layout.channels == 4
    assert cell_set(cells_from_layout(plan, result.layout)) == cell_set(reference)
    assert "mod 4" in result.layout.metadata["channel_rule"]


def test_patterns_reject_a_different_beacon_budget_and_plans_without_a_grid(nbp_maps, tmp_path):
    plan = load_floorplan(nbp_maps / "map1.txt")
    with pytest.raises(ConfigError, match="fixed pattern of 544"):
        run_planner("grid-a", request(plan, tmp_path, beacons=100))
    scattered = floorplan_from_dict({"extent": {"width": 4, "height": 4},
                                     "candidates": {"points": [[1, 1], [2, 2], [3, 3]]}}, "points.yaml")
    with pytest.raises(ConfigError, match="candidate grid"):
        run_planner("grid-b", request(scattered, tmp_path))


# ---- the regular grid ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name, n", [("office", 40), ("office", 7), ("warehouse", 30)])
def test_grid_places_n_distinct_beacons_on_free_candidate_sites(name, n, tmp_path):
    plan = find_floorplan(name)
    result = run_planner("grid", request(plan, tmp_path, beacons=n, options={"snap": "candidates"}))
    layout = result.layout
    assert layout.count == n
    assert plan.is_free(layout.positions).all()
    gap = np.linalg.norm(layout.positions[:, None] - plan.candidates[None], axis=-1).min(1)
    assert gap.max() < 1e-5  # on candidate sites
    assert len(np.unique(layout.positions.round(6), axis=0)) == n
    counts = layout.beacons_per_channel()
    assert max(counts) - min(counts) <= 1  # balanced channels
    again = run_planner("grid", request(plan, tmp_path / "again", beacons=n, options={"snap": "candidates"}))
    np.testing.assert_array_equal(again.layout.positions, layout.positions)
    np.testing.assert_array_equal(again.layout.channel, layout.channel)


def test_grid_spreads_equal_channels_further_than_naive_assignments(tmp_path):
    plan = find_floorplan("office")
    layout = run_planner("grid", request(plan, tmp_path, beacons=48)).layout
    ours = min_cochannel_distance(layout.positions, layout.channel)
    order = np.lexsort((layout.positions[:, 1], layout.positions[:, 0]))
    round_robin = np.empty(48, int)
    round_robin[order] = np.arange(48) % 8
    rng = np.random.default_rng(0)
    shuffled = [min_cochannel_distance(layout.positions, rng.permutation(np.arange(48) % 8)) for _ in range(50)]
    assert ours > min_cochannel_distance(layout.positions, round_robin)
    assert ours > max(shuffled)


def test_grid_free_snap_keeps_lattice_points_in_free_space(tmp_path):
    plan = find_floorplan("warehouse")
    layout = run_planner("grid", request(plan, tmp_path, beacons=25, options={"snap": "free"})).layout
    assert layout.count == 25 and plan.is_free(layout.positions).all()
    xs, ys = np.unique(layout.positions[:, 0].round(9)), np.unique(layout.positions[:, 1].round(9))
    assert np.allclose(np.diff(xs), np.diff(xs)[0]) and np.allclose(np.diff(ys), np.diff(ys)[0])  # one lattice


def test_grid_needs_a_budget_and_enough_sites(tmp_path):
    plan = find_floorplan("office")
    with pytest.raises(ConfigError, match="beacon count"):
        run_planner("grid", request(plan, tmp_path))
    with pytest.raises(ConfigError, match="only 160 candidate sites"):
        run_planner("grid", request(plan, tmp_path, beacons=161, options={"snap": "candidates"}))


def test_regular_grid_is_a_full_lattice_when_n_fits_exactly():
    plan = find_floorplan("square40")
    pts = regular_grid(plan, 16)
    xs, ys = np.unique(pts[:, 0]), np.unique(pts[:, 1])
    np.testing.assert_allclose(xs, [5, 15, 25, 35])
    np.testing.assert_allclose(ys, [5, 15, 25, 35])


def test_farthest_point_order_starts_with_the_opposite_corner():
    order = farthest_point_order(lattice(3, 3))
    assert order[0] == 0 and order[1] == 8  # (0,0) then (2,2)
    assert sorted(order) == list(range(9))


# ---- channel colouring against brute force ---------------------------------------------------------------------
@pytest.mark.parametrize("nx, ny, channels", [(3, 3, 3), (3, 4, 3), (2, 4, 2)])
def test_assign_channels_finds_the_max_min_optimum_on_small_lattices(nx, ny, channels):
    pts = lattice(nx, ny)
    got = min_cochannel_distance(pts, assign_channels(pts, channels))
    assert got == pytest.approx(brute_force_maxmin(pts, channels))


def test_assign_channels_is_near_optimal_on_random_points():
    rng = np.random.default_rng(7)
    ratios = []
    for _ in range(6):
        pts = rng.uniform(0, 1, (9, 2))
        ratios.append(min_cochannel_distance(pts, assign_channels(pts, 3)) / brute_force_maxmin(pts, 3))
    assert min(ratios) > 0.9 and np.mean(ratios) > 0.97


def test_assign_channels_4x4_lattice_reaches_spacing_two():
    pts = lattice(4, 4)
    channel = assign_channels(pts, 4)
    assert np.bincount(channel).tolist() == [4, 4, 4, 4]
    assert min_cochannel_distance(pts, channel) == pytest.approx(2.0)


# ---- text format -------------------------------------------------------------------------------------------------
def test_parse_nbp_layout_reads_cells_and_reports_bad_lines():
    cells, lines = parse_nbp_layout("# header\n0 0 1\n\n2 3 4  # trailing comment\n", "t.txt")
    assert cells.tolist() == [[0, 0, 1], [2, 3, 4]] and lines.tolist() == [2, 4]
    for text, match in [("0 0\n", "line 1: expected 3 integers"), ("0 0 0\n1 x 2\n", "line 2"),
                        ("0 -1 0\n", "line 1: indices and channel must be >= 0"), ("# nothing\n", "no beacons"),
                        ("0 0 0.5\n", "line 1")]:
        with pytest.raises(ConfigError, match=match) as err:
            parse_nbp_layout(text, "t.txt")
        assert str(err.value).startswith("t.txt")


def test_layout_from_cells_rejects_cells_off_the_grid_channels_and_repeats(nbp_maps):
    plan = load_floorplan(nbp_maps / "map1.txt")
    lines = np.array([5, 6])
    for cells, match in [([[0, 0, 0], [25, 0, 0]], "line 6: cell \\(25, 0\\) is outside the 25 x 25"),
                         ([[0, 0, 0], [1, 0, 8]], "line 6: channel 8"),
                         ([[0, 0, 0], [0, 0, 1]], "line 6: cell \\(0, 0\\) is repeated \\(first at line 5\\)")]:
        with pytest.raises(ConfigError, match=match):
            layout_from_cells(plan, np.array(cells), 8, source="f.txt", lines=lines)
    layout = layout_from_cells(plan, np.array([[0, 0, 3], [24, 24, 7]]), 8, source="f.txt")
    np.testing.assert_allclose(layout.positions, [[1 / 26, 0.7 / 26], [25 / 26, 0.7 * 25 / 26]])
    assert cells_from_layout(plan, layout).tolist() == [[0, 0, 3], [24, 24, 7]]
