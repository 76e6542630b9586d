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
Tests of the APEC planner.

APEC: pairwise LDA/QDA error probabilities vs Monte Carlo, the predictive variances vs a hierarchical simulation,
the expected loss, greedy vs exhaustive search, the planner's output files and bad-input errors.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
import yaml

from beacon_localizer.survey_plan import load_survey_plan, survey_plan_from_dict
from beacon_planner.apec import config_from_request
from beacon_planner.apec_model import (ApecConfig, all_router_sets, build_problem, compositions, exhaustive_allocation,
                                       expected_loss, greedy_allocation, pair_error_probability, pair_probabilities,
                                       predictive_variances, region_neighbors, simulate_actual_loss, solve,
                                       survey_points, uniform_allocation)
from beacon_planner.base import PlanRequest, run_planner
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import read_yaml
from beacon_sim.floorplan import floorplan_from_dict, load_floorplan
from beacon_sim.propagation import profile_from_dict
from beacon_sim.scene import find_floorplan, find_profile

MC_SAMPLES = 200_000


@pytest.fixture(scope="module")
def toy():
    return find_floorplan("apec_toy")


@pytest.fixture(scope="module")
def log_distance():
    return find_profile("log_distance")


@pytest.fixture(scope="module")
def problem(toy, log_distance):
    return build_problem(toy, log_distance, rho=0.5)


def monte_carlo_error(mu_true, mu_other, var_true, var_other, rng) -> tuple[float, float]:
    """Share of x ~ N(mu_true, var_true I) that the Bayes rule between the two isotropic Gaussians calls 'other'."""
    k = len(mu_true)
    x = mu_true + math.sqrt(var_true) * rng.standard_normal((MC_SAMPLES, k))
    log_true = -0.5 * ((x - mu_true) ** 2).sum(1) / var_true - 0.5 * k * math.log(var_true)
    log_other = -0.5 * ((x - mu_other) ** 2).sum(1) / var_other - 0.5 * k * math.log(var_other)
    p = float(np.mean(log_other > log_true))
    return p, math.sqrt(max(p * (1 - p), 1e-12) / MC_SAMPLES)


# ---- pairwise probabilities ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("k, distance", [(1, 1.0), (3, 2.5), (5, 0.4)])
def test_lda_probability_matches_gaussian_cdf_and_monte_carlo(k, distance):
    rng = np.random.default_rng(k)
    var_t, var_o = predictive_variances(4, 4, 0.5)
    assert var_t == pytest.approx(var_o)  # equal counts: equal predictive variances, linear boundary
    mu_t = np.zeros(k)
    mu_o = rng.standard_normal(k)
    mu_o *= distance / np.linalg.norm(mu_o)
    p = float(pair_error_probability(distance**2, var_t, var_o, k))
    # Phi(-|D| / (2 s)) by hand: 0.5 erfc(|D| / (2 s sqrt 2))
    assert p == pytest.approx(0.5 * math.erfc(distance / (2 * math.sqrt(var_t) * math.sqrt(2))), rel=1e-12)
    mc, se = monte_carlo_error(mu_t, mu_o, var_t, var_o, rng)
    assert abs(p - mc) < 4 * se + 1e-4


@pytest.mark.parametrize("n_true, n_other, k, distance, rho", [
    (1, 6, 1, 0.8, 0.0),  # true region surveyed less: wider predictive, r > 1
    (2, 9, 3, 1.5, 0.5),
    (7, 1, 2, 1.2, 0.5),  # r < 1
    (10, 2, 3, 0.3, 0.8),
    (3, 5, 4, 0.0, 0.3),  # identical means: only the variances differ
])
def test_qda_probability_matches_monte_carlo(n_true, n_other, k, distance, rho):
    rng = np.random.default_rng(n_true * 100 + n_other)
    var_t, var_o = predictive_variances(n_true, n_other, rho)
    assert abs(var_t / var_o - 1) > 1e-3  # unequal counts: quadratic boundary
    mu_t = np.zeros(k)
    mu_o = np.zeros(k)
    mu_o[0] = distance
    p = float(pair_error_probability(distance**2, var_t, var_o, k))
    mc, se = monte_carlo_error(mu_t, mu_o, var_t, var_o, rng)
    assert abs(p - mc) < 4 * se + 1e-4, (p, mc, se)


