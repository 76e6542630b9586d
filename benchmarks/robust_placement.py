#!/usr/bin/env python3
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
Benchmark: placement that survives a dead beacon (Map 1, the paper's settings; not a test, 15 CPU-minutes a plan).

Three plans, each with ``--minutes`` of training, at most 25 beacons for the joint ones (the paper's count):

* ``joint``: the joint planner as it is (``beacon plan --method joint``);
* ``joint --robust 1``: its layout search scores the mean of the intact RMSE and the single-failure RMSE, and its
  network trains with a beacon dead in half of its readings;
* ``grid-b``: the paper's handcrafted layout B (180 beacons) with a network trained for it (``--train-net``).

Each layout is scored with its trained ``net`` as a user runs it, which is not told that a beacon died: the intact
RMSE on ``--locations`` x ``--samples`` readings, and the mean and worst RMSE over every single-beacon failure
(each on ``--failure-locations`` x ``--failure-samples`` readings; a dead beacon's signal leaves its channel's sum).
Then with ``bayes`` told of the failure: rebuilt on the layout without the dead beacon, as ``localizer_node`` is when
such a layout is published (``beacon evaluate --dead 1 --told``), against its own intact RMSE on the same locations.
And the failure detector (``detect_failures``): for each single failure, how many of ``--detect-readings`` readings at
random places it takes to name the dead beacon, and its verdicts on as many intact readings; then the same for 32
sampled pairs of beacons dead at once, on 1.5x as many readings each. Prints a table and
writes ``benchmarks/results/robust_placement.json``. ``--score-only`` scores the plans of an earlier run in ``--out``
again.

Goal: with ``--robust 1`` the mean single-failure RMSE is at most 1.15x the intact RMSE, and the intact RMSE stays
<= 0.033 with <= 25 beacons.

    .venv/bin/python benchmarks/robust_placement.py --jobs 2              # two plans at a time, one core each
    .venv/bin/python benchmarks/robust_placement.py --quick              # 1-minute plans: a smoke run
    .venv/bin/python benchmarks/robust_placement.py --score-only         # score the plans in --out again
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
MAPS = ROOT.parent / "shared" / "reference" / "nbp_maps"
RUNS = {"joint": {"method": "joint"}, "joint-robust1": {"method": "joint", "robust": 1},
        "grid-b": {"method": "grid-b"}}
GOAL_RATIO, GOAL_RMSE, GOAL_BEACONS = 1.15, 0.033, 25


def plan_one(name: str, args: argparse.Namespace) -> dict:
    """Plan (and train) one run in this process, one torch thread."""
    import torch
    torch.set_num_threads(args.threads)
    from beacon_planner.base import PlanRequest, run_planner
    from beacon_planner.joint import train_for_layout
    from beacon_sim.floorplan import load_floorplan
    from beacon_sim.scene import find_profile

    spec = RUNS[name]
    map_path = MAPS / "map1.txt"
    plan, profile = load_floorplan(map_path), find_profile("nbp_paper")
    out = args.out / name
    options = {"minutes": args.minutes, "robust": spec.get("robust", 0)}
    request = PlanRequest(plan, profile, str(map_path), "nbp_paper", out, seed=args.seed, options=options,
                          beacons=GOAL_BEACONS if spec["method"] == "joint" else None)
    start = time.monotonic()
    result = run_planner(spec["method"], request)
    if spec["method"] != "joint":
        result = train_for_layout(request, result.layout)
    return {"run": name, "plan_s": round(time.monotonic() - start, 1), "summary": result.summary}


def score(name: str, args: argparse.Namespace) -> dict:
    """Intact and single-failure RMSE of the run's layout with its net, and bayes intact and told of the failure."""
    import torch
    torch.set_num_threads(args.threads)
    from beacon_localizer.base import build_estimator
    from beacon_localizer.evaluation import evaluate, evaluate_detection, evaluate_failures
    from beacon_sim.floorplan import load_floorplan
    from beacon_sim.layout import load_layout
    from beacon_sim.scene import Scene, find_profile

    plan, profile = load_floorplan(MAPS / "map1.txt"), find_profile("nbp_paper")
    scene = Scene(plan, profile, load_layout(args.out / name / "layout.yaml"))
    net = build_estimator("net", scene)
    start = time.monotonic()
    intact = evaluate(scene, net, args.locations, args.samples, args.test_seed)
    failures = evaluate_failures(scene, net, 1, args.failure_locations, args.failure_samples, args.test_seed,
                                 max_sets=scene.layout.count)
    bayes = evaluate(scene, build_estimator("bayes", scene), args.failure_locations, args.failure_samples,
                     args.test_seed)
    told = evaluate_failures(scene, None, 1, args.failure_locations, args.failure_samples, args.test_seed,
                             max_sets=scene.layout.count, rebuild=lambda survivors: build_estimator("bayes", survivors))
    detection = evaluate_detection(scene, args.detect_readings, args.test_seed).to_dict()
    pairs = evaluate_detection(scene, round(1.5 * args.detect_readings), args.test_seed, dead=2, max_sets=32,
                               intact_readings=0).to_dict()
    return {"run": name, "beacons": scene.layout.count, "detection": detection, "detection_pairs": pairs,
            "intact_rmse": intact.rmse,
            "intact_worst": intact.worst_rmse,
            "failure_mean_rmse": failures.mean_rmse, "failure_worst_rmse": failures.worst_rmse,
            "failure_worst_set": list(failures.worst_set), "failure_sets": len(failures.sets),
            "ratio": failures.mean_rmse / intact.rmse, "bayes_intact_rmse": bayes.rmse,
            "bayes_told_mean_rmse": told.mean_rmse, "bayes_told_worst_rmse": told.worst_rmse,
            "bayes_told_ratio": told.mean_rmse / bayes.rmse,
            "score_s": round(time.monotonic() - start, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--minutes", type=float, default=15.0, help="training budget per plan (default 15)")
    ap.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    ap.add_argument("--jobs", type=int, default=1, help="plans at a time (one core each on an idle machine)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per plan")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--locations", type=int, default=2000)
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--failure-locations", type=int, default=500)
    ap.add_argument("--failure-samples", type=int, default=8)
    ap.add_argument("--test-seed", type=int, default=12345)
    ap.add_argument("--detect-readings", type=int, default=200, help="readings per failure for the detector")
    ap.add_argument("--quick", action="store_true", help="1-minute plans and fewer test readings")
    ap.add_argument("--score-only", action="store_true", help="score the plans already in --out, plan nothing")
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "robust_placement")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "robust_placement.json")
    args = ap.parse_args(argv)
    if not (MAPS / "map1.txt").is_file():
        print(f"robust_placement: {MAPS / 'map1.txt'} not found", file=sys.stderr)
        return 2
    if args.quick:
        args.minutes, args.locations, args.samples = 1.0, 500, 4
        args.failure_locations, args.failure_samples, args.detect_readings = 200, 4, 50
    started = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        if args.score_only:
            missing = [name for name in args.runs if not (args.out / name / "layout.yaml").is_file()]
            if missing:
                print(f"robust_placement: --score-only: no {args.out / missing[0] / 'layout.yaml'}", file=sys.stderr)
                return 2
            plans = [{"run": name, "plan_s": None, "summary": None} for name in args.runs]
        else:
            plans = list(pool.map(plan_one, args.runs, [args] * len(args.runs)))
        scores = list(pool.map(score, args.runs, [args] * len(args.runs)))
    rows = [{**p, **s} for p, s in zip(plans, scores)]
    print(f"\nMap 1, nbp_paper, {args.minutes:g} min per plan ({args.jobs} at a time, {args.threads} thread(s) each); "
          f"net RMSE, intact on {args.locations} x {args.samples}, single failures on "
          f"{args.failure_locations} x {args.failure_samples} each")
    print(f"  {'run':<15}{'beacons':>8}{'intact':>9}{'fail mean':>11}{'fail worst':>12}{'ratio':>8}"
          f"{'bayes':>9}{'told mean':>11}{'told worst':>12}{'ratio':>8}   (told: bayes rebuilt without the dead one)")
    for r in rows:
        print(f"  {r['run']:<15}{r['beacons']:>8}{r['intact_rmse']:>9.4f}{r['failure_mean_rmse']:>11.4f}"
              f"{r['failure_worst_rmse']:>12.4f}{r['ratio']:>8.3f}{r['bayes_intact_rmse']:>9.4f}"
              f"{r['bayes_told_mean_rmse']:>11.4f}{r['bayes_told_worst_rmse']:>12.4f}{r['bayes_told_ratio']:>8.3f}")
    for r in rows:
        d, p = r["detection"], r["detection_pairs"]
        print(f"  {r['run']:<15} detect_failures: {round(d['detected'] * d['failures'])} of {d['failures']} named "
              f"within {d['readings']} readings (median {d['delay_median']}, at most {d['delay_max']}), "
              f"{d['wrong_readings']} readings naming a wrong one, {d['false_alarms']} of {d['intact_readings']} "
              f"intact readings with a verdict; two at once: {round(p['detected'] * p['failures'])} of "
              f"{p['failures']} pairs named within {p['readings']} readings (median {p['delay_median']}), "
              f"{p['wrong_readings']} readings naming a wrong one")
    robust = next((r for r in rows if r["run"] == "joint-robust1"), None)
    goals = None
    if robust is not None:
        goals = {"ratio": robust["ratio"] <= GOAL_RATIO, "intact_rmse": robust["intact_rmse"] <= GOAL_RMSE,
                 "beacons": robust["beacons"] <= GOAL_BEACONS}
        print(f"  goal (--robust 1): failure mean <= {GOAL_RATIO}x intact: {'met' if goals['ratio'] else 'MISSED'}; "
              f"intact <= {GOAL_RMSE}: {'met' if goals['intact_rmse'] else 'MISSED'}; <= {GOAL_BEACONS} beacons: "
              f"{'met' if goals['beacons'] else 'MISSED'}")
        goals["told_ratio"] = robust["bayes_told_ratio"] <= GOAL_RATIO
        print(f"  told of the failure (bayes rebuilt without it): failure mean {robust['bayes_told_ratio']:.3f}x its "
              f"intact: {'within' if goals['told_ratio'] else 'above'} {GOAL_RATIO}x")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    machine = {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
               "loadavg_1m_end": round(os.getloadavg()[0], 2)}
    args.json.write_text(json.dumps({"settings": settings, "machine": machine, "rows": rows, "goals": goals,
                                     "wall_s": round(time.monotonic() - started, 1)}, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
