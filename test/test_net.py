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
Tests of the ``net`` estimator.

The ``net`` estimator: loads what the joint planner / train_localizer wrote, refuses mismatches, calibrated
ellipses.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from beacon_localizer.base import build_estimator
from beacon_planner.base import run_planner
from beacon_localizer.covariance_table import ellipse_coverage, fit_covariance_table
from beacon_localizer.networks import NetworkSpec, build_localizer, fork_optimizer_state, restrict_inputs
from beacon_planner.joint import train_for_layout, train_localizer
from beacon_planner.training import PROFILES, heldout_set, rmse
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout, load_layout
from beacon_sim.scene import Scene, find_profile
from test_joint import (TINY, centroid_rmse, plan_request, single_torch_thread, tiny_config,  # noqa: F401
                        tiny_plan, tiny_profile)

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """One short joint run shared by the tests of this module: (output dir, plan result)."""
    out = tmp_path_factory.mktemp("joint")
    saved = PROFILES.get("tiny")
    PROFILES["tiny"] = TINY
    try:
        result = run_planner("joint", plan_request(out, iterations=400))
    finally:
        PROFILES.pop("tiny") if saved is None else PROFILES.__setitem__("tiny", saved)
    return out, result


def loaded_scene(out, profile="nbp_paper", plan=None) -> Scene:
    return Scene(plan or tiny_plan(), find_profile(profile), load_layout(out / "layout.yaml"))


def test_saved_model_reproduces_the_planners_heldout_rmse(planned):
    out, result = planned
    estimator = build_estimator("net", loaded_scene(out))
    heldout = estimator.trained.heldout
    points, rss = heldout_set(estimator.scene, heldout["samples"], heldout["seed"])  # the planner's test set
    estimate = estimator.estimate(rss)
    assert estimate.position.shape == (len(points), 2) and estimate.covariance.shape == (len(points), 2, 2)
    assert rmse(points, estimate.position) == pytest.approx(result.summary["heldout_rmse"], rel=1e-3)
    assert estimator.heldout_rmse == pytest.approx(result.summary["heldout_rmse"])
    assert rmse(points, estimate.position) < 0.4 * centroid_rmse(points)


def test_model_file_is_plain_tensors_with_the_training_record(planned):
    out, _ = planned
    payload = torch.load(out / "model.pt", weights_only=True)
    meta = payload["metadata"]
    assert meta["scene"]["floorplan_hash"] == tiny_plan().content_hash
    assert meta["scene"]["channels"] == 8 and meta["network"]["kind"] == "mlp"
    assert len(meta["input"]["mean"]) == len(meta["input"]["std"]) == 8
    assert meta["training"]["iterations"] == 400 and meta["training"]["profile"]["name"] == "tiny"
    assert torch.allclose(payload["state_dict"]["standardize.mean"], torch.tensor(meta["input"]["mean"]))


def test_covariance_ellipses_hold_95_percent_of_fresh_errors(planned):
    out, _ = planned
    estimator = build_estimator("net", loaded_scene(out))
    points, rss = heldout_set(estimator.scene, 6000, 4242)  # fresh: neither calibration nor test samples
    estimate = estimator.estimate(rss)
    assert ellipse_coverage(points, estimate.position, estimate.covariance) == pytest.approx(0.95, abs=0.015)
    # regions differ: the table is not one global matrix
    table = estimator.trained.covariance.table
    assert table.shape[:2] == estimator.trained.covariance.grid and np.ptp(table[..., 0, 0]) > 0


def test_covariance_table_recovers_known_per_cell_noise():
    rng = np.random.default_rng(0)
    pred = rng.uniform((0, 0), (2, 1), size=(40000, 2))
    sigma = np.where(pred[:, :1] < 1.0, 0.01, 0.05)  # left half precise, right half 5x worse
    truth = pred + rng.normal(size=pred.shape) * sigma
    table = fit_covariance_table(truth, pred, 2.0, 1.0, cells=8)
    left, right = table.covariance(np.array([[0.3, 0.5], [1.7, 0.5]]))
    assert np.sqrt(left[0, 0]) == pytest.approx(0.01, rel=0.1) and np.sqrt(right[1, 1]) == pytest.approx(0.05, rel=0.1)
    assert abs(left[0, 1]) < 1e-5
    assert table.scale == pytest.approx(1.0, abs=0.05)  # Gaussian residuals need no inflation


