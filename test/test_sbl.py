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
Tests of the SBL face map and the ``sbl`` estimator.

SBL face map and the ``sbl`` estimator: face counts against the bisector / Apollonius arrangements, the popcount
Kendall matcher against a brute-force count, ZOOM, NU-SBL loci, walls, and noise-free recovery.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import shapely
import torch
from shapely.ops import polygonize, unary_union

from beacon_localizer.base import build_estimator
from beacon_localizer.facemap import FaceMapBuilder, build_face_map, encode_ranking, kendall_distance
from beacon_sim.errors import ConfigError
from beacon_sim.geometry import segments_cross_walls
from beacon_sim.propagation import BeaconTensors

from localizer_toys import single_torch_thread  # noqa: F401 (autouse fixture)
from localizer_toys import WALL, interference_scene, log_distance_scene, room

# Generic 4-beacon configurations whose arrangement faces are all fat (>= 0.1 m^2, no sliver corridors), so a 5 cm
# grid resolves every face.
EQUAL_4 = np.array([[7.14, 7.16], [5.11, 3.5], [1.88, 4.18], [4.36, 1.82]])
UNEQUAL_4 = np.array([[5.88, 7.78], [6.93, 3.08], [3.6, 7.61], [1.54, 7.25]])
UNEQUAL_4_DB = np.array([3.6, -0.4, -2.4, -2.7])


def beacons(pos, power=None) -> BeaconTensors:
    n = len(pos)
    p = np.zeros(n) if power is None else np.asarray(power, float)
    return BeaconTensors(torch.tensor(pos, dtype=torch.float64), torch.eye(n, dtype=torch.float64),
                         torch.tensor(p, dtype=torch.float64))


def bound_equal(n: int) -> float:
    return n ** 4 / 8 - 5 * n ** 3 / 12 + 7 * n ** 2 / 8 - 7 * n / 12 + 1


def bound_unequal(n: int) -> float:
    return n ** 4 / 4 - n ** 3 / 2 - n ** 2 / 4 + n / 2 + 2


def bisector_face_count(pos: np.ndarray, size: float) -> int:
    """
    Count the faces of the perpendicular-bisector arrangement inside the open box.

    Faces of the perpendicular-bisector arrangement inside the open box, by Euler's formula for lines in a convex
    region: 1 + (lines meeting the box) + sum over interior vertices of (lines through it - 1).
    """
    lines = []
    for i, j in itertools.combinations(range(len(pos)), 2):
        d = pos[j] - pos[i]
        lines.append(((pos[i] + pos[j]) / 2, np.array([-d[1], d[0]]) / np.linalg.norm(d)))
    box = shapely.box(0, 0, size, size)
    crossing = sum(shapely.LineString([p - 1e3 * u, p + 1e3 * u]).intersects(box) for p, u in lines)
    vertices: list[tuple[np.ndarray, set]] = []
    for a, b in itertools.combinations(range(len(lines)), 2):
        (p, u), (q, v) = lines[a], lines[b]
        m = np.column_stack([u, -v])
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        x = p + np.linalg.solve(m, q - p)[0] * u
        if not (0 < x[0] < size and 0 < x[1] < size):
            continue
        for vx, members in vertices:
            if np.linalg.norm(vx - x) < 1e-7:  # concurrent bisectors (a triple's circumcentre)
                members.update((a, b))
                break
        else:
            vertices.append((x, {a, b}))
    return 1 + crossing + sum(len(m) - 1 for _, m in vertices)


def apollonius_face_count(pos: np.ndarray, power_db: np.ndarray, eta: float, size: float) -> int:
    """
    Count the faces cut out of the box by the equal-RSS loci.

    Faces cut out of the box by the equal-RSS loci |v - b_i| / |v - b_j| = 10^((P_i - P_j) / (10 eta)) (circles,
    or lines for equal powers), via shapely polygonize. Concurrent loci meet in numerical slivers (< 1e-6 m^2 for
    1024-gon circles), which are not faces.
    """
    box = shapely.box(0, 0, size, size)
    curves = [box.boundary]
    for i, j in itertools.combinations(range(len(pos)), 2):
        k = 10 ** ((power_db[i] - power_db[j]) / (10 * eta))
        c = (pos[i] - k * k * pos[j]) / (1 - k * k)
        r = k * np.linalg.norm(pos[i] - pos[j]) / abs(1 - k * k)
        curves.append(shapely.Point(c).buffer(r, quad_segs=256).boundary.intersection(box))
    return sum(p.area > 1e-6 for p in polygonize(unary_union(curves)))


def test_equal_power_face_count_matches_bisector_arrangement():
    plan = room(walls=False)
    model = log_distance_scene(walls=False).model
    for pos in (EQUAL_4[:3], EQUAL_4):
        fm = build_face_map(plan, model, beacons(pos), 0.05)
        expected = bisector_face_count(pos, 10.0)
        assert fm.face_count == expected
        assert fm.face_count <= bound_equal(len(pos))
        assert np.isclose(fm.areas.sum(), 100.0)
    assert bisector_face_count(EQUAL_4, 10.0) == 16  # the count itself, against a hand check of this layout


