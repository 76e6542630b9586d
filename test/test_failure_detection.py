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

"""Finding a dead beacon from interference readings alone: the evidence of each single failure, and its CUSUM."""
import numpy as np
import pytest
import torch

from beacon_localizer.bayes import MeasurementModel
from beacon_localizer.evaluation import evaluate_detection, scene_without, test_locations
from beacon_localizer.failure_detection import DetectorConfig, FailureDetector
from beacon_localizer.grids import position_grid
from beacon_localizer.pipeline import EstimatorConfig, build_pipeline, check_config
from beacon_localizer.stream import Incoming, StreamLocalizer
from beacon_sim.errors import ConfigError
from beacon_sim.scene import load_scene
from beacon_sim.simulator import FieldSimulator, ReceptionConfig
from beacon_sim.trajectory import TrajectoryConfig, plan_trajectory
from localizer_toys import interference_scene, log_distance_scene, single_torch_thread  # noqa: F401

STEP = 0.4  # metres: 625 cells on the 10 m room


def evidence(scene, rss: np.ndarray, step: float) -> np.ndarray:
    """Return log sum_p p(s | p) over the grid's cells, from the whole layout's own tables (no per-channel shortcut)."""
    grid = position_grid(scene.plan, step)
    model = MeasurementModel(scene.model, scene.beacons.to(dtype=torch.float64))
    ll = model.log_likelihood(rss, model.tables(scene.features(grid.points)))
    return torch.logsumexp(ll, 1).numpy()


def test_log_factors_are_the_evidence_of_the_layout_without_each_beacon_against_the_whole_one():
    scene = interference_scene()  # 8 beacons, two on each of 4 channels
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    rss = scene.sample_rss(test_locations(scene, 12, 4), torch.Generator().manual_seed(4))
    factors = detector.log_factors(rss)
    assert factors.shape == (12, 8)
    whole = evidence(scene, rss, STEP)
    for j in (0, 5):  # the survivors' evidence computed from their own layout's tables, every channel
        expected = evidence(scene_without(scene, [j]), rss, STEP) - whole
        np.testing.assert_allclose(factors[:, j], expected, rtol=1e-9, atol=1e-6)


def test_a_channels_only_beacon_dead_leaves_its_channel_to_the_noise():
    scene = interference_scene(shared=False)  # one beacon per channel: without it the channel measures noise alone
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    rss = scene_without(scene, [2]).sample_rss(test_locations(scene, 20, 1), torch.Generator().manual_seed(1))
    factors = detector.log_factors(rss)
    # Noise where beacon 2's signal should be: most readings favour its death, those near it decisively.
    assert np.mean(factors[:, 2] > 0) >= 0.8 and np.median(factors[:, 2]) > 5.0, factors[:, 2]
    assert np.all(np.delete(factors, 2, axis=1).mean(0) < 0)  # and no other beacon's
    assert detector.update(rss) == 2


def test_every_single_failure_is_found_in_a_few_readings_and_an_intact_stream_raises_no_alarm():
    scene = interference_scene()
    result = evaluate_detection(scene, readings=300, seed=3, intact_readings=1200,
                                config=DetectorConfig(grid_step=STEP))
    summary = result.to_dict()
    assert result.final == list(range(8)) and summary["detected"] == 1.0, result.final
    # Some beacons share their channel with a stronger one: their absence shows in fewer places (~150 readings).
    assert summary["never"] == 0 and summary["delay_median"] <= 80 and summary["delay_max"] <= 250, result.delays
    assert summary["wrong_readings"] == 0 and result.false_alarms == 0, summary


def test_a_verdict_holds_away_from_the_beacon_and_clears_once_it_transmits_again():
    scene = interference_scene()
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    generator = torch.Generator().manual_seed(6)
    dead = scene_without(scene, [1]).sample_rss(test_locations(scene, 150, 6), generator)
    assert detector.update(dead) == 1
    held = detector.scores[1]
    assert held <= detector.config.cap_factor * detector.config.threshold
    alive = scene.sample_rss(test_locations(scene, 400, 7), generator)
    verdicts = [detector.update(alive[i:i + 1]) for i in range(len(alive))]
    assert verdicts[-1] is None and detector.scores[1] < held
    cleared = verdicts.index(None)
    assert all(v is None for v in verdicts[cleared:]), verdicts  # no flicker once cleared
    assert all(v in (1, None) for v in verdicts)


def test_log_distance_layouts_and_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="log-distance readings name their beacons"):
        FailureDetector(log_distance_scene())
    with pytest.raises(ConfigError, match="threshold"):
        FailureDetector(interference_scene(), DetectorConfig(threshold=0.0))
    with pytest.raises(ConfigError, match="clip"):
        FailureDetector(interference_scene(), DetectorConfig(clip=-1.0))


@pytest.mark.parametrize("tracking", [None, "particles", "grid"])
def test_a_pipeline_detecting_failures_serves_the_layout_without_the_dead_beacon(tracking):
    scene = load_scene(layout="office_demo")  # 16 beacons on the office, an interference profile
    path = plan_trajectory(scene.plan, TrajectoryConfig(speed=1.0, waypoints=20, seed=0))
    sim = FieldSimulator(scene, path, seed=0, reception=ReceptionConfig(dead=("b5",)))
    ticks = [sim.tick(0.1 * k) for k in range(400)]  # 40 s at 10 Hz, as field_node publishes them
    track = {} if tracking is None else {"tracking": True, "tracker": tracking, "particles": 500, "seed": 1}
    errors = {}
    for detect in (False, True):
        pipeline = build_pipeline(scene, EstimatorConfig(detect_failures=detect, **track))
        stream = StreamLocalizer(pipeline)
        poses = [out for k, t in enumerate(ticks)
                 for out in stream.process([Incoming([], t.scans[0].values, (k + 1) * 100_000_000, 0.0)])]
        assert len(poses) == len(ticks)
        errors[detect] = np.linalg.norm(np.array([p.position for p in poses]) - [t.position for t in ticks], axis=1)
        if detect:
            assert pipeline.estimator.dead_id == "b5" and "detecting dead beacons" in pipeline.config.describe()
    late = slice(200, None)  # the verdict comes within the first 100 readings on this path
    rmse = {k: float(np.sqrt(np.mean(e[late] ** 2))) for k, e in errors.items()}
    assert rmse[True] < 0.6 * rmse[False], rmse


def test_failure_detection_is_refused_where_it_cannot_work():
    for scene, config, message in ((log_distance_scene(), EstimatorConfig(detect_failures=True), "log-distance"),
                                   (interference_scene(), EstimatorConfig(method="net", detect_failures=True),
                                    "a net is trained for its layout")):
        with pytest.raises(ConfigError, match=message):
            check_config(scene, config)
    with pytest.raises(ConfigError, match="exceed its budget"):
        FailureDetector(interference_scene(), DetectorConfig(grid_step=0.005))  # 4M cells x 8 beacons
