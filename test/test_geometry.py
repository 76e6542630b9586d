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

"""Wall crossings and distances: hand-derived cases, agreement with GEOS (shapely) and with brute force."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import shapely
import torch

from beacon_sim.floorplan import floorplan_from_dict, load_floorplan
from beacon_sim.geometry import PathFeatures, crossing_matrix, path_features, segments_cross_walls
from beacon_sim.scene import find_floorplan

# A 10 x 10 room. Wall A: x = 3, full height. Wall B: x = 6 with a door between y = 4 and y = 6; its lower part is
# concrete (2.5 standard walls). A pillar [4, 5] x [8, 9] with faces of attenuation 0.5.
ROOM = {
    "name": "room",
    "extent": {"width": 10, "height": 10},
    "walls": [[0, 0, 10, 0], [10, 0, 10, 10], [10, 10, 0, 10], [0, 10, 0, 0],
              [3, 0, 3, 10],
              {"segment": [6, 0, 6, 4], "attenuation": 2.5}, [6, 6, 6, 10]],
    "obstacles": [{"polygon": [[4, 8], [5, 8], [5, 9], [4, 9]], "attenuation": 0.5}],
    "candidates": {"points": [[1, 5], [1, 2], [4, 5], [3.5, 8.5], [9, 9]]},
}


@pytest.fixture(scope="module")
def room():
    return floorplan_from_dict(ROOM, "room.yaml")


def brute_force(points, sites, segments):
    """(P, L) crossings from the two-orientation test over every (point, site, wall): the reference on small sizes."""
    p, s = points[:, None, None, :], sites[None, :, None, :]
    a, b = segments[None, None, :, :2], segments[None, None, :, 2:]

    def orient(o, u, v):
        return np.sign((u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1])
                       - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0]))

    return ((orient(a, b, p) * orient(a, b, s) < 0) & (orient(p, s, a) * orient(p, s, b) < 0)).sum(-1)


def shapely_crossings(plan, points, sites):
    """Per paired path points[i] -> sites[i]: (segments intersected, their summed attenuation), from an STRtree."""
    walls = shapely.linestrings(plan.segments.reshape(-1, 2, 2))
    paths = shapely.linestrings(np.stack([points, sites], 1))
    path_idx, wall_idx = shapely.STRtree(walls).query(paths, predicate="intersects")
    count = np.bincount(path_idx, minlength=len(paths))
    loss = np.bincount(path_idx, weights=plan.segment_attenuation[wall_idx], minlength=len(paths))
    return count, loss


@pytest.mark.parametrize("point, site, walls, loss", [
    ((4, 7.5), (1, 5), 1, 1.0),      # behind wall A
    ((8, 2), (1, 2), 2, 3.5),        # walls A and the concrete half of B: 1 + 2.5
    ((8, 5), (4, 5), 0, 0.0),        # straight through the door
    ((8, 8), (4, 5), 1, 1.0),        # beside the door: the upper half of B
    ((5.5, 8.5), (3.5, 8.5), 2, 1.0),  # through the pillar: two faces of 0.5
    ((9, 1), (9, 9), 0, 0.0),        # along the east side, parallel to everything it passes
    ((2, 8.5), (9, 9), 4, 3.0),      # A, B (upper), and both pillar faces: 1 + 1 + 0.5 + 0.5
    ((2, 8.5), (4, 8.5), 1, 1.0),    # from a beacon on the pillar's west face, away from it: only A
    ((5.5, 8.5), (4, 8.5), 1, 0.5),  # from that beacon through the pillar: only the far face
])
def test_hand_derived_wall_counts(room, point, site, walls, loss):
    feats = path_features(room, np.array([point], float), np.array([site], float), dtype=torch.float64)
    assert feats.walls.item() == walls
    assert feats.wall_loss.item() == pytest.approx(loss)
    assert feats.distance.item() == pytest.approx(np.hypot(point[0] - site[0], point[1] - site[1]))
    # the count does not depend on which end is the site
    back = path_features(room, np.array([site], float), np.array([point], float), dtype=torch.float64)
    assert back.walls.item() == walls


def test_feature_tables_shapes_dtypes_and_views(room):
    pts = room.sample_free(300, np.random.default_rng(1))
    feats = path_features(room, pts, room.candidates)
    assert isinstance(feats, PathFeatures)
    for t in (feats.distance, feats.walls, feats.wall_loss):
        assert t.shape == (300, 5) and t.dtype == torch.float32 and t.is_contiguous()
    np.testing.assert_allclose(feats.distance.numpy(), np.linalg.norm(pts[:, None] - room.candidates[None], axis=-1),
                               rtol=1e-6)
    assert torch.equal(feats.select(slice(10, 20)).walls, feats.walls[10:20])
    assert torch.equal(feats.columns([4, 0]).wall_loss, feats.wall_loss[:, [4, 0]])
    assert feats.to(dtype=torch.float64).walls.dtype == torch.float64
    # one set larger than the other, both ways round (the kernel centres the smaller set)
    wide = path_features(room, pts[:3], pts, dtype=torch.float64)
    tall = path_features(room, pts, pts[:3], dtype=torch.float64)
    assert torch.equal(wide.walls, tall.walls.T) and torch.allclose(wide.wall_loss, tall.wall_loss.T)


def test_empty_inputs_and_wall_free_plans():
    plan = find_floorplan("square40")
    assert len(plan.segments) == 0
    feats = path_features(plan, np.array([[1.0, 1.0], [3.0, 5.0]]), plan.candidates[:4])
    assert feats.walls.shape == (2, 4) and not feats.walls.any() and not feats.wall_loss.any()
    assert feats.distance[0, 0].item() == pytest.approx(np.hypot(*(plan.candidates[0] - 1.0)))
    count, loss = crossing_matrix(np.zeros((0, 2)), plan.candidates, np.array([[0, 0, 1, 1.0]]))
    assert count.shape == (0, len(plan.candidates)) and loss.shape == count.shape


def test_map1_agrees_with_shapely_on_random_pairs(nbp_maps):
    plan = load_floorplan(nbp_maps / "map1.txt")
    rng = np.random.default_rng(2)
    pts = rng.uniform((0, 0), (plan.width, plan.height), (4000, 2))
    count, loss = crossing_matrix(pts, plan.candidates, plan.segments, plan.segment_attenuation)
    i = rng.integers(0, len(pts), 20000)
    j = rng.integers(0, len(plan.candidates), 20000)
    ref_count, ref_loss = shapely_crossings(plan, pts[i], plan.candidates[j])
    assert ref_count.max() >= 5 and (ref_count == 0).any()  # the sample covers open and heavily walled paths
    np.testing.assert_array_equal(count.numpy()[i, j], ref_count)
    np.testing.assert_allclose(loss.numpy()[i, j], ref_loss)


@pytest.mark.parametrize("name", ["office", "warehouse", "hall"])
def test_weighted_plans_agree_with_shapely(name):
    plan = find_floorplan(name)
    rng = np.random.default_rng(3)
    pts = plan.sample_free(3000, rng)
    feats = path_features(plan, pts, plan.candidates, dtype=torch.float64)
    # GEOS counts a wall touched by a path's end; the rule does not (warehouse has sites on rack faces): leave those out
    walls = shapely.multilinestrings(plan.segments.reshape(-1, 2, 2))
    clear = np.flatnonzero(shapely.distance(walls, shapely.points(plan.candidates)) > 1e-9)
    i = rng.integers(0, len(pts), 10000)
    j = clear[rng.integers(0, len(clear), 10000)]
    ref_count, ref_loss = shapely_crossings(plan, pts[i], plan.candidates[j])
    assert len(set(plan.segment_attenuation)) > 1 and ref_count.max() >= 2
    np.testing.assert_array_equal(feats.walls.numpy()[i, j], ref_count)
    np.testing.assert_allclose(feats.wall_loss.numpy()[i, j], ref_loss, atol=1e-12)


def test_full_matrix_matches_brute_force_for_any_grid_resolution(nbp_maps):
    """The polar grid only decides which pairs get the exact test: coarse, default and fine grids agree exactly."""
    plan = load_floorplan(nbp_maps / "map3.txt")
    rng = np.random.default_rng(4)
    pts = rng.uniform((0, 0), (plan.width, plan.height), (250, 2))
    sites = plan.candidates[rng.choice(len(plan.candidates), 120, replace=False)]
    expected = brute_force(pts, sites, plan.segments)
    for grid in (None, (1, 1), (3, 8), (64, 1024)):
        count, loss = crossing_matrix(pts, sites, plan.segments, grid=grid)
        np.testing.assert_array_equal(count.numpy(), expected, err_msg=f"grid {grid}")
        assert torch.equal(count, loss)
    count, _ = crossing_matrix(sites, pts, plan.segments)  # sites as points: the other set is centred
    np.testing.assert_array_equal(count.numpy(), expected.T)
    count, _ = crossing_matrix(pts, sites, plan.segments, workers=2, chunk_pairs=1000)  # many chunks, two threads
    np.testing.assert_array_equal(count.numpy(), expected)


@pytest.mark.parametrize("centres", [1, 3, 40])
def test_sides_on_demand_and_the_side_table_give_the_same_crossings(nbp_maps, monkeypatch, centres):
    """Few centres test only the pairs they must (sides on demand); many share a (walls, others) side table."""
    import beacon_sim.geometry as geometry
    plan = load_floorplan(nbp_maps / "map3.txt")
    rng = np.random.default_rng(5)
    pts = np.concatenate([rng.uniform((0, 0), (plan.width, plan.height), (3000, 2)),
                          plan.segments[:50, :2] + 1e-9, plan.segments[:50, 2:] - 1e-9,  # a hair from walls' ends
                          0.5 * (plan.segments[:50, :2] + plan.segments[:50, 2:])])  # on walls: never crossing them
    sites = plan.candidates[rng.choice(len(plan.candidates), centres, replace=False)]
    expected = brute_force(pts, sites, plan.segments)
    got = {}
    for mode, (few, per_wall) in {"on demand": (10 ** 9, 0), "table": (-1, 10 ** 9)}.items():
        monkeypatch.setattr(geometry, "LAZY_SIDES_CENTRES", few)
        monkeypatch.setattr(geometry, "LAZY_SIDES_PER_WALL", per_wall)
        got[mode] = crossing_matrix(pts, sites, plan.segments, plan.segment_attenuation)
        np.testing.assert_array_equal(got[mode][0].numpy(), expected, err_msg=mode)
    assert torch.equal(got["on demand"][1], got["table"][1])


def test_paths_ending_near_walls_and_on_wall_lines(room):
    """Points a hair from a wall on either side, and sites exactly on a wall's line (which never see that wall)."""
    eps = 1e-9
    pts = np.array([[3 - eps, 5.0], [3 + eps, 5.0], [6 - eps, 2.0], [6 + eps, 2.0], [6 + eps, 5.0]])
    sites = np.array([[1.0, 5.0], [8.0, 2.0], [3.0, 1.0]])  # the last one lies on wall A's line
    count, _ = crossing_matrix(pts, sites, room.segments)
    np.testing.assert_array_equal(count.numpy(), [[0, 2, 0], [1, 1, 0], [1, 1, 0], [2, 0, 1], [1, 0, 0]])


