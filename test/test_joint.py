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
Tests of joint placement + inference (Schaff et al.).

Joint placement + inference (Schaff et al.): the soft model, the schedules, short training runs, artifacts,
resume.
"""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from beacon_planner import joint
from beacon_planner.base import NullProgress, PlanRequest, run_planner
from beacon_planner.layout_search import SearchConfig
from beacon_planner.training import (PROFILES, Budget, RegSchedule, SiteWeights, TemperatureSchedule, TrainConfig,
                                     Trainer, TrainingProfile, heldout_set, one_hot, rmse)
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan, interior_grid
from beacon_sim.geometry import path_features
from beacon_sim.layout import load_layout
from beacon_sim.propagation import BeaconTensors
from beacon_sim.scene import Scene, find_profile

pytestmark = pytest.mark.timeout(120)

# Small enough for a test (a step takes ~2 ms), big enough to learn a 1 x 0.7 floor in a few hundred steps.
TINY = TrainingProfile(name="tiny", network={"kind": "mlp", "width": 64, "depth": 2, "transform": "log"},
                       optimizer="adam", lr=5e-3, site_lr=2e-2, batch_size=256, pool_size=4000)


TINY_SEARCH = SearchConfig(test_points=500, refresh_every=40, grid_step=0.02)


def tiny_plan() -> FloorPlan:
    """1 x 0.7 floor, one interior wall, a 6 x 5 candidate grid (30 sites)."""
    walls = np.array([[0, 0, 1, 0], [1, 0, 1, .7], [1, .7, 0, .7], [0, .7, 0, 0], [0.5, 0, 0.5, 0.4]], float)
    cands, idx = interior_grid(1.0, 0.7, 6, 5)
    return FloorPlan(name="tiny", width=1.0, height=0.7, walls=walls, wall_attenuation=np.ones(len(walls)),
                     candidates=cands, candidate_grid=(6, 5), candidate_index=idx)


def tiny_config(iterations: int = 300, **changes) -> TrainConfig:
    base = TrainConfig(profile=TINY, budget=Budget(iterations=iterations), eval_points=500,
                       calibration_points=6000, test_points=3000, evaluations=10, search=TINY_SEARCH)
    return replace(base, **changes)


@pytest.fixture(scope="module", autouse=True)
def single_torch_thread():
    """Tiny networks run fastest on one thread, and the CI machine is shared."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def centroid_rmse(points: np.ndarray) -> float:
    """Return the no-information baseline: always answer the mean position."""
    return rmse(points, np.broadcast_to(points.mean(0), points.shape))


@pytest.fixture
def tiny_profile(monkeypatch):
    monkeypatch.setitem(PROFILES, "tiny", TINY)
    return "tiny"


def plan_request(out_dir, seed=0, **options) -> PlanRequest:
    return PlanRequest(tiny_plan(), find_profile("nbp_paper"), "tiny", "nbp_paper", out_dir, seed=seed,
                       options={"profile": "tiny", **options})


# ---- the soft model ----------------------------------------------------------------------------------------------
def test_gradient_reaches_site_weights_through_the_soft_model():
    plan = tiny_plan()
    trainer = Trainer(plan, find_profile("nbp_paper").model, plan.candidates, 8, tiny_config())
    loss, mse = trainer.batch_loss(0.3)
    loss.backward(retain_graph=True)
    grad = trainer.site_weights.weight.grad
    assert grad is not None and torch.isfinite(grad).all()
    # every site's channel weights get a signal from the localization error (not only from the penalty)
    trainer.site_weights.weight.grad = None
    mse.backward()
    channel_grad = trainer.site_weights.weight.grad[:, 1:].abs().sum(1)
    assert (channel_grad > 0).all()


def test_pool_holds_the_models_path_terms_of_the_training_locations():
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    trainer = Trainer(plan, model, plan.candidates, 8, tiny_config())
    pool = trainer.pool
    rows = torch.arange(0, pool.size, 97)
    feats = path_features(plan, pool.points[rows].numpy(), plan.candidates)
    expected = model.path_terms(feats, trainer._beacons(None, torch.zeros(30, 8)))
    points, terms = pool.batch(rows)
    assert terms.dtype == torch.float32 and torch.equal(points, pool.points[rows])
    assert torch.allclose(terms, expected, rtol=1e-3, atol=1e-6)  # float16 storage
    cols = torch.tensor([3, 7, 11])
    assert torch.equal(pool.batch(rows, cols)[1], terms[:, cols])


