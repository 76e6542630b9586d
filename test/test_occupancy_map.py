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
Tests of the Nav2 map import.

Nav2 map import (beacon_sim.occupancy, ``beacon import-map``): map_server semantics, vectorising, bad input, and
the round trip office -> the field node's ``map`` cells -> PGM/YAML -> import -> wall crossings.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import yaml
from PIL import Image

from beacon_cli.main import main
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import floorplan_from_dict, load_floorplan, write_floorplan
from beacon_sim.geometry import path_features
from beacon_sim.occupancy import (FREE, OCCUPIED, UNKNOWN, CellClass, MapImportOptions, OccupancyMap,
                                  crossing_agreement, floorplan_from_occupancy, occupancy_cells, read_map_yaml,
                                  write_cells, write_map_yaml)
from beacon_sim.resources import config_dir

BEACON = Path(sys.executable).parent / "beacon"
OFFICE = config_dir() / "floorplans" / "office.yaml"


def write_map(folder: Path, pixels: np.ndarray, *, mode: str | None = None, image: str = "map.pgm",
              **fields) -> Path:
    """Write a map YAML + image from ``pixels`` (rows from the top, as in the image file)."""
    Image.fromarray(np.asarray(pixels, np.uint8)).save(folder / image)
    meta = {"image": image, "resolution": 0.1, "origin": [0.0, 0.0, 0.0], "negate": 0, "occupied_thresh": 0.65,
            "free_thresh": 0.196, **fields}
    if mode:
        meta["mode"] = mode
    path = folder / "map.yaml"
    path.write_text(yaml.safe_dump(meta))
    return path


def occ_map(classes_top_down: list[str], resolution: float = 0.1) -> OccupancyMap:
    """Build a map from rows of '#' (occupied), '.' (free), '?' (unknown), written top row first like an image."""
    value = {"#": OCCUPIED, ".": FREE, "?": UNKNOWN}
    cells = np.array([[value[ch] for ch in row] for row in classes_top_down], np.int8)[::-1]
    return OccupancyMap(np.ascontiguousarray(cells), resolution, (0.0, 0.0, 0.0), source="hand.yaml")


# ---- map_server semantics ------------------------------------------------------------------------------------------
def test_trinary_thresholds_negate_and_row_order(tmp_path):
    # p = 1 - v/255: 0 -> 1 (occupied), 89 -> 0.651 (occupied), 90 -> 0.647 (unknown), 205 -> 0.196 (unknown: not
    # below 0.196), 206 -> 0.192 (free), 254 -> free
    pixels = [[0, 89, 90], [205, 206, 254]]
    m = read_map_yaml(write_map(tmp_path, pixels))
    assert m.cells.shape == (2, 3) and m.cells.dtype == np.int8
    assert m.cells[1].tolist() == [OCCUPIED, OCCUPIED, UNKNOWN]  # the image's top row is grid row 1 (higher y)
    assert m.cells[0].tolist() == [UNKNOWN, FREE, FREE]
    negated = read_map_yaml(write_map(tmp_path, pixels, negate=1))  # p = v/255: 0, 0.349, 0.353 / 0.80 .. 1
    assert negated.cells[1].tolist() == [FREE, UNKNOWN, UNKNOWN] and negated.cells[0].tolist() == [OCCUPIED] * 3
    assert read_map_yaml(write_map(tmp_path, pixels, negate=True)).cells.tolist() == negated.cells.tolist()
    assert m.classes()[1].tolist() == [CellClass.OCCUPIED, CellClass.OCCUPIED, CellClass.UNKNOWN]


def test_a_threshold_tie_resolves_as_map_servers_float64(tmp_path):
    # free_thresh 0.2 and v = 204: p is 0.2 exactly on paper; map_server computes 1 - (204*257)/65535 =
    # 0.19999999999999996 < 0.2, so the cell is free.
    m = read_map_yaml(write_map(tmp_path, [[204, 203]], free_thresh=0.2))
    assert 1.0 - (204 * 257) / 65535.0 < 0.2
    assert m.cells.tolist() == [[FREE, UNKNOWN]]  # 203: p = 0.2039 > 0.2