def test_qda_tends_to_lda_as_the_variances_meet():
    lda = float(pair_error_probability(2.0, 1.5, 1.5, 3))
    for eps in (1e-2, 1e-3, -1e-3, -1e-2):
        qda = float(pair_error_probability(2.0, 1.5 * (1 + eps), 1.5, 3))
        assert qda == pytest.approx(lda, abs=20 * abs(eps) * lda)
        assert qda != lda  # really the QDA branch


def test_predictive_variance_matches_hierarchical_simulation():
    """
    Predictive variances match a hierarchical simulation.

    Theta ~ N(0, sigma^2 [[1, rho], [rho, 1]]), survey means ~ N(theta, sigma^2 / n); a new fingerprint of region m
    minus the posterior mean of theta_m (Gaussian conditioning, computed here with plain linear algebra).
    """
    rng = np.random.default_rng(7)
    sigma, rho, n = 3.0, 0.6, np.array([2, 5])
    prior = sigma**2 * np.array([[1, rho], [rho, 1]])
    theta = rng.multivariate_normal([0, 0], prior, size=MC_SAMPLES)
    means = theta + rng.standard_normal((MC_SAMPLES, 2)) * sigma / np.sqrt(n)
    gain = prior @ np.linalg.inv(prior + np.diag(sigma**2 / n))
    posterior_mean = means @ gain.T
    fresh = theta + sigma * rng.standard_normal((MC_SAMPLES, 2))
    empirical = (fresh - posterior_mean).var(0) / sigma**2
    v_m, v_l = predictive_variances(n[0], n[1], rho)
    assert empirical == pytest.approx([v_m, v_l], rel=0.015)
    assert v_m > v_l  # fewer fingerprints: wider predictive


# ---- expected loss -------------------------------------------------------------------------------------------------
def test_toy_neighbours_come_from_shared_walls(toy):
    names = [r.name for r in toy.regions]
    got = {frozenset((names[i], names[j])) for i, ns in enumerate(region_neighbors(toy)) for j in ns}
    assert got == {frozenset(p) for p in ("AB", "BC", "AD", "BD", "BE", "CE", "DE")}


def test_corner_contact_is_not_a_neighbour_and_lists_are_symmetrised():
    square = lambda x, y: [[x, y], [x + 1, y], [x + 1, y + 1], [x, y + 1]]  # noqa: E731
    regions = [{"name": "sw", "polygon": square(0, 0)}, {"name": "se", "polygon": square(1, 0)},
               {"name": "nw", "polygon": square(0, 1)}, {"name": "ne", "polygon": square(1, 1)}]
    data = {"extent": {"width": 2, "height": 2}, "candidates": {"grid": [2, 2]}, "regions": regions}
    assert region_neighbors(floorplan_from_dict(data, "grid.yaml")) == ((1, 2), (0, 3), (0, 3), (1, 2))
    regions[0] = dict(regions[0], neighbors=["ne"])  # an explicit list joins corner-touching regions, both ways;
    # the geometric neighbours se and nw keep sw in their lists, and the union puts them back into sw's
    assert region_neighbors(floorplan_from_dict(data, "grid.yaml")) == ((1, 2, 3), (0, 3), (0, 3), (0, 1, 2))


def test_expected_loss_is_the_weighted_sum_of_pair_probabilities(problem):
    routers, counts = np.array([0, 4, 8]), np.array([1, 3, 2, 5, 4])
    total = 0.0
    for i, ns in enumerate(problem.neighbors):
        for j in ns:
            d2 = float(((problem.region_mean_db[i, routers] - problem.region_mean_db[j, routers]) ** 2).sum())
            v_i, v_j = predictive_variances(counts[i], counts[j], problem.rho)
            p = float(pair_error_probability(d2 / problem.sigma_db**2, v_i, v_j, len(routers)))
            total += problem.frequency[i] * problem.priority[j] * p
    assert expected_loss(problem, routers, counts) == pytest.approx(total, rel=1e-12)
    assert pair_probabilities(problem, routers, counts)[0, 2] == 0.0  # A and C are not neighbours
    assert problem.frequency.sum() == pytest.approx(1.0)


def test_more_fingerprints_and_more_routers_lower_the_loss(problem):
    losses = [expected_loss(problem, [0, 4, 8], np.full(5, n)) for n in range(1, 6)]
    assert np.all(np.diff(losses) < 0)
    assert expected_loss(problem, [0, 4, 8, 2], np.full(5, 3)) < expected_loss(problem, [0, 4, 8], np.full(5, 3))
    batch = expected_loss(problem, all_router_sets(9, 3)[:5], compositions(8, 5))
    assert batch.shape == (5, 35)


