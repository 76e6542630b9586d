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

"""Floor plans: the shipped plans, the NBP text importer, derived geometry, and one-line errors for bad YAML."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import floorplan_from_dict, interior_grid, load_floorplan
from beacon_sim.resources import DEFAULTS, shipped
from beacon_sim.scene import find_floorplan

SHIPPED = ["hall", "office", "square40", "warehouse"]


def test_every_shipped_plan_loads_with_free_candidates():
    assert set(SHIPPED) <= set(shipped("floorplan"))
    for name in SHIPPED:
        plan = find_floorplan(name)
        assert plan.name == name and plan.units == "m"
        assert len(plan.candidates) > 0 and plan.is_free(plan.candidates).all()
        assert len(plan.segments) == len(plan.segment_attenuation)
        assert plan.summary()["hash"] == plan.content_hash[:16]


def test_office_is_the_default_30_by_20_plan_with_regions():
    assert DEFAULTS["floorplan"] == "office"
    plan = find_floorplan("office")
    assert (plan.width, plan.height) == (30.0, 20.0)
    assert len(plan.walls) == 22 and not plan.obstacles
    # the concrete partition counts as two standard walls, every other wall as one
    concrete = np.flatnonzero(plan.wall_attenuation != 1.0)
    assert concrete.tolist() == [19] and plan.wall_attenuation[19] == 2.0
    assert plan.walls[19].tolist() == [7.5, 11, 7.5, 20]
    # 16 x 10 interior grid, none on a wall line (x = 30 k / 17, y = 20 k / 11)
    assert plan.candidate_grid == (16, 10) and len(plan.candidates) == 160
    expected, _ = interior_grid(30.0, 20.0, 16, 10)
    np.testing.assert_allclose(plan.candidates, expected)
    names = [r.name for r in plan.regions]
    assert len(names) == 12 and {"lab", "corridor_c", "server_room", "reception"} <= set(names)
    server = next(r for r in plan.regions if r.name == "server_room")
    assert (server.priority, server.frequency) == ("HIGH", "SELDOM")
    assert (server.priority_weight, server.frequency_weight) == (3, 1)
    assert sum(r.shape.area for r in plan.regions) == pytest.approx(600.0)  # the regions tile the floor
    assert plan.free_area == pytest.approx(600.0)


def test_obstacles_remove_free_space_and_add_attenuating_edges():
    plan = find_floorplan("warehouse")
    rack = plan.obstacles[0]
    assert rack.attenuation == 2.0
    inside = rack.polygon.mean(0)
    assert not plan.is_free(inside[None])[0] and plan.is_free(np.array([[1.0, 1.0]]))[0]
    # four edges per rack follow the walls in `segments`, each with the rack's attenuation
    assert len(plan.segments) == len(plan.walls) + sum(len(o.polygon) for o in plan.obstacles)
    edges = plan.segments[len(plan.walls):len(plan.walls) + 4]
    np.testing.assert_allclose(edges[:, :2], rack.polygon)
    np.testing.assert_allclose(plan.segment_attenuation[len(plan.walls):], 2.0)
    racks_area = sum(np.prod(np.ptp(o.polygon, 0)) for o in plan.obstacles)
    assert plan.free_area == pytest.approx(40 * 25 - racks_area)


def test_sample_free_is_seeded_and_stays_free():
    plan = find_floorplan("warehouse")
    a = plan.sample_free(500, np.random.default_rng(7))
    b = plan.sample_free(500, np.random.default_rng(7))
    c = plan.sample_free(500, np.random.default_rng(8))
    assert a.shape == (500, 2) and plan.is_free(a).all()
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    pts, (nx, ny) = plan.grid_points(1.0)
    assert (nx, ny) == (40, 25) and plan.is_free(pts).all() and len(pts) < nx * ny


def test_nbp_map1_import(nbp_maps):
    plan = load_floorplan(nbp_maps / "map1.txt")
    assert len(plan.walls) == 89 and len(plan.segments) == 89
    assert (plan.width, plan.height) == pytest.approx((1.0, 0.7))
    assert plan.candidate_grid == (25, 25) and len(plan.candidates) == 625
    xs = np.linspace(0, 1000, 27)[1:-1] * 1e-3
    ys = np.linspace(0, 700, 27)[1:-1] * 1e-3
    np.testing.assert_allclose(np.unique(plan.candidates[:, 0]), xs)
    np.testing.assert_allclose(np.unique(plan.candidates[:, 1]), ys)
    # x-major order with (ix, iy) indices
    ix, iy = plan.candidate_index.T
    np.testing.assert_allclose(plan.candidates, np.stack([xs[ix], ys[iy]], 1))
    assert plan.candidate_index[:3].tolist() == [[0, 0], [0, 1], [0, 2]]
    # the first wall of the file is the bottom edge, 1000 map units long = 1.0
    np.testing.assert_allclose(plan.walls[0], [0, 0, 1.0, 0])
    np.testing.assert_allclose(plan.wall_attenuation, 1.0)
    assert plan.meta == {"format": "nbp", "scale": 1e-3}


def test_nbp_maps_2_and_3_wall_counts(nbp_maps):
    assert len(load_floorplan(nbp_maps / "map2.txt").walls) == 128
    assert len(load_floorplan(nbp_maps / "map3.txt").walls) == 237


def test_nbp_scale_option(nbp_maps):
    raw = load_floorplan(nbp_maps / "map1.txt", scale=1.0)
    metres = load_floorplan(nbp_maps / "map1.txt", scale=0.03)
    assert (raw.width, raw.height) == (1000.0, 700.0)
    assert (metres.width, metres.height) == pytest.approx((30.0, 21.0))
    np.testing.assert_allclose(metres.walls, raw.walls * 0.03)
    np.testing.assert_allclose(metres.candidates, raw.candidates * 0.03)
    assert raw.content_hash != metres.content_hash
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="scale"):
            load_floorplan(nbp_maps / "map1.txt", scale=bad)


@pytest.mark.parametrize("text, field", [
    ("1000 700\n", None),  # no grid line
    ("1000 700\n25\n0 0 1000 0\n", "line 2"),
    ("1000 700\n25 25\n0 0 1000\n", "line 3"),
    ("1000 700\n25 25\n0 0 1200 0\n", "line 3"),  # outside the extent
    ("1000 700\n25 x\n", "line 2"),
    ("1000 700\n2.5 25\n", "line 2"),
])
def test_nbp_bad_input_names_the_line(tmp_path, text, field):
    path = tmp_path / "bad_map.txt"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_floorplan(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    assert err.value.field == field


# ---- YAML plans ----------------------------------------------------------------------------------------------------
BASE = {
    "name": "box",
    "extent": {"width": 10.0, "height": 6.0},
    "walls": [[0, 0, 10, 0], {"segment": [5, 0, 5, 4], "attenuation": 2.0}],
    "obstacles": [{"polygon": [[7, 1], [8, 1], [8, 2], [7, 2]], "name": "pillar"}],
    "candidates": {"grid": [4, 3]},
    "regions": [
        {"name": "west", "polygon": [[0, 0], [5, 0], [5, 6], [0, 6]], "priority": "HIGH", "neighbors": ["east"]},
        {"name": "east", "polygon": [[5, 0], [10, 0], [10, 6], [5, 6]], "frequency": "SELDOM"},
    ],
}


def _write(tmp_path, data, name="plan.yaml"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def test_yaml_plan_round_trip_of_fields(tmp_path):
    plan = load_floorplan(_write(tmp_path, BASE))
    assert plan.name == "box" and (plan.width, plan.height) == (10.0, 6.0)
    assert plan.wall_attenuation.tolist() == [1.0, 2.0]
    assert len(plan.segments) == 2 + 4 and plan.obstacles[0].name == "pillar"
    assert plan.candidate_grid == (4, 3) and len(plan.candidates) == 12  # no grid site falls inside the pillar
    assert [r.name for r in plan.regions] == ["west", "east"]
    assert plan.regions[0].neighbors == ("east",) and plan.regions[1].neighbors is None
    assert (plan.regions[1].priority, plan.regions[1].frequency) == ("MED", "SELDOM")


def test_candidates_skip_obstacles_and_accept_spacing_or_points(tmp_path):
    data = copy.deepcopy(BASE)
    data["candidates"] = {"spacing": 0.5}  # 19 x 11 interior grid, the pillar hides some sites
    plan = load_floorplan(_write(tmp_path, data))
    assert plan.candidate_grid == (19, 11) and len(plan.candidates) < 19 * 11
    assert plan.is_free(plan.candidates).all() and len(plan.candidate_index) == len(plan.candidates)
    data["candidates"] = {"points": [[1, 1], [9, 5]]}
    plan = load_floorplan(_write(tmp_path, data))
    assert plan.candidates.tolist() == [[1, 1], [9, 5]] and plan.candidate_grid is None


def test_content_hash_follows_geometry_only(tmp_path):
    a = load_floorplan(_write(tmp_path, BASE, "a.yaml"))
    renamed = copy.deepcopy(BASE)
    renamed["name"] = "other"
    moved = copy.deepcopy(BASE)
    moved["walls"][0] = [0, 0, 9, 0]
    assert load_floorplan(_write(tmp_path, renamed, "b.yaml")).content_hash == a.content_hash
    assert load_floorplan(_write(tmp_path, moved, "c.yaml")).content_hash != a.content_hash


def _edit(path_and_value):
    """Return BASE with one change: ('a.b.c', value) sets a nested key (list indices allowed), value None deletes it."""
    data = copy.deepcopy(BASE)
    keys, value = path_and_value
    *parents, last = keys.split(".")
    node = data
    for k in parents:
        node = node[int(k)] if isinstance(node, list) else node[k]
    key = int(last) if isinstance(node, list) else last
    if value is _DELETE:
        del node[key]
    else:
        node[key] = value
    return data


_DELETE = object()


@pytest.mark.parametrize("change, field, words", [
    (("extent", _DELETE), "extent", "missing"),
    (("extent.width", "wide"), "extent.width", "number"),
    (("extent.height", -1), "extent.height", "> 0"),
    (("walls", "all of them"), "walls", "list"),
    (("walls.0", [0, 0, 11, 0]), "walls[0]", "outside the extent"),
    (("walls.0", [0, 0, float("nan"), 0]), "walls[0]", "finite"),
    (("walls.0", [0, 0, 10]), "walls[0]", "4"),
    (("walls.0", [2, 2, 2, 2]), "walls[0]", "zero length"),
    (("walls.1", {"segment": [5, 0, 5, 4], "attenuation": -1}), "walls[1].attenuation", ">= 0"),
    (("obstacles.0.polygon", [[7, 1], [8, 2], [8, 1], [7, 2]]), "obstacles[0].polygon", "self-intersecting"),
    (("candidates", _DELETE), "candidates", "missing"),
    (("candidates", {"grid": [0, 3]}), "candidates.grid", "positive integers"),
    (("candidates", {"grid": [4, 3], "spacing": 1.0}), "candidates", "exactly one"),
    (("candidates", {"points": [[1, 1], [7.5, 1.5]]}), "candidates.points[1]", "outside the free space"),
    (("candidates", {"points": [[1, 1], [12, 1]]}), "candidates.points[1]", "outside the free space"),
    (("candidates", {"spacing": float("nan")}), "candidates.spacing", "finite"),
    (("regions.1.polygon", [[4, 0], [10, 0], [10, 6], [4, 6]]), "regions[1].polygon", "overlaps region 'west'"),
    (("regions.0.priority", "URGENT"), "regions[0].priority", "HIGH, MED, LOW"),
    (("regions.1.frequency", "ALWAYS"), "regions[1].frequency", "OFTEN, SOME, SELDOM"),
    (("regions.0.neighbors", ["north"]), "regions[0].neighbors", "unknown neighbour region 'north'"),
    (("regions.1.name", "west"), "regions[1].name", "duplicate"),
])
def test_bad_yaml_is_a_one_line_error_naming_file_and_field(tmp_path, change, field, words):
    path = _write(tmp_path, _edit(change))
    with pytest.raises(ConfigError) as err:
        load_floorplan(path)
    message = str(err.value)
    assert message.startswith(f"{path}: {field}: "), message
    assert words in message and "\n" not in message
    assert err.value.field == field


def test_unknown_keys_invalid_yaml_and_missing_files(tmp_path):
    data = copy.deepcopy(BASE)
    data["wals"] = []
    with pytest.raises(ConfigError, match="unknown field.*wals"):
        load_floorplan(_write(tmp_path, data))
    with pytest.raises(ConfigError, match=r"plan.yaml: line \d+: invalid YAML"):
        load_floorplan(_write(tmp_path, "name: x\nextent: {width: 3\n"))
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_floorplan(_write(tmp_path, "- 1\n- 2\n"))
    with pytest.raises(ConfigError, match="file not found"):
        load_floorplan(tmp_path / "nowhere.yaml")
    with pytest.raises(ConfigError, match="scale applies only to NBP"):
        load_floorplan(_write(tmp_path, BASE), scale=2.0)


def test_sampling_a_floor_without_free_space_is_an_error_not_a_hang():
    """Files cannot say it (no candidate in free space is refused), but a crop of a Nav2 map's unknown space can."""
    from dataclasses import replace

    from beacon_sim.floorplan import Obstacle
    plan = floorplan_from_dict({"name": "full", "extent": {"width": 10, "height": 5}, "candidates": {"grid": [2, 2]}},
                               "full.yaml")
    plan = replace(plan, obstacles=(Obstacle(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0], [0.0, 5.0]])),))
    assert plan.free_area == 0.0
    with pytest.raises(ConfigError, match="full.yaml: obstacles: the obstacles cover the whole floor"):
        plan.sample_free(10, np.random.default_rng(0))
