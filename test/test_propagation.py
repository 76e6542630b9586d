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
Propagation models against hand-derived values and their own statistics; profile files and their errors.

Statistical checks use many independent draws with tolerances of several standard errors derived from the sample
size, so they fail for a wrong model (bias of a few per cent) and essentially never by chance.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import yaml

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import floorplan_from_dict
from beacon_sim.geometry import PathFeatures, path_features
from beacon_sim.propagation import BeaconTensors, InterferenceModel, LogDistanceModel, load_profile
from beacon_sim.resources import shipped
from beacon_sim.scene import find_profile

P0, ZETA, BETA, NOISE = 6.25e-4, 2.0, math.exp(-1.0), 1e-4


def features(distance, walls=0.0, wall_loss=None, rows: int = 1) -> PathFeatures:
    """`rows` identical receivers seeing L beacons at the given distances / wall counts (float64)."""
    d = torch.as_tensor(distance, dtype=torch.float64).reshape(1, -1).expand(rows, -1)
    w = torch.as_tensor(walls, dtype=torch.float64).expand_as(d)
    loss = w if wall_loss is None else torch.as_tensor(wall_loss, dtype=torch.float64).expand_as(d)
    return PathFeatures(d.contiguous(), w.contiguous(), loss.contiguous())


def beacons(channels_of: list[int], n_channels: int, tx_db=None, requires_grad=False) -> BeaconTensors:
    n = len(channels_of)
    assign = torch.zeros(n, n_channels, dtype=torch.float64)
    assign[torch.arange(n), torch.as_tensor(channels_of)] = 1.0
    assign.requires_grad_(requires_grad)
    tx = torch.zeros(n, dtype=torch.float64) if tx_db is None else torch.as_tensor(tx_db, dtype=torch.float64)
    return BeaconTensors(torch.zeros(n, 2, dtype=torch.float64), assign, tx)


def paper_model(**kw) -> InterferenceModel:
    return InterferenceModel(**{"channels": 2, "p0": P0, "zeta": ZETA, "beta": BETA, "noise_var": NOISE, **kw})


# ---- interference model (Schaff et al. eq. 3-4) ----------------------------------------------------------------------
def test_single_beacon_power_through_walls_of_a_real_plan():
    # a beacon at (1, 1) and receivers 0.2 away: in the open, and behind one and two walls
    plan = floorplan_from_dict({"extent": {"width": 2, "height": 2}, "candidates": {"points": [[1, 1]]},
                                "walls": [[0, 1.05, 2, 1.05], {"segment": [0, 1.1, 2, 1.1], "attenuation": 1.0}]},
                               "plan.yaml")
    pts = np.array([[1.2, 1.0], [1.0, 1.08], [1.0, 1.2]])
    feats = path_features(plan, pts, plan.candidates, dtype=torch.float64)
    assert feats.walls[:, 0].tolist() == [0, 1, 2]
    model = paper_model()
    b = beacons([1], 2)
    power = model.received_power(feats, b)[:, 0]
    expected = [P0 * 0.2 ** -ZETA, P0 * 0.08 ** -ZETA * BETA, P0 * 0.2 ** -ZETA * BETA ** 2]
    np.testing.assert_allclose(power.numpy(), expected, rtol=1e-12)
    mean = model.mean(feats, b)
    np.testing.assert_allclose(mean[:, 1].numpy(), np.array(expected) + 2 * NOISE, rtol=1e-12)
    np.testing.assert_allclose(mean[:, 0].numpy(), 2 * NOISE)  # the empty channel holds noise only


def test_weighted_wall_loss_and_tx_power():
    model = paper_model()
    feats = features([0.5], walls=[1.0], wall_loss=[2.5])  # one concrete wall worth 2.5 standard walls
    power = model.received_power(feats, beacons([0], 2, tx_db=[3.0]))
    assert power.item() == pytest.approx(P0 * 10 ** 0.3 * 0.5 ** -ZETA * BETA ** 2.5, rel=1e-12)