def test_mismatched_model_is_refused(planned, tmp_path):
    out, _ = planned
    layout = load_layout(out / "layout.yaml")
    moved = layout.positions.copy()
    moved[0] += 0.01
    other_layout = replace(layout, positions=moved)
    with pytest.raises(ConfigError, match="beacon"):
        build_estimator("net", Scene(tiny_plan(), find_profile("nbp_paper"), other_layout))
    with pytest.raises(ConfigError, match="profile"):
        build_estimator("net", loaded_scene(out, profile="nbp_high_noise"))
    plan = tiny_plan()
    other_plan = FloorPlan(**{**plan.__dict__, "walls": plan.walls[:-1],
                              "wall_attenuation": plan.wall_attenuation[:-1]})
    with pytest.raises(ConfigError, match="floor plan"):
        build_estimator("net", Scene(other_plan, find_profile("nbp_paper"), replace(layout, floorplan_hash=None)))
    fewer = replace(layout, positions=layout.positions[1:], channel=layout.channel[1:],
                    tx_power_db=layout.tx_power_db[1:])
    with pytest.raises(ConfigError, match="beacons"):
        build_estimator("net", Scene(tiny_plan(), find_profile("nbp_paper"), fewer))


def test_missing_or_damaged_model_is_a_config_error(planned, tmp_path):
    out, _ = planned
    layout = load_layout(out / "layout.yaml")
    with pytest.raises(ConfigError, match="model"):
        build_estimator("net", Scene(tiny_plan(), find_profile("nbp_paper"), replace(layout, model=None)))
    with pytest.raises(ConfigError, match="not found"):
        build_estimator("net", loaded_scene(out), model_path=tmp_path / "absent.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ConfigError, match="junk.pt"):
        build_estimator("net", loaded_scene(out), model_path=tmp_path / "junk.pt")


def five_beacon_scene(folder) -> Scene:
    """Five log-distance beacons on the tiny floor, the layout file (and its model.pt) in ``folder``."""
    sites = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.6], [0.9, 0.6], [0.5, 0.55]])
    layout = Layout(positions=sites, channel=np.zeros(5, int), tx_power_db=np.zeros(5), channels=1,
                    floorplan="tiny", propagation="log_distance", model="model.pt", source=str(folder / "layout.yaml"))
    return Scene(tiny_plan(), find_profile("log_distance"), layout)


def test_fixed_layout_training_for_log_distance(tmp_path):
    """--train-net for a hand-made layout with the log-distance model (one RSS entry per beacon, in dBm)."""
    scene = five_beacon_scene(tmp_path)
    result = train_localizer(scene, tiny_config(300), out_dir=tmp_path)
    assert (tmp_path / "model.pt").is_file() and result.complete
    estimator = build_estimator("net", scene)
    assert estimator.input_length == 5 and estimator.trained.network.spec.transform == "identity"
    points, rss = heldout_set(scene, 3000, 0)
    assert rmse(points, estimator.estimate(rss).position) == pytest.approx(result.rmse, rel=1e-6)
    assert result.rmse < 0.7 * centroid_rmse(points)


def test_train_net_for_a_given_layout_rewrites_its_layout_file(tmp_path, tiny_profile):
    """--train-net after another planner: model.pt next to layout.yaml, found through the layout's model field."""
    plan = tiny_plan()
    picked = [0, 4, 12, 17, 25, 29]
    layout = Layout(positions=plan.candidates[picked], channel=np.arange(6) % 8, tx_power_db=np.zeros(6), channels=8,
                    floorplan="tiny", propagation="nbp_paper")
    request = plan_request(tmp_path, iterations=200)
    result = train_for_layout(request, layout)
    assert result.layout.model == "model.pt" and result.summary["net_complete"] is True
    saved = load_layout(tmp_path / "layout.yaml")  # source = that file: model.pt resolves next to it
    assert saved.model_path() == tmp_path / "model.pt"
    estimator = build_estimator("net", Scene(plan, find_profile("nbp_paper"), saved))
    assert estimator.heldout_rmse == pytest.approx(result.summary["net_rmse"])


