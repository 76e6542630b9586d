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

"""Layouts: YAML text and file round trips, validation against a plan and a profile, atomic saves, tensors."""
from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest
import torch
import yaml

from beacon_sim import fileio
from beacon_sim.errors import ConfigError
from beacon_sim.layout import FORMAT, Layout, layout_from_yaml, load_layout
from beacon_sim.scene import find_floorplan, find_profile, load_scene


@pytest.fixture(scope="module")
def office():
    return find_floorplan("office")


@pytest.fixture
def layout(office):
    return Layout(positions=np.array([[1.5, 2.0], [10.25, 9.5], [29.0, 19.0]]), channel=np.array([0, 3, 7]),
                  tx_power_db=np.array([0.0, -2.5, 4.0]), channels=8, floorplan="office", propagation="nbp_metric",
                  floorplan_hash=office.content_hash[:16], model="model.pt",
                  metadata={"planner": "grid", "rmse": np.float64(0.081), "sites": np.array([3, 4]), "n": np.int64(3)})


def assert_same(a: Layout, b: Layout) -> None:
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.channel, b.channel)
    np.testing.assert_array_equal(a.tx_power_db, b.tx_power_db)
    assert (a.channels, a.floorplan, a.propagation, a.floorplan_hash, a.model) == \
           (b.channels, b.floorplan, b.propagation, b.floorplan_hash, b.model)


def test_round_trip_through_yaml_text(layout):
    text = layout.to_yaml()
    data = yaml.safe_load(text)  # plain YAML: numpy scalars and arrays became numbers and lists
    assert data["format"] == FORMAT and data["metadata"] == {"planner": "grid", "rmse": 0.081, "sites": [3, 4], "n": 3}
    assert data["beacons"][1] == {"x": 10.25, "y": 9.5, "channel": 3, "tx_power_db": -2.5}
    back = layout_from_yaml(text)
    assert_same(layout, back)
    assert back.metadata == data["metadata"] and back.source == "layout message"
    assert back.beacons_per_channel() == [1, 0, 0, 1, 0, 0, 0, 1]


def test_round_trip_through_a_file(layout, tmp_path):
    path = tmp_path / "sub" / "layout.yaml"
    layout.save(path)
    back = load_layout(path)
    assert_same(layout, back)
    assert back.source == str(path) and back.model_path() == path.parent / "model.pt"
    assert os.listdir(path.parent) == ["layout.yaml"]  # the temporary file was renamed, nothing else left behind


