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
Tests of the joint planner on log-distance profiles.

The joint planner on log-distance profiles: every candidate site a potential beacon whose reading a relaxed
presence gate lets through, the network restricted exactly to the chosen sites, and a short run that places beacons
and localizes with them.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from beacon_localizer.base import build_estimator
from beacon_localizer.networks import NetworkSpec, build_localizer, restrict_inputs
from beacon_planner.base import PlanRequest, run_planner
from beacon_planner.training import SiteWeights, TrainingProfile, heldout_set, rmse
from beacon_sim.buildings import office_building
from beacon_sim.layout import load_layout
from beacon_sim.scene import Scene, find_profile

pytestmark = pytest.mark.timeout(180)

SMALL = TrainingProfile(name="small_ld", network={"kind": "mlp", "width": 64, "depth": 2}, optimizer="adam",
                        lr=5e-3, site_lr=2e-2, batch_size=256, pool_size=4000)


@pytest.fixture(autouse=True)
def small_profile(one_thread_profile):
    one_thread_profile(SMALL)


def building():
    return office_building(30.0, 15.0, candidate_spacing=3.0)  # 36 candidate sites


def request(out_dir, seed=0, **options) -> PlanRequest:
    return PlanRequest(building(), find_profile("log_distance"), "office_30x15", "log_distance", out_dir, seed=seed,
                       options={"profile": "small_ld", "iterations": 500, **options})


def test_restricted_network_computes_exactly_what_the_masked_one_does_on_those_entries():
    net = build_localizer(NetworkSpec(inputs=10, kind="mlp", width=32, depth=2, transform="identity", masked=True),
                          30.0, 15.0, seed=3)
    net.train()
    net(torch.randn(64, 10) * 10 - 70, (torch.rand(64, 10) > 0.3).float())  # non-trivial input statistics
    net.eval()
    entries = torch.tensor([1, 4, 7])
    rss = torch.randn(16, 10) * 10 - 70
    mask = torch.zeros(16, 10)
    mask[:, entries] = 1.0
    small = restrict_inputs(net, entries)
    assert small.spec.inputs == 3
    assert not small.training  # it keeps the mode: a training-mode copy would update its statistics
    with torch.no_grad():
        assert torch.allclose(small(rss[:, entries]), net(rss, mask), atol=1e-5)
        partial = torch.tensor([[1.0, 0.0, 1.0]]).expand(16, -1)
        assert torch.allclose(small(rss[:, entries], partial), net(rss, mask * torch.tensor(
            [0, 1, 0, 0, 0, 0, 0, 1, 0, 0.0])), atol=1e-5)


def test_presence_draws_follow_the_site_probability_and_their_score_finds_the_useful_site():
    g = torch.Generator().manual_seed(0)
    weights = SiteWeights(3, 1, 0.0, g)
    weights.presence_bias = float(np.log(8.0))
    with torch.no_grad():  # p = sigmoid(w_1 - w_0 + log 8) = 0.05, 0.5, 0.95
        weights.weight[:, 1] = torch.tensor([np.log(1 / 19) - np.log(8), -np.log(8) - 1e-3, np.log(19) - np.log(8)])
    assert torch.allclose(weights.presence(1.0), torch.tensor([0.05, 0.5, 0.95]), atol=1e-3)
    m, log_prob = weights.sample_presence(1.0, 40000, g)
    assert torch.allclose(m.mean(0), torch.tensor([0.05, 0.5, 0.95]), atol=0.01)
    error = 1.0 - m[:, 1]  # only site 1's reading helps
    ((error - error.mean()) * log_prob).mean().backward()
    grad = weights.weight.grad[:, 1]
    assert grad[1] < -0.05 and abs(grad[0]) < 0.01 and abs(grad[2]) < 0.01  # descent opens site 1 alone
    sites, channels = weights.hard(alpha=1.0)
    assert sites.tolist() == [2] and channels.tolist() == [0]  # more likely present than not


def test_joint_on_log_distance_places_beacons_that_its_net_localizes_with(tmp_path):
    result = run_planner("joint", request(tmp_path / "a", search=0.2))  # with the bayes-scored layout search
    layout = load_layout(tmp_path / "a" / "layout.yaml")
    profile = find_profile("log_distance")
    assert 0 < layout.count < len(building().candidates) and (layout.channel == 0).all()
    assert np.all(layout.tx_power_db == profile.model.tx_power_db)
    scene = Scene(building(), profile, layout)
    points, rss = heldout_set(scene, 2000, 9)
    net = build_estimator("net", scene)  # model.pt takes the layout's entries: the restricted network
    assert net.input_length == layout.count
    centroid = rmse(points, np.broadcast_to(points.mean(0), points.shape))
    got = rmse(points, net.estimate(rss).position)
    assert got < 0.6 * centroid
    assert abs(result.summary["heldout_rmse"] - got) < 0.25 * got  # the recorded figure is the net's own
    training = torch.load(tmp_path / "a" / "model.pt", weights_only=True)["metadata"]["training"]
    assert training["hard_fraction"] == 0.3  # a log-distance plan's default freeze, in any arithmetic


def test_same_seed_same_log_distance_plan(tmp_path):
    layouts = []
    for run, seed in (("a", 4), ("b", 4)):
        run_planner("joint", request(tmp_path / run, seed=seed, iterations=120, search=0))
        layouts.append(load_layout(tmp_path / run / "layout.yaml"))
    assert np.array_equal(layouts[0].positions, layouts[1].positions)


def test_a_short_budget_still_lets_the_count_penalty_close_gates(tmp_path, monkeypatch):
    """
    A short budget still lets the count penalty close gates.

    150 steps leave 45 soft-phase steps: at the profile's own site rate most of the 36 sites stay open (17 and 20
    kept, seeds 0 and 1, when measured); the rate scaled to SITE_SOFT_STEPS' movement (8.9x) kept 11 and 9.
    """
    from beacon_planner.training import trainer as training

    counts = {}
    for name, steps in (("unscaled", 0), ("scaled", training.SITE_SOFT_STEPS)):
        monkeypatch.setattr(training, "SITE_SOFT_STEPS", steps)
        run_planner("joint", request(tmp_path / name, iterations=150, search=0))
        counts[name] = load_layout(tmp_path / name / "layout.yaml").count
    assert 0 < counts["scaled"] <= counts["unscaled"] - 3
