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
Tests of the Monte Carlo evaluation and ``beacon evaluate``.

Monte Carlo evaluation (beacon_localizer.evaluation) and ``beacon evaluate``: metric formulas against hand-made
errors, exact localization on noise-free data, seeds, Ctrl-C and one-line errors.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from beacon_cli.main import main
from beacon_localizer import base
from beacon_localizer.base import Estimate, Estimator, build_estimator
from beacon_localizer.evaluation import Evaluation, estimator_options, evaluate, test_locations as draw_locations
from beacon_planner.handcrafted import regular_grid, snap_to_candidates
from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout
from beacon_sim.scene import load_scene

from localizer_toys import single_torch_thread  # noqa: F401 - autouse fixture

pytestmark = pytest.mark.timeout(60)
BEACON = Path(sys.executable).parent / "beacon"
KEYS = {"rmse", "worst_rmse", "failure_rate", "beacons", "latency_ms"}


@pytest.fixture(scope="module")
def square(tmp_path_factory) -> Path:
    """16 beacons on a 4 x 4 lattice in the open 40 m square, with a noise-free and a 2 dB log-distance profile."""
    folder = tmp_path_factory.mktemp("square")
    for name, sigma in (("quiet", 0.0), ("noisy", 2.0)):
        (folder / f"{name}.yaml").write_text(yaml.safe_dump(
            {"model": "log_distance", "name": name, "sigma_db": sigma, "eta": 2.0, "wall_loss_db": 5.0}))
    scene = load_scene("square40", folder / "quiet.yaml")
    sites = scene.plan.candidates[snap_to_candidates(regular_grid(scene.plan, 16), scene.plan.candidates)]
    Layout(sites, np.zeros(16, int), np.zeros(16), 1, floorplan="square40",
           propagation="quiet.yaml").save(folder / "layout.yaml")
    Layout(sites, np.arange(16) % 8, np.zeros(16), 8, floorplan="square40",
           propagation="nbp_metric").save(folder / "layout8.yaml")  # an interference layout
    return folder


