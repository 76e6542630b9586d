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
import threading
import time

import numpy as np
import pytest
import torch

from beacon_localizer.bayes import MeasurementModel
from beacon_localizer.evaluation import evaluate_detection, scene_without, test_locations
from beacon_localizer.base import build_estimator
from beacon_localizer.failure_detection import DetectorConfig, FailureAware, FailureDetector, cell_points
from beacon_localizer.grids import position_grid
from beacon_localizer.pipeline import EstimatorConfig, build_pipeline, check_config
from beacon_localizer.stream import Incoming, StreamLocalizer
from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout
from beacon_sim.readings import ReadingSchema
from beacon_sim.scene import Scene, load_scene
from beacon_sim.simulator import FieldSimulator, ReceptionConfig
from beacon_sim.trajectory import TrajectoryConfig, plan_trajectory
from localizer_toys import interference_scene, log_distance_scene, single_torch_thread  # noqa: F401

STEP = 0.4  # metres: 625 cells on the 10 m room


def evidence(scene, rss: np.ndarray, step: float, subcells: int = 3) -> np.ndarray:
    """Return log sum_p p(s | p) over the grid's cells, from the whole layout's own tables (no per-channel shortcut)."""
    points = cell_points(position_grid(scene.plan, step), subcells)
    model = MeasurementModel(scene.model, scene.beacons.to(dtype=torch.float64))
    ll = model.log_likelihood(rss, model.cell_tables(scene.features(points), subcells ** 2))
    return torch.logsumexp(ll, 1).numpy()


def test_log_factors_are_the_evidence_of_the_layout_without_each_beacon_against_the_whole_one():
    scene = interference_scene()  # 8 beacons, two on each of 4 channels
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    rss = scene.sample_rss(test_locations(scene, 12, 4), torch.Generator().manual_seed(4))
    factors, pair = detector.log_factors(rss)
    assert factors.shape == (12, 8) and pair is None
    whole = evidence(scene, rss, STEP)
    for j in (0, 5):  # the survivors' evidence computed from their own layout's tables, every channel
        expected = evidence(scene_without(scene, [j]), rss, STEP) - whole
        np.testing.assert_allclose(factors[:, j], expected, rtol=1e-9, atol=1e-6)


def test_flips_of_a_verdict_and_a_pair_are_the_evidence_of_their_own_layouts():
    scene = interference_scene()  # channels 0 1 2 3 1 0 3 2: beacons 0 and 5 share channel 0
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    rss = scene.sample_rss(test_locations(scene, 10, 5), torch.Generator().manual_seed(5))
    whole = evidence(scene, rss, STEP)
    single = {j: evidence(scene_without(scene, [j]), rss, STEP) - whole for j in range(8)}
    for pair in ((0, 5), (0, 1)):  # one channel, two channels
        _, both = detector.log_factors(rss, pair=pair)
        expected = evidence(scene_without(scene, pair), rss, STEP) - whole - np.maximum(*(single[j] for j in pair))
        np.testing.assert_allclose(both, expected, rtol=1e-9, atol=1e-6)
    detector._flip({1})  # the verdict "beacon 1 dead": its flip is its revival, every other flip a second death
    assert detector.dead == (1,)
    factors, _ = detector.log_factors(rss)
    without = evidence(scene_without(scene, [1]), rss, STEP)
    np.testing.assert_allclose(factors[:, 1], whole - without, rtol=1e-9, atol=1e-6)
    for j in (4, 2):  # beacon 1's channel mate, and another channel
        np.testing.assert_allclose(factors[:, j], evidence(scene_without(scene, [1, j]), rss, STEP) - without,
                                   rtol=1e-9, atol=1e-6)


