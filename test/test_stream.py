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
Tests of readings as scanners deliver them, end to end without ROS.

Readings as scanners deliver them, end to end without ROS: the simulator's reception model (detection, packaging,
dead beacons), the stream localizer's window / publish rate / tracking, and evaluation with missing readings and
dead beacons.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from scipy.special import ndtr

from beacon_cli.main import main
from beacon_localizer.base import build_estimator
from beacon_localizer.evaluation import evaluate, evaluate_failures, failure_sets
from beacon_localizer.pipeline import EstimatorConfig, build_pipeline
from beacon_localizer.stream import Incoming, StreamLocalizer
from beacon_sim.errors import ConfigError
from beacon_sim.readings import entry_labels
from beacon_sim.scene import Scene
from beacon_sim.simulator import FieldSimulator, ReceptionConfig
from beacon_sim.trajectory import Trajectory
from localizer_toys import interference_scene, log_distance_scene, single_torch_thread  # noqa: F401

S = 1_000_000_000


def line_trajectory() -> Trajectory:
    return Trajectory(np.array([[1.0, 8.0], [9.0, 8.0], [9.0, 9.0], [1.0, 9.0], [1.0, 8.0]]), speed=1.0)


# ---- the reception model -------------------------------------------------------------------------------------------
def test_per_beacon_readings_each_at_its_own_time_and_pose():
    scene = log_distance_scene(0.0, sensitivity_db=-200.0)  # noise-free: each value is the mean at its own pose
    sim = FieldSimulator(scene, line_trajectory(), seed=1,
                         reception=ReceptionConfig(publish_mode="per_beacon", scan_jitter=0.3))
    tick = sim.tick(2.0)
    offsets = [s.offset for s in tick.scans]
    assert len(tick.scans) == 8 and sorted(offsets) == offsets and all(-0.3 < o <= 0 for o in offsets)
    assert sorted(int(s.entries[0]) for s in tick.scans) == list(range(8))  # every beacon once, in time order
    for scan in tick.scans:
        assert scan.position == pytest.approx(line_trajectory().state(2.0 + scan.offset).position)
        mean = scene.mean_rss(scan.position[None])[0, scan.entries[0]]
        assert scan.values[0] == pytest.approx(mean, abs=1e-9)


def test_bursts_share_the_tick_stamp_and_vectors_hold_what_was_delivered():
    scene = log_distance_scene(2.0)
    burst = FieldSimulator(scene, line_trajectory(), reception=ReceptionConfig(publish_mode="burst")).tick(1.0)
    assert len(burst.scans) == 8 and {s.offset for s in burst.scans} == {0.0}
    lossy = FieldSimulator(scene, line_trajectory(), seed=4, reception=ReceptionConfig(detection=0.5))
    ticks = [lossy.tick(0.1 * i) for i in range(400)]
    delivered = sum(len(s.entries) for t in ticks for s in t.scans)
    assert delivered / (8 * 400) == pytest.approx(0.5, abs=0.03)
    assert all(len(t.scans) <= 1 for t in ticks)  # a vector per tick (none when nothing got through)


def test_detection_falls_towards_the_sensitivity_floor():
    """P(delivered) = detection * Phi((mu - floor) / width): a beacon whose mean is at the floor half the time."""
    scene = log_distance_scene(3.0, walls=False, sensitivity_db=-55.0)
    reception = ReceptionConfig(detection=0.9, detection_width_db=4.0)
    sim = FieldSimulator(scene, None, seed=2, reception=reception)
    pose = (2.0, 2.0, 0.0)
    mu = scene.model.path_terms(scene.features(np.array([pose[:2]])), scene.beacons).numpy()[0]
    hits = np.zeros(8)
    trials = 3000
    for i in range(trials):
        for scan in sim.tick(0.1 * i, pose).scans:
            hits[scan.entries] += 1
    expected = 0.9 * ndtr((mu + 55.0) / 4.0)
    assert np.all(np.abs(hits / trials - expected) < 4 * np.sqrt(expected * (1 - expected) / trials) + 1e-3)
    assert expected.min() < 0.3 < 0.85 < expected.max()  # the test spans near and far beacons


