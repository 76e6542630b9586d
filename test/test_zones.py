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

"""Zones: floor-plan crops, the zone tiling, merging zone layouts, and a zoned joint plan end to end."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from beacon_planner.base import PlanRequest, run_planner
from beacon_planner.training import TrainingProfile
from beacon_planner.zones import Zone, merge_zone_layouts, zone_grid
from beacon_sim.buildings import office_building
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import Obstacle, floorplan_from_dict
from beacon_sim.geometry import path_features
from beacon_sim.layout import Layout, load_layout
from beacon_sim.scene import find_profile

pytestmark = pytest.mark.timeout(180)

TINY = TrainingProfile(name="tiny_zones", network={"kind": "mlp", "width": 32, "depth": 2}, optimizer="adam",
                       lr=5e-3, site_lr=2e-2, batch_size=128, pool_size=1500)


@pytest.fixture(autouse=True)
def tiny_profile(one_thread_profile):
    one_thread_profile(TINY)


def test_a_crop_sees_the_walls_of_the_full_plan_for_every_path_inside_it():
    plan = office_building(60.0, 30.0)
    plan = replace(plan, origin=(-7.0, 2.5), obstacles=(
        Obstacle(np.array([[8.0, 3.0], [14.0, 3.0], [14.0, 6.0], [8.0, 6.0]]), 2.0, "shelf"),))
    box = (10.0, 5.0, 40.0, 25.0)
    crop = plan.crop(box)
    assert (crop.width, crop.height) == (30.0, 20.0)
    assert crop.origin == (3.0, 7.5)  # map positions stay put: origin + (x0, y0)
    inside = ((plan.candidates >= [10, 5]) & (plan.candidates <= [40, 25])).all(1)
    np.testing.assert_allclose(crop.candidates, plan.candidates[inside] - [10, 5])
    # The shelf is clipped to the part inside the box: x 10..14, y 5..6.
    (shelf,) = crop.obstacles
    assert shelf.attenuation == 2.0
    np.testing.assert_allclose(sorted(map(tuple, shelf.polygon)), [(0, 0), (0, 1), (4, 0), (4, 1)], atol=1e-12)
    points = crop.sample_free(1500, np.random.default_rng(0))
    full = path_features(plan, points + [10, 5], crop.candidates + [10, 5])
    part = path_features(crop, points, crop.candidates)
    assert int(full.walls.sum()) > 1000  # the paths do cross walls
    assert torch.equal(full.walls, part.walls) and torch.equal(full.wall_loss, part.wall_loss)
    torch.testing.assert_close(full.distance, part.distance)
    with pytest.raises(ValueError, match="not inside"):
        plan.crop((50.0, 0.0, 70.0, 10.0))


def test_zone_cores_tile_the_floor_and_outer_boxes_overlap_by_the_margin():
    plan = office_building(70.0, 30.0)
    zones = zone_grid(plan, 30.0, 5.0)
    assert len(zones) == 3 * 1  # ceil(70 / 30) x ceil(30 / 30)
    np.testing.assert_allclose([z.core for z in zones], [(0, 0, 70 / 3, 30), (70 / 3, 0, 140 / 3, 30),
                                                         (140 / 3, 0, 70, 30)])
    assert zones[0].outer == (0.0, 0.0, 70 / 3 + 5, 30.0) and zones[1].outer == (70 / 3 - 5, 0.0, 140 / 3 + 5, 30.0)
    points = np.concatenate([np.random.default_rng(1).uniform((0, 0), (70, 30), (4000, 2)),
                             [[0, 0], [70, 30], [70 / 3, 15], [70, 0]]])  # corners and a core edge
    owners = np.stack([z.holds(points, plan) for z in zones]).sum(0)
    assert (owners == 1).all()  # every point of the floor in exactly one core
    with pytest.raises(ConfigError, match="--zones"):
        zone_grid(plan, 0.001, 0.0)  # 2.1 billion zones: refused before any is made
    with pytest.raises(ConfigError, match="--zone-overlap"):
        zone_grid(plan, 30.0, float("nan"))


def test_merging_keeps_each_zones_core_beacons_in_the_plan_frame():
    plan = floorplan_from_dict({"name": "strip", "extent": {"width": 40, "height": 10}, "walls": [],
                                "candidates": {"grid": [8, 2]}}, "strip")
    zones = [Zone(0, (0, 0, 20, 10), (0, 0, 25, 10)), Zone(1, (20, 0, 40, 10), (15, 0, 40, 10))]
    # Zone layouts in their crops' frames (origin = the crop's corner): zone 1's corner is x = 15.
    left = Layout(np.array([[5.0, 5.0], [22.0, 5.0]]), np.zeros(2, int), np.full(2, -59.0), 1, origin=(0.0, 0.0))
    right = Layout(np.array([[3.0, 5.0], [10.0, 2.0], [20.0, 8.0]]), np.zeros(3, int), np.array([-59., -58., -57.]),
                   1, origin=(15.0, 0.0))
    merged = merge_zone_layouts(plan, zones, [left, None, right][::2], 1)
    # left keeps x = 5 (22 is in zone 1's core); right keeps x = 25 and 35 (18 is in zone 0's core).
    np.testing.assert_allclose(merged.positions, [[5, 5], [25, 2], [35, 8]])
    np.testing.assert_allclose(merged.tx_power_db, [-59, -58, -57])
    assert merged.beacon_ids == ("b0", "b1", "b2") and merged.model is None
    with pytest.raises(ConfigError, match="no zone placed"):
        merge_zone_layouts(plan, zones, [None, None], 1)


def _request(out_dir, **options) -> PlanRequest:
    plan = office_building(36.0, 15.0, candidate_spacing=3.0)
    return PlanRequest(plan, find_profile("log_distance"), "building", "log_distance", out_dir, seed=4,
                       options={"profile": "tiny_zones", "iterations": 40, "zones": 18.0, "zone_overlap": 3.0,
                                **options})


def test_a_zoned_joint_plan_merges_its_zones_and_resumes_zone_by_zone(tmp_path):
    result = run_planner("joint", _request(tmp_path / "a"))
    zones = result.summary["zones"]
    assert [z["zone"] for z in zones] == [0, 1] and all(z["iterations"] == 40 for z in zones)
    assert result.layout.count == sum(z["kept"] for z in zones) > 0
    layout = load_layout(tmp_path / "a" / "layout.yaml")
    assert layout.model is None and layout.metadata["zones"] == 2
    left = load_layout(tmp_path / "a" / "zones" / "zone000" / "zone_layout.yaml")
    assert (left.positions[:, 0] <= 21.0 + 1e-9).all()  # zone 0 saw up to its core (18) + the overlap (3)
    mine = left.positions[left.positions[:, 0] < 18.0]
    np.testing.assert_allclose(layout.positions[layout.positions[:, 0] < 18.0], mine)  # the left core: zone 0's
    # Same seed, same plan; a run that lost zone 1 resumes it alone and gives the same layout.
    again = run_planner("joint", _request(tmp_path / "b"))
    np.testing.assert_array_equal(again.layout.positions, result.layout.positions)
    (tmp_path / "b" / "zones" / "zone001" / "zone_layout.yaml").unlink()
    resumed = run_planner("joint", _request(tmp_path / "b", resume=True))
    assert [z.get("resumed", False) for z in resumed.summary["zones"]] == [True, False]
    np.testing.assert_array_equal(resumed.layout.positions, result.layout.positions)


def test_a_zones_penalty_is_lambda_per_hundred_candidate_sites():
    from beacon_planner.joint import zone_reg
    assert zone_reg("anneal", 324) == "anneal:0.648"  # the default lambda0 = 0.2, on 3.24 hundred sites
    assert zone_reg("fixed:0.05", 200) == "fixed:0.1"
    assert zone_reg("none", 500) == "none"


def test_a_zones_training_pool_is_capped_per_candidate_site(tmp_path, monkeypatch):
    import beacon_planner.joint as joint
    monkeypatch.setattr(joint, "ZONE_MIN_POOL", 100)
    monkeypatch.setattr(joint, "ZONE_POOL_PER_SITE", 20)
    capped = run_planner("joint", _request(tmp_path / "a", iterations=5)).summary["zones"]
    assert [z["pool"] for z in capped] == [20 * z["sites"] for z in capped]  # 20 x ~35 sites, under TINY's 1500
    assert all(z["pool"] < TINY.pool_size for z in capped)
    monkeypatch.setattr(joint, "ZONE_POOL_PER_SITE", 1000)
    assert [z["pool"] for z in run_planner("joint", _request(tmp_path / "b", iterations=5)).summary["zones"]] == [
        TINY.pool_size] * 2  # never more than the profile's own


def test_a_zone_with_no_free_space_is_skipped_not_sampled_forever(tmp_path):
    """A zone all inside an obstacle (a Nav2 map's unknown space) has sites but nowhere to draw readings."""
    request = _request(tmp_path / "a")
    plan = replace(request.plan, obstacles=(Obstacle(np.array([[15.0, 0.0], [36.0, 0.0], [36.0, 15.0], [15.0, 15.0]]),
                                                     1.0, "unknown"),))
    result = run_planner("joint", replace(request, plan=plan))
    left, right = result.summary["zones"]
    assert right["skipped"] and right["sites"] > 0 and left["beacons"] > 0
    assert (result.layout.positions[:, 0] < 18.0).all()


class _CancelAfter:
    """Progress that asks to stop once it has heard ``calls`` reports (as Ctrl-C in the CLI does)."""

    def __init__(self, calls: int):
        self.calls, self.messages = calls, []

    def __call__(self, fraction, message="", **values):
        self.messages.append((fraction, message))

    def cancelled(self) -> bool:
        return len(self.messages) >= self.calls


def test_zones_in_parallel_processes_give_the_sequential_layout_and_resume(tmp_path):
    sequential = run_planner("joint", _request(tmp_path / "a"))
    parallel = run_planner("joint", _request(tmp_path / "b", zone_jobs=2))
    # The worker processes did not inherit tiny_zones by import: the parent handed it over.
    assert [z["iterations"] for z in parallel.summary["zones"]] == [40, 40]
    np.testing.assert_array_equal(parallel.layout.positions, sequential.layout.positions)
    assert load_layout(tmp_path / "b" / "layout.yaml").metadata["zones_planned"] == 2
    (tmp_path / "b" / "zones" / "zone000" / "zone_layout.yaml").unlink()  # the first zone lost: not a prefix left
    resumed = run_planner("joint", _request(tmp_path / "b", zone_jobs=2, resume=True))
    assert [z.get("resumed", False) for z in resumed.summary["zones"]] == [False, True]
    np.testing.assert_array_equal(resumed.layout.positions, sequential.layout.positions)


def test_a_cancel_stops_the_running_zone_processes_and_keeps_their_checkpoints(tmp_path):
    progress = _CancelAfter(1)
    result = run_planner("joint", _request(tmp_path / "a", iterations=100_000, zone_jobs=2), progress)
    assert not result.summary["complete"]
    assert all(z["iterations"] < 100_000 for z in result.summary["zones"])
    for k in (0, 1):  # each stopped zone wrote what --resume continues from, and no finished zone_layout.yaml
        folder = tmp_path / "a" / "zones" / f"zone{k:03d}"
        assert (folder / "checkpoint.pt").is_file() and not (folder / "zone_layout.yaml").exists()
    assert any(message.startswith("zone ") for _, message in progress.messages)