def test_compositions_enumerate_every_allocation():
    allocs = compositions(9, 4)
    assert len(allocs) == math.comb(8, 3)
    assert np.all(allocs.sum(1) == 9) and allocs.min() == 1
    assert len(np.unique(allocs, axis=0)) == len(allocs)
    assert len(compositions(3, 4, minimum=0)) == math.comb(6, 3)
    assert uniform_allocation(5, 12).tolist() == [3, 3, 2, 2, 2]


# ---- search --------------------------------------------------------------------------------------------------------
def test_greedy_equals_exhaustive_on_a_tiny_case(problem):
    base = dict(routers=2, fingerprints=9, decouple=0)
    exhaustive = solve(problem, ApecConfig(exhaustive=True, **base))
    greedy = solve(problem, ApecConfig(batch=1, candidates=5, **base))
    assert greedy.loss == pytest.approx(exhaustive.loss, rel=1e-12)
    assert greedy.routers.tolist() == exhaustive.routers.tolist()
    assert exhaustive.evaluations > greedy.evaluations


def test_greedy_never_beats_exhaustive_per_router_set(problem):
    rng = np.random.default_rng(3)
    gaps = []
    for routers in all_router_sets(9, 3)[::7]:
        best = exhaustive_allocation(problem, routers, 12)
        assert best.counts.sum() == 12 and best.counts.min() >= 1
        for batch, candidates in ((1, 5), (2, 4), (3, 6)):
            g = greedy_allocation(problem, routers, 12, batch=batch, candidates=candidates, rng=rng)
            assert g.counts.sum() == 12 and g.counts.min() >= 1
            assert g.loss >= best.loss - 1e-12
            assert g.loss == pytest.approx(expected_loss(problem, routers, g.counts), rel=1e-12)
            gaps.append(g.loss / best.loss - 1)
    assert np.mean(gaps) < 0.05


def _greedy_by_full_loss(problem, routers, total, batch, candidates, rng):
    """APEC Greedy with every candidate's eq. 11 computed over all pairs: the reference of the incremental one."""
    from beacon_planner.apec_model import loss_from_dist2, router_dist2
    dist2 = router_dist2(problem, np.asarray(routers)[None])
    n = problem.num_regions
    counts, remaining = np.ones(n, dtype=int), total - n
    while remaining > 0:
        step = min(batch, remaining)
        if math.comb(n + step - 1, step) <= candidates:
            increments = compositions(step, n, minimum=0)
        else:
            increments = (rng.integers(0, n, size=(candidates, step))[:, :, None] == np.arange(n)).sum(1)
        trial = counts + increments
        counts = trial[int(np.argmin(loss_from_dist2(problem, dist2, trial, len(routers))[0]))]
        remaining -= step
    return counts


@pytest.mark.parametrize("batch, candidates", [(1, 10), (3, 6), (2, 200)])
def test_greedy_picks_what_the_full_loss_picks_on_a_building(log_distance, batch, candidates):
    """The greedy step updates only the pairs a placement touches; its choices match the full recomputation."""
    from beacon_sim.buildings import office_building
    problem = build_problem(office_building(36.0, 30.0, regions=True, candidate_spacing=4.0), log_distance)
    assert problem.num_regions == 26 and len(problem.pair_true) > 60
    for seed, routers in enumerate(([0, 7, 20], [3, 11, 30, 33])):
        total = 3 * problem.num_regions
        got = greedy_allocation(problem, routers, total, batch=batch, candidates=candidates,
                                rng=np.random.default_rng(seed))
        want = _greedy_by_full_loss(problem, routers, total, batch, candidates, np.random.default_rng(seed))
        assert got.counts.tolist() == want.tolist() and got.counts.sum() == total
        assert got.loss == pytest.approx(expected_loss(problem, routers, got.counts), rel=1e-12)


def test_search_is_seeded(problem):
    config = ApecConfig(routers=3, fingerprints=15, batch=2, candidates=3, seed=11)
    a, b = solve(problem, config), solve(problem, config)
    assert a.loss == b.loss and a.counts.tolist() == b.counts.tolist() and a.routers.tolist() == b.routers.tolist()


def test_decoupling_recovers_the_jointly_best_router_set(problem):
    joint = solve(problem, ApecConfig(routers=3, fingerprints=15, exhaustive=True, decouple=0))
    decoupled = solve(problem, ApecConfig(routers=3, fingerprints=15, decouple=5))
    assert decoupled.optimised_sets == 5 and joint.optimised_sets == 84
    assert decoupled.routers.tolist() == joint.routers.tolist()
    assert decoupled.loss == pytest.approx(joint.loss, rel=1e-9)


