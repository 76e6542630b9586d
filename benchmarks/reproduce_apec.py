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
Reproduce APEC's toy case (Jin, Jia & Spanos): M = 9 sites, N = 5 regions, K = 3 routers, N_tot = 15.

For each of the C(9, 3) = 84 router sets: the expected loss (eq. 11) of APEC Exhaustive, of APEC Greedy for several
(b, B), of a uniform and of random allocations, and the run times. Then the decoupling heuristic (rank router sets by
the uniform allocation, optimise fingerprints for the top few) against the joint optimum, the growth of the two
searches with N_tot, and objective consistency: the expected loss next to the actual loss of a 1-NN classifier over a
simulated survey (eq. 12-13) for many configurations.

    python benchmarks/reproduce_apec.py [--quick] [--seed S] [--out benchmarks/results/reproduce_apec.json]

Goals from the issue: Greedy within 2 % of Exhaustive on average at >= 10x less time; decoupling recovers the best
router sets; expected and actual loss correlate.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's packages, not an installed copy

from beacon_planner.apec_model import (  # noqa: E402
    all_router_sets, build_problem, exhaustive_allocation, expected_loss, greedy_allocation, random_allocation,
    simulate_actual_loss, uniform_allocation)
from beacon_sim.fileio import atomic_write_text  # noqa: E402
from beacon_sim.scene import find_floorplan, find_profile  # noqa: E402