def test_paper_architecture_matches_the_authors_network():
    """6 blocks of 2 x (FC 1024 + batch norm + ReLU), max pool over groups of 4 after each block, FC 2 output."""
    from beacon_localizer.networks import NetworkSpec, build_localizer, parameter_count
    net = build_localizer(PROFILES["paper"].network_spec(8), 1.0, 0.7)
    linear = [m for m in net.body if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linear] == (
        [(8, 1024), (1024, 1024)] + [(256, 1024), (1024, 1024)] * 5 + [(256, 2)])
    assert sum(isinstance(m, torch.nn.BatchNorm1d) for m in net.body) == 12
    fc = sum(m.in_features * m.out_features + m.out_features for m in linear)
    assert parameter_count(net) == fc + 12 * 2 * 1024
    net.eval()
    assert net(torch.rand(5, 8)).shape == (5, 2)
    with pytest.raises(ConfigError):
        NetworkSpec(inputs=8, kind="paper", width=1022, pool=4)


def test_batch_norm_network_round_trips_through_model_pt(tmp_path):
    small_paper = replace(PROFILES["paper"], name="paper-small", batch_size=128, pool_size=3000,
                          network={**PROFILES["paper"].network, "width": 32, "blocks": 2})
    plan = tiny_plan()
    layout = Layout(positions=plan.candidates[[0, 5, 24, 29]], channel=np.arange(4), tx_power_db=np.zeros(4),
                    channels=8, floorplan="tiny", propagation="nbp_paper", model="model.pt",
                    source=str(tmp_path / "layout.yaml"))
    scene = Scene(plan, find_profile("nbp_paper"), layout)
    result = train_localizer(scene, tiny_config(60, profile=small_paper, calibration_points=2000, test_points=1000),
                             out_dir=tmp_path)
    estimator = build_estimator("net", scene)
    points, rss = heldout_set(scene, 1000, 0)
    assert rmse(points, estimator.estimate(rss).position) == pytest.approx(result.rmse, rel=1e-6)
    assert torch.load(tmp_path / "model.pt", weights_only=True)["metadata"]["network"]["kind"] == "paper"


def test_a_masked_net_localizes_partial_readings_with_honest_ellipses(tmp_path):
    """
    Trained with random presence masks, one network serves full and partial readings.

    With 2 of 5 beacons absent it is worse than with all five but far better than the centroid, and its
    partial-reading covariance factor keeps the 95 % ellipses near 95 %. A network trained on full readings only
    refuses partial ones.
    """
    scene = five_beacon_scene(tmp_path)
    train_localizer(scene, tiny_config(600), out_dir=tmp_path)
    estimator = build_estimator("net", scene)
    assert estimator.trained.network.spec.masked and estimator.accepts_partial
    table = estimator.trained.covariance
    assert table.presence_fraction[-1] == 1.0 and np.all(np.diff(table.presence_scale) <= 0)
    points, rss = heldout_set(scene, 4000, 11)
    mask = np.argsort(np.random.default_rng(2).random(rss.shape), axis=1) < 3
    rss_nan = np.where(mask, rss, np.nan)  # absent values are never looked at
    full, partial = estimator.estimate(rss), estimator.estimate(rss_nan, mask)
    assert rmse(points, full.position) < rmse(points, partial.position) < 0.8 * centroid_rmse(points)
    assert ellipse_coverage(points, partial.position, partial.covariance) == pytest.approx(0.95, abs=0.04)

    plain = tmp_path / "plain"
    train_localizer(scene, tiny_config(100, input_dropout=0.0), out_dir=plain)
    old = build_estimator("net", scene, model_path=str(plain / "model.pt"))
    assert not old.trained.network.spec.masked and not old.accepts_partial
    old.estimate(rss)
    with pytest.raises(ValueError, match="full readings only"):
        old.estimate(rss_nan, mask)


