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

"""Calibration from a survey: the fit recovers a simulated building's radio; the radio map is used everywhere."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from beacon_localizer.calibration import (CalibrationConfig, calibrate, histogram_survey_dict,
                                          load_survey_observations, save_calibration)
from beacon_localizer.base import build_estimator
from beacon_localizer.knn import Survey, load_survey, save_survey
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_text, dump_yaml
from beacon_sim.geometry import path_features
from beacon_sim.layout import Layout
from beacon_sim.propagation import LogDistanceModel, Profile, load_profile
from beacon_sim.radio_map import RadioMap, load_radio_map, save_radio_map
from beacon_sim.scene import Scene, find_floorplan

from test_cli import assert_one_line_error, run_main

TRUE = dict(p_d0_db=40.0, eta=2.4, wall_loss_db=4.0, sigma_db=3.0)
OFFSETS = np.array([2.0, -3.0, 0.5, -1.0, 3.0, -1.5])


@pytest.fixture(scope="module")
def office():
    return find_floorplan("office")


def site_layout(ids=True) -> Layout:
    positions = np.array([[3.0, 4.0], [15.0, 4.0], [27.0, 4.0], [4.0, 16.0], [16.0, 16.0], [26.0, 15.0]])
    return Layout(positions, np.zeros(6, dtype=int), np.zeros(6), 1, propagation="log_distance",
                  ids=tuple(f"tag-{i}" for i in range(6)) if ids else (),
                  heights=np.array([2.5, 2.5, 1.0, 2.5, 1.0, 2.5]))


def simulate_survey(plan, layout, *, points=150, samples=40, bump=None, seed=0):
    """Read of the TRUE model (offsets per beacon, optional smooth +bump dB near a point for beacon 0)."""
    rng = np.random.default_rng(seed)
    pts = plan.sample_free(points, rng)
    model = LogDistanceModel(**TRUE, receiver_z=1.2)
    truth = Layout(layout.positions, layout.channel, OFFSETS, 1, ids=layout.ids, heights=layout.heights)
    mu = model.mean_db(path_features(plan, pts, layout.positions, dtype=torch.float64),
                       truth.tensors(dtype=torch.float64)).numpy()
    if bump is not None:
        centre, height = bump
        mu[:, 0] += height * np.exp(-np.sum((pts - centre) ** 2, 1) / (2 * 3.0 ** 2))
    rss = mu[:, None, :] + rng.normal(0, TRUE["sigma_db"], (points, samples, layout.count))
    return pts, np.round(rss)


def histogram_file(tmp_path, pts, rss, layout, z=1.2) -> Path:
    bins = np.arange(-120.0, -9.0)
    hist = np.stack([np.stack([np.histogram(rss[i, :, k], bins=np.append(bins, 1.0) - 0.5)[0] / rss.shape[1]
                               for k in range(layout.count)]) for i in range(len(pts))])
    path = tmp_path / "survey.yaml"
    atomic_write_text(path, dump_yaml(histogram_survey_dict(pts, list(layout.beacon_ids), bins, hist,
                                                            np.full(len(pts), z))))
    return path


def test_parameters_of_a_simulated_survey_are_recovered(office, tmp_path):
    layout = site_layout()
    pts, rss = simulate_survey(office, layout)
    survey = load_survey_observations(histogram_file(tmp_path, pts, rss, layout), layout)
    cal = calibrate(office, layout, load_profile_named("log_distance"), survey,
                    CalibrationConfig(residual_maps=False))
    m = cal.profile.model
    # Tolerances: 150 points x 40 readings x 6 beacons; the estimators' spread on such surveys is ~1/3 of these.
    assert m.eta == pytest.approx(TRUE["eta"], abs=0.08)
    assert m.wall_loss_db == pytest.approx(TRUE["wall_loss_db"], abs=0.5)
    assert cal.sigma_parametric_db == pytest.approx(TRUE["sigma_db"], abs=0.15)  # readings rounded to 1 dB
    reference = np.array([b.reference_db for b in cal.beacons])
    assert reference == pytest.approx(OFFSETS - TRUE["p_d0_db"], abs=0.7)
    assert m.receiver_z == pytest.approx(1.2)
    assert m.sensitivity_db <= rss.min()
    # The fitted model's means are the true ones (offsets go into the radio map, p_d0 is their mean).
    assert m.p_d0_db - cal.radio_map.offset_db.mean() == pytest.approx(TRUE["p_d0_db"], abs=0.5)


def test_per_beacon_eta(office, tmp_path):
    layout = site_layout()
    pts, rss = simulate_survey(office, layout, samples=20)
    survey = load_survey_observations(histogram_file(tmp_path, pts, rss, layout), layout)
    cal = calibrate(office, layout, load_profile_named("log_distance"), survey,
                    CalibrationConfig(per_beacon_eta=True, residual_maps=False))
    assert [b.eta for b in cal.beacons] == pytest.approx([TRUE["eta"]] * 6, abs=0.2)


def test_residual_map_finds_a_systematic_bump(office, tmp_path):
    layout = site_layout()
    centre = np.array([9.0, 5.0])
    pts, rss = simulate_survey(office, layout, points=200, samples=10, bump=(centre, 8.0), seed=1)
    survey = load_survey_observations(histogram_file(tmp_path, pts, rss, layout), layout)
    cal = calibrate(office, layout, load_profile_named("log_distance"), survey, CalibrationConfig(map_step=0.5))
    rm = cal.radio_map

    def at(xy, b):
        return float(rm.interpolate(torch.tensor(np.array([xy], dtype=float)), np.array([b]),
                                    torch.zeros(1, dtype=torch.float64)))
    bump0 = at(centre, 0)
    # The parametric part absorbs the bump's mean, so compare the bump against the map far from it.
    assert bump0 - at([27.0, 17.0], 0) > 5.0
    assert abs(at(centre, 3)) < 2.0  # beacons without a bump get a flat map
    before, after = cal.beacons[0].rms_before_db, cal.beacons[0].rms_after_db
    assert after < 0.6 * before  # leave-one-out: the map predicts unsurveyed points


def test_calibrated_profile_round_trips_and_drives_every_consumer(office, tmp_path):
    layout = site_layout()
    pts, rss = simulate_survey(office, layout, samples=10, bump=(np.array([9.0, 5.0]), 8.0), seed=2)
    survey = load_survey_observations(histogram_file(tmp_path, pts, rss, layout), layout)
    cal = calibrate(office, layout, load_profile_named("log_distance"), survey, CalibrationConfig(map_step=0.5))
    paths = save_calibration(cal, tmp_path / "site.yaml")
    loaded = load_profile(paths["profile"])
    assert isinstance(loaded.model.radio_map, RadioMap)
    assert loaded.model.radio_map.ids == layout.beacon_ids
    scene = Scene(office, loaded, layout)
    fitted = Scene(office, cal.profile, layout)
    assert scene.mean_rss(pts[:20]) == pytest.approx(fitted.mean_rss(pts[:20]), abs=1e-3)
    # The map changes the mean: without it (plain profile, same numbers) beacon 0 differs near the bump.
    plain = Scene(office, Profile("plain", LogDistanceModel(
        **{k: getattr(loaded.model, k) for k in ("p_d0_db", "eta", "wall_loss_db", "sigma_db", "receiver_z")})),
        layout)
    near = np.array([[9.0, 5.0]])
    assert abs(scene.mean_rss(near)[0, 0] - plain.mean_rss(near)[0, 0]) > 2.0
    # Estimators on the calibrated scene: a noise-free reading of the calibrated model is localized where it is.
    truth = np.array([[9.5, 5.5], [20.0, 15.0]])
    reading = scene.mean_rss(truth)
    for method in ("bayes", "lse", "sbl"):
        est = build_estimator(method, scene).estimate(reading)
        err = np.linalg.norm(est.position - truth, axis=1)
        assert (err < (1.0 if method != "sbl" else 3.0)).all(), (method, err)


def test_fingerprint_survey_and_unknown_columns(office, tmp_path):
    layout = site_layout()
    pts, rss = simulate_survey(office, layout, samples=1)
    rows = rss[:, 0, :].copy()
    rows[0, 2] = np.nan  # not heard there
    path = tmp_path / "fp.yaml"
    atomic_write_text(path, dump_yaml({"format": "beacon_localization/survey", "points": pts.tolist(),
                                       "beacons": [*layout.beacon_ids[:5], "stranger"],
                                       "rss": [[None if math.isnan(v) else float(v) for v in r] for r in rows]}))
    obs = load_survey_observations(path, layout)
    assert obs.beacons == 6 and 5 not in set(obs.beacon.tolist())  # the stranger column is not a layout beacon
    assert len(obs.value) == len(pts) * 5 - 1
    npz = tmp_path / "fp.npz"
    save_survey(npz, Survey(pts, rss[:, 0, :]))
    assert len(load_survey_observations(npz, layout).value) == len(pts) * 6


@pytest.mark.parametrize("data, field", [
    ({"format": "beacon_localization/survey_histogram", "points": [[1, 1]], "beacons": ["x"], "bins": [-50],
      "histograms": [[[1.0]]]}, "beacons"),
    ({"format": "beacon_localization/survey_histogram", "points": [[1, 1]], "beacons": ["tag-0"], "bins": [-50],
      "histograms": [[[1.5]]]}, "histograms"),
    ({"format": "beacon_localization/survey", "points": [[1, 1]]}, "rss"),
    ({"format": "beacon_localization/survey", "points": [[1, 1]], "rss": [[-50, -60]]}, None),
])
def test_bad_surveys_name_the_field(tmp_path, data, field):
    path = tmp_path / "bad.yaml"
    atomic_write_text(path, dump_yaml(data))
    with pytest.raises(ConfigError) as info:
        load_survey_observations(path, site_layout())
    assert str(path) in str(info.value)
    if field:
        assert field in str(info.value)


def test_radio_map_bilinear_and_bad_files(tmp_path):
    rm = RadioMap(("a", "b"), np.array([1.0, -1.0]), np.array([np.nan, 2.0]), np.array([0.0, 0.0]), 2.0,
                  np.array([[[0.0, 4.0], [8.0, 12.0]], [[1.0, 1.0], [1.0, 1.0]]]))
    like = torch.zeros(1, dtype=torch.float64)
    pts = torch.tensor([[1.0, 1.0], [0.0, 2.0], [-5.0, 0.0], [2.0, 0.0]], dtype=torch.float64)
    # Cell centres at 0 and 2: (1, 1) is the mean of the four corners, (0, 2) a corner, (-5, 0) clamps to the edge.
    assert rm.interpolate(pts, np.array([0]), like)[:, 0].tolist() == pytest.approx([6.0, 4.0, 0.0, 8.0])
    offset, eta, residual = rm.terms(("b", "zzz", "a"), pts, like)
    assert offset.tolist() == [-1.0, 0.0, 1.0]
    assert torch.isnan(eta[1]) and eta[0] == 2.0
    assert residual[:, 1].abs().max() == 0  # an unknown beacon: no correction
    save_radio_map(tmp_path / "ok.npz", rm)
    assert load_radio_map(tmp_path / "ok.npz").ids == ("a", "b")
    np.savez(tmp_path / "short.npz", ids=np.array(["a"]), offset_db=np.zeros(1))
    with pytest.raises(ConfigError, match="eta"):
        load_radio_map(tmp_path / "short.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="junk.npz"):
        load_radio_map(tmp_path / "junk.npz")
    np.savez(tmp_path / "pickled.npz", ids=np.array([{"x": 1}], dtype=object), offset_db=np.zeros(1),
             eta=np.zeros(1), origin=np.zeros(2), step=np.array(1.0), residual_db=np.zeros((1, 1, 1)))
    with pytest.raises(ConfigError):
        load_radio_map(tmp_path / "pickled.npz")


def test_cli_calibrate_evaluate_and_plan_on_it(office, tmp_path, capsys):
    layout = site_layout()
    layout_path = tmp_path / "layout.yaml"
    Layout(layout.positions, layout.channel, layout.tx_power_db, 1, floorplan="office", propagation="log_distance",
           ids=layout.ids, heights=layout.heights).save(layout_path)
    pts, rss = simulate_survey(office, layout, samples=10)
    survey = histogram_file(tmp_path, pts, rss, layout)
    out = tmp_path / "site.yaml"
    code, text, err = run_main(capsys, "calibrate", "--layout", layout_path, "--survey", survey, "--out", out,
                               "--map-step", "1.0")
    assert code == 0, err
    assert "RMS before" in text and "tag-5" in text
    assert out.is_file() and out.with_suffix(".npz").is_file() and (tmp_path / "site_residuals.png").is_file()
    code, text, err = run_main(capsys, "evaluate", "--layout", layout_path, "--propagation", out, "--method",
                               "bayes", "--locations", "40", "--samples", "2", "--json")
    assert code == 0, err
    code, text, err = run_main(capsys, "plan", "--method", "grid", "--floorplan", "office", "--propagation", out,
                               "--beacons", "6", "--out", tmp_path / "plan")
    assert code == 0, err
    # Bad input: one line, exit 2.
    code, _, err = run_main(capsys, "calibrate", "--layout", layout_path, "--survey", tmp_path / "none.yaml",
                            "--out", out)
    assert_one_line_error(code, err, "none.yaml")
    code, _, err = run_main(capsys, "calibrate", "--layout", layout_path, "--survey", survey, "--out",
                            tmp_path / "site.txt")
    assert_one_line_error(code, err, "--out")
    code, _, err = run_main(capsys, "calibrate", "--layout", layout_path, "--survey", survey, "--out", out,
                            "--propagation", "nbp_paper")
    assert_one_line_error(code, err, "nbp_paper")
    out.with_suffix(".npz").write_bytes(b"garbage")
    code, _, err = run_main(capsys, "info", out)
    assert_one_line_error(code, err, "site.npz")


def load_profile_named(name: str) -> Profile:
    from beacon_sim.scene import find_profile
    return find_profile(name)


def test_calibrate_from_a_recorded_walk_with_ground_truth(office, tmp_path, capsys):
    """A bag (CSV -> import-readings) of a simulated walk: each reading at its interpolated true position."""
    layout = site_layout()
    layout_path = tmp_path / "layout.yaml"
    Layout(layout.positions, layout.channel, layout.tx_power_db, 1, floorplan="office", propagation="log_distance",
           ids=layout.ids, heights=layout.heights).save(layout_path)
    rng = np.random.default_rng(3)
    pts = office.sample_free(400, rng)
    truth = Layout(layout.positions, layout.channel, OFFSETS, 1, ids=layout.ids, heights=layout.heights)
    model = LogDistanceModel(**TRUE, receiver_z=1.2)
    mu = model.mean_db(path_features(office, pts, layout.positions, dtype=torch.float64),
                       truth.tensors(dtype=torch.float64)).numpy()
    rows = ["stamp,beacon,rssi,x,y"]
    for i, p in enumerate(pts):  # the receiver stands at each point for one scan of all six beacons
        for k, bid in enumerate(layout.beacon_ids):
            value = round(float(mu[i, k] + rng.normal(0, TRUE["sigma_db"])))
            rows.append(f"{i + 0.001 * k:.3f},{bid},{value},{p[0]:.4f},{p[1]:.4f}")
    csv_path = tmp_path / "walk.csv"
    csv_path.write_text("\n".join(rows) + "\n")
    code, _, err = run_main(capsys, "import-readings", csv_path, "--layout", layout_path, "--out", tmp_path / "bag")
    assert code == 0, err
    out = tmp_path / "fromwalk.yaml"
    code, text, err = run_main(capsys, "calibrate", "--layout", layout_path, "--bag", tmp_path / "bag", "--out", out,
                               "--receiver-z", "1.2", "--json")
    assert code == 0, err
    import json
    fit = json.loads(text)
    assert fit["rms_after_db"] <= fit["rms_before_db"] + 0.05  # no systematic residual here: the maps stay flat
    assert fit["eta"] == pytest.approx(TRUE["eta"], abs=0.15)
    assert fit["wall_loss_db"] == pytest.approx(TRUE["wall_loss_db"], abs=0.8)
    assert fit["sigma_parametric_db"] == pytest.approx(TRUE["sigma_db"], abs=0.3)
    from beacon_localizer.calibration import bag_observations
    obs = bag_observations(tmp_path / "bag", layout)
    assert len(obs.value) == 400 * 6 and len(obs.points) < 400  # pooled into 0.5 m cells (points in one share)
    code, _, err = run_main(capsys, "calibrate", "--layout", layout_path, "--bag", tmp_path / "nobag", "--out", out)
    assert_one_line_error(code, err, "nobag")


def test_knn_and_calibration_read_a_histogram_survey_alike(office, tmp_path):
    """
    Knn and calibration read a histogram survey alike.

    One reader of the histogram format: knn's fingerprint means are calibration's per-point means where a
    beacon was heard, the lowest bin where it never was; a bad file is refused by both with the same field.
    """
    layout = site_layout()
    pts, rss = simulate_survey(office, layout, samples=6)
    rss[0, :, 2] = -200.0  # beacon 2 never heard at point 0 (outside every bin)
    path = histogram_file(tmp_path, pts, rss, layout)
    observed = load_survey_observations(path, layout)
    mean, weight = observed.point_means()
    fingerprints = load_survey(path).in_layout_order(layout.beacon_ids)
    heard = weight > 0
    assert not heard[0, 2] and heard.sum() > 0.9 * heard.size
    np.testing.assert_allclose(fingerprints.rss[heard], mean[heard])
    in_bins = (rss >= -120.5) & (rss < -9.5)  # the readings the histograms' bins hold
    by_hand = [rss[i, :, k][in_bins[i, :, k]].mean() for i, k in zip(*np.nonzero(heard))]
    np.testing.assert_allclose(mean[heard], by_hand, rtol=1e-5)  # shares are written with 6 digits
    assert fingerprints.rss[0, 2] == -120.0  # the lowest bin
    data = yaml.safe_load(path.read_text())
    data["histograms"][0][0] = [1.5] + data["histograms"][0][0][1:]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    for read in (lambda: load_survey(bad), lambda: load_survey_observations(bad, layout)):
        with pytest.raises(ConfigError, match="histograms"):
            read()