def test_segments_cross_walls(room):
    starts = np.array([[2.0, 5.0], [5.0, 5.0], [4.0, 1.0], [3.5, 8.5], [7.0, 1.0]])
    ends = np.array([[4.0, 5.0], [7.0, 5.0], [5.5, 3.0], [4.5, 8.5], [7.0, 9.0]])
    # through A; through the door; inside the middle room; into the pillar; along the east room
    assert segments_cross_walls(starts, ends, room.segments).tolist() == [True, False, False, True, False]
    assert segments_cross_walls(np.zeros((0, 2)), np.zeros((0, 2)), room.segments).shape == (0,)


def test_segments_cross_walls_agrees_with_shapely_for_short_steps(nbp_maps):
    plan = load_floorplan(nbp_maps / "map1.txt")
    rng = np.random.default_rng(5)
    starts = rng.uniform((0, 0), (plan.width, plan.height), (5000, 2))
    ends = starts + rng.normal(0, 0.05, starts.shape)
    ref, _ = shapely_crossings(plan, starts, ends)
    got = segments_cross_walls(starts, ends, plan.segments)
    assert 100 < got.sum() < 4900
    np.testing.assert_array_equal(got, ref > 0)


def test_zero_attenuation_walls_still_count():
    plan = floorplan_from_dict({"extent": {"width": 4, "height": 2}, "candidates": {"points": [[0.5, 1]]},
                                "walls": [{"segment": [1, 0, 1, 2], "attenuation": 0.0}, [2, 0, 2, 2]]}, "glass.yaml")
    pts = np.array([[1.5, 1.0], [3.0, 1.5], [0.2, 0.2]])
    count, loss = crossing_matrix(pts, plan.candidates, plan.segments, plan.segment_attenuation)
    assert count[:, 0].tolist() == [1, 2, 0] and loss[:, 0].tolist() == [0, 1, 0]