@pytest.mark.parametrize("kind", ["mlp", "paper"])
def test_the_complete_readings_body_forks_as_the_same_function_and_answers_only_complete_rows(kind):
    """
    Forking copies the masked body's function on complete readings exactly (first layer: W_x, b + W_m 1).

    From then on rows with every entry present go through the copy and partial rows through the masked body; the
    optimiser state follows the copied parameters.
    """
    spec = NetworkSpec(inputs=5, kind=kind, width=32, depth=2, blocks=2, pool=2, transform="identity", masked=True,
                       full_body=True)
    net = build_localizer(spec, 2.0, 1.0, seed=3)
    optimizer = torch.optim.Adam(net.parameters(), 1e-2)
    x = torch.randn(64, 5)
    mask = torch.rand(64, 5) > 0.4
    mask[:24] = True
    complete = mask.all(1)
    net.train()
    for _ in range(3):
        optimizer.zero_grad()
        net(x, mask).pow(2).sum().backward()
        optimizer.step()
    assert all(p.grad is None for p in net.full_body.parameters())  # unused before the fork
    net.eval()
    before = net(x, mask)
    pairs = net.fork_full_body()
    fork_optimizer_state(optimizer, pairs)
    assert bool(net.full_body_ready)
    assert torch.allclose(net(x, mask), before, atol=1e-5)
    first_weight = net.body[0].weight
    state, forked = optimizer.state[first_weight], optimizer.state[net.full_body[0].weight]
    assert torch.equal(forked["exp_avg"], state["exp_avg"][:, :5]) and torch.equal(forked["step"], state["step"])
    with torch.no_grad():
        net.full_body[-1].bias.add_(1.0)
    after = net(x, mask)
    assert torch.allclose(after[~complete], before[~complete], atol=1e-6)
    assert torch.allclose(after[complete], before[complete] + net.half_extent, atol=1e-5)
    assert torch.allclose(net(x[:4]), after[:4], atol=1e-6)  # no mask: complete readings
    with pytest.raises(ValueError, match="complete-readings body"):
        restrict_inputs(net, [0, 2])
    with pytest.raises(ConfigError, match="full_body"):
        NetworkSpec(inputs=5, full_body=True)


def test_training_forks_the_complete_readings_body_and_model_pt_keeps_it(tmp_path):
    """
    A masked net forks its complete-readings body at ``full_body_from`` and model.pt reloads both bodies.

    The estimator answers complete readings with the copy (it differs from the masked body after training on its own)
    and partial ones with the masked body; ``full_body_from`` 1 trains one body only.
    """
    scene = five_beacon_scene(tmp_path)
    train_localizer(scene, tiny_config(200, full_body_from=0.5), out_dir=tmp_path)
    estimator = build_estimator("net", scene)
    net = estimator.trained.network
    assert net.spec.full_body and bool(net.full_body_ready)
    points, rss = heldout_set(scene, 500, 4)
    full = estimator.estimate(rss).position
    net.eval()
    with torch.no_grad():
        x = net.standardize(torch.as_tensor(rss, dtype=torch.float32))
        through_masked = net._through(net.body, torch.cat([x, torch.ones_like(x)], 1)).double().numpy()
        through_copy = net._through(net.full_body, x).double().numpy()
    np.testing.assert_allclose(full, through_copy, atol=1e-5)
    assert np.abs(through_masked - through_copy).max() > 1e-3
    mask = np.ones(rss.shape, bool)
    mask[:, 0] = False
    partial = estimator.estimate(np.where(mask, rss, np.nan), mask).position
    assert rmse(points, partial) < 0.8 * centroid_rmse(points)

    single = tmp_path / "single"
    train_localizer(scene, tiny_config(50, full_body_from=1.0), out_dir=single)
    one = build_estimator("net", scene, model_path=str(single / "model.pt")).trained.network
    assert one.spec.masked and not one.spec.full_body and not hasattr(one, "full_body")