def test_a_partial_reading_is_weighed_given_the_entries_before_it():
    scene = interference_scene()
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    rss = scene_without(scene, [3]).sample_rss(test_locations(scene, 6, 2), torch.Generator().manual_seed(2))
    whole, _ = detector.log_factors(rss)
    # A scanner's channels one at a time, each given the ones before it: the increments add up to the whole reading
    # (the chain rule p(s_1..s_C) = prod_c p(s_c | s_1..s_c-1)).
    order = [2, 0, 3, 1]
    total, one_by_one = np.zeros_like(whole), np.zeros_like(whole)
    for n in range(len(order)):
        mask = np.zeros(rss.shape, dtype=bool)
        mask[:, order[:n + 1]] = True
        context = mask.copy()
        context[:, order[n]] = False
        part, _ = detector.log_factors(np.where(mask, rss, np.nan), mask, context)
        total += part
    np.testing.assert_allclose(total, whole, rtol=1e-9, atol=1e-8)
    for b in range(len(rss)):  # a stream's way: one reading at a time, the round's evidence so far remembered
        for n in range(len(order)):
            mask = np.zeros((1, rss.shape[1]), dtype=bool)
            mask[:, order[:n + 1]] = True
            context = mask.copy()
            context[:, order[n]] = False
            part, _ = detector.log_factors(np.where(mask, rss[b:b + 1], np.nan), mask, context)
            one_by_one[b] += part[0]
    np.testing.assert_allclose(one_by_one, whole, rtol=1e-9, atol=1e-8)
    # A flip changes one channel's column: with that channel absent, its factor is 0.
    partial = rss.copy()
    partial[:, 0] = np.nan  # channel 0: beacons 0 and 5
    factors, _ = detector.log_factors(partial)
    assert np.all(factors[:, [0, 5]] == 0.0) and np.all(factors[:, [1, 2]] != 0.0)


def test_two_beacons_dead_at_once_are_both_found():
    scene = interference_scene()
    result = evaluate_detection(scene, readings=400, seed=3, dead=2, intact_readings=0,
                                config=DetectorConfig(grid_step=STEP))
    summary = result.to_dict()
    assert summary["failures"] == 28 and summary["dead"] == 2  # every pair of the 8 beacons
    print(summary, [(d, f) for d, f in zip(result.sets, result.final) if d != f])
    assert summary["detected"] >= 0.9 and summary["wrong_readings"] == 0, summary


def test_a_cells_likelihood_takes_the_moments_of_the_mixture_over_its_points():
    scene = interference_scene()
    model = MeasurementModel(scene.model, scene.beacons.to(dtype=torch.float64))
    points = np.array([[1.0, 1.0], [1.2, 1.0], [1.0, 1.3], [2.0, 2.0]])  # one cell of 4 points
    m, v = scene.model.moments(scene.features(points).to(dtype=torch.float64), model.beacons)
    cell = model.cell_tables(scene.features(points), 4)
    mean, var = m.mean(0), v.mean(0) + ((m - m.mean(0)) ** 2).mean(0)  # the law of total variance, by hand
    # The gamma's parameters give the moments back: shape a = log_term + 1, scale t = -1 / linear, mean a t, var a t^2.
    shape, scale = cell.log_term[0] + 1.0, -1.0 / cell.linear[0]
    torch.testing.assert_close(shape * scale, mean, rtol=1e-9, atol=0.0)
    torch.testing.assert_close(shape * scale ** 2, var, rtol=1e-9, atol=0.0)
    same = model.cell_tables(scene.features(np.repeat(points[:1], 3, axis=0)), 3)  # one point three times
    torch.testing.assert_close(same.stacked, model.tables(scene.features(points[:1])).stacked)


def test_a_channels_only_beacon_dead_leaves_its_channel_to_the_noise():
    scene = interference_scene(shared=False)  # one beacon per channel: without it the channel measures noise alone
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    rss = scene_without(scene, [2]).sample_rss(test_locations(scene, 20, 1), torch.Generator().manual_seed(1))
    factors, _ = detector.log_factors(rss)
    # Noise where beacon 2's signal should be: most readings favour its death, those near it decisively.
    assert np.mean(factors[:, 2] > 0) >= 0.8 and np.median(factors[:, 2]) > 5.0, factors[:, 2]
    assert np.all(np.delete(factors, 2, axis=1).mean(0) < 0)  # and no other beacon's
    assert detector.update(rss) == (2,)


def test_every_single_failure_is_found_in_a_few_readings_and_an_intact_stream_raises_no_alarm():
    scene = interference_scene()
    result = evaluate_detection(scene, readings=300, seed=3, intact_readings=1200,
                                config=DetectorConfig(grid_step=STEP))
    summary = result.to_dict()
    assert result.final == [(j,) for j in range(8)] and summary["detected"] == 1.0, result.final
    # Some beacons share their channel with a stronger one: their absence shows in fewer places (~150 readings).
    assert summary["never"] == 0 and summary["delay_median"] <= 80 and summary["delay_max"] <= 250, result.delays
    assert summary["wrong_readings"] == 0 and result.false_alarms == 0, summary