def test_zero_length_segments_cross_nothing_and_warn_nothing():
    segments = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, 0.0, 1.0, 2.0]])  # a repeated vertex, then a real wall
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        count, loss = crossing_matrix(np.array([[0.5, 1.0], [1.5, 1.0]]), np.array([[2.0, 1.0]]), segments, [5.0, 1.0])
    assert count[:, 0].tolist() == [1, 0] and loss[:, 0].tolist() == [1, 0]


def test_segment_grid_finds_every_crossing_of_short_and_long_moves():
    from beacon_sim.buildings import office_building
    from beacon_sim.geometry import SegmentGrid, _pairs_cross, segment_box_tree, segments_cross_walls

    plan = office_building(60.0, 30.0)
    grid = plan.segment_grid
    assert isinstance(grid, SegmentGrid) and grid.cell == 2.0
    rng = np.random.default_rng(3)
    p = rng.uniform((-1.0, -1.0), (plan.width + 1.0, plan.height + 1.0), (3000, 2))  # some start off the floor
    for scale in (0.1, 0.5, 3.0):  # within the grid's reach, at its edge, and long ones (the tree's)
        q = p + rng.normal(0.0, scale, p.shape)
        want = _pairs_cross(p[:, None], q[:, None], plan.segments[None, :, :2], plan.segments[None, :, 2:]).any(1)
        assert want.any() and not want.all()
        assert np.array_equal(segments_cross_walls(p, q, plan.segments, grid), want)
        assert np.array_equal(segments_cross_walls(p, q, plan.segments, segment_box_tree(plan.segments)), want)
        assert np.array_equal(segments_cross_walls(p, q, plan.segments), want)


