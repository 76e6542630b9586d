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
Benchmark: Schaff et al.'s Table I setting on the NBP maps (not a test; minutes to hours of CPU).

For each map: the joint planner (``--minutes`` of training) and, with ``--baselines``, the handcrafted layouts A and B
(``grid-a``, ``grid-b``) with a localizer trained for them for the same time, also scored with the paper's ``knn``
baseline and the training-free ``bayes`` estimator (the practical floor for a fixed layout; every row, joint ones
too, reports both, so a row shows how far its net is from its layout's floor). Every result is measured
as the paper does, on ``--locations`` test locations x ``--samples`` readings each (2000 x 20, seed ``--test-seed``)
through the ``net`` estimator as a user would run it: RMSE, worst-case RMSE (sqrt of the mean over locations of the
largest squared error of its readings), failure rates at 0.1 / 0.2 / 0.5. ``--seeds`` repeats the training for a mean
and spread. Prints each row next to the paper's and writes ``OUT/results.json`` and
``benchmarks/results/reproduce_nbp.json``.

    .venv/bin/python benchmarks/reproduce_nbp.py --maps 1 --minutes 15 --out build/nbp_bench
    .venv/bin/python benchmarks/reproduce_nbp.py --maps 1 2 3 --minutes 15 --baselines --seeds 0 1 2
    .venv/bin/python benchmarks/reproduce_nbp.py --maps 1 --reg high --tag m1high    # Table I's fixed-penalty lines

Rows are named by their Table I line: ``joint`` (annealed penalty), ``joint-low`` / ``joint-high`` (fixed penalty,
:data:`REG_LINES`), ``grid-a`` / ``grid-b``.

Goal on a 2-core CPU (Map 1, profile nbp_paper, 15 minutes): RMSE <= 0.036 with <= 25 beacons. The reference
data lives outside the repository (``../shared/reference/nbp_maps``, GPL-3, see its README).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's packages, not an installed copy
MAPS = ROOT.parent / "shared" / "reference" / "nbp_maps"
FAILURE_THRESHOLDS = (0.1, 0.2, 0.5)  # the paper's error thresholds, in map units


# Schaff et al., Table I (RMSE, worst-case RMSE, beacons), map units.
PAPER = {
    (1, "joint"): (0.0497, 0.1169, 25), (2, "joint"): (0.0473, 0.1142, 35), (3, "joint"): (0.0493, 0.1158, 43),
    (1, "grid-b"): (0.0811, None, 180), (2, "grid-b"): (0.0624, None, 180), (3, "grid-b"): (0.0649, None, 180),
    (1, "grid-a"): (0.0716, None, 544), (1, "joint-high"): (0.0633, None, 12),
}
# Table I's learned lines with a fixed beacon penalty. The paper does not print its lambdas; these give its counts
# on Map 1 (3-minute calibration runs, seed 0: fixed:0.05 -> 12 beacons, the paper's high line; fixed:0.01 -> 49).
REG_LINES = {"low": "fixed:0.01", "high": "fixed:0.05"}


def line_name(method: str, reg: str) -> str:
    """
    Return the Table I line of a run.

    ``joint`` (annealed penalty), ``joint-low`` / ``joint-high`` (REG_LINES), or ``joint-fixed:L`` for another fixed
    lambda; handcrafted layouts are their method.
    """
    if method != "joint" or reg.startswith("anneal"):
        return method
    for name, value in REG_LINES.items():
        if reg == value:
            return f"joint-{name}"
    return f"joint-{reg}"


def evaluate(out_dir: Path, plan, profile, locations: int, samples: int, seed: int, method: str = "net") -> dict:
    """Compute the paper's metrics on ``locations`` x ``samples`` fresh readings (beacon_localizer.evaluation)."""
    from beacon_localizer.base import build_estimator
    from beacon_localizer.evaluation import evaluate as monte_carlo
    from beacon_sim.layout import load_layout
    from beacon_sim.scene import Scene

    scene = Scene(plan, profile, load_layout(out_dir / "layout.yaml"))
    result = monte_carlo(scene, build_estimator(method, scene), locations, samples, seed, FAILURE_THRESHOLDS)
    d = result.to_dict()
    return {"beacons": scene.layout.count, "rmse": d["rmse"], "worst_rmse": d["worst_rmse"], "median": d["median"],
            **{f"fail_{k}": v for k, v in d["failure_rate"].items()}}


def planner_options(args) -> dict:
    """Return the planner flags of the run, as ``PlanRequest.options``."""
    return {"minutes": args.minutes, "profile": args.profile, "reg": args.reg, "device": args.device,
            "search": args.search, "hard_fraction": args.hard_fraction, "input_dropout": args.input_dropout,
            "full_body_from": args.full_body_from}  # None: the planner's default


def run_method(method: str, plan, profile, map_ref: str, out_dir: Path, args, beacons: int | None = None) -> dict:
    from beacon_planner.base import PlanRequest, run_planner
    from beacon_planner.joint import train_for_layout

    request = PlanRequest(plan, profile, map_ref, profile.name, out_dir, beacons=beacons, seed=args.seed,
                          options=planner_options(args))
    start = time.monotonic()
    result = run_planner(method, request)
    if method != "joint":
        result = train_for_layout(request, result.layout)
    return {"method": method, "wall_s": round(time.monotonic() - start, 1), "summary": result.summary}


def format_row(r: dict) -> str:
    paper = PAPER.get((r["map"], r["method"])) if r["profile"] == "nbp_paper" else None
    ref = "" if paper is None else f"  | paper RMSE {paper[0]:.4f}" + (f" worst {paper[1]:.4f}" if paper[1] else "") + \
        f" ({paper[2]} beacons)"
    bayes = (f"  knn {r['knn_rmse']:.4f}  bayes {r['bayes_rmse']:.4f}" if "bayes_rmse" in r else "")
    summary = r.get("summary") or {}
    search = summary.get("search") if isinstance(summary.get("search"), dict) else {}
    steps = (f"  {summary['iterations']} it" + (f", {search['evaluations']} search evals" if "evaluations" in search
                                                else "") + f", {summary.get('precision', '?')}"
             if "iterations" in summary else "")
    return (f"map {r['map']} {r['profile']} {r['method']:10s} seed {r['seed']}: {r['beacons']:4d} beacons  "
            f"RMSE {r['rmse']:.4f}  "
            f"worst {r['worst_rmse']:.4f}  fail>0.1/0.2/0.5 {r['fail_0.1']:.3f}/{r['fail_0.2']:.3f}/{r['fail_0.5']:.3f}"
            f"{bayes}  ({r['wall_s']:.0f} s{steps}){ref}")


def summary_table(rows: list[dict]) -> str:
    """Mean and spread over seeds per (map, method), next to the paper."""
    out = ["map  profile              method      seeds  beacons        RMSE (mean +- sd)   worst RMSE     "
           "paper RMSE / worst / beacons"]
    for key in sorted({(r["map"], r["profile"], r["method"]) for r in rows}):
        group = [r for r in rows if (r["map"], r["profile"], r["method"]) == key]
        rm = np.array([r["rmse"] for r in group])
        wr = np.array([r["worst_rmse"] for r in group])
        bc = np.array([r["beacons"] for r in group])
        paper = PAPER.get((key[0], key[2])) if key[1] == "nbp_paper" else None
        ref = "-" if paper is None else f"{paper[0]:.4f} / {paper[1] or '-'} / {paper[2]}"
        out.append(f"{key[0]:3d}  {key[1]:20s} {key[2]:10s} {len(group):5d}  {bc.mean():7.1f}   "
                   f"{rm.mean():.4f} +- {rm.std():.4f}"
                   f"      {wr.mean():.4f}       {ref}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--maps", nargs="+", type=int, default=[1], choices=[1, 2, 3])
    parser.add_argument("--minutes", type=float, default=15.0, help="training budget per method and map")
    parser.add_argument("--profile", default="fast", choices=["fast", "paper"])
    parser.add_argument("--reg", default="anneal",
                        help="joint's beacon penalty: anneal (the paper's main line, default), low / high (its fixed "
                             f"lines: {', '.join(f'{k} = {v}' for k, v in REG_LINES.items())}), or fixed:L")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--methods", nargs="+", default=["joint"], choices=["joint", "grid-a", "grid-b"],
                        help="planners to run (handcrafted layouts get a localizer trained for the same time)")
    parser.add_argument("--baselines", action="store_true", help="shorthand for adding grid-a and grid-b")
    parser.add_argument("--profiles", nargs="+", default=["nbp_paper"],
                        help="propagation profiles; Table II: nbp_low_attenuation nbp_high_noise nbp_4ch nbp_16ch")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="several training seeds (mean and spread)")
    parser.add_argument("--locations", type=int, default=2000, help="test locations (the paper: >= 2000)")
    parser.add_argument("--samples", type=int, default=20, help="readings per test location (the paper: 20)")
    parser.add_argument("--test-seed", type=int, default=12345)
    parser.add_argument("--no-cap", dest="cap", action="store_false",
                        help="let the joint planner keep any number of beacons (default: at most the paper's count "
                             "for the map and line, annealed 25 / 35 / 43 and high 12, the goal's 'no more beacons')")
    parser.add_argument("--search", type=float, default=None,
                        help="joint: budget fraction of the Bayes-scored layout search (default: the planner's)")
    parser.add_argument("--hard-fraction", type=float, default=None,
                        help="joint: budget fraction at which the layout is frozen (default: the planner's)")
    parser.add_argument("--input-dropout", type=float, default=None,
                        help="share of training readings with entries absent (default: the planner's, 0.5, so that "
                             "the net also localizes partial readings; 0: the paper's full readings only)")
    parser.add_argument("--full-body-from", type=float, default=None,
                        help="share of the training on the final layout after which complete readings train a "
                             "body of the net of their own (default: the planner's, 0.5; 1: one body)")
    parser.add_argument("--tag", default="", help="results file benchmarks/results/reproduce_nbp[-TAG].json, so "
                                                  "runs in parallel (one core each) keep their own")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "nbp_bench")
    args = parser.parse_args(argv)
    args.reg = REG_LINES.get(args.reg, args.reg)
    from beacon_planner.joint import config_from_options
    from beacon_sim.errors import ConfigError
    try:  # every planner flag checked before minutes of training, not after
        config_from_options(planner_options(args), args.seed)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not MAPS.is_dir():
        print(f"reference maps not found in {MAPS}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    from beacon_sim.floorplan import load_floorplan
    from beacon_sim.machine import describe_machine, machine_facts
    from beacon_sim.scene import find_profile

    methods = list(dict.fromkeys(args.methods + (["grid-a", "grid-b"] if args.baselines else [])))
    machine = machine_facts(args.device)
    print(f"machine: {describe_machine(machine)}", flush=True)
    rows = []
    for number in args.maps:
        map_path = MAPS / f"map{number}.txt"
        plan = load_floorplan(map_path)
        for profile, seed in [(find_profile(p), s) for p in args.profiles for s in args.seeds or [args.seed]]:
            args.seed = seed
            for method in methods:
                line = line_name(method, args.reg)
                out_dir = args.out / f"map{number}" / profile.name / f"{line}-seed{seed}"
                paper = PAPER.get((number, line))  # the joint lines are capped at the paper's count for that line
                cap = paper[2] if method == "joint" and args.cap and paper and profile.name == "nbp_paper" else None
                record = run_method(method, plan, profile, str(map_path), out_dir, args, beacons=cap)
                record.update(method=line, reg=args.reg if method == "joint" else None, map=number, seed=seed,
                              profile=profile.name, machine=machine,
                              **evaluate(out_dir, plan, profile, args.locations, args.samples, args.test_seed))
                # the paper's kNN line and our training-free reference: the layout's own posterior mean (the lowest
                # RMSE any localizer can expect on it), so the net's gap to its layout shows in every row
                for name in ("knn", "bayes"):
                    other = evaluate(out_dir, plan, profile, args.locations, args.samples, args.test_seed, name)
                    record[f"{name}_rmse"] = other["rmse"]
                    record[f"{name}_worst_rmse"] = other["worst_rmse"]
                rows.append(record)
                print(format_row(record), flush=True)
    print(summary_table(rows))
    args.out.mkdir(parents=True, exist_ok=True)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    payload = json.dumps({"settings": settings, "machine": machine, "results": rows}, indent=2)
    (args.out / "results.json").write_text(payload)
    results = ROOT / "benchmarks" / "results"
    results.mkdir(parents=True, exist_ok=True)
    (results / f"reproduce_nbp{'-' + args.tag if args.tag else ''}.json").write_text(payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