def test_unequal_power_face_count_matches_apollonius_arrangement():
    plan = room(walls=False)
    model = log_distance_scene(walls=False).model
    fm = build_face_map(plan, model, beacons(UNEQUAL_4, UNEQUAL_4_DB), 0.05)
    assert fm.face_count == apollonius_face_count(UNEQUAL_4, UNEQUAL_4_DB, model.eta, 10.0)
    assert fm.face_count <= bound_unequal(4)
    rng = np.random.default_rng(3)
    for n in (5, 6):
        pos, power = rng.uniform(1, 9, (n, 2)), rng.uniform(-10, 10, n)
        assert build_face_map(plan, model, beacons(pos, power), 0.05).face_count <= bound_unequal(n)


def test_nonuniform_power_locus_is_the_apollonius_circle():
    """Two beacons, 6 dB apart: the equal-RSS locus is the circle |v - b0| = k |v - b1|, k = 10^(6 / (10 eta))."""
    plan = room(walls=False)
    model = log_distance_scene(walls=False).model
    pos = np.array([[3.0, 5.0], [6.0, 5.0]])
    fm = build_face_map(plan, model, beacons(pos, [6.0, 0.0]), 0.05)
    assert fm.face_count == 2
    k = 10 ** (6.0 / (10 * model.eta))
    pts = fm.grid.points
    ratio = np.linalg.norm(pts - pos[0], axis=1) / np.linalg.norm(pts - pos[1], axis=1)
    louder0 = ratio < k
    face_of_louder0 = fm.cell_face[np.argmin(np.abs(pts - pos[0]).sum(1))]
    assert np.array_equal(fm.cell_face == face_of_louder0, louder0)
    assert louder0.mean() > 0.5  # the stronger beacon owns the larger side, not the bisector half


def test_popcount_matcher_equals_brute_force_kendall():
    rng = np.random.default_rng(0)
    for n in (5, 12, 14):  # 10, 66 (two words) and 91 pairs
        faces = rng.normal(size=(40, n))
        obs = rng.normal(size=(25, n))
        obs[:5, 1] = obs[:5, 2]  # ties: no order, not counted
        obs[5:8] = np.round(obs[5:8])
        codes, _ = encode_ranking(faces)
        order, known = encode_ranking(obs)
        fast = kendall_distance(codes, order, known)
        brute = np.zeros((len(obs), len(faces)), int)
        for b, f in itertools.product(range(len(obs)), range(len(faces))):
            for i, j in itertools.combinations(range(n), 2):
                if obs[b, i] != obs[b, j] and (obs[b, i] > obs[b, j]) != (faces[f, i] > faces[f, j]):
                    brute[b, f] += 1
        assert np.array_equal(fast, brute)


def test_zoom_restricts_faces_to_the_box():
    scene = log_distance_scene()
    box = (1.0, 6.5, 9.0, 9.5)
    full = build_estimator("sbl", scene, resolution=0.05, calibration_samples=0)
    zoom = build_estimator("sbl", scene, resolution=0.05, box=box, calibration_samples=0)
    pts = zoom.face_map.grid.points
    assert pts[:, 0].min() > 1.0 and pts[:, 0].max() < 9.0 and pts[:, 1].min() > 6.5 and pts[:, 1].max() < 9.5
    assert np.isclose(zoom.face_map.areas.sum(), 8.0 * 3.0)
    assert zoom.face_map.face_count < full.face_map.face_count
    rng = np.random.default_rng(1)
    est = zoom.estimate(scene.mean_rss(rng.uniform((0, 0), (10, 10), (50, 2))))
    x, y = est.position.T
    assert np.all((x >= 1.0) & (x <= 9.0) & (y >= 6.5) & (y <= 9.5))
    with pytest.raises(ConfigError, match="box"):
        build_estimator("sbl", scene, box=(2, 2, 1, 3))


def test_faces_do_not_connect_through_walls():
    scene = log_distance_scene()
    fm = build_estimator("sbl", scene, resolution=0.1, calibration_samples=0).face_map
    pts = fm.grid.points
    pairs = fm.grid.neighbour_pairs(diagonal=True)
    same_face = fm.cell_face[pairs[:, 0]] == fm.cell_face[pairs[:, 1]]
    across = segments_cross_walls(pts[pairs[:, 0]], pts[pairs[:, 1]], np.array([WALL]))
    # a face may wrap round the wall's end, but cells on either side of the wall are never joined directly: every
    # face is a connected set of wall-free neighbour steps, so labelling without the blocked pairs changes nothing
    assert across.any()
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    keep = pairs[same_face & ~across]
    n = len(pts)
    n_comp, _ = connected_components(coo_matrix((np.ones(len(keep)), (keep[:, 0], keep[:, 1])), shape=(n, n)))
    assert n_comp == fm.face_count


@pytest.mark.parametrize("make", [lambda: log_distance_scene(), lambda: interference_scene()],
                         ids=["log_distance_walls", "interference_walls"])