def test_a_better_plan_has_a_lower_simulated_loss(problem):
    sets = all_router_sets(9, 3)
    uniform = uniform_allocation(5, 15)
    ranked = sets[np.argsort(expected_loss(problem, sets, uniform))]
    rng = np.random.default_rng(0)
    best = simulate_actual_loss(problem, ranked[0], uniform, rng, tests_per_region=200, surveys=3)
    worst = simulate_actual_loss(problem, ranked[-1], uniform, rng, tests_per_region=200, surveys=3)
    assert np.allclose(best.confusion.sum(1), 1.0)
    assert best.loss < worst.loss and best.error_rate < worst.error_rate


def test_survey_points_are_spread_inside_the_region(problem):
    shape = problem.region_shapes[3]
    a = survey_points(shape, 6, np.random.default_rng(5))
    b = survey_points(shape, 6, np.random.default_rng(5))
    assert np.array_equal(a, b)
    assert shapely.contains_xy(shape, a[:, 0], a[:, 1]).all()
    gaps = np.linalg.norm(a[:, None] - a[None], axis=-1) + np.eye(6) * 1e9
    assert gaps.min() > 0.5 * math.sqrt(shape.area / 6)  # no two spots bunched together
    one = survey_points(shape, 1, np.random.default_rng(0))[0]
    assert np.linalg.norm(one - np.array(shape.centroid.coords[0])) < 0.2  # a lone spot sits at the centre


# ---- the planner and its files -------------------------------------------------------------------------------------
def make_request(plan, profile, out: Path, **options) -> PlanRequest:
    return PlanRequest(plan=plan, profile=profile, floorplan_ref="apec_toy", propagation_ref="log_distance",
                       out_dir=out, seed=2, options=options)