def test_alpha_counts_in_trinary_and_makes_scale_unknown(tmp_path):
    white, black = (255, 255, 255), (0, 0, 0)
    rgba = np.array([[[*white, 255], [*white, 0], [*black, 255], [128, 128, 128, 255]]], np.uint8)
    # trinary: alpha is averaged in as a fourth channel; transparent white = 191.25/255 -> p = 0.25: unknown
    m = read_map_yaml(write_map(tmp_path, rgba, image="map.png"))
    assert m.cells.tolist() == [[FREE, UNKNOWN, OCCUPIED, UNKNOWN]]
    # scale: not fully opaque -> unknown; in between -> rint(100 (p - free) / (occ - free))
    s = read_map_yaml(write_map(tmp_path, rgba, image="map.png", mode="scale", free_thresh=0.25))
    p = 1.0 - (128 * 257) / 65535.0
    assert s.cells.tolist() == [[FREE, UNKNOWN, OCCUPIED, round((p - 0.25) / (0.65 - 0.25) * 100)]]
    assert s.classes().tolist() == [[CellClass.FREE, CellClass.UNKNOWN, CellClass.OCCUPIED, CellClass.UNKNOWN]]
    # grey + alpha (LA) is R = G = B = L plus alpha
    la = np.array([[[255, 0], [0, 255]]], np.uint8)
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    m = read_map_yaml(write_map(tmp_path, rgba, image="map.png"))  # rewrite yaml, then point it at la.png
    (tmp_path / "map.yaml").write_text((tmp_path / "map.yaml").read_text().replace("map.png", "la.png"))
    assert read_map_yaml(tmp_path / "map.yaml").cells.tolist() == [[UNKNOWN, OCCUPIED]]


def test_raw_mode_keeps_values_0_to_100(tmp_path):
    m = read_map_yaml(write_map(tmp_path, [[0, 40, 100, 101, 255]], mode="raw"))
    assert m.cells.tolist() == [[0, 40, 100, UNKNOWN, UNKNOWN]]
    # classes: v/100 against the thresholds (0.65 / 0.196)
    assert m.classes().tolist() == [[CellClass.FREE, CellClass.UNKNOWN, CellClass.OCCUPIED, CellClass.UNKNOWN,
                                     CellClass.UNKNOWN]]


# ---- vectorising ---------------------------------------------------------------------------------------------------
ROOM = ["..........",
        ".######...",
        ".#....#...",
        ".#....#...",
        ".######...",
        ".........."]


def test_a_room_with_a_hole_becomes_simple_pieces_and_boundary_walls():
    plan = floorplan_from_occupancy(occ_map(ROOM), MapImportOptions(simplify=0, min_area=0, spacing=0.1))
    assert (plan.width, plan.height) == pytest.approx((1.0, 0.6))
    # pieces carry no loss; the ring's two outlines (outer 0.6 x 0.4, inner 0.4 x 0.2) are the attenuating walls
    assert all(o.attenuation == 0 for o in plan.obstacles) and len(plan.obstacles) >= 2
    assert shapely.union_all([shapely.Polygon(o.polygon) for o in plan.obstacles]).area == pytest.approx(0.24 - 0.08)
    assert plan.wall_attenuation.tolist() == [0.5] * 8
    assert plan.is_free(np.array([[0.35, 0.3], [0.05, 0.05]])).all()  # inside the room and outside
    assert not plan.is_free(np.array([[0.15, 0.3]]))[0]
    inside, outside = np.array([[0.35, 0.3]]), np.array([[0.85, 0.3]])
    feats = path_features(plan, inside, outside)
    assert float(feats.wall_loss[0, 0]) == pytest.approx(1.0)  # one wall traversal = two edges x 0.5
    # a plan without holes: the polygon itself attenuates
    pillar = floorplan_from_occupancy(occ_map(["....", ".##.", ".##.", "...."]),
                                      MapImportOptions(min_area=0, spacing=0.1))
    assert [o.attenuation for o in pillar.obstacles] == [0.5] and len(pillar.walls) == 0


def test_specks_are_dropped_and_pinholes_filled():
    rows = ["..........",
            "..#.......",  # a one-cell occupied speck
            "......?...",  # a one-cell unknown speck
            "##########",
            "####.#####",  # a pinhole in a thick wall
            "##########",
            ".........."]
    plan = floorplan_from_occupancy(occ_map(rows), MapImportOptions(simplify=0, min_area=0.02, spacing=0.1))
    assert len(plan.obstacles) == 1 and not plan.obstacles[0].attenuation == 0  # the wall only, no hole left
    assert shapely.Polygon(plan.obstacles[0].polygon).area == pytest.approx(3.0 * 0.1)
    kept = floorplan_from_occupancy(occ_map(rows), MapImportOptions(simplify=0, min_area=0, spacing=0.1))
    assert len(kept.obstacles) == 3 + 1 and len(kept.walls) == 8  # speck, unknown speck, wall pieces; the pinhole
    assert {o.attenuation for o in kept.obstacles} == {0.0, 0.5}