def test_r_min_floor_and_length_scale():
    model = paper_model(r_min=0.01)
    b = beacons([0], 2)
    at_zero = model.received_power(features([0.0]), b).item()
    assert at_zero == pytest.approx(P0 * 0.01 ** -ZETA, rel=1e-12)
    assert model.received_power(features([0.005]), b).item() == at_zero
    metric = paper_model(length_scale=30.0)
    assert metric.received_power(features([6.0]), b).item() == pytest.approx(
        model.received_power(features([0.2]), b).item(), rel=1e-12)


def test_two_beacons_on_one_channel_add_powers_analytically_and_by_monte_carlo():
    model = paper_model()
    n = 200_000
    feats = features([0.1, 0.1], rows=n)  # two equal beacons on channel 0, nothing on channel 1
    b = beacons([0, 0], 2)
    p = P0 * 0.1 ** -ZETA  # 0.0625 each
    mean, var = model.moments(feats, b)
    assert mean[0, 0].item() == pytest.approx(2 * p + 2 * NOISE, rel=1e-12)
    assert model.mean(feats, b)[0, 0].item() == pytest.approx(2 * p + 2 * NOISE, rel=1e-12)
    m = 2 * p + 2 * NOISE
    assert var[0, 0].item() == pytest.approx(m * m - 2 * p * p, rel=1e-12)
    s = model.sample(feats, b, torch.Generator().manual_seed(0), clip=False)
    assert s.shape == (n, 2) and (s >= 0).all()
    se = math.sqrt(var[0, 0].item() / n)
    assert abs(s[:, 0].mean().item() - m) < 5 * se  # se is 0.4 % of the mean
    assert s[:, 0].var().item() == pytest.approx(var[0, 0].item(), rel=0.01)  # se 0.2 %
    # the empty channel: |e|^2 with e ~ N(0, sigma^2 I2) is exponential with mean 2 sigma^2
    assert abs(s[:, 1].mean().item() - 2 * NOISE) < 5 * 2 * NOISE / math.sqrt(n)


def test_beacons_on_different_channels_do_not_interfere():
    model = paper_model()
    feats = features([0.1, 0.2], rows=50_000)
    s = model.sample(feats, beacons([0, 1], 2), torch.Generator().manual_seed(1), clip=False)
    for c, r in enumerate((0.1, 0.2)):
        m = P0 * r ** -ZETA + 2 * NOISE
        sd = math.sqrt(m * m - (P0 * r ** -ZETA) ** 2)
        assert abs(s[:, c].mean().item() - m) < 5 * sd / math.sqrt(50_000)


def test_clipping_at_tau():
    model = paper_model(clip=0.05)
    feats = features([0.02], rows=1000)  # P = 1.5625, far above tau
    b = beacons([0], 2)
    clipped = model.sample(feats, b, torch.Generator().manual_seed(2))
    raw = model.sample(feats, b, torch.Generator().manual_seed(2), clip=False)
    assert (clipped[:, 0] == 0.05).all() and (raw[:, 0] > 0.05).all()
    assert torch.equal(clipped[:, 1], raw[:, 1])  # the noise-only channel stays below tau
    assert model.mean(feats, b)[0, 0].item() > 1.0  # `mean` is the unclipped expectation


def test_same_seed_same_samples_different_seed_different():
    model = paper_model()
    feats = features([0.1, 0.3, 0.5], rows=100)
    b = beacons([0, 1, 1], 2)
    a = model.sample(feats, b, torch.Generator().manual_seed(5))
    assert torch.equal(a, model.sample(feats, b, torch.Generator().manual_seed(5)))
    assert not torch.equal(a, model.sample(feats, b, torch.Generator().manual_seed(6)))


def test_sampling_from_cached_path_terms_is_sampling_from_features():
    """Trainers cache path_terms for a pool of locations; drawing from them must be the model's own sample."""
    feats = features([0.1, 0.3, 0.5], walls=[0, 1, 2], rows=50)
    tx = [0.0, 3.0, -2.0]
    for model in (paper_model(), LogDistanceModel(sigma_db=4.0, sensitivity_db=-60.0)):
        b = beacons([0, 1, 1], 2, tx_db=tx)
        terms = model.path_terms(feats, b)
        assert terms.shape == (50, 3)
        direct = model.sample(feats, b, torch.Generator().manual_seed(9))
        cached = model.sample_from_terms(terms, b.assignment, torch.Generator().manual_seed(9))
        assert torch.equal(direct, cached)
    # the interference terms are the amplitudes sqrt(P_l), transmit power included
    amp = paper_model().path_terms(features([0.2]), beacons([0], 1, tx_db=[10.0]))
    assert float(amp[0, 0]) == pytest.approx(math.sqrt(P0 * 10.0 / 0.2 ** 2))