def test_planner_writes_layout_survey_and_png(toy, log_distance, tmp_path):
    result = run_planner("apec", make_request(toy, log_distance, tmp_path, routers=3, fingerprints=15))
    layout = result.layout
    assert layout.count == 3 and layout.channel.tolist() == [0, 1, 2] and layout.channels == 3
    assert np.all(layout.tx_power_db == log_distance.model.tx_power_db)
    assert all(np.isclose(toy.candidates, p).all(1).any() for p in layout.positions)
    survey = load_survey_plan(result.artifacts["survey"])
    assert survey.regions == [r.name for r in toy.regions]
    assert survey.counts.sum() == 15 and survey.counts.min() >= 1
    assert survey.points.shape == (15, 2)
    for name, (x, y) in zip(survey.labels(), survey.points):
        region = next(r for r in toy.regions if r.name == name)
        assert region.shape.buffer(1e-6).contains(shapely.Point(x, y))
    assert result.artifacts["survey_png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    problem = build_problem(toy, log_distance)
    sites = [int(np.flatnonzero(np.isclose(toy.candidates, p).all(1))[0]) for p in layout.positions]
    assert result.summary["expected_loss"] == pytest.approx(expected_loss(problem, sites, survey.counts))
    assert layout.metadata["planner"] == "apec"


def test_options_map_to_the_config(toy, log_distance, tmp_path):
    config = config_from_request(make_request(toy, log_distance, tmp_path, routers=4, rho=0.2, batch=3,
                                              candidates=7, decouple=0, exhaustive=True, fingerprints=None))
    assert (config.routers, config.rho, config.batch, config.candidates, config.decouple, config.exhaustive,
            config.total(5), config.seed) == (4, 0.2, 3, 7, 0, True, 20, 2)
    assert config_from_request(make_request(toy, log_distance, tmp_path, exhaustive=True)).top_sets == 0  # joint
    assert config_from_request(make_request(toy, log_distance, tmp_path)).top_sets == 10
    with pytest.raises(ConfigError, match="--batch"):
        config_from_request(make_request(toy, log_distance, tmp_path, batch="two"))


# ---- bad input -----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy_yaml(toy) -> dict:
    return read_yaml(toy.source)


def test_overlapping_and_unknown_level_regions_surface_from_the_loader(toy_yaml, tmp_path):
    bad = dict(toy_yaml, regions=[dict(r) for r in toy_yaml["regions"]])
    bad["regions"][1]["polygon"] = [[5, 0], [10.5, 0], [10.5, 4.5], [5, 4.5]]
    path = tmp_path / "overlap.yaml"
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(ConfigError, match=r"regions\[1\]\.polygon: region 'B' overlaps region 'A'"):
        load_floorplan(path)
    bad["regions"][1]["polygon"] = toy_yaml["regions"][1]["polygon"]
    bad["regions"][2]["priority"] = "URGENT"
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(ConfigError, match=r"regions\[2\]\.priority: must be one of HIGH, MED, LOW"):
        load_floorplan(path)


def test_cli_plans_with_the_apec_flags(tmp_path, capsys):
    from beacon_cli.main import main  # the CLI is another module's: import it only in the tests that drive it
    out = tmp_path / "out"
    code = main(["plan", "--method", "apec", "--floorplan", "apec_toy", "--propagation", "log_distance",
                 "--routers", "2", "--fingerprints", "8", "--batch", "2", "--candidates", "4", "--decouple", "3",
                 "--rho", "0.3", "--out", str(out), "--quiet", "--json"])
    assert code == 0, capsys.readouterr().err
    survey = load_survey_plan(out / "survey.yaml")
    assert survey.counts.sum() == 8
    summary = json.loads(capsys.readouterr().out)["summary"]
    assert summary["optimised_sets"] == 3 and summary["routers"] == 2


def test_cli_reports_bad_regions_in_one_line(toy_yaml, tmp_path, capsys):
    from beacon_cli.main import main
    bad = dict(toy_yaml, regions=[dict(r) for r in toy_yaml["regions"]])
    bad["regions"][4]["frequency"] = "ALWAYS"
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(bad))
    code = main(["plan", "--method", "apec", "--floorplan", str(path), "--propagation", "log_distance",
                 "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "regions[4].frequency" in err


def test_bad_problems_raise_config_errors(toy, toy_yaml, log_distance):
    no_regions = floorplan_from_dict(dict(toy_yaml, regions=[]), "noregions.yaml")
    with pytest.raises(ConfigError, match="noregions.yaml: regions: APEC needs floor-plan regions"):
        build_problem(no_regions, log_distance)
    island = dict(toy_yaml, regions=toy_yaml["regions"][:2] + [
        {"name": "island", "polygon": [[12, 7], [14, 7], [14, 9], [12, 9]]}])
    with pytest.raises(ConfigError, match=r"regions\[2\]: region 'island' has no neighbour"):
        build_problem(floorplan_from_dict(island, "island.yaml"), log_distance)
    interference = profile_from_dict({"model": "interference"}, "nbp.yaml", "nbp")
    with pytest.raises(ConfigError, match="needs a log_distance profile"):
        build_problem(toy, interference)
    with pytest.raises(ConfigError, match="--rho"):
        build_problem(toy, log_distance, rho=1.0)
    problem = build_problem(toy, log_distance)
    with pytest.raises(ConfigError, match=r"--fingerprints: N_tot = 4 is below the number of regions N = 5"):
        solve(problem, ApecConfig(fingerprints=4))
    with pytest.raises(ConfigError, match=r"--routers: K = 10 routers but the floor plan has only 9"):
        solve(problem, ApecConfig(routers=10))
    with pytest.raises(ConfigError, match="--exhaustive"):
        solve(problem, ApecConfig(routers=3, fingerprints=200, exhaustive=True, decouple=0))


def test_bad_survey_plans_raise_config_errors():
    good = {"format": "beacon_localization/survey_plan", "fingerprints": 3,
            "regions": [{"name": "a", "count": 2, "points": [[0, 0], [1, 1]]}, {"name": "b", "count": 1,
                                                                                "points": [[2, 2]]}]}
    plan = survey_plan_from_dict(good, "s.yaml")
    assert plan.points.shape == (3, 2) and plan.regions == ["a", "b"] and plan.counts.tolist() == [2, 1]
    assert plan.labels().tolist() == ["a", "a", "b"]
    bad = {**good, "regions": [{"name": "a", "count": 2, "points": [[0, 0]]}]}
    with pytest.raises(ConfigError, match=r"s.yaml: regions\[0\].points: region 'a' has count 2 but 1 points"):
        survey_plan_from_dict(bad, "s.yaml")
    with pytest.raises(ConfigError, match="fingerprints: is 4"):
        survey_plan_from_dict({**good, "fingerprints": 4}, "s.yaml")
    with pytest.raises(ConfigError, match=r"regions\[1\].count: must be >= 1"):
        survey_plan_from_dict({**good, "regions": [good["regions"][0], {"name": "b", "count": 0, "points": []}]},
                              "s.yaml")
