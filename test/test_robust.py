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
Tests of placement that survives dead beacons.

Placement that survives dead beacons: the layout search's failure term, beacon dropout in training, the joint
planner's --robust flag, and every planner's --failures report.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from beacon_cli.main import main
from beacon_planner.layout_search import LayoutScorer
from beacon_planner.training import beacon_dropout
from beacon_sim.layout import load_layout
from beacon_sim.scene import find_profile
from test_joint import TINY_SEARCH, plan_request, single_torch_thread, tiny_plan  # noqa: F401


@pytest.fixture(scope="module")
def scorer():
    plan = tiny_plan()
    return LayoutScorer(plan, find_profile("nbp_paper").model, plan.candidates, 8,
                        replace(TINY_SEARCH, test_points=1200), seed=2)


def test_a_failure_costs_a_lean_layout_more_than_a_redundant_one(scorer):
    """
    A failure costs a lean layout more than a redundant one.

    Three beacons: each is crucial. Six (the three, each with a near twin on another channel): one can die. The
    robust score (mean of intact and single-failure RMSE) is above the intact one, and rises more for the lean.
    """
    lean_sites, lean_channels = np.array([0, 9, 29]), np.array([0, 1, 2])
    twins, twin_channels = np.array([0, 1, 9, 10, 28, 29]), np.array([0, 3, 1, 4, 5, 2])
    robust = replace(scorer.config, robust=1)
    ratios = {}
    for name, sites, channels in (("lean", lean_sites, lean_channels), ("twins", twins, twin_channels)):
        intact = scorer.score(sites, channels)
        scorer.config = robust
        both = scorer.score(sites, channels)
        scorer.config = replace(robust, robust=0)
        assert both > intact, name
        ratios[name] = both / intact
    assert ratios["lean"] > ratios["twins"], ratios


def test_the_failure_term_is_the_mean_over_single_failures(scorer):
    """
    The failure term is the mean over single failures.

    With robust 1, score = (intact + failed) / 2, where failed is the RMSE over the readings of each group with
    its one beacon dead: rebuilt here from the same pieces for a five-beacon layout.
    """
    sites, channels = np.array([0, 7, 22, 29, 14]), np.array([0, 1, 2, 3, 1])  # b1, b4 share a channel
    terms, truth = scorer.terms, scorer.points
    full = torch.zeros((terms.shape[1], scorer.channels), dtype=torch.float64)  # beacons at `sites`, zero elsewhere
    full[torch.as_tensor(sites), torch.as_tensor(channels)] = 1.0

    def readings(amplitudes):  # the scorer's common random numbers: its generator, seeded per round
        generator = torch.Generator().manual_seed(scorer.seed * 1_000_003 + scorer.round)
        return scorer.model.sample_from_terms(amplitudes, full, generator)

    intact = scorer._squared_errors(readings(terms), truth, *scorer._tables(sites, channels)).sum()
    failed = 0.0
    n = len(sites)
    for j in range(n):
        alive = torch.ones_like(terms)
        alive[:, sites[j]] = 0.0
        rss = readings(terms * alive)  # the same random numbers, beacon j silent
        keep = np.arange(n) != j
        # the reduced layout's own tables, in full: the scorer recomputes only the dead beacon's channel
        failed += scorer._squared_errors(rss[j::n], truth[j::n],
                                         *scorer._tables(sites[keep], channels[keep])).sum()
    count = len(truth)
    scorer.config = replace(scorer.config, robust=1)
    try:
        assert scorer.score(sites, channels) == pytest.approx(0.5 * (np.sqrt(intact / count) +
                                                                     np.sqrt(failed / count)), rel=1e-9)
    finally:
        scorer.config = replace(scorer.config, robust=0)


def test_beacon_dropout_kills_k_beacons_in_a_share_of_the_readings():
    mask = beacon_dropout(20000, 12, 2, 0.5, torch.Generator().manual_seed(0))
    dead = (mask == 0).sum(1)
    assert set(dead.tolist()) == {0, 2} and float((dead == 2).float().mean()) == pytest.approx(0.5, abs=0.02)
    assert torch.allclose((mask == 0).float().mean(0), torch.full((12,), 1 / 12), atol=0.01)  # any beacon may die


def test_joint_with_robust_and_every_planner_reports_failures(tmp_path, capsys):
    from beacon_planner.training import PROFILES
    from test_joint import TINY
    PROFILES["tiny"] = TINY
    try:
        out = tmp_path / "joint"
        assert main(["plan", "--method", "joint", "--floorplan", "hall", "--iterations",
                     "150", "--profile", "tiny", "--robust", "1", "--beacons", "6", "--failures", "1", "--out",
                     str(out), "--quiet", "--json"]) == 0
    finally:
        PROFILES.pop("tiny")
    report = json.loads(capsys.readouterr().out)
    failures = report["summary"]["failures"]
    assert failures["estimator"] == "net" and failures["exhaustive"] and failures["sets"] == report["beacons"]
    assert failures["worst_rmse"] >= failures["mean_rmse"] > 0
    layout = load_layout(out / "layout.yaml")
    assert layout.metadata["failures"]["mean_rmse"] == failures["mean_rmse"]
    training = torch.load(out / "model.pt", weights_only=True)["metadata"]["training"]
    assert training["search"] is None or "evaluations" in training["search"]
    assert training["precision"] in ("float32", "bfloat16") and training["machine"]["cores"] >= 1
    assert report["summary"]["precision"] == training["precision"] and "threads" in report["summary"]["machine"]

    nusbl = tmp_path / "nusbl"
    assert main(["plan", "--method", "nu-sbl", "--floorplan", "square40", "--beacons", "4", "--iterations", "40",
                 "--restarts", "1", "--resolution", "2.0", "--polish-steps", "0", "--failures", "1", "--out",
                 str(nusbl), "--quiet", "--json"]) == 0
    f = json.loads(capsys.readouterr().out)["summary"]["failures"]
    assert f["estimator"] == "sbl" and f["sets"] == 4 and f["mean_rmse"] > f["intact_rmse"]
    apec = tmp_path / "apec"
    assert main(["plan", "--method", "apec", "--floorplan", "apec_toy", "--propagation", "log_distance",
                 "--routers", "3", "--fingerprints", "8", "--failures", "1", "--out", str(apec), "--quiet",
                 "--json"]) == 0
    f = json.loads(capsys.readouterr().out)["summary"]["failures"]
    assert f["estimator"] == "knn" and f["sets"] == 3 and f["worst_rmse"] >= f["mean_rmse"]
    for bad, message in ((["--method", "joint", "--robust", "-1"], "--robust: must be in [0, 8], got -1"),
                         (["--method", "grid", "--failures", "9"], "--failures: must leave a beacon")):
        code = main(["plan", "--floorplan", "office", "--beacons", "4", "--out", str(tmp_path / "bad"), "--quiet"]
                    + bad)
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and message in err, err