def test_simplify_straightens_a_staircase():
    n = 60
    diagonal = np.full((n, n), FREE, np.int8)
    for i in range(n):
        diagonal[i, max(0, i - 1):i + 2] = OCCUPIED  # a 3-cell-wide diagonal band
    m = OccupancyMap(diagonal, 0.05, (0.0, 0.0, 0.0), source="diag.yaml")
    exact = floorplan_from_occupancy(m, MapImportOptions(simplify=0))
    simple = floorplan_from_occupancy(m, MapImportOptions())  # default tolerance: one cell
    assert len(exact.obstacles) == len(simple.obstacles) == 1
    assert len(exact.obstacles[0].polygon) > 200 > 6 > len(simple.obstacles[0].polygon)
    a_exact, a_simple = (shapely.Polygon(p.obstacles[0].polygon).area for p in (exact, simple))
    assert a_exact == pytest.approx(3 * n * 0.05 ** 2 - 2 * 0.05 ** 2) and a_simple == pytest.approx(a_exact, rel=0.02)


def test_unknown_is_not_free_and_costs_nothing_and_sites_sit_on_free_cells():
    rows = ["??????????"] * 2 + ["..........", "....##....", ".........."] + ["??????????"] * 2
    plan = floorplan_from_occupancy(occ_map(rows), MapImportOptions(spacing=0.1))
    unknown = [o for o in plan.obstacles if o.name.startswith("unknown")]
    assert len(unknown) == 2 and all(o.attenuation == 0 for o in unknown)
    assert not plan.is_free(np.array([[0.5, 0.65]]))[0]
    cells = occ_map(rows).cells
    ix, iy = (plan.candidates / 0.1).astype(int).T
    assert len(plan.candidates) > 10 and (cells[iy, ix] == FREE).all()


def test_origin_is_recorded_written_and_published(tmp_path):
    path = write_map(tmp_path, np.full((20, 30), 254), origin=[-3.5, 2.25, 0.0])
    plan = load_floorplan(path)  # a map YAML wherever a floor plan goes
    assert plan.origin == (-3.5, 2.25) and plan.meta["format"] == "nav2_map"
    write_floorplan(plan, tmp_path / "floor.yaml")
    text = yaml.safe_load((tmp_path / "floor.yaml").read_text())
    assert text["origin"] == [-3.5, 2.25]
    again = load_floorplan(tmp_path / "floor.yaml")
    assert again.origin == (-3.5, 2.25) and again.content_hash == plan.content_hash
    assert load_floorplan(OFFICE).origin == (0.0, 0.0)
    with pytest.raises(ConfigError, match="origin"):
        floorplan_from_dict({**text, "origin": [1, 2, 3]}, "x.yaml")
    from beacon_sim.ros_interface import occupancy_grid  # the field node's map carries it as info.origin
    from builtin_interfaces.msg import Time
    msg = occupancy_grid(plan, 0.1, Time(), "map")
    assert (msg.info.origin.position.x, msg.info.origin.position.y) == (-3.5, 2.25)
    assert (msg.info.width, msg.info.height) == (30, 20)


def test_write_floorplan_round_trips_a_shipped_plan(tmp_path):
    office = load_floorplan(OFFICE)
    write_floorplan(office, tmp_path / "office.yaml", header="copy")
    again = load_floorplan(tmp_path / "office.yaml")
    assert again.content_hash == office.content_hash and [r.name for r in again.regions] == \
        [r.name for r in office.regions]
    assert again.candidate_grid == office.candidate_grid


# ---- bad input -----------------------------------------------------------------------------------------------------
BAD_FIELDS = {
    "image": ({"image": None}, "missing required field"),
    "resolution": ({"resolution": 0}, "must be > 0"),
    "occupied_thresh": ({"occupied_thresh": 1.5}, "must be <= 1"),
    "free_thresh": ({"free_thresh": 0.7}, "below occupied_thresh"),
    "mode": ({"mode": "ternary"}, "trinary, scale, raw"),
    "origin": ({"origin": [0, 0, 0.5]}, "yaw 0.5 rad is not supported"),
    "negate": ({"negate": 2}, "expected 0, 1"),
}


