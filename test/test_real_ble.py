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
A real site end to end, as the README's walkthrough runs it, on the ble_tetam BLE recording (skipped without it).

Map in (Nav2 map of the dataset's occupancy grid), survey in, calibrated profile out, a real walk replayed as the
node would receive it, scored against the camera ground truth.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from beacon_sim.scene import find_floorplan

from test_cli import run_beacon

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "reference" / "ble_tetam"
sys.path.insert(0, str(ROOT / "benchmarks"))


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    if not (DATA / "cnf" / "tetam.dev").is_file():
        pytest.skip("../shared/reference/ble_tetam is not available")
    from datasets.ble_tetam import convert

    out = tmp_path_factory.mktemp("tetam")
    convert(DATA, out, tracks=[DATA / "trk" / "straight_01_all_sensors.mbd"])
    return out


def test_map_survey_calibrate_import_replay_evaluate(site, tmp_path):
    done = run_beacon("info", site / "map.yaml", "--json")
    assert done.returncode == 0 and json.loads(done.stdout)["format"] == "nav2_map", done.stderr
    done = run_beacon("import-map", site / "map.yaml", "--out", site / "floor.yaml")
    assert done.returncode == 0, done.stderr
    plan = find_floorplan(site / "floor.yaml")
    assert plan.width == pytest.approx(20.8) and len(plan.obstacles) > 10

    done = run_beacon("calibrate", "--layout", site / "layout.yaml", "--floorplan", site / "floor.yaml",
                      "--survey", site / "survey.yaml", "--out", site / "radio.yaml", "--json")
    assert done.returncode == 0, done.stderr
    fit = json.loads(done.stdout)
    # The dataset's README: a plain per-sensor fit leaves ~4 dB RMS; the residual maps must do better, honestly
    # (leave-one-out), and the fitted physics must be plausible for an office.
    assert 3.0 < fit["rms_before_db"] < 5.0
    assert fit["rms_after_db"] < fit["rms_before_db"] - 0.3
    assert 1.0 < fit["eta"] < 3.0 and 3.0 < fit["sigma_db"] < 7.0

    done = run_beacon("import-readings", site / "walks" / "straight_01.csv", "--layout", site / "layout.yaml",
                      "--out", tmp_path / "walk")
    assert done.returncode == 0, done.stderr

    done = run_beacon("replay", tmp_path / "walk", "--method", "bayes", "--tracking", "--floorplan",
                      site / "floor.yaml", "--propagation", site / "radio.yaml", "--out", tmp_path / "poses")
    assert done.returncode == 0, done.stderr
    done = run_beacon("bag-eval", tmp_path / "poses", "--json")
    assert done.returncode == 0, done.stderr
    scores = json.loads(done.stdout)
    topic = next(t for t in scores if "bayes" in t)
    # Every reading is scored at its own stamp (start-up included). The free area's centroid scores ~5 m here,
    # the untracked grid ~2.3 m; tracking on the calibrated map ~0.8 m.
    assert scores[topic]["rmse"] < 2.0, scores[topic]