def run_main(capsys, *args) -> tuple[int, str, str]:
    code = main(["evaluate", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(code: int, err: str, *needles: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], lines[0]


class FixedEstimator(Estimator):
    """Always answers ``point`` with covariance ``variance * I``: the errors are known without the estimator."""

    name = "fixed"

    def __init__(self, scene, point=(20.0, 20.0), variance=1.0, interrupt_after: int | None = None):
        super().__init__(scene)
        self.point = np.asarray(point, float)
        self.variance = variance
        self.calls = 0
        self.interrupt_after = interrupt_after

    def estimate(self, rss, mask=None):
        self.calls += 1
        if self.interrupt_after is not None and self.calls == self.interrupt_after:
            os.kill(os.getpid(), signal.SIGINT)  # as a user's Ctrl-C would arrive mid-run
        n = len(rss)
        return Estimate(np.tile(self.point, (n, 1)), np.tile(self.variance * np.eye(2), (n, 1, 1)))


# ---- metric formulas -----------------------------------------------------------------------------------------------
def test_metrics_of_hand_made_errors():
    errors = np.array([[1.0, 3.0], [2.0, 2.0]])
    ev = Evaluation("x", np.zeros((2, 2)), errors, np.array([[True, False], [True, True]]), beacons=5,
                    estimate_seconds=0.002, thresholds=(1.5, 2.5))
    assert ev.rmse == pytest.approx(np.sqrt((1 + 9 + 4 + 4) / 4))
    assert ev.worst_rmse == pytest.approx(np.sqrt((9 + 4) / 2))  # worst of each location, then RMS over locations
    np.testing.assert_allclose(ev.location_rmse, [np.sqrt(5), 2.0])
    assert ev.failure_rate == {1.5: 0.75, 2.5: 0.25}
    d = ev.to_dict()
    assert KEYS <= set(d) and d["failure_rate"] == {"1.5": 0.75, "2.5": 0.25}
    assert d["latency_ms"] == pytest.approx(0.5) and d["coverage95"] == 0.75 and d["beacons"] == 5


def test_constant_estimator_errors_are_distances_to_its_point(square):
    scene = load_scene(None, None, square / "layout.yaml")
    est = FixedEstimator(scene, variance=100.0)
    ev = evaluate(scene, est, 300, samples=3, seed=4, thresholds=(5.0, 15.0))
    truth = draw_locations(scene, 300, 4)
    np.testing.assert_allclose(ev.locations, truth)
    dist = np.linalg.norm(truth - [20.0, 20.0], axis=1)
    np.testing.assert_allclose(ev.errors, np.repeat(dist[:, None], 3, axis=1))
    assert ev.rmse == pytest.approx(np.sqrt(np.mean(dist ** 2)))
    assert ev.worst_rmse == pytest.approx(ev.rmse)  # every sample of a location has the same error
    assert ev.failure_rate[5.0] == pytest.approx(np.mean(dist > 5.0))
    # 95 % ellipse of variance 100: radius sqrt(100 * 5.991) = 24.5 m
    assert np.mean(ev.inside95) == pytest.approx(np.mean(dist ** 2 <= 100 * 5.991), abs=1e-12)
    assert ev.complete and ev.beacons == 16 and ev.latency_ms > 0


# ---- real estimators -----------------------------------------------------------------------------------------------
def test_lse_is_exact_on_noise_free_open_floor(square):
    """
    Lse is exact on a noise-free open floor.

    Noise-free log-distance in open space: every reading inverts to the exact distance, so multilateration is
    exact up to rounding (the Gauss-Newton refinement converges to the true point).
    """
    scene = load_scene(None, None, square / "layout.yaml")
    ev = evaluate(scene, build_estimator("lse", scene), 100, samples=2, seed=1)
    assert ev.rmse < 1e-6 and ev.worst_rmse < 1e-6
    assert all(v == 0.0 for v in ev.failure_rate.values())


def test_cli_json_keys_plausible_rmse_and_seeds(square, capsys):
    args = ["--layout", square / "layout.yaml", "--propagation", square / "noisy.yaml", "--method", "bayes",
            "--locations", 150, "--samples", 4, "--json", "--quiet"]
    code, out, _ = run_main(capsys, *args, "--seed", 3)
    assert code == 0
    first = json.loads(out)
    assert KEYS <= set(first) and first["beacons"] == 16 and first["locations"] == 150 and first["samples"] == 4
    assert set(first["failure_rate"]) == {"0.1", "0.2", "0.5"}
    rates = [first["failure_rate"][k] for k in ("0.1", "0.2", "0.5")]
    assert rates == sorted(rates, reverse=True)
    # 2 dB on 16 beacons within ~15 m: metre-level errors, far below the 16.3 m of always guessing the centre
    # (sqrt((40^2 + 40^2) / 12)), and not zero.
    assert 0.05 < first["rmse"] < 3.0
    assert first["worst_rmse"] >= first["rmse"]
    assert first["latency_ms"] > 0 and 0.8 <= first["coverage95"] <= 1.0

    code, out, _ = run_main(capsys, *args, "--seed", 3)
    assert json.loads(out)["rmse"] == first["rmse"] and json.loads(out)["worst_rmse"] == first["worst_rmse"]
    code, out, _ = run_main(capsys, *args, "--seed", 4)
    assert json.loads(out)["rmse"] != first["rmse"]


def test_cli_table_and_custom_thresholds_via_the_console_script(square):
    proc = subprocess.run([str(BEACON), "evaluate", "--layout", str(square / "layout.yaml"), "--method", "sbl",
                           "--locations", "50", "--samples", "2", "--thresholds", "1", "3"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "16 beacons, 50 locations x 2 samples" in proc.stdout
    assert "failure > 1" in proc.stdout and "failure > 3" in proc.stdout and "worst_rmse" in proc.stdout


def test_ctrl_c_reports_the_locations_done(square, monkeypatch, capsys):
    monkeypatch.setitem(base.ESTIMATORS, "fixed", lambda scene, **kw: FixedEstimator(scene, interrupt_after=2))
    monkeypatch.setattr("beacon_localizer.evaluation.CHUNK_ESTIMATES", 100)
    code, out, err = run_main(capsys, "--layout", square / "layout.yaml", "--method", "fixed", "--locations", 500,
                              "--samples", 1, "--json", "--quiet")
    assert code == 0 and "Traceback" not in err
    report = json.loads(out)
    assert report["complete"] is False and report["locations"] == 200  # the chunk in progress still finished


def test_cancelled_before_the_first_batch_is_an_error(square, monkeypatch, capsys):
    monkeypatch.setitem(base.ESTIMATORS, "fixed", lambda scene, **kw: FixedEstimator(scene))
    monkeypatch.setattr("beacon_cli.common.ProgressBar.cancelled", lambda self: True)
    code, _, err = run_main(capsys, "--layout", square / "layout.yaml", "--method", "fixed", "--locations", 10,
                            "--quiet")
    one_line_error(code, err, "nothing to report")


# ---- bad input ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout, extra, needles", [
    ("layout", ["--method", "sbl", "--k", "3"], ["--k", "applies to method knn, not sbl"]),
    ("layout8", ["--method", "lse"], ["lse localizer needs a log_distance profile"]),
    ("layout", ["--method", "lse", "--propagation", "nbp_metric"], ["layout has 1 channels, profile nbp_metric"]),
    ("layout", ["--method", "net"], ["net localizer needs a trained model"]),
    ("layout", ["--method", "bayes", "--device", "potato"], ["device", "potato"]),
])
def test_bad_input_is_one_line_exit_2(square, capsys, layout, extra, needles):
    code, _, err = run_main(capsys, "--layout", square / f"{layout}.yaml", *extra, "--locations", 5, "--quiet")
    one_line_error(code, err, *needles)


def test_bad_files_and_numbers(square, tmp_path, capsys):
    code, _, err = run_main(capsys, "--layout", tmp_path / "missing.yaml", "--method", "sbl")
    one_line_error(code, err, "missing.yaml")
    (tmp_path / "bad.yaml").write_text("channels: 1\nbeacons: [{x: 1, y: oops}]\nfloorplan: square40\n")
    code, _, err = run_main(capsys, "--layout", tmp_path / "bad.yaml", "--method", "sbl")
    one_line_error(code, err, "bad.yaml", "beacons[0].y")
    for bad in (["--thresholds", "-1"], ["--samples", "0"], ["--method", "teleport"]):
        with pytest.raises(SystemExit) as exit_:
            main(["evaluate", "--layout", str(square / "layout.yaml"), "--method", "sbl", *bad])
        assert exit_.value.code == 2
    capsys.readouterr()


def test_estimator_options_map_shared_names():
    assert estimator_options("sbl", grid_step=0.5, k=None) == {"resolution": 0.5}
    assert estimator_options("knn", k=3, grid_step=1.0) == {"k": 3, "survey_step": 1.0}
    assert estimator_options("lse", k=3, device="cpu") == {}  # the node: options a method lacks are ignored
    with pytest.raises(ConfigError, match="--model-path: applies to method net, not bayes"):
        estimator_options("bayes", strict=True, model_path="m.pt")