def test_a_layout_of_some_sites_reads_its_part_of_one_draw():
    """
    One draw over every site gives each layout of some of them its own sample.

    A layout search scores many layouts on one draw: the readings of beacons at sites S must be those that
    sample_from_terms gives for an assignment with beacons at S only, from the same generator state.
    """
    feats = features([0.1, 0.3, 0.5, 0.7, 0.9], walls=[0, 1, 2, 0, 1], rows=40)
    sites = torch.tensor([3, 0, 4])
    for model in (paper_model(), LogDistanceModel(sigma_db=4.0, sensitivity_db=-60.0)):
        b = beacons([0, 1, 1, 0, 1], 2)
        terms = model.path_terms(feats, b)
        full = torch.zeros((5, 2), dtype=torch.float64)
        full[sites, torch.tensor([1, 0, 1])] = 1.0
        expected = model.sample_from_terms(terms, full, torch.Generator().manual_seed(4))
        draw = model.draw_from_terms(terms, 2, torch.Generator().manual_seed(4))
        got = model.readings_from_draw(draw, full[sites], sites)
        if model.kind == "log_distance":
            expected = expected[:, sites]  # one entry per beacon
        assert got.shape == expected.shape
        assert torch.allclose(got, expected, rtol=1e-6, atol=1e-12)
        assert torch.equal(model.readings_from_draw(draw, full), expected if model.kind == "interference"
                           else model.sample_from_terms(terms, full, torch.Generator().manual_seed(4)))


def test_soft_assignment_is_differentiable():
    model = paper_model()
    feats = features([0.1, 0.3], rows=64)
    b = beacons([0, 1], 2, requires_grad=True)
    soft = BeaconTensors(b.positions, torch.softmax(b.assignment * 3.0, dim=1), b.tx_power_db)
    model.sample(feats, soft, torch.Generator().manual_seed(0), clip=False)[:, 0].sum().backward()
    grad = b.assignment.grad
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
    b.assignment.grad = None
    soft = BeaconTensors(b.positions, torch.softmax(b.assignment * 3.0, dim=1), b.tx_power_db)
    model.mean(feats, soft)[:, 1].sum().backward()
    assert b.assignment.grad.abs().sum() > 0


def test_num_channels():
    b = beacons([0, 1, 1], 4)
    assert paper_model().num_channels(b) == 4
    assert LogDistanceModel().num_channels(b) == 3


# ---- log-distance model ----------------------------------------------------------------------------------------------
def test_log_distance_mean_is_hand_computed():
    model = LogDistanceModel(p_d0_db=37.0, d0=1.0, eta=2.2, wall_loss_db=5.0, sigma_db=6.0)
    feats = features([10.0, 1.0, 0.001], walls=[1.0, 0.0, 0.0], wall_loss=[1.0, 0.0, 0.0])
    mean = model.mean_db(feats, beacons([0, 1, 2], 3, tx_db=[0.0, 4.0, 0.0]))
    # -37 - 22 * log10(10) - 5 = -64; 4 - 37 - 0 = -33; d_min = 0.01: -37 - 22 * log10(0.01) = +7
    np.testing.assert_allclose(mean[0].numpy(), [-64.0, -33.0, 7.0], atol=1e-12)
    d = model.distance_from_rss(torch.tensor([-64.0 + 5.0]), torch.tensor([0.0]))
    assert d.item() == pytest.approx(10.0)


def test_log_distance_samples_have_the_mean_and_variance():
    model = LogDistanceModel(sigma_db=6.0)
    n = 100_000
    feats = features([5.0], rows=n)
    s = model.sample(feats, beacons([0], 1), torch.Generator().manual_seed(3))[:, 0].double()
    mu = model.mean_db(feats, beacons([0], 1))[0, 0].item()
    assert abs(s.mean().item() - mu) < 5 * 6.0 / math.sqrt(n)
    # the sample variance of n Gaussian draws has standard error sigma^2 * sqrt(2 / (n - 1)) (0.45 % here)
    assert abs(s.var().item() - 36.0) < 5 * 36.0 * math.sqrt(2 / (n - 1))