def test_large_temperature_makes_the_soft_layout_the_argmax_layout():
    gen = torch.Generator().manual_seed(3)
    weights = SiteWeights(30, 8, 1.0, gen)
    sites, channels = weights.hard()
    hard = torch.zeros(30, 8)
    hard[sites] = one_hot(channels, 8)
    soft = weights.soft(1e4)[:, 1:]
    assert torch.allclose(soft, hard, atol=1e-6)
    # and the physics agrees: the mean received power of the soft layout equals that of the argmax layout
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    feats = path_features(plan, plan.sample_free(200, np.random.default_rng(0)), plan.candidates)
    pos = torch.as_tensor(plan.candidates, dtype=torch.float32)
    mean_soft = model.mean(feats, BeaconTensors(pos, soft, torch.zeros(30)))
    mean_hard = model.mean(feats, BeaconTensors(pos, hard, torch.zeros(30)))
    assert torch.allclose(mean_soft, mean_hard, rtol=1e-5)


def test_max_beacons_keeps_the_clearest_sites():
    weights = SiteWeights(4, 2, 0.0, torch.Generator())
    with torch.no_grad():
        weights.weight.copy_(torch.tensor([[0, 1, 0], [0, 0, 3], [1, 0, 0], [0, 2, 0]], dtype=torch.float32))
    sites, channels = weights.hard()
    assert sites.tolist() == [0, 1, 3] and channels.tolist() == [0, 1, 0]
    sites, channels = weights.hard(max_beacons=2)
    assert sites.tolist() == [1, 3] and channels.tolist() == [1, 0]


def test_schedules_follow_the_paper_forms():
    t = TemperatureSchedule(alpha0=2.0, growth=125.0)
    assert t.at(0.0) == 2.0 and t.at(1.0) == pytest.approx(2.0 * 126) and t.at(0.5) == pytest.approx(2 * 32.25)
    anneal = RegSchedule.parse("anneal")
    assert anneal.at(0.0) == pytest.approx(0.2)
    assert anneal.at(0.1) == pytest.approx(0.05)  # one decay of 0.25 per tenth (paper: per 100k of 1e6)
    assert RegSchedule.parse("fixed:0.03").at(0.7) == pytest.approx(0.03)
    assert RegSchedule.parse("anneal:1.5").at(0.2) == pytest.approx(1.5 / 16)
    assert RegSchedule.parse("none").at(0.0) == 0.0
    for bad in ("fixed", "fixed:abc", "fixed:-1", "cosine:1", "none:2"):
        with pytest.raises(ConfigError):
            RegSchedule.parse(bad)
    assert Budget(iterations=200).fraction(50, 1e9) == 0.25
    assert Budget(minutes=1.0).fraction(10 ** 9, 30.0) == 0.5


def test_site_learning_rate_scales_up_to_a_short_soft_phase():
    """The site rate is multiplied by SITE_SOFT_STEPS / (soft-phase steps), within [1, SITE_LR_MAX_FACTOR]."""
    from beacon_planner.training import trainer as training

    plan = tiny_plan()
    model = find_profile("nbp_paper").model

    def factor(config):
        return Trainer(plan, model, plan.candidates, 8, config).site_lr_factor()

    assert training.SITE_SOFT_STEPS == 400 and training.SITE_LR_MAX_FACTOR == 10.0
    assert factor(tiny_config(300, hard_fraction=0.3)) == pytest.approx(400 / 90)  # 90 soft steps
    assert factor(tiny_config(1000, hard_fraction=0.5)) == 1.0  # 500 soft steps: never below 1
    assert factor(tiny_config(1000, hard_fraction=0.2)) == pytest.approx(400 / 200)
    assert factor(tiny_config(5000)) == 1.0  # 1500 soft steps: the profile's own rate
    assert factor(tiny_config(20)) == 10.0  # 6 soft steps: capped
    # A wall-clock budget: 1 until SITE_RATE_PROBE_STEPS steps are timed, then from the rate so far.
    timed = Trainer(plan, model, plan.candidates, 8, replace(tiny_config(), budget=Budget(minutes=1.0)))
    assert timed.site_lr_factor() == 1.0
    timed.iteration, timed.seconds = 40, 6.0  # 40 steps in 6 s of 60: 400 steps in all, 120 of them soft
    assert timed.site_lr_factor() == pytest.approx(400 / 120)
    # The step applies it to the site weights only, and hardening ends it.
    trainer = Trainer(plan, model, plan.candidates, 8, tiny_config(300))
    trainer.step()
    net_group, site_group = trainer.optimizer.param_groups
    assert net_group["lr"] == pytest.approx(TINY.lr)
    assert site_group["lr"] == pytest.approx(TINY.site_lr * 400 / 90)


