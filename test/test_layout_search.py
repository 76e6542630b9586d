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

"""The Bayes-scored layout search: its score is the bayes estimator's RMSE, moves only help, the trainer runs it."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from beacon_localizer.bayes import GridBayesEstimator
from beacon_planner import joint, layout_search
from beacon_planner.base import NullProgress
from beacon_planner.layout_search import (LayoutScore, LayoutScorer, SearchConfig, SearchState, neighbour_table,
                                          search_layout)
from beacon_planner.training import Trainer
from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout
from beacon_sim.scene import Scene, find_profile

from test_joint import single_torch_thread, tiny_config, tiny_plan  # noqa: F401 (autouse fixture)

pytestmark = pytest.mark.timeout(120)
SMALL = SearchConfig(test_points=300, refresh_every=40, grid_step=0.02)


@pytest.fixture(scope="module")
def scorer() -> LayoutScorer:
    plan = tiny_plan()
    return LayoutScorer(plan, find_profile("nbp_paper").model, plan.candidates, 8, SMALL, seed=3)


def test_score_is_the_bayes_estimators_rmse_on_the_same_readings(scorer):
    plan, profile = tiny_plan(), find_profile("nbp_paper")
    sites, channels = np.array([0, 7, 14, 22, 29]), np.array([0, 1, 2, 1, 3])
    layout = Layout(positions=plan.candidates[sites], channel=channels, tx_power_db=np.zeros(5), channels=8)
    estimator = GridBayesEstimator(Scene(plan, profile, layout), grid_step=SMALL.grid_step)
    assignment = torch.zeros((len(plan.candidates), 8), dtype=torch.float64)  # every site; unused rows zero
    assignment[torch.as_tensor(sites), torch.as_tensor(channels)] = 1.0
    gen = torch.Generator()
    gen.manual_seed(scorer.seed * 1_000_003 + scorer.round)
    rss = profile.model.sample_from_terms(scorer.terms, assignment, gen)
    truth = scorer.points.numpy()
    est = estimator.estimate(rss.numpy()).position
    expected = float(np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=1))))
    exact = LayoutScorer(plan, profile.model, plan.candidates, 8, replace(SMALL, precision="float64"), seed=3)
    exact.round = scorer.round
    assert exact.score(sites, channels) == pytest.approx(expected, rel=1e-9)  # the estimator's own arithmetic
    assert scorer.score(sites, channels) == pytest.approx(expected, rel=1e-5)  # the default: float32 posteriors
    assert scorer.score(sites, channels) == scorer.score(sites, channels)  # common random numbers
    order = np.array([3, 0, 4, 1, 2])
    assert scorer.score(sites[order], channels[order]) == pytest.approx(scorer.score(sites, channels), rel=1e-6)
    assert exact.score(sites[order], channels[order]) == pytest.approx(expected, rel=1e-12)  # order plays no part


def test_float32_posteriors_score_like_float64_and_fall_back_where_a_term_outgrows_float32(scorer, monkeypatch):
    plan, model = tiny_plan(), find_profile("nbp_paper").model
    exact = LayoutScorer(plan, model, plan.candidates, 8, replace(SMALL, precision="float64"), seed=3)
    rng = np.random.default_rng(5)
    scorer.round = exact.round = 0
    took = []
    for _ in range(6):
        sites = rng.choice(len(plan.candidates), 6, replace=False)
        channels = rng.integers(8, size=6)
        single, double = scorer.evaluate(sites, channels).errors, exact.evaluate(sites, channels).errors
        # each reading's posterior mean to a thousandth of the 0.02 cell, so the paired tests decide alike
        assert np.abs(np.sqrt(single) - np.sqrt(double)).max() < 2e-5
        assert np.sqrt(single.mean()) == pytest.approx(np.sqrt(double.mean()), rel=1e-5)
        # the round's readings are one block: float32 unless one of its terms X_bk T_pk outgrows SINGLE_TERM_MAX
        trial = layout_search._Trial(exact, sites, channels)
        x, _ = trial.measurement.design(exact._readings(sites, channels), trial.tables)
        centred = trial.tables.stacked - trial.tables.stacked.mean(0)
        largest = float((x.abs()[:, None, :] * centred.abs()[None]).max())
        took.append(largest <= layout_search.SINGLE_TERM_MAX)
        assert np.array_equal(single, double) == (not took[-1])
    assert any(took) and not all(took)  # (these six layouts exercise both paths)
    corner = np.argsort(np.hypot(*plan.candidates.T))[:4]
    a = search_layout(scorer, corner, np.zeros(4, dtype=np.int64), seed=0, evaluations=35)
    scorer.round = 0
    b = search_layout(exact, corner, np.zeros(4, dtype=np.int64), seed=0, evaluations=35)
    assert np.array_equal(a.sites, b.sites) and np.array_equal(a.channels, b.channels) and a.accepted == b.accepted
    # A term float32 cannot hold (here: every term) sends its block of readings to float64: the exact scores.
    monkeypatch.setattr(layout_search, "SINGLE_TERM_MAX", 0.0)
    exact.round = scorer.round = 0
    assert np.array_equal(scorer.evaluate(sites, channels).errors, exact.evaluate(sites, channels).errors)
    with pytest.raises(ConfigError, match="precision"):
        LayoutScorer(plan, model, plan.candidates, 8, replace(SMALL, precision="half"))


def test_each_round_has_its_own_test_points_and_a_round_comes_back_the_same(scorer):
    scorer.round = 0
    first, terms = scorer.points.clone(), scorer.terms
    sites, channels = np.array([0, 7, 14, 22, 29]), np.array([0, 1, 2, 1, 3])
    score = scorer.score(sites, channels)
    scorer.next_round()
    assert scorer.points.shape == first.shape and not torch.equal(scorer.points, first)
    assert scorer.score(sites, channels) != score
    scorer.round = 0  # a resumed search's round: the same points, terms and readings again
    assert torch.equal(scorer.points, first) and torch.equal(scorer.terms, terms)
    assert scorer.score(sites, channels) == score


def test_a_move_is_kept_only_when_it_gains_more_than_z_paired_standard_errors():
    current = LayoutScore(np.array([[1.0, 1.0, 1.0, 1.0]]))
    even = LayoutScore(np.array([[0.9, 0.9, 0.9, 0.9]]))  # every reading gains: no spread, any z passes
    assert even.beats(current, 0.0) and even.beats(current, 5.0)
    assert not current.beats(even, 0.0) and not current.beats(current, 0.0)
    # The same mean, from one reading alone. Score sqrt(0.9) - 1 = -0.05132; paired d_n = (e' - e) / (2 sqrt(1)) =
    # (-0.5, 0.1, 0.1, 0.1): std 0.25981, standard error 0.12990, so the move passes for z < 0.3951.
    lucky = LayoutScore(np.array([[0.0, 1.2, 1.2, 1.2]]))
    assert lucky.value == pytest.approx(np.sqrt(0.9))
    assert lucky.beats(current, 0.0) and lucky.beats(current, 0.39) and not lucky.beats(current, 0.40)
    # Two terms (robust): S = (sqrt(mean a) + sqrt(mean b)) / 2, each term's differences scaled by its own RMSE.
    both = LayoutScore(np.array([[1.0, 1.0], [4.0, 4.0]]))
    assert both.value == pytest.approx(1.5)
    assert LayoutScore(np.array([[1.0, 1.0], [3.0, 3.0]])).beats(both, 3.0)
    assert not LayoutScore(np.array([[1.0, 1.0], [0.0, 8.0]])).beats(both, 0.0)  # equal mean b: no gain


@pytest.mark.parametrize("robust", [0, 1])
def test_a_staged_trial_gets_the_full_score_or_is_dropped_where_a_stage_finds_it_worse(scorer, robust):
    plan = tiny_plan()
    scorer.round = 0
    staged = LayoutScorer(plan, scorer.model, plan.candidates, 8, replace(SMALL, robust=robust), seed=3)
    spread, spread_channels = np.array([0, 7, 14, 22, 29]), np.array([0, 1, 2, 1, 3])
    corner = np.argsort(np.hypot(*plan.candidates.T))[:5]  # crowded in one corner, one channel: clearly worse
    crowded = np.zeros(5, dtype=np.int64)
    good, bad = staged.evaluate(spread, spread_channels), staged.evaluate(corner, crowded)
    n = good.errors.shape[1]
    assert good.errors.shape == (1 + robust, n) == bad.errors.shape
    # A survivor's score is evaluate's, reading by reading: the stages' ranges of readings make up the whole round.
    survivor = staged.challenge(bad, spread, spread_channels)
    # (float32 products of other row counts round differently, at a millionth; float64 ones agree to the bit)
    assert survivor is not None and np.allclose(survivor.errors, good.errors, rtol=1e-5, atol=0.0)
    exact = LayoutScorer(plan, scorer.model, plan.candidates, 8, replace(SMALL, robust=robust, precision="float64"),
                         seed=3)
    assert np.allclose(exact.challenge(bad, spread, spread_channels).errors,
                       exact.evaluate(spread, spread_channels).errors, rtol=1e-12, atol=0.0)
    # The first stage (a quarter of the readings, z 1) sees the crowded layout lose and drops it there.
    quarter = round(SMALL.futility[0][0] * n)
    assert bad.prefix(quarter).worse_than(good.prefix(quarter), SMALL.futility[0][1])
    assert staged.challenge(good, corner, crowded) is None
    # Without stages every trial is scored in full.
    full = LayoutScorer(plan, scorer.model, plan.candidates, 8, replace(SMALL, robust=robust, futility=()), seed=3)
    assert np.array_equal(full.challenge(good, corner, crowded).errors, bad.errors)


def test_worse_than_mirrors_beats():
    current = LayoutScore(np.array([[1.0, 1.0, 1.0, 1.0]]))
    unlucky = LayoutScore(np.array([[2.0, 0.8, 0.8, 0.8]]))  # the same spread as `lucky` above, the other way
    # Score sqrt(1.1) - 1 = 0.04881; d_n = (0.5, -0.1, -0.1, -0.1): standard error 0.12990, so worse for z < 0.3757.
    assert unlucky.worse_than(current, 0.0) and unlucky.worse_than(current, 0.37)
    assert not unlucky.worse_than(current, 0.38) and not current.worse_than(unlucky, 0.0)
    assert not current.worse_than(current, 0.0)
    assert unlucky.prefix(1).errors.tolist() == [[2.0]]


def test_neighbours_are_the_sites_within_the_radius():
    grid = np.array([[x, y] for x in range(3) for y in range(3)], float)
    table = neighbour_table(grid, 1.5)
    assert sorted(table[4].tolist()) == [0, 1, 2, 3, 5, 6, 7, 8]  # centre: all eight
    assert sorted(table[0].tolist()) == [1, 3, 4]  # corner: its three
    assert sorted(neighbour_table(grid, 1.0)[0].tolist()) == [1, 3]


def test_search_improves_a_bad_layout_and_keeps_the_count(scorer):
    plan = tiny_plan()
    corner = np.argsort(np.hypot(*plan.candidates.T))[:4]  # four beacons crowded in one corner, one channel
    channels = np.zeros(4, dtype=np.int64)
    scorer.round = 0
    start = scorer.score(corner, channels)
    result = search_layout(scorer, corner, channels, seed=0, evaluations=35)  # no refresh within 35
    assert result.evaluations == 35 and result.accepted >= 3
    assert len(result.sites) == 4 and len(set(result.sites.tolist())) == 4
    assert result.initial_score == pytest.approx(start)
    assert result.score < 0.8 * start
    scorer.round = 0
    assert scorer.score(result.sites, result.channels) == pytest.approx(result.score)
    again = search_layout(scorer, corner, channels, seed=0, evaluations=35)  # scorer.round is 0 again
    assert np.array_equal(again.sites, result.sites) and np.array_equal(again.channels, result.channels)


def test_the_search_keeps_only_the_moves_its_acceptance_test_passes(scorer):
    plan = tiny_plan()
    corner = np.argsort(np.hypot(*plan.candidates.T))[:4]  # crowded in one corner: real gains are easy
    channels = np.zeros(4, dtype=np.int64)

    def search(z):
        one = LayoutScorer(plan, scorer.model, plan.candidates, 8, replace(SMALL, accept_z=z), seed=3)
        return search_layout(one, corner, channels, seed=0, evaluations=35)

    strict = search(1.0)  # the default: real gains pass it
    assert strict.accepted >= 3 and strict.score < 0.8 * strict.initial_score
    frozen = search(1e6)  # no real move gains a million standard errors: the layout stays as it was
    assert frozen.accepted == 0 and frozen.score == frozen.initial_score
    assert np.array_equal(frozen.sites, np.sort(corner))


def test_add_moves_fill_up_to_max_beacons_and_no_further(scorer):
    scorer.round = 0
    result = search_layout(scorer, np.array([3, 26]), np.array([0, 1]), seed=1, max_beacons=4, evaluations=60)
    assert 2 < len(result.sites) <= 4
    scorer.round = 0
    same = search_layout(scorer, np.array([3, 26]), np.array([0, 1]), seed=1, evaluations=60)
    assert len(same.sites) == 2


def test_remove_moves_drop_beacons_that_only_interfere():
    # One channel: every beacon's signal adds to one sum with a random phase, so each extra beacon blurs the others.
    plan = tiny_plan()
    one = LayoutScorer(plan, find_profile("nbp_paper").model, plan.candidates, 1,
                       replace(SMALL, remove_move=0.5, min_beacons=1), seed=3)
    crowd, channels = np.array([0, 4, 8, 12, 16, 20, 24, 28]), np.zeros(8, dtype=np.int64)
    result = search_layout(one, crowd, channels, seed=0, evaluations=30)
    assert len(result.sites) < 8 and result.score < result.initial_score
    floor = search_layout(LayoutScorer(plan, find_profile("nbp_paper").model, plan.candidates, 1,
                                       replace(SMALL, remove_move=1.0, min_beacons=5), seed=3),
                          crowd, channels, seed=0, evaluations=30)
    assert len(floor.sites) == 5  # every move a removal: they help down to min_beacons and stop there


def test_a_stopped_search_resumes_exactly_from_its_checkpointed_state(scorer, tmp_path):
    plan = tiny_plan()
    corner = np.argsort(np.hypot(*plan.candidates.T))[:4]
    channels = np.zeros(4, dtype=np.int64)
    scorer.round = 0
    straight = search_layout(scorer, corner, channels, seed=2, max_beacons=6, evaluations=55)  # refresh at 40
    scorer.round = 0
    seen = []
    first = search_layout(scorer, corner, channels, seed=2, max_beacons=6, evaluations=55,
                          should_stop=lambda: bool(seen) and seen[-1] >= 23,
                          report=lambda state: seen.append(state.evaluations))
    assert first.evaluations == 23
    torch.save({"search_state": first.to_dict()}, tmp_path / "state.pt")  # as the trainer checkpoints it
    saved = SearchState.from_dict(torch.load(tmp_path / "state.pt", weights_only=True)["search_state"])
    scorer.round = 5  # a fresh scorer's round does not matter: the state carries its own
    resumed = search_layout(scorer, np.array([0]), np.array([0]), seed=2, max_beacons=6, evaluations=55,
                            resume=saved)
    assert resumed.evaluations == 55 and resumed.round == straight.round == 1
    assert np.array_equal(resumed.sites, straight.sites) and np.array_equal(resumed.channels, straight.channels)
    assert resumed.score == straight.score and resumed.accepted == straight.accepted


def test_trainer_stopped_mid_search_resumes_to_the_same_result(tmp_path):
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    config = replace(tiny_config(300, checkpoint_seconds=1e9), search=SMALL)
    straight = Trainer(plan, model, plan.candidates, 8, config)
    assert straight.run() and straight.search_result.evaluations == 12

    class StopInSearch(NullProgress):
        def __init__(self, trainer):
            self.trainer = trainer

        def cancelled(self):
            state = self.trainer.search_state
            return state is not None and state.evaluations >= 5

    first = Trainer(plan, model, plan.candidates, 8, config)
    assert not first.run(StopInSearch(first), tmp_path / "checkpoint.pt")
    assert first.search_result is None and first.search_summary["finished"] is False
    assert first.search_summary["evaluations"] == 5
    sites, channels = first.current_hard_layout()  # the run's output is the search's best so far
    assert np.array_equal(sites.numpy(), first.search_state.sites)
    resumed = Trainer(plan, model, plan.candidates, 8, config)
    resumed.load_checkpoint(tmp_path / "checkpoint.pt")
    assert resumed.search_state.evaluations == 5 and resumed.run()
    assert resumed.search_summary == straight.search_summary
    assert torch.equal(resumed.hard_sites, straight.hard_sites)
    assert torch.equal(resumed.hard_channels, straight.hard_channels)
    for (k, v), (_, w) in zip(resumed.network.state_dict().items(), straight.network.state_dict().items()):
        assert torch.equal(v, w), k


def test_trainer_searches_after_hardening_and_outputs_the_searched_layout():
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    config = replace(tiny_config(300), search=SMALL)
    trainer = Trainer(plan, model, plan.candidates, 8, config)
    assert trainer.search_evaluations() == round(0.4 * 300 / 10)
    trainer.run()
    result = trainer.search_result
    assert result is not None and result.evaluations == trainer.search_evaluations()
    sites, channels = trainer.current_hard_layout()
    assert np.array_equal(sites.numpy(), result.sites) and np.array_equal(channels.numpy(), result.channels)
    assert result.score <= result.initial_score or result.evaluations >= SMALL.refresh_every
    off = Trainer(plan, model, plan.candidates, 8, replace(config, search_fraction=0.0))
    off.run()
    assert off.search_result is None


def test_a_slow_cpu_moves_search_budget_to_the_final_training(tmp_path):
    """
    Where steps are slow, the search hands budget to the final training.

    With a 15-minute budget (hard at 0.3, search 0.4), the final training should get HARD_PHASE_STEPS steps at the
    measured rate: 100 steps/s needs 0.22 of the budget (the configured 0.3 stands), 50 steps/s 0.44 (the search
    shrinks to 0.256), 15 steps/s more than the search can give (it keeps half its share). The share is settled by
    the rate of the first RATE_PROBE_STEPS steps on the frozen layout (not the slower joint phase's), and a
    checkpoint keeps it, settled or not.
    """
    from beacon_planner.training import Budget
    from beacon_planner.training.trainer import HARD_PHASE_STEPS, MIN_SEARCH_SHARE, RATE_PROBE_STEPS
    plan = tiny_plan()
    model = find_profile("nbp_paper").model
    config = replace(tiny_config(300), budget=Budget(minutes=15.0), search=SMALL)
    trainer = Trainer(plan, model, plan.candidates, 8, config)
    assert trainer.search_fraction == 0.4
    for rate, expected in ((100.0, 0.4), (50.0, 1.0 - 0.3 - HARD_PHASE_STEPS / (50.0 * 900)),
                           (15.0, MIN_SEARCH_SHARE * 0.4)):
        trainer.seconds, trainer.iteration = 270.0, int(270 * rate)
        assert trainer.adapted_search_fraction() == pytest.approx(expected), rate
    assert 0.2 < 1.0 - 0.3 - HARD_PHASE_STEPS / (50.0 * 900) < 0.4  # the middle case is neither bound
    trainer.seconds, trainer.iteration = 270.0, int(270 * 15.0)  # a slow joint phase ...
    trainer.harden()
    assert not trainer.split_settled and trainer.search_fraction == 0.4 and trainer.search_summary is None
    trainer.save_checkpoint(tmp_path / "probe.pt")
    probing = Trainer(plan, model, plan.candidates, 8, config)
    probing.load_checkpoint(tmp_path / "probe.pt")
    assert not probing.split_settled and probing.hard_start == (int(270 * 15.0), 270.0)
    trainer.seconds += RATE_PROBE_STEPS / 50.0  # ... then hard steps at 50 steps/s
    trainer.iteration += RATE_PROBE_STEPS
    trainer.settle_split()
    middle = 1.0 - 0.3 - HARD_PHASE_STEPS / (50.0 * 900)
    assert trainer.split_settled and trainer.search_fraction == pytest.approx(middle)
    trainer.save_checkpoint(tmp_path / "checkpoint.pt")
    resumed = Trainer(plan, model, plan.candidates, 8, config)
    resumed.load_checkpoint(tmp_path / "checkpoint.pt")
    assert resumed.split_settled and resumed.search_fraction == pytest.approx(middle)

    run = Trainer(plan, model, plan.candidates, 8, replace(config, budget=Budget(minutes=0.1)))
    assert run.run() and run.split_settled and run.search_result is not None
    assert run.search_summary["budget_fraction"] == pytest.approx(run.search_fraction)
    both = replace(config, budget=Budget(iterations=300, minutes=15.0))  # an iteration budget: the same everywhere
    counted = Trainer(plan, model, plan.candidates, 8, both)
    counted.seconds, counted.iteration = 270.0, 4050
    assert counted.adapted_search_fraction() == 0.4


def test_search_flags_parse_and_bad_values_are_config_errors():
    config = joint.config_from_options({"iterations": 10, "search": 0.3, "hard_fraction": 0.4})
    assert config.search_fraction == 0.3 and config.hard_fraction == 0.4

    def split(kind="interference", max_beacons=25, **options):
        config = joint.config_from_options({"iterations": 10, **options}, kind=kind, max_beacons=max_beacons)
        return config.hard_fraction, config.search_fraction

    # Capped interference plans whose steps run in float32 on a CPU freeze early and search long; bfloat16 steps (3x
    # the relaxation's steps), uncapped plans (the search adds no beacon there) and log-distance plans keep (0.3, 0.4).
    assert split(precision="float32") == (0.1, 0.8)
    assert split(precision="float32", max_beacons=None) == (0.3, 0.4)
    assert split(precision="bfloat16") == (0.3, 0.4)
    assert split("log_distance", precision="float32") == split("log_distance", precision="bfloat16") == (0.3, 0.4)
    assert split(precision="float32", search=0.5) == (0.1, 0.5)  # each flag overrides its own default only
    assert split(precision="float32", hard_fraction=0.2) == (0.2, 0.8)
    assert split(precision="float32", hard_fraction=0.3) == (0.3, 0.7)  # a later freeze: the default fits in
    assert split(profile="paper", precision="float32") == (0.9, 0.0)  # the paper's recipe
    for options, flag in (({"search": 1.5}, "--search"), ({"hard_fraction": -0.1}, "--hard-fraction"),
                          ({"search": "lots"}, "--search"), ({"search": 0.6, "hard_fraction": 0.6}, "--search")):
        with pytest.raises(ConfigError, match=flag):
            joint.config_from_options({"iterations": 10, **options})