# ---- the on-disk cache of sweeps -----------------------------------------------------------------------------------

@pytest.fixture
def cache(tmp_path, monkeypatch):
    """Return an empty cache folder that keeps every sweep, however small."""
    from beacon_sim import path_cache
    monkeypatch.setenv("BEACON_CACHE_DIR", str(tmp_path / "paths"))
    monkeypatch.delenv("BEACON_PATH_CACHE", raising=False)
    monkeypatch.setattr(path_cache, "MIN_WORK", 0)
    monkeypatch.setattr(path_cache, "MIN_SECONDS", 0.0)
    return tmp_path / "paths"


def no_sweep(monkeypatch):
    import beacon_sim.geometry as geometry

    def refuse(*args, **kwargs):
        raise AssertionError("swept although the cache holds the tables")
    monkeypatch.setattr(geometry, "_Sweep", refuse)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("points", [40, 2])  # more points than sites, and fewer (the sweep's centres swap)
def test_a_cached_sweep_is_read_back_exactly(room, cache, monkeypatch, dtype, points):
    pts = room.sample_free(points, np.random.default_rng(points))
    fresh = path_features(room, pts, room.candidates, dtype=dtype, cache=True)
    assert len(list(cache.glob("*.npz"))) == 1
    with monkeypatch.context() as m:
        no_sweep(m)
        again = path_features(room, pts, room.candidates, dtype=dtype, cache=True)
    for name in ("distance", "walls", "wall_loss"):
        assert getattr(again, name).dtype == dtype
        torch.testing.assert_close(getattr(again, name), getattr(fresh, name), rtol=0, atol=0)
    assert (fresh.wall_loss != fresh.walls).any()  # the room's weighted walls: the loss table round-trips too
    # Other points, or the default (no cache): swept again.
    path_features(room, pts[::-1].copy(), room.candidates, dtype=dtype, cache=True)
    path_features(room, pts + 0.01, room.candidates, dtype=dtype)
    assert len(list(cache.glob("*.npz"))) == 2