def test_a_verdict_holds_away_from_the_beacon_and_clears_once_it_transmits_again():
    scene = interference_scene()
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    generator = torch.Generator().manual_seed(6)
    dead = scene_without(scene, [1]).sample_rss(test_locations(scene, 150, 6), generator)
    assert detector.update(dead) == (1,)
    # Against the verdict, beacon 1's statistic is now that of its revival: the dead readings keep it at the floor.
    more = scene_without(scene, [1]).sample_rss(test_locations(scene, 150, 8), generator)
    assert [detector.update(more[i:i + 1]) for i in range(len(more))] == [(1,)] * len(more)
    alive = scene.sample_rss(test_locations(scene, 400, 7), generator)
    verdicts = [detector.update(alive[i:i + 1]) for i in range(len(alive))]
    assert verdicts[-1] == () and set(verdicts) <= {(1,), ()}, verdicts
    cleared = verdicts.index(())
    assert cleared < 150 and all(v == () for v in verdicts[cleared:]), verdicts  # no flicker once cleared


def test_log_distance_layouts_and_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="log-distance readings name their beacons"):
        FailureDetector(log_distance_scene())
    with pytest.raises(ConfigError, match="threshold"):
        FailureDetector(interference_scene(), DetectorConfig(threshold=0.0))
    with pytest.raises(ConfigError, match="clip"):
        FailureDetector(interference_scene(), DetectorConfig(clip=-1.0))


@pytest.mark.parametrize("tracking, dead",
                         [(None, ("b5",)), ("particles", ("b5",)), ("grid", ("b5",)), (None, ("b5", "b10"))])
def test_a_pipeline_detecting_failures_serves_the_layout_without_the_dead_beacons(tracking, dead):
    scene = load_scene(layout="office_demo")  # 16 beacons on the office, an interference profile
    path = plan_trajectory(scene.plan, TrajectoryConfig(speed=1.0, waypoints=20, seed=0))
    sim = FieldSimulator(scene, path, seed=0, reception=ReceptionConfig(dead=dead))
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
            assert pipeline.estimator.dead_id == ",".join(dead) and "detecting" in pipeline.config.describe()
    late = slice(200, None)  # the verdict comes within the first 200 readings on this path
    rmse = {k: float(np.sqrt(np.mean(e[late] ** 2))) for k, e in errors.items()}
    assert rmse[True] < 0.6 * rmse[False], rmse


def test_a_rebuild_in_the_background_leaves_the_old_layout_serving_until_it_is_ready():
    scene = interference_scene()
    gate = threading.Event()

    def rebuild(survivors):
        assert gate.wait(30)
        return build_estimator("bayes", survivors)

    aware = FailureAware(build_estimator("bayes", scene), rebuild, DetectorConfig(grid_step=STEP), background=True)
    dead = scene_without(scene, [1]).sample_rss(test_locations(scene, 150, 6), torch.Generator().manual_seed(6))
    assert aware.observe(dead) == (1,) and aware.dead_id == "b1"
    assert aware.serving() is aware.intact and aware.served_dead == ()  # its rebuild waits on the gate
    held = aware.estimate(dead[:5])
    np.testing.assert_array_equal(held.position, aware.intact.estimate(dead[:5]).position)
    gate.set()
    deadline = time.monotonic() + 30
    while aware.serving() is aware.intact and time.monotonic() < deadline:
        time.sleep(0.01)
    assert aware.served_dead == (1,) and aware.serving().scene.layout.count == 7
    told = build_estimator("bayes", scene_without(scene, [1])).estimate(dead[:5])
    np.testing.assert_allclose(aware.estimate(dead[:5]).position, told.position)


