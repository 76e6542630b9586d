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
Tests of the synthetic office buildings.

Synthetic office buildings: the walls the module docstring counts, doors that connect every room to its
corridor, regions that tile the floor, and bad sizes refused.
"""
from __future__ import annotations

import numpy as np
import pytest

from beacon_sim.buildings import density_grid_target, office_building
from beacon_sim.errors import ConfigError
from beacon_sim.geometry import segments_cross_walls


def test_wall_counts_and_beacon_density():
    small, big = office_building(30.0, 15.0), office_building(240.0, 120.0)
    assert len(small.walls) == 24 and len(big.walls) == 1291
    assert density_grid_target(big) == 288 and density_grid_target(small) == 4


def test_every_room_opens_onto_its_corridor_through_its_door():
    plan = office_building(30.0, 15.0)  # rooms 6 m wide, corridor y in [6, 9]
    centres = np.array([[3.0 + 6.0 * r, y] for r in range(5) for y in (3.0, 12.0)])
    door = np.array([[c[0], 7.5] for c in centres])  # straight through the door, in the middle of the room's wall
    assert not segments_cross_walls(centres, door, plan.segments).any()
    beside = centres + [1.5, 0.0]  # 1.5 m off the door's axis: through the wall
    assert segments_cross_walls(beside, beside * [1, 0] + [0, 7.5], plan.segments).all()


def test_regions_tile_the_floor():
    plan = office_building(60.0, 30.0, regions=True)
    assert len(plan.regions) == 2 * 21  # two corridors, 40 rooms
    assert sum(r.shape.area for r in plan.regions) == pytest.approx(60.0 * 30.0)
    assert {r.name for r in plan.regions if r.priority == "HIGH"} == {"corridor0", "corridor1"}


def test_bad_sizes_are_one_line_errors():
    with pytest.raises(ConfigError, match="width"):
        office_building(-1.0, 10.0)
    with pytest.raises(ConfigError, match="budget"):
        office_building(5000.0, 10.0)
    with pytest.raises(ConfigError, match="door"):
        office_building(30.0, 15.0, door=7.0)