def test_float32_cpu_training_uses_the_profile_s_narrower_network():
    """A profile's ``float32_cpu_width`` is the network's width where CPU steps run in float32, not in bfloat16."""
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    narrow = replace(TINY, float32_cpu_width=32)

    def width(precision: str, profile=narrow) -> int:
        trainer = Trainer(plan, model, plan.candidates, 8, tiny_config(profile=profile, precision=precision))
        return trainer.network.spec.width

    assert width("float32") == 32
    assert width("bfloat16") == 64
    assert width("float32", TINY) == 64  # no float32 width: the profile's network everywhere
    assert PROFILES["fast"].float32_cpu_width == 256 and PROFILES["fast"].network["width"] == 512


def test_pool_is_the_same_whatever_its_chunk_size():
    from beacon_planner.training.pool import build_pool

    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    sites = BeaconTensors(torch.as_tensor(plan.candidates, dtype=torch.float32), torch.zeros((30, 8)),
                          torch.zeros(30))
    whole = build_pool(plan, model, sites, 3000, 5)
    pieces = build_pool(plan, model, sites, 3000, 5, chunk=700)  # 5 calls, the last one short
    assert torch.equal(whole.points, pieces.points)
    assert torch.equal(whole.batch(torch.arange(3000))[1], pieces.batch(torch.arange(3000))[1])


def test_regularizer_lowers_the_expected_beacon_count():
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    counts = {}
    for reg in ("none", "fixed:2.0"):
        trainer = Trainer(plan, model, plan.candidates, 8, tiny_config(150, reg=RegSchedule.parse(reg),
                                                                       hard_fraction=1.0))
        trainer.run()
        counts[reg] = trainer.history[-1].expected_beacons
    assert counts["fixed:2.0"] < 0.6 * counts["none"]


def test_the_beacon_penalty_means_the_same_on_a_floor_in_metres():
    """
    The beacon penalty means the same on a floor in metres.

    The same floor at 30x the size (with the profile's length_scale to match) prunes the same way: the loss
    measures errors in floor widths, the unit of the paper's lambda.
    """
    plan = tiny_plan()
    k = 30.0
    big = FloorPlan(name="tiny30", width=k, height=0.7 * k, walls=plan.walls * k,
                    wall_attenuation=plan.wall_attenuation, candidates=plan.candidates * k,
                    candidate_grid=plan.candidate_grid, candidate_index=plan.candidate_index)
    model = find_profile("nbp_paper").model
    counts = {}
    for name, p, m in (("unit", plan, model), ("metres", big, replace(model, length_scale=k))):
        trainer = Trainer(p, m, p.candidates, 8, tiny_config(150, reg=RegSchedule.parse("fixed:2.0"),
                                                             hard_fraction=1.0))
        trainer.run()
        counts[name] = trainer.history[-1].expected_beacons
    assert counts["metres"] == pytest.approx(counts["unit"], rel=0.15)


# ---- training runs -------------------------------------------------------------------------------------------------
def test_short_joint_run_localizes_far_better_than_the_centroid(tmp_path, tiny_profile):
    result = run_planner("joint", plan_request(tmp_path, iterations=300))
    layout = load_layout(tmp_path / "layout.yaml")
    assert layout.model == "model.pt" and layout.count == result.summary["beacons"] > 0
    scene = Scene(tiny_plan(), find_profile("nbp_paper"), layout)
    points, _ = heldout_set(scene, 3000, 0)
    assert result.summary["heldout_rmse"] < 0.4 * centroid_rmse(points)
    for name in ("layout.yaml", "model.pt", "training.csv", "training.png", "checkpoint.pt"):
        assert (tmp_path / name).stat().st_size > 0
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
    header, *rows = (tmp_path / "training.csv").read_text().splitlines()
    assert header.split(",")[:2] == ["iteration", "seconds"] and "heldout_rmse" in header
    assert rows[-1].split(",")[0] == "300" and rows[-1].endswith("hard")
    meta = torch.load(tmp_path / "model.pt", weights_only=True)["metadata"]
    assert meta["scene"]["beacon_count"] == layout.count
    # an uncapped interference plan's default split, in any arithmetic (the search cannot add beacons there)
    assert (meta["training"]["hard_fraction"], meta["training"]["configured_search_fraction"]) == (0.3, 0.4)


