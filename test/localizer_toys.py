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

"""Toy scenes for the estimator tests: a 10 m x 10 m room (open, or with one wall) and a few beacons."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from beacon_sim.floorplan import FloorPlan, floorplan_from_dict
from beacon_sim.layout import Layout
from beacon_sim.propagation import InterferenceModel, LogDistanceModel, Profile
from beacon_sim.scene import Scene, default_layout, find_floorplan, find_profile

WALL = [5.0, 0.0, 5.0, 6.0]  # from the bottom edge up to y = 6: the room's two halves meet above it
BEACONS = np.array([[1, 1], [9, 1], [1, 9], [9, 9], [5, 9.5], [3, 5], [7, 5], [5, 0.5]], dtype=float)


def room(walls: bool = True, size: float = 10.0) -> FloorPlan:
    return floorplan_from_dict({"name": "toy_room", "extent": {"width": size, "height": size},
                                "walls": [WALL] if walls else [], "candidates": {"spacing": 1.0}}, "toy_room")


def log_distance_scene(sigma_db: float = 0.0, *, walls: bool = True, beacons: np.ndarray = BEACONS,
                       tx_power_db=None, sensitivity_db: float | None = None, eta: float = 2.2) -> Scene:
    model = dataclasses.replace(LogDistanceModel(), sigma_db=sigma_db, sensitivity_db=sensitivity_db, eta=eta)
    power = np.zeros(len(beacons)) if tx_power_db is None else np.asarray(tx_power_db, float)
    layout = Layout(np.asarray(beacons, float), np.zeros(len(beacons), int), power, 1)
    return Scene(room(walls), Profile("toy_log_distance", model), layout)


def interference_scene(*, walls: bool = True, shared: bool = True, noise_var: float = 1e-4, clip: float = 1.0
                       ) -> Scene:
    """
    Build Schaff et al.'s interference scene on the 10 m room.

    Schaff et al.'s model on the 10 m room (1 model unit = 10 m): 4 channels with two beacons each (``shared``),
    or 8 channels with one beacon each (then a reading is a_l^2 plus small noise: nearly deterministic).
    """
    channel = np.array([0, 1, 2, 3, 1, 0, 3, 2]) if shared else np.arange(8)
    channels = int(channel.max()) + 1
    model = InterferenceModel(channels=channels, length_scale=10.0, noise_var=noise_var, clip=clip)
    layout = Layout(BEACONS.copy(), channel, np.zeros(len(BEACONS)), channels)
    return Scene(room(walls), Profile("toy_interference", model), layout)


def with_noise(scene: Scene, sigma_db: float) -> Scene:
    return Scene(scene.plan, Profile(scene.profile.name, dataclasses.replace(scene.model, sigma_db=sigma_db)),
                 scene.layout)


def mahalanobis2(truth: np.ndarray, position: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    err = truth - position
    return np.einsum("bi,bij,bj->b", err, np.linalg.inv(covariance), err)


def coverage_tolerance(n: int, p: float = 0.95, z: float = 3.0) -> float:
    """Z binomial standard deviations of the hit rate of n independent trials."""
    return z * float(np.sqrt(p * (1 - p) / n))


@pytest.fixture(autouse=True, scope="module")
def single_torch_thread():
    """Small batched ops: on 2 shared cores, torch's intra-op threads cost 5-10x more than they save."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def write_ble_office(folder: Path) -> Path:
    """Write a BLE-like profile (3 dB shadowing, a -95 dBm floor) and a 4 x 2 grid of beacons on the office."""
    import yaml

    (folder / "ld.yaml").write_text(yaml.safe_dump({"model": "log_distance", "name": "ld", "sigma_db": 3.0,
                                                    "sensitivity_db": -95.0}))
    plan, profile = find_floorplan("office"), find_profile(folder / "ld.yaml")
    default_layout(plan, profile, 10).save(folder / "grid.yaml")
    return folder / "grid.yaml"