def test_dead_beacons_are_silent_and_failures_come_at_seeded_times():
    scene = log_distance_scene(1.0)
    ids = scene.layout.beacon_ids
    sim = FieldSimulator(scene, line_trajectory(), seed=3, reception=ReceptionConfig(dead=("b2", "b5")))
    entries = np.concatenate([s.entries for t in range(20) for s in sim.tick(0.1 * t).scans])
    assert set(entries.tolist()) == set(range(8)) - {2, 5}
    with pytest.raises(ConfigError, match="dead_beacons.*b9"):
        FieldSimulator(scene, None, reception=ReceptionConfig(dead=("b9",)))
    failing = FieldSimulator(scene, line_trajectory(), seed=3, reception=ReceptionConfig(failure_rate=0.5))
    again = FieldSimulator(scene, line_trajectory(), seed=3, reception=ReceptionConfig(failure_rate=0.5))
    assert np.array_equal(failing.death_time, again.death_time) and np.all(np.isfinite(failing.death_time))
    t = float(np.median(failing.death_time))
    heard = {int(e) for s in failing.tick(t).scans for e in s.entries}
    assert heard == {i for i in range(8) if failing.death_time[i] > t} and failing.dead_at(t) == [
        ids[i] for i in range(8) if failing.death_time[i] <= t]


def test_a_dead_interference_beacon_leaves_its_channel_but_not_its_signal():
    scene = interference_scene(walls=False, noise_var=1e-12)  # nearly noise-free
    sim = FieldSimulator(scene, None, reception=ReceptionConfig(dead=("b0",)))
    pose = (2.0, 3.0, 0.0)
    got = sim.tick(0.0, pose).scans[0]
    assert got.entries.tolist() == [0, 1, 2, 3]  # every channel is measured
    alive = Scene(scene.plan, scene.profile, scene.layout.subset(np.arange(1, 8)))
    # channel 0 holds beacons 0 and 5: with beacon 0 dead only beacon 5's power remains (phases do not matter alone)
    np.testing.assert_allclose(got.values[0], alive.mean_rss(np.array([pose[:2]]))[0, 0], rtol=1e-4)
    assert got.values[0] < 0.6 * scene.mean_rss(np.array([pose[:2]]))[0, 0]  # b0 gave half the power here


# ---- the stream localizer ------------------------------------------------------------------------------------------
def stream(scene, method="bayes", **kwargs) -> StreamLocalizer:
    options = {"tracking": kwargs.pop("tracking", False), "particles": kwargs.pop("particles", 500)}
    return StreamLocalizer(build_pipeline(scene, EstimatorConfig(method=method, seed=1, **options)), **kwargs)


def named(scene, rss, entries, stamp):
    labels = entry_labels(scene)
    return Incoming([labels[e] for e in entries], rss[entries], stamp, float(stamp))


def test_per_beacon_messages_of_one_scan_end_in_the_vector_estimate():
    scene = log_distance_scene(3.0, sensitivity_db=-90.0)
    rss = scene.sample_rss(np.array([[2.0, 3.0], [7.0, 7.0]]), torch.Generator().manual_seed(0))
    whole = stream(scene).process([Incoming([], rss[0], S, 0.0), Incoming([], rss[1], 2 * S, 0.0)])
    parts = stream(scene).process([named(scene, r, [e], (k + 1) * S) for k, r in enumerate(rss)
                                   for e in np.random.default_rng(k).permutation(8)])
    assert len(whole) == 2 and len(parts) == 16
    for k in range(2):
        last = parts[8 * k + 7]
        assert last.stamp_ns == whole[k].stamp_ns and last.entries == 8
        np.testing.assert_allclose(last.position, whole[k].position, atol=1e-9)
    assert [p.entries for p in parts[:8]] == list(range(1, 9))  # the first scan fills up; the second replaces