ROOT = Path(__file__).resolve().parent
K, N_TOT, RHO = 3, 15, 0.5


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer greedy settings, draws and test fingerprints")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "reproduce_apec.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)

    plan, profile = find_floorplan("apec_toy"), find_profile("log_distance")
    problem = build_problem(plan, profile, rho=RHO)
    n = problem.num_regions
    sets = all_router_sets(problem.num_sites, K)
    greedy_settings = [(1, 5), (2, 5), (3, 10)] if args.quick else [(1, 2), (1, 5), (2, 3), (2, 5), (2, 10), (3, 5),
                                                                    (3, 10), (5, 10)]
    random_draws = 5 if args.quick else 20

    # ---- per router set: exhaustive vs greedy vs uniform vs random ---------------------------------------------------
    exhaustive = [exhaustive_allocation(problem, s, N_TOT) for s in sets]
    ex_loss = np.array([a.loss for a in exhaustive])
    ex_time = sum(a.seconds for a in exhaustive)
    ex_evals = sum(a.evaluations for a in exhaustive)
    greedy_rows = []
    for b, cands in greedy_settings:
        g_rng = np.random.default_rng([args.seed, b, cands])
        runs = [greedy_allocation(problem, s, N_TOT, batch=b, candidates=cands, rng=g_rng) for s in sets]
        loss = np.array([a.loss for a in runs])
        gap = loss / ex_loss - 1
        seconds = sum(a.seconds for a in runs)
        greedy_rows.append({"batch": b, "candidates": cands, "mean_gap": float(gap.mean()),
                            "max_gap": float(gap.max()), "equal_sets": int(np.sum(gap < 1e-12)),
                            "seconds": seconds, "speedup": ex_time / seconds,
                            "evaluations": int(sum(a.evaluations for a in runs)), "mean_loss": float(loss.mean())})
    uniform = uniform_allocation(n, N_TOT)
    uni_loss = expected_loss(problem, sets, uniform)
    rand_allocs = np.stack([random_allocation(n, N_TOT, rng) for _ in range(random_draws * len(sets))])
    rand_loss = np.array([expected_loss(problem, s, rand_allocs[i * random_draws:(i + 1) * random_draws]).mean()
                          for i, s in enumerate(sets)])

    # ---- decoupling --------------------------------------------------------------------------------------------------
    order = np.argsort(uni_loss, kind="stable")
    best = int(np.argmin(ex_loss))
    joint_top5 = set(np.argsort(ex_loss, kind="stable")[:5].tolist())
    decoupling = []
    for top in (1, 3, 5, 10):
        chosen = order[:top]
        d_loss = float(ex_loss[chosen].min())
        decoupling.append({"top": top, "loss": d_loss, "gap": d_loss / ex_loss[best] - 1,
                           "recovers_best": bool(best in chosen.tolist()),
                           "joint_top5_found": len(joint_top5 & set(chosen.tolist()))})
    uniform_rank_of_best = int(np.flatnonzero(order == best)[0]) + 1
    rank_corr = float(stats.spearmanr(uni_loss, ex_loss).statistic)

    # ---- growth with N_tot (one router set) -------------------------------------------------------------------------
    growth = []
    for total in ((10, 15, 20) if args.quick else (10, 15, 20, 25, 30)):
        e = exhaustive_allocation(problem, sets[best], total)
        g = greedy_allocation(problem, sets[best], total, batch=1, candidates=5, rng=np.random.default_rng(0))
        growth.append({"fingerprints": total, "allocations": math.comb(total - 1, n - 1), "exhaustive_s": e.seconds,
                       "greedy_s": g.seconds, "speedup": e.seconds / g.seconds, "gap": g.loss / e.loss - 1})

    # ---- objective consistency ---------------------------------------------------------------------------------------
    tests, surveys = (60, 2) if args.quick else (150, 4)
    configs = []
    picks = range(0, len(sets), 3) if args.quick else range(len(sets))
    for i in picks:
        for kind, counts in (("optimal", exhaustive[i].counts), ("uniform", uniform),
                             ("random", random_allocation(n, N_TOT, rng))):
            actual = simulate_actual_loss(problem, sets[i], counts, rng, tests_per_region=tests, surveys=surveys)
            configs.append({"routers": sets[i].tolist(), "allocation": kind, "counts": np.asarray(counts).tolist(),
                            "expected": float(expected_loss(problem, sets[i], counts)), "actual": actual.loss,
                            "error_rate": actual.error_rate})
    exp_ = np.array([c["expected"] for c in configs])
    act = np.array([c["actual"] for c in configs])
    consistency = {"configurations": len(configs), "pearson": float(stats.pearsonr(exp_, act).statistic),
                   "spearman": float(stats.spearmanr(exp_, act).statistic),
                   "tests_per_region": tests, "surveys": surveys,
                   "mean_by_allocation": {k: {"expected": float(exp_[m].mean()), "actual": float(act[m].mean())}
                                          for k in ("optimal", "uniform", "random")
                                          for m in [np.array([c["allocation"] == k for c in configs])]}}

    # ---- report ------------------------------------------------------------------------------------------------------
    print(f"APEC toy case: M={problem.num_sites} sites, N={n} regions, K={K}, N_tot={N_TOT}, rho={RHO}, "
          f"{len(sets)} router sets, sigma={problem.sigma_db:g} dB (timings on a shared 2-core machine)")
    print(f"\nper router set (mean over {len(sets)} sets)     loss    gap vs exh   time [s]  speedup  evaluations")
    print(f"  exhaustive ({math.comb(N_TOT - 1, n - 1)} allocations)       {ex_loss.mean():.4f}   {0:>9.2%}  "
          f"{ex_time:9.3f}  {1:>7.1f}  {ex_evals:>11d}")
    for r in greedy_rows:
        print(f"  greedy b={r['batch']} B={r['candidates']:<2d}                  {r['mean_loss']:.4f}   "
              f"{r['mean_gap']:>9.2%}  {r['seconds']:9.3f}  {r['speedup']:>7.1f}  {r['evaluations']:>11d}"
              f"   (max gap {r['max_gap']:.2%}, equal on {r['equal_sets']}/{len(sets)})")
    print(f"  uniform allocation                 {uni_loss.mean():.4f}   {np.mean(uni_loss / ex_loss - 1):>9.2%}")
    print(f"  random allocation (mean of {random_draws})       {rand_loss.mean():.4f}   "
          f"{np.mean(rand_loss / ex_loss - 1):>9.2%}")
    print(f"\ndecoupling: joint optimum {ex_loss[best]:.4f} at routers {sets[best].tolist()} "
          f"(counts {exhaustive[best].counts.tolist()}); it ranks #{uniform_rank_of_best} under the uniform "
          f"allocation; Spearman(uniform, optimised) over sets = {rank_corr:.3f}")
    for d in decoupling:
        print(f"  top {d['top']:>2d}: loss {d['loss']:.4f} (gap {d['gap']:.2%}), best set recovered: "
              f"{d['recovers_best']}, joint top-5 sets among them: {d['joint_top5_found']}")
    print("\ngrowth with N_tot (best router set)  allocations  exhaustive [s]  greedy b=1 B=5 [s]  speedup  gap")
    for g in growth:
        print(f"  N_tot = {g['fingerprints']:<3d}                   {g['allocations']:>10d}  {g['exhaustive_s']:>14.4f}"
              f"  {g['greedy_s']:>18.4f}  {g['speedup']:>7.1f}  {g['gap']:.2%}")
    print(f"\nobjective consistency over {len(configs)} configurations (1-NN, {tests} test fingerprints per region, "
          f"{surveys} survey draws): Pearson {consistency['pearson']:.3f}, Spearman {consistency['spearman']:.3f}")
    for k, v in consistency["mean_by_allocation"].items():
        print(f"  {k:<8s} expected {v['expected']:.4f}  actual {v['actual']:.4f}")

    best_greedy = min(greedy_rows, key=lambda r: (r["mean_gap"] > 0.02, -r["speedup"]))
    goals = {"greedy_within_2pct_at_10x": bool(best_greedy["mean_gap"] <= 0.02 and best_greedy["speedup"] >= 10),
             "greedy_setting": {k: best_greedy[k] for k in ("batch", "candidates", "mean_gap", "speedup")},
             "decoupling_top5_recovers_best": decoupling[2]["recovers_best"],
             "positive_correlation": bool(consistency["pearson"] > 0)}
    print(f"\ngoals: {json.dumps(goals)}")
    result = {"case": {"sites": problem.num_sites, "regions": n, "routers": K, "fingerprints": N_TOT, "rho": RHO,
                       "router_sets": len(sets), "quick": args.quick, "seed": args.seed,
                       "note": "timings on a shared 2-core machine (contention)"},
              "exhaustive": {"mean_loss": float(ex_loss.mean()), "seconds": ex_time, "evaluations": ex_evals},
              "greedy": greedy_rows,
              "uniform": {"mean_loss": float(uni_loss.mean()), "mean_gap": float(np.mean(uni_loss / ex_loss - 1))},
              "random": {"mean_loss": float(rand_loss.mean()), "mean_gap": float(np.mean(rand_loss / ex_loss - 1)),
                         "draws": random_draws},
              "per_set": [{"routers": s.tolist(), "exhaustive": float(e), "uniform": float(u), "random": float(r),
                           "counts": a.counts.tolist()}
                          for s, e, u, r, a in zip(sets, ex_loss, uni_loss, rand_loss, exhaustive)],
              "decoupling": {"joint_best": sets[best].tolist(), "joint_loss": float(ex_loss[best]),
                             "uniform_rank_of_best": uniform_rank_of_best, "spearman": rank_corr,
                             "top": decoupling},
              "growth": growth, "consistency": {**consistency, "points": configs}, "goals": goals}
    atomic_write_text(args.out, json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