def test_noise_free_readings_find_their_own_face(make):
    scene = make()
    est = build_estimator("sbl", scene, resolution=0.1, calibration_samples=0)
    fm = est.face_map
    assert fm.items == scene.rss_length  # beacons, or channels for interference
    rng = np.random.default_rng(2)
    cells = rng.choice(fm.grid.count, 300, replace=False)
    pts = fm.grid.points[cells]
    face, dist = fm.match(scene.mean_rss(pts))
    assert np.all(dist == 0)
    # several faces may share a rank vector (4 channels have only 24 rankings): the matched face has the cell's
    # rank vector and is the largest such face (faces are numbered by decreasing area)
    same = [np.flatnonzero(np.all(fm.codes == fm.codes[f], axis=1)) for f in fm.cell_face[cells]]
    assert np.array_equal(face, [s.min() for s in same])
    unique_code = np.array([len(s) == 1 for s in same])
    assert unique_code.mean() > (0.9 if scene.model.kind == "log_distance" else 0.5)
    out = est.estimate(scene.mean_rss(pts))
    assert np.allclose(out.position[unique_code], fm.centroids[fm.cell_face[cells]][unique_code])
    # within the resolution of SBL: the distance to the centroid stays inside the face's own extent
    spread = np.sqrt(np.trace(fm.covariances[fm.cell_face[cells]], axis1=1, axis2=2))
    err = np.linalg.norm(out.position - pts, axis=1)
    assert np.median(err / spread) < 1.5


def test_builder_rebuild_matches_fresh_build_after_power_and_position_changes():
    scene = log_distance_scene()
    plan, model = scene.plan, scene.model
    builder = FaceMapBuilder(plan, model, 0.1)
    pos = scene.layout.positions.copy()
    first = builder.build(beacons(pos))
    power = np.linspace(-6, 6, len(pos))
    pos2 = pos.copy()
    pos2[2] = [2.0, 8.0]
    for p, w in ((pos, power), (pos2, power)):
        again = builder.build(beacons(p, w))
        fresh = build_face_map(plan, model, beacons(p, w), 0.1)
        assert np.array_equal(again.cell_face, fresh.cell_face) and np.array_equal(again.codes, fresh.codes)
    assert builder.build(beacons(pos)).face_count == first.face_count
    assert first.max_area == first.areas.max() and first.labels.shape == first.grid.shape


def test_an_estimators_face_map_is_read_back_from_the_disk_cache_as_it_was_built(tmp_path, monkeypatch):
    from beacon_localizer import facemap
    monkeypatch.setenv("BEACON_CACHE_DIR", str(tmp_path / "cache"))
    scene = log_distance_scene()
    pos = scene.layout.positions.copy()
    built = FaceMapBuilder(scene.plan, scene.model, 0.1).build(beacons(pos), cache=True)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1
    labelled = []
    monkeypatch.setattr(facemap, "faces_from_values", lambda *a: labelled.append(a) or pytest.fail("relabelled"))
    again = FaceMapBuilder(scene.plan, scene.model, 0.1).build(beacons(pos), cache=True)
    for name in facemap.FACE_ARRAYS + ("items",):
        assert np.array_equal(getattr(again, name), getattr(built, name)), name
    assert np.array_equal(again.pairs, built.pairs) and again.grid is not built.grid and not labelled
    monkeypatch.undo()
    monkeypatch.setenv("BEACON_CACHE_DIR", str(tmp_path / "cache"))
    pos[2] = [2.0, 8.0]  # another layout: another key, labelled afresh
    moved = FaceMapBuilder(scene.plan, scene.model, 0.1).build(beacons(pos), cache=True)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2 and not np.array_equal(moved.cell_face, built.cell_face)
    for entry in (tmp_path / "cache").glob("*.npz"):
        entry.write_bytes(b"not a zip")  # a damaged entry is dropped and rebuilt
    again = FaceMapBuilder(scene.plan, scene.model, 0.1).build(beacons(pos), cache=True)
    assert np.array_equal(again.cell_face, moved.cell_face)
    uncached = FaceMapBuilder(scene.plan, scene.model, 0.1).build(beacons(pos))  # a planner's builds: no file
    assert np.array_equal(uncached.codes, moved.codes) and len(list((tmp_path / "cache").glob("*.npz"))) == 2


def test_calibrated_covariance_matches_the_error_on_fresh_noisy_data():
    scene = log_distance_scene(sigma_db=3.0)
    est = build_estimator("sbl", scene, resolution=0.1, calibration_samples=1500, seed=4)
    rng = np.random.default_rng(9)
    pts = scene.plan.sample_free(1500, rng)
    out = est.estimate(scene.sample_rss(pts, torch.Generator().manual_seed(9)))
    err = pts - out.position
    ratio = np.trace(err.T @ err / len(pts)) / np.trace(out.covariance.mean(0))
    assert 0.8 < ratio < 1.25
    deterministic = build_estimator("sbl", scene, resolution=0.1, calibration_samples=1500, seed=4)
    assert np.array_equal(deterministic.calibration, est.calibration)