def test_atomic_save_keeps_the_old_file_when_writing_fails(layout, tmp_path, monkeypatch):
    path = tmp_path / "layout.yaml"
    layout.save(path)
    before = path.read_text()

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(fileio.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        replace(layout, channel=np.array([1, 1, 1])).save(path)
    assert path.read_text() == before and os.listdir(tmp_path) == ["layout.yaml"]


def test_hard_tensors(layout):
    t = layout.tensors(dtype=torch.float64)
    assert t.assignment.shape == (3, 8) and t.assignment.dtype == torch.float64
    assert t.assignment.sum(1).tolist() == [1, 1, 1] and t.assignment.argmax(1).tolist() == [0, 3, 7]
    assert torch.equal(t.positions, torch.as_tensor(layout.positions)) and t.tx_power_db.tolist() == [0, -2.5, 4]
    empty = replace(layout, positions=np.zeros((0, 2)), channel=np.zeros(0, int), tx_power_db=np.zeros(0))
    assert empty.tensors().assignment.shape == (0, 8)


def test_validate_accepts_a_matching_plan_and_profile(layout, office):
    def same(checked, original):  # the office's origin is (0, 0): validating moves nothing
        return np.array_equal(checked.positions, original.positions) and checked.origin == (0.0, 0.0)

    assert same(layout.validate(office, find_profile("nbp_metric")), layout)
    unhashed = replace(layout, floorplan_hash=None)
    assert same(unhashed.validate(office), unhashed)  # no hash: nothing to compare
    three = replace(layout, channels=3, channel=np.array([0, 1, 2]))
    assert same(three.validate(office, find_profile("log_distance")), three)  # log-distance: no channel count


@pytest.mark.parametrize("change, field, words", [
    ({"positions": np.array([[1.5, 2.0], [30.5, 9.5], [29.0, 19.0]])}, "beacons[1]", "outside office's 30 x 20 extent"),
    ({"positions": np.array([[1.5, 2.0], [10.0, -0.1], [29.0, 19.0]])}, "beacons[1]", "outside"),
    ({"positions": np.array([[1.5, np.nan], [10.0, 9.5], [29.0, 19.0]])}, "beacons[0]", "finite"),
    ({"tx_power_db": np.array([0.0, np.inf, 0.0])}, "beacons[1]", "finite"),
    ({"channel": np.array([0, 8, 7])}, "beacons[1].channel", "outside 0..7"),
    ({"channel": np.array([-1, 3, 7])}, "beacons[0].channel", "outside 0..7"),
    ({"floorplan_hash": "0123abcd"}, "floorplan_hash", "another floor plan"),
    ({"channels": 16, "channel": np.array([0, 3, 15])}, "channels", "profile nbp_metric has 8"),
])
def test_validate_rejects(layout, office, change, field, words):
    bad = replace(layout, source="lay.yaml", **change)
    with pytest.raises(ConfigError) as err:
        bad.validate(office, find_profile("nbp_metric"))
    assert str(err.value).startswith(f"lay.yaml: {field}: ") and words in str(err.value), str(err.value)
    assert err.value.field == field


def test_wrong_hash_from_another_plan(layout, nbp_maps):
    from beacon_sim.floorplan import load_floorplan

    with pytest.raises(ConfigError, match="made for another floor plan"):
        layout.validate(load_floorplan(nbp_maps / "map1.txt", scale=0.03))


@pytest.mark.parametrize("text, field, words", [
    ("channels: 8\nbeacons: [{x: 1, y: 1, channel: 8}]\n", "beacons[0].channel", "<= 7"),
    ("channels: 8\nbeacons: [{x: .nan, y: 1}]\n", "beacons[0].x", "finite"),
    ("channels: 8\nbeacons: [{x: 1}]\n", "beacons[0].y", "missing"),
    ("channels: 0\nbeacons: []\n", "channels", ">= 1"),
    ("beacons: []\n", "channels", "missing"),
    ("channels: 8\nbeacons: {x: 1}\n", "beacons", "list"),
    ("channels: 8\nbeacons: [{x: 1, y: 1, power: 3}]\n", "beacons[0]", "unknown field(s) power"),
    ("format: something/else\nchannels: 8\nbeacons: []\n", "format", "expected"),
    ("channels: 8\nbeacons: [{x: 1, y: 1}]\nmetadata: [1]\n", "metadata", "mapping"),
    ("channels: 8\nbeacons: [{x: 1, y: 1, tx_power_db: 500}]\n", "beacons[0].tx_power_db", "<= 100"),
])
def test_bad_layout_yaml(tmp_path, text, field, words):
    path = tmp_path / "bad_layout.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_layout(path)
    message = str(err.value)
    assert message.startswith(f"{path}: {field}: ") and words in message and "\n" not in message, message
    with pytest.raises(ConfigError, match="layout message"):
        layout_from_yaml(text)


def test_load_scene_resolves_the_layouts_references(layout, tmp_path):
    path = tmp_path / "office_layout.yaml"
    layout.save(path)
    scene = load_scene(layout=path)
    assert scene.plan.name == "office" and scene.profile.name == "nbp_metric"
    assert scene.rss_length == 8
    mean = scene.mean_rss(np.array([[1.5, 3.0], [20.0, 15.0]]))
    assert mean.shape == (2, 8) and (mean[:, [1, 2, 4, 5, 6]] == pytest.approx(2e-4))  # empty channels: noise only
    assert mean[0, 0] > mean[1, 0]  # 1 m from beacon 0 vs across the floor


def test_atomic_writes_get_the_usual_file_permissions(tmp_path):
    import os
    import stat

    from beacon_sim.fileio import UMASK, atomic_write_text, make_staging_dir

    atomic_write_text(tmp_path / "a.txt", "x")
    assert stat.S_IMODE(os.stat(tmp_path / "a.txt").st_mode) == 0o666 & ~UMASK
    assert stat.S_IMODE(os.stat(make_staging_dir(tmp_path / "report")).st_mode) == 0o777 & ~UMASK