def test_a_broken_entry_is_recomputed_and_the_cache_can_be_off_or_bounded(room, cache, monkeypatch):
    rng = np.random.default_rng(0)
    pts = room.sample_free(30, rng)
    fresh = path_features(room, pts, room.candidates, cache=True)
    (entry,) = cache.glob("*.npz")
    entry.write_bytes(b"not an npz")
    again = path_features(room, pts, room.candidates, cache=True)
    torch.testing.assert_close(again.walls, fresh.walls)
    assert entry.stat().st_size > 100  # rewritten
    monkeypatch.setenv("BEACON_PATH_CACHE", "0")
    path_features(room, room.sample_free(30, rng), room.candidates, cache=True)
    assert len(list(cache.glob("*.npz"))) == 1
    monkeypatch.setenv("BEACON_PATH_CACHE", "1")
    monkeypatch.setenv("BEACON_CACHE_MAX_MB", str(1.5 * entry.stat().st_size / 2 ** 20))
    path_features(room, room.sample_free(30, rng), room.candidates, cache=True)
    assert len(list(cache.glob("*.npz"))) == 1  # the least recently used entry made room


def test_a_scene_keeps_its_large_sweeps(cache, monkeypatch):
    from beacon_sim import path_cache
    from beacon_sim.scene import load_scene
    monkeypatch.setattr(path_cache, "MIN_WORK", 10 ** 12)  # nothing this size is looked up
    scene = load_scene(layout="office_demo")
    scene.features(scene.plan.sample_free(50, np.random.default_rng(1)))
    assert not cache.exists()
    monkeypatch.setattr(path_cache, "MIN_WORK", 0)
    points = scene.plan.sample_free(50, np.random.default_rng(1))
    first = scene.mean_rss(points)
    with monkeypatch.context() as m:
        no_sweep(m)
        np.testing.assert_array_equal(scene.mean_rss(points), first)


def test_the_cache_folder_follows_the_environment(monkeypatch, tmp_path, capsys):
    from beacon_sim import path_cache
    monkeypatch.delenv("BEACON_CACHE_DIR", raising=False)
    monkeypatch.delenv("BEACON_PATH_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert path_cache.cache_dir() == tmp_path / "beacon_localization" / "paths"
    monkeypatch.delenv("XDG_CACHE_HOME")

    def no_home():
        raise RuntimeError("Could not determine home directory.")
    monkeypatch.setattr(path_cache.Path, "home", staticmethod(no_home))
    assert path_cache.cache_dir() is None  # no home: no cache, and no error
    assert path_cache.load("0" * 40) is None
    path_cache.store("0" * 40, {"count": np.zeros(3)})
    monkeypatch.setenv("BEACON_CACHE_DIR", str(tmp_path / "here"))
    assert path_cache.cache_dir() == tmp_path / "here"
    for bad in ("lots", "-5", "nan"):
        monkeypatch.setenv("BEACON_CACHE_MAX_MB", bad)
        path_cache.store("1" * 40, {"count": np.zeros(3)})  # kept: the default budget, and a one-line warning
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "BEACON_CACHE_MAX_MB" in err and repr(bad) in err, err
    assert (tmp_path / "here" / f"{'1' * 40}.npz").is_file()
    monkeypatch.setenv("BEACON_PATH_CACHE", "off")
    assert path_cache.cache_dir() is None