def test_a_capped_float32_plan_freezes_early_and_searches_up_to_its_cap(tmp_path, tiny_profile):
    request = replace(plan_request(tmp_path, iterations=60, precision="float32"), beacons=6)
    result = run_planner("joint", request)
    training = torch.load(tmp_path / "model.pt", weights_only=True)["metadata"]["training"]
    assert (training["hard_fraction"], training["configured_search_fraction"]) == joint.FLOAT32_CPU_SPLIT
    assert training["precision"] == "float32" and training["search"]["evaluations"] == round(0.8 * 60 / 10)
    assert 0 < result.summary["beacons"] <= 6


def test_same_seed_same_layout_and_network(tmp_path, tiny_profile):
    layouts = []
    for run in ("a", "b", "c"):
        seed = 5 if run != "c" else 6
        run_planner("joint", plan_request(tmp_path / run, seed=seed, iterations=80))
        layouts.append(load_layout(tmp_path / run / "layout.yaml"))
    a, b, c = layouts
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.channel, b.channel)
    wa = torch.load(tmp_path / "a" / "model.pt", weights_only=True)["state_dict"]
    wb = torch.load(tmp_path / "b" / "model.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert not (np.array_equal(a.positions, c.positions) and np.array_equal(a.channel, c.channel))


@pytest.mark.parametrize("stop", [50, 110])  # before and after the complete-readings body forks (step 79)
def test_resume_continues_to_the_same_result(tmp_path, stop):
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    config = tiny_config(120, checkpoint_seconds=1e9)
    straight = Trainer(plan, model, plan.candidates, 8, config)
    assert straight.run()
    assert straight.network.spec.full_body and bool(straight.network.full_body_ready)

    class StopAt(NullProgress):
        def __init__(self, trainer):
            self.trainer = trainer

        def cancelled(self):
            return self.trainer.iteration >= stop

    first = Trainer(plan, model, plan.candidates, 8, config)
    assert not first.run(StopAt(first), tmp_path / "checkpoint.pt")
    assert first.iteration == stop and bool(first.network.full_body_ready) == (stop >= 80)
    resumed = Trainer(plan, model, plan.candidates, 8, config)
    resumed.load_checkpoint(tmp_path / "checkpoint.pt")
    assert resumed.iteration == stop and resumed.run()
    assert torch.equal(resumed.hard_sites, straight.hard_sites)
    assert torch.equal(resumed.hard_channels, straight.hard_channels)
    for (k, v), (_, w) in zip(resumed.network.state_dict().items(), straight.network.state_dict().items()):
        assert torch.equal(v, w), k
    assert [r.iteration for r in resumed.history][-1] == 120

    other = Trainer(plan, model, plan.candidates, 8, replace(config, seed=1))
    with pytest.raises(ConfigError, match="seed"):
        other.load_checkpoint(tmp_path / "checkpoint.pt")


@pytest.mark.parametrize("search", [0.4, 0.0])
def test_complete_readings_body_forks_partway_through_the_final_layouts_training(search):
    """
    The fork comes ``full_body_from`` of the way from the first step on the final layout to the end of the budget.

    An iteration budget of 100, frozen in the step at iteration 20: without a search the final layout trains from
    that step (fraction 0.2), a search (by evaluations, no steps) comes after it and the final layout trains from the
    next (0.21). A fork at 0.455 then comes at 0.2 + 0.455 * 0.8 = 0.564 or 0.21 + 0.455 * 0.79 = 0.569, in the step
    taken at iteration 57 either way; a fixed layout trains from 0: 0.455, iteration 46.
    """
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    config = tiny_config(100, hard_fraction=0.2, search_fraction=search, full_body_from=0.455)

    class Watch(NullProgress):
        def __init__(self, trainer):
            self.trainer, self.forked_after = trainer, None

        def cancelled(self):
            if self.forked_after is None and bool(self.trainer.network.full_body_ready):
                self.forked_after = self.trainer.iteration  # the steps done when the fork is first seen
            return False

    joint_trainer = Trainer(plan, model, plan.candidates, 8, config)
    watch = Watch(joint_trainer)
    assert joint_trainer.run(watch)
    assert joint_trainer.final_start == pytest.approx(0.21 if search else 0.2)
    assert (joint_trainer.search_result is not None) == (search > 0)
    assert watch.forked_after == 58  # 58 steps done: forked in the one taken at iteration 57

    layout = BeaconTensors(torch.as_tensor(plan.candidates[:6], dtype=torch.float32), torch.eye(8)[:6],
                           torch.zeros(6))
    fixed = Trainer(plan, model, plan.candidates[:6], 8, config, fixed=layout)
    watch = Watch(fixed)
    assert fixed.run(watch) and fixed.final_start == 0.0 and watch.forked_after == 47


def test_ctrl_c_stops_cleanly_and_resume_finishes(tmp_path, tiny_profile):
    class InterruptAt(NullProgress):
        def __init__(self):
            self.sent = False

        def __call__(self, fraction, message="", **values):
            if fraction >= 0.3 and not self.sent:
                self.sent = True
                os.kill(os.getpid(), signal.SIGINT)  # what Ctrl-C does; the trainer stops after this step

    result = run_planner("joint", plan_request(tmp_path, iterations=200), InterruptAt())
    assert result.summary["complete"] is False and result.summary["iterations"] < 200
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
    assert load_layout(tmp_path / "layout.yaml").metadata["complete"] is False
    resumed = run_planner("joint", plan_request(tmp_path, iterations=200, resume=True))
    assert resumed.summary["complete"] is True and resumed.summary["iterations"] == 200


def test_bad_requests_are_config_errors(tmp_path, tiny_profile):
    with pytest.raises(ConfigError, match="--reg"):
        run_planner("joint", plan_request(tmp_path, iterations=10, reg="sometimes"))
    with pytest.raises(ConfigError, match="--profile"):
        run_planner("joint", plan_request(tmp_path, iterations=10, profile="huge"))
    with pytest.raises(ConfigError, match="checkpoint"):
        run_planner("joint", plan_request(tmp_path / "empty", iterations=10, resume=True))
    req = plan_request(tmp_path, iterations=10)
    with pytest.raises(ConfigError, match="--channels.*one entry per beacon"):
        run_planner("joint", replace(req, profile=find_profile("log_distance"), channels=4))
    with pytest.raises(ConfigError, match="channels"):
        run_planner("joint", replace(req, channels=4))
    with pytest.raises(ConfigError, match="--iterations"):
        joint.config_from_options({"iterations": 0})


def test_flags_parse_into_the_config():
    import argparse
    from beacon_planner.options import add_arguments
    parser = argparse.ArgumentParser()
    add_arguments(joint.JointOptions, parser)
    args = parser.parse_args(["--reg", "fixed:0.05", "--iterations", "40", "--profile", "paper", "--resume"])
    config = joint.config_from_options(vars(args), seed=3)
    assert config.reg.kind == "fixed" and config.reg.weight == 0.05
    assert config.budget.iterations == 40 and config.budget.minutes is None
    assert config.profile.name == "paper" and config.seed == 3
    assert joint.config_from_options({}).budget.minutes == joint.DEFAULT_MINUTES


def test_a_killed_joint_plan_resumes_from_its_last_checkpoint(tmp_path):
    """
    A killed joint plan resumes from its last checkpoint.

    SIGKILL (no chance to save) a ``beacon plan --method joint`` seconds into training: the time-based
    checkpoint is there from the first seconds on, and ``--resume`` finishes the run from it.
    """
    from beacon_cli.main import main
    from ros_helpers import node_command
    out = tmp_path / "joint"
    args = ["plan", "--method", "joint", "--floorplan", "hall", "--minutes", "0.25", "--checkpoint-seconds", "1",
            "--seed", "4", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(node_command("beacon") + args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    checkpoint = out / "checkpoint.pt"
    deadline = time.monotonic() + 90
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if checkpoint.is_file() and torch.load(checkpoint, weights_only=True)["iteration"] > 0:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[0].decode()[-2000:]  # still training when killed
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    saved = torch.load(checkpoint, weights_only=True)
    assert 0 < saved["iteration"] and 0 < saved["seconds"] < 15.0
    assert not (out / "model.pt").exists() and not [p for p in os.listdir(out) if p.endswith(".tmp")]
    assert main(args + ["--resume"]) == 0
    history = list(csv.DictReader((out / "training.csv").open()))
    assert int(history[-1]["iteration"]) > saved["iteration"]
    assert torch.load(out / "model.pt", weights_only=True)["metadata"]["training"]["complete"] is True