@pytest.mark.parametrize("field", sorted(BAD_FIELDS))
def test_each_bad_field_names_file_and_field(tmp_path, field):
    change, message = BAD_FIELDS[field]
    path = write_map(tmp_path, [[254]])
    meta = {k: v for k, v in {**yaml.safe_load(path.read_text()), **change}.items() if v is not None}
    path.write_text(yaml.safe_dump(meta))
    with pytest.raises(ConfigError) as err:
        read_map_yaml(path)
    assert err.value.field == field and message in str(err.value) and str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_bad_images_are_refused_before_decoding(tmp_path):
    path = write_map(tmp_path, np.full((40, 50), 254))
    with pytest.raises(ConfigError, match=r"image: .*50 x 40 = 2,000 pixels exceeds the budget of 1,000"):
        read_map_yaml(path, max_pixels=1000)
    (tmp_path / "map.pgm").write_text("not an image")
    with pytest.raises(ConfigError, match="image: .*cannot read as an image"):
        read_map_yaml(path)
    (tmp_path / "map.pgm").unlink()
    with pytest.raises(ConfigError, match="image: .*file not found"):
        read_map_yaml(path)


def test_cli_errors_are_one_line_and_exit_2(tmp_path, capsys):
    import subprocess
    path = write_map(tmp_path, [[254]], resolution=-1)
    for args, needles in [((path, "--out", tmp_path / "f.yaml"), ("map.yaml", "resolution")),
                          ((path, "--out", path), ("--out", "input map")),
                          ((path, "--out", tmp_path), ("--out", "folder")),
                          ((tmp_path / "none.yaml", "--out", tmp_path / "f.yaml"), ("none.yaml", "not found"))]:
        code = main(["import-map", *map(str, args)])
        err = capsys.readouterr().err
        assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert all(n in err for n in needles), err
    proc = subprocess.run([str(BEACON), "import-map", str(path), "--out", str(tmp_path / "f.yaml")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "resolution" in proc.stderr
    assert not (tmp_path / "f.yaml").exists()


# ---- the round trip ------------------------------------------------------------------------------------------------
def test_office_round_trip_through_the_field_nodes_map(tmp_path, capsys):
    """
    The office round-trips through the field node's map with the same wall crossings.

    Agreement (see :func:`crossing_agreement`): per (point, site) pair, ``c`` = walls the office path crosses,
    ``c'`` = occupied regions the imported path traverses. Required: line of sight, ``(c > 0) == (c' > 0)``, on
    >= 99 % of pairs. The exact count differs only where a path passes within a wall's thickness of a wall end or a
    junction (a door jamb clipped, two walls crossed in one junction blob): guarded at >= 95 %, within one >= 99.5 %.
    The full 10k-point figure is in benchmarks/map_roundtrip.py.
    """
    office = load_floorplan(OFFICE)
    files = write_map_yaml(office, 0.05, tmp_path / "office_map.yaml")
    assert Image.open(files.image).size == (600, 400)
    code = main(["import-map", str(files.yaml), "--out", str(tmp_path / "floor.yaml")])
    out = capsys.readouterr().out
    assert code == 0 and "wrote" in out and "candidates" in out
    imported = load_floorplan(tmp_path / "floor.yaml")
    assert imported.content_hash == load_floorplan(files.yaml).content_hash  # the map YAML loads to the same plan
    # the imported plan's non-free area is the map's occupied cells (to the simplification)
    blocked = shapely.union_all([shapely.Polygon(o.polygon) for o in imported.obstacles])
    assert blocked.area == pytest.approx((occupancy_cells(office, 0.05) == OCCUPIED).sum() * 0.05 ** 2, rel=0.01)
    figures = crossing_agreement(office, imported, points=2000, seed=1)
    print(f"\noffice round trip at 0.05 m, {figures['pairs']} pairs: line of sight {figures['line_of_sight']:.2%}, "
          f"count {figures['count']:.2%}, within one {figures['within_one']:.2%} "
          f"(pairs crossing a wall: {figures['crossing_share']:.1%})")
    assert figures["points"] > 1900 and figures["sites"] == 160
    assert figures["line_of_sight"] >= 0.99
    assert figures["count"] >= 0.95 and figures["within_one"] >= 0.995


def test_write_cells_keeps_unknown_unknown(tmp_path):
    cells = np.array([[FREE, OCCUPIED], [UNKNOWN, FREE]], np.int8)
    files = write_cells(cells, 0.5, tmp_path / "m.yaml", origin=(1.0, 2.0))
    m = read_map_yaml(files.yaml)
    assert m.cells.tolist() == cells.tolist() and m.origin == (1.0, 2.0, 0.0) and m.resolution == 0.5