def test_the_window_keeps_the_latest_of_each_beacon_and_forgets_old_ones():
    scene = log_distance_scene(3.0)
    est = build_estimator("bayes", scene)
    rss = scene.sample_rss(np.array([[3.0, 3.0]] * 3), torch.Generator().manual_seed(1))
    s = stream(scene, window_s=1.0)
    s.process([named(scene, rss[0], [0, 1, 2, 3, 4], 10 * S)])
    out = s.process([named(scene, rss[1], [3, 4, 5, 6, 7], 10 * S + S // 2)])[0]
    values = np.r_[rss[0][:3], rss[1][3:]]
    np.testing.assert_allclose(out.position, est.estimate(values[None]).position[0], atol=1e-9)
    late = s.process([named(scene, rss[2], [0], 11 * S + S // 4)])[0]  # 1.25 s: beacons 1, 2 fell out
    mask = np.array([1, 0, 0, 1, 1, 1, 1, 1], bool)
    values = np.where(mask, np.r_[rss[2][0], rss[0][1:3], rss[1][3:]], np.nan)
    np.testing.assert_allclose(late.position, est.estimate(values[None], mask[None]).position[0], atol=1e-9)
    assert s.process([named(scene, rss[0], [0], 11 * S)]) == [] and s.counts["stale"] == 1  # older than beacon 0's
    zero = stream(scene, window_s=0.0)
    zero.process([named(scene, rss[0], [0, 1, 2, 3, 4], 10 * S)])
    assert zero.process([named(scene, rss[1], [5, 6], 10 * S + 1)])[0].entries == 2


def test_publish_rate_limits_poses_by_stamp_time_and_a_jump_restarts():
    scene = log_distance_scene(3.0)
    rss = scene.sample_rss(np.array([[3.0, 3.0]] * 40), torch.Generator().manual_seed(2))
    s = stream(scene, publish_rate=2.0)
    out = s.process([Incoming([], r, S + i * S // 10, 0.0) for i, r in enumerate(rss)])  # 10 Hz for 4 s
    assert [o.stamp_ns for o in out] == [S + i * S // 2 for i in range(8)]
    later = s.process([Incoming([], rss[0], 60 * S, 0.0)])  # 55 s later: starts afresh, the window empty
    assert len(later) == 1 and later[0].entries == 8


def test_tracked_pose_estimators_use_every_reading_once():
    """
    Lse inside the filter, fed one beacon at a time, uses every reading once.

    Lse inside the filter, fed one beacon at a time: a pose measurement each time all beacons have reported
    again, or an entry reports twice (a beacon missed the round).
    """
    scene = log_distance_scene(3.0)
    s = stream(scene, "lse", tracking=True)
    used = []
    original = s.estimator.estimate

    def counting(rss, mask=None):
        used.append(8 if mask is None else int(mask.sum()))
        return original(rss, mask)

    s.estimator.estimate = counting
    rng = np.random.default_rng(3)
    rss = scene.sample_rss(np.array([[4.0, 6.0]] * 6), torch.Generator().manual_seed(3))
    messages, stamp = [], S
    for k, r in enumerate(rss):
        entries = rng.permutation(8) if k != 3 else rng.permutation(8)[:6]  # round 3 misses two beacons
        for e in entries:
            stamp += S // 100
            messages.append(named(scene, r, [e], stamp))
    out = s.process(messages)
    assert sum(used) == len(messages)  # each reading in exactly one measurement
    assert used[:3] == [8, 8, 8] and 6 in used and len(out) == len(used)
    assert np.linalg.norm(out[-1].position - [4.0, 6.0]) < 2.0


def test_a_full_reading_net_drops_partial_windows_counted(tmp_path):
    from test_joint import tiny_config, tiny_plan
    from beacon_planner.joint import train_localizer
    from beacon_sim.layout import Layout
    from beacon_sim.scene import find_profile
    plan = tiny_plan()
    sites = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.6], [0.9, 0.6]])
    layout = Layout(sites, np.zeros(4, int), np.zeros(4), 1, model="model.pt", source=str(tmp_path / "l.yaml"))
    scene = Scene(plan, find_profile("log_distance"), layout)
    train_localizer(scene, tiny_config(30, input_dropout=0.0, calibration_points=500, test_points=200),
                    out_dir=tmp_path)
    s = stream(scene, "net", window_s=0.0)
    rss = scene.mean_rss(np.array([[0.5, 0.3]]))[0]
    assert len(s.process([Incoming([], rss, S, 0.0)])) == 1
    assert s.process([named(scene, rss, [0, 2], 2 * S)]) == [] and s.counts["partial_unsupported"] == 1


# ---- evaluation with missing readings and dead beacons -----------------------------------------------------------
def test_missing_readings_and_dead_beacons_cost_accuracy_as_expected():
    scene = log_distance_scene(3.0, sensitivity_db=-90.0)
    bayes = build_estimator("bayes", scene, grid_step=0.25)
    intact = evaluate(scene, bayes, 300, 4, seed=1)
    lossy = evaluate(scene, bayes, 300, 4, seed=1, missing=0.3)
    assert intact.rmse < lossy.rmse < 3 * intact.rmse
    assert 0.85 < float(np.mean(lossy.inside95)) < 0.99  # still honest covariances
    dead = evaluate(scene, bayes, 300, 4, seed=1, dead=[2])
    alone = evaluate(Scene(scene.plan, scene.profile, scene.layout.subset(np.arange(8) != 2)),
                     build_estimator("bayes", Scene(scene.plan, scene.profile,
                                                    scene.layout.subset(np.arange(8) != 2)), grid_step=0.25),
                     300, 4, seed=1)
    assert dead.rmse == pytest.approx(alone.rmse, rel=1e-9)  # a dead beacon = the layout without it
    failures = evaluate_failures(scene, bayes, 1, 200, 3, seed=1)
    assert failures.exhaustive and len(failures.sets) == 8 and failures.sets[2] == ("b2",)
    assert intact.rmse < failures.mean_rmse <= failures.worst_rmse
    assert failure_sets(30, 3, 50, 0)[1] is False and len(failure_sets(30, 3, 50, 0)[0]) == 50


def test_a_localizer_told_of_a_dead_beacon_is_rebuilt_without_it_and_does_better():
    # Interference channels: a dead beacon's channel still reads (its co-channel beacon, noise), so a posterior that
    # is not told expects the dead beacon's signal there; told, it is the posterior of the layout without it.
    scene = interference_scene()
    bayes = build_estimator("bayes", scene, grid_step=0.25)
    unaware = evaluate_failures(scene, bayes, 1, 150, 3, seed=2)
    told = evaluate_failures(scene, bayes, 1, 150, 3, seed=2,
                             rebuild=lambda survivors: build_estimator("bayes", survivors, grid_step=0.25))
    assert told.told and not unaware.told and told.to_dict()["told"] is True
    assert told.sets == unaware.sets and len(told.sets) == 8
    # Set 3 by hand: the layout without beacon 3, on the same test locations and the same draws of readings.
    survivors = Scene(scene.plan, scene.profile, scene.layout.subset(np.arange(8) != 3))
    alone = evaluate(survivors, build_estimator("bayes", survivors, grid_step=0.25),
                     told.evaluations[3].locations, 3, seed=2)
    assert told.evaluations[3].rmse == pytest.approx(alone.rmse, rel=1e-12)
    assert np.array_equal(told.evaluations[3].locations, unaware.evaluations[3].locations)
    assert told.mean_rmse < 0.8 * unaware.mean_rmse, (told.mean_rmse, unaware.mean_rmse)
    assert all(t <= u * 1.05 for t, u in zip(told.rmses, unaware.rmses)), (told.rmses, unaware.rmses)


def test_evaluate_cli_reports_missing_and_dead(tmp_path, capsys):
    scene = log_distance_scene(3.0, sensitivity_db=-90.0)
    floor = tmp_path / "room.yaml"
    floor.write_text("name: toy_room\nextent: {width: 10, height: 10}\nwalls: [[5, 0, 5, 6]]\n"
                     "candidates: {spacing: 1.0}\n")
    profile = tmp_path / "ld.yaml"
    profile.write_text("model: log_distance\nsigma_db: 3.0\nsensitivity_db: -90.0\n")
    layout = dataclasses.replace(scene.layout, floorplan=str(floor), propagation=str(profile))
    layout.save(tmp_path / "layout.yaml")
    argv = ["evaluate", "--layout", str(tmp_path / "layout.yaml"), "--method", "bayes", "--locations", "100",
            "--samples", "3", "--quiet"]
    assert main(argv + ["--missing", "0.3", "--dead", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["missing"]["probability"] == 0.3 and report["missing"]["rmse"] > report["rmse"]
    assert report["failures"]["sets"] == 8 and report["failures"]["exhaustive"]
    assert report["failures"]["worst_rmse"] >= report["failures"]["mean_rmse"] > report["rmse"]
    assert main(argv + ["--dead", "1", "--dead-sets", "3"]) == 0
    text = capsys.readouterr().out
    assert "1 dead (3 sets, sampled)" in text and "worst set:" in text
    assert main(argv + ["--dead", "1", "--told", "--json"]) == 0
    told = json.loads(capsys.readouterr().out)["failures"]
    assert told["told"] is True and told["sets"] == 8 and math.isfinite(told["mean_rmse"])
    for bad, message in ((["--dead", "8"], "--dead: must leave a beacon"), (["--missing", "1"], "--missing"),
                         (["--told"], "--told: needs --dead"),
                         (["--dead", "1", "--told", "--method", "net"], "--told: a net is trained for its layout")):
        assert main(argv + bad) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert math.isfinite(report["failures"]["mean_rmse"])