def test_a_rebuild_that_fails_leaves_the_verdict_before_serving_and_says_why():
    scene = interference_scene()
    dead = scene_without(scene, [1]).sample_rss(test_locations(scene, 150, 6), torch.Generator().manual_seed(6))
    calls = []

    def rebuild(survivors):
        calls.append(survivors.layout.count)
        raise ConfigError("layout", None, "no room for it")

    for background in (False, True):
        calls.clear()
        aware = FailureAware(build_estimator("bayes", scene), rebuild, DetectorConfig(grid_step=STEP),
                             background=background)
        assert aware.observe(dead) == (1,)
        deadline = time.monotonic() + 30
        while not aware.rebuild_error and time.monotonic() < deadline:
            aware.serving()
            time.sleep(0.01)
        assert "rebuild without b1 failed" in aware.rebuild_error and "no room for it" in aware.rebuild_error
        np.testing.assert_array_equal(aware.estimate(dead[:3]).position, aware.intact.estimate(dead[:3]).position)
        assert calls == [7]  # tried once, not at every reading


def test_no_verdict_leaves_fewer_than_two_beacons_alive():
    scene = scene_without(interference_scene(shared=False), [3, 4, 5, 6, 7])  # three beacons, a channel each
    detector = FailureDetector(scene, DetectorConfig(grid_step=STEP))
    noise = np.random.default_rng(0).exponential(2 * scene.model.noise_var, (400, scene.rss_length))  # all silent
    verdicts = [detector.update(noise[i:i + 1]) for i in range(len(noise))]
    assert max(len(v) for v in verdicts) == 1, verdicts  # one named dead, never a second


def test_a_stream_of_one_channel_messages_finds_the_dead_beacon():
    scene = load_scene(layout="office_demo")
    path = plan_trajectory(scene.plan, TrajectoryConfig(speed=1.0, waypoints=20, seed=0))
    labels = ReadingSchema.for_scene(scene).label_list
    verdicts = {}
    for dead in ((), ("b5",)):
        sim = FieldSimulator(scene, path, seed=0, reception=ReceptionConfig(dead=dead, publish_mode="per_beacon"))
        pipeline = build_pipeline(scene, EstimatorConfig(detect_failures=True))
        stream = StreamLocalizer(pipeline, window_s=0.1)
        for k in range(300):  # 30 s at 10 Hz, each channel in a message of its own
            tick = sim.tick(0.1 * k)
            assert all(len(scan.entries) == 1 for scan in tick.scans)
            stream.process([Incoming([labels[int(scan.entries[0])]], scan.values,
                                     int(round((0.1 * k + scan.offset) * 1e9)) + 1_000_000_000, 0.0)
                            for scan in tick.scans])
        verdicts[dead] = pipeline.estimator.dead_id
    assert verdicts == {(): "", ("b5",): "b5"}, verdicts


def test_a_net_detecting_failures_serves_bayes_on_the_survivors(tmp_path):
    from beacon_planner.joint import train_localizer
    from test_joint import tiny_config

    toy = interference_scene()
    layout = Layout(toy.layout.positions, toy.layout.channel, np.zeros(toy.layout.count), toy.layout.channels,
                    model="model.pt", source=str(tmp_path / "layout.yaml"))
    scene = Scene(toy.plan, toy.profile, layout)
    train_localizer(scene, tiny_config(30, calibration_points=200, test_points=100), out_dir=tmp_path)
    pipeline = build_pipeline(scene, EstimatorConfig(method="net", detect_failures=True))
    assert "bayes on the survivors" in pipeline.config.describe()
    stream = StreamLocalizer(pipeline)
    generator = torch.Generator().manual_seed(6)
    dead = scene_without(scene, [1]).sample_rss(test_locations(scene, 200, 6), generator)
    first = stream.process([Incoming([], dead[0], 100_000_000, 0.0)])[0]
    np.testing.assert_allclose(first.position, pipeline.estimator.intact.estimate(dead[:1]).position[0])
    stream.process([Incoming([], dead[i], (i + 1) * 100_000_000, 0.0) for i in range(1, 150)])
    assert pipeline.estimator.dead_id == "b1" and pipeline.estimator.serving().name == "bayes"
    last = stream.process([Incoming([], dead[150], 151 * 100_000_000, 0.0)])[0]
    told = build_estimator("bayes", scene_without(scene, [1])).estimate(dead[150:151])
    np.testing.assert_allclose(last.position, told.position[0])


def test_failure_detection_is_refused_where_it_cannot_work():
    with pytest.raises(ConfigError, match="log-distance"):
        check_config(log_distance_scene(), EstimatorConfig(detect_failures=True))
    with pytest.raises(ConfigError, match="exceed its budget"):
        FailureDetector(interference_scene(), DetectorConfig(grid_step=0.005))  # 4M cells x 8 beacons