def test_sensitivity_floor():
    model = LogDistanceModel(sigma_db=6.0, sensitivity_db=-70.0)
    n = 100_000
    feats = features([30.0], rows=n)  # mean -37 - 22 log10(30) = -69.5 dBm, just above the floor
    b = beacons([0], 1)
    mu = model.mean_db(feats, b)[0, 0].item()
    assert mu == pytest.approx(-37 - 22 * math.log10(30))
    s = model.sample(feats, b, torch.Generator().manual_seed(4))[:, 0]
    assert s.min().item() == -70.0
    below = 0.5 * math.erfc((mu + 70.0) / (6.0 * math.sqrt(2)))  # P(N(mu, 6^2) < -70)
    frac = (s == -70.0).double().mean().item()
    assert abs(frac - below) < 5 * math.sqrt(below * (1 - below) / n)
    far = features([1e4])  # a mean far below the floor reads as the floor
    assert model.mean(far, b).item() == -70.0 and model.mean_db(far, b).item() < -120


# ---- profiles --------------------------------------------------------------------------------------------------------
def test_every_shipped_profile_loads():
    names = shipped("propagation")
    assert {"nbp_paper", "nbp_4ch", "nbp_16ch", "nbp_metric", "sbl_paper", "log_distance"} <= set(names)
    for name in names:
        profile = find_profile(name)
        assert profile.name == name and profile.summary()["model"] == profile.kind
    paper = find_profile("nbp_paper").model
    assert (paper.channels, paper.p0, paper.zeta, paper.noise_var, paper.clip) == (8, 6.25e-4, 2.0, 1e-4, 1.0)
    assert paper.beta == pytest.approx(math.exp(-1))
    assert find_profile("nbp_16ch").model.channels == 16 and find_profile("nbp_metric").model.length_scale == 30.0
    assert find_profile("log_distance").model.sensitivity_db == -95.0


@pytest.mark.parametrize("change, field, words", [
    ({"model": "ray_tracing"}, "model", "must be one of interference, log_distance"),
    ({"model": None}, "model", "missing"),
    ({"beta": 1.5}, "beta", "<= 1"),
    ({"beta": 0.0}, "beta", "> 0"),
    ({"noise_var": -1e-4}, "noise_var", ">= 0"),
    ({"channels": 0}, "channels", ">= 1"),
    ({"channels": 2.5}, "channels", "integer"),
    ({"p0": "high"}, "p0", "number"),
    ({"clip": float("nan")}, "clip", "finite"),
    ({"wall_loss_db": 3.0}, None, "unknown field(s) wall_loss_db"),
])
def test_bad_interference_profile(tmp_path, change, field, words):
    data = {"model": "interference", "channels": 8, "p0": 6.25e-4, **change}
    data = {k: v for k, v in data.items() if v is not None}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as err:
        load_profile(path)
    message = str(err.value)
    assert message.startswith(f"{path}: {field + ': ' if field else ''}") and words in message, message
    assert "\n" not in message and err.value.field == field


@pytest.mark.parametrize("change, field, words", [
    ({"tx_power_bounds_db": [5.0, -5.0]}, "tx_power_bounds_db", "above high"),
    ({"tx_power_bounds_db": [1.0]}, "tx_power_bounds_db", "[low, high]"),
    ({"sigma_db": -1.0}, "sigma_db", ">= 0"),
    ({"eta": 0.0}, "eta", "> 0"),
    ({"channels": 4}, None, "unknown field(s) channels"),
])
def test_bad_log_distance_profile(tmp_path, change, field, words):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"model": "log_distance", **change}))
    with pytest.raises(ConfigError) as err:
        load_profile(path)
    assert words in str(err.value) and str(path) in str(err.value) and err.value.field == field


def test_profile_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_profile(tmp_path / "none.yaml")
    (tmp_path / "list.yaml").write_text("- interference\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_profile(tmp_path / "list.yaml")
    with pytest.raises(ConfigError, match="not found"):
        find_profile("no_such_profile")
