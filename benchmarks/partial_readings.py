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
Benchmark: accuracy on partial readings (each entry lost with probability ``--missing``, default 0.3).

Scenes: Schaff et al.'s Map 1 with the handcrafted layout B (``nbp_paper``, 180 beacons on 8 channels: an entry is a
channel) and the shipped office demo layout (``config/layouts/office_demo.yaml``, ``nbp_metric``, 16 beacons on
8 channels). Every method localizes the same readings, full and partial: bayes, knn, sbl, and a ``net`` trained
with random presence masks (the planners' default). The net is trained here for ``--minutes`` (or taken from
``--model-b`` / ``--model-office``, e.g. the one ``robust_placement.py`` trained for grid-b).

Goals (30 % missing): bayes within 10 % of its full-reading RMSE on B; the masked net within 5 % of bayes.
Prints a table and writes ``benchmarks/results/partial_readings.json``.

    .venv/bin/python benchmarks/partial_readings.py [--minutes 10] [--model-b build/robust_placement/grid-b/model.pt]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
MAPS = ROOT.parent / "shared" / "reference" / "nbp_maps"
METHODS = ("bayes", "net", "knn", "sbl")
GOAL_BAYES, GOAL_NET = 1.10, 1.05


def scenes(args):
    from beacon_planner.base import PlanRequest, run_planner
    from beacon_sim.floorplan import load_floorplan
    from beacon_sim.resources import config_dir
    from beacon_sim.scene import Scene, find_profile, load_scene

    out = {}
    if (MAPS / "map1.txt").is_file():
        plan, profile = load_floorplan(MAPS / "map1.txt"), find_profile("nbp_paper")
        request = PlanRequest(plan, profile, str(MAPS / "map1.txt"), "nbp_paper", args.out / "map1_b")
        out["map1 grid-b"] = (Scene(plan, profile, run_planner("grid-b", request).layout), args.model_b)
    else:
        print(f"map1 grid-b: skipped, {MAPS / 'map1.txt'} not found")
    out["office demo"] = (load_scene(layout=config_dir() / "layouts" / "office_demo.yaml"), args.model_office)
    return out


def trained_net(name: str, scene, model: Path | None, args) -> Path:
    from beacon_planner.joint import config_from_options, train_localizer
    if model is not None:
        return model
    folder = args.out / name.replace(" ", "_")
    start = time.monotonic()
    train_localizer(scene, config_from_options({"minutes": args.minutes}, args.seed), out_dir=folder)
    print(f"{name}: trained the masked net for {args.minutes:g} min ({time.monotonic() - start:.0f} s with its "
          f"calibration)", flush=True)
    return folder / "model.pt"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--missing", type=float, default=0.3)
    ap.add_argument("--minutes", type=float, default=10.0, help="net training per scene, unless a model is given")
    ap.add_argument("--model-b", type=Path, default=None, help="a trained model.pt for Map 1 grid-b")
    ap.add_argument("--model-office", type=Path, default=None, help="a trained model.pt for the office demo layout")
    ap.add_argument("--locations", type=int, default=2000)
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--test-seed", type=int, default=12345)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="1-minute nets, 500 x 4 readings")
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "partial_readings")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "partial_readings.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.minutes, args.locations, args.samples = 1.0, 500, 4
    torch.set_num_threads(args.threads)
    from beacon_localizer.base import build_estimator
    from beacon_localizer.evaluation import evaluate

    rows = []
    for name, (scene, model) in scenes(args).items():
        model = trained_net(name, scene, model, args)
        row = {"scene": name, "beacons": scene.layout.count, "entries": scene.rss_length, "model": str(model)}
        for method in METHODS:
            est = build_estimator(method, scene, **({"model_path": model} if method == "net" else {}))
            full = evaluate(scene, est, args.locations, args.samples, args.test_seed)
            part = evaluate(scene, est, full.locations, args.samples, args.test_seed, missing=args.missing)
            row[method] = {"full_rmse": full.rmse, "missing_rmse": part.rmse, "ratio": part.rmse / full.rmse,
                           "missing_coverage95": float(part.inside95.mean()), "latency_ms": part.latency_ms}
        row["goals"] = {"bayes_within_10pct": row["bayes"]["ratio"] <= GOAL_BAYES,
                        "net_within_5pct_of_bayes": row["net"]["missing_rmse"] <= GOAL_NET *
                        row["bayes"]["missing_rmse"]}
        rows.append(row)
        print(f"\n{name}: {scene.layout.count} beacons, {scene.rss_length} entries, {args.missing:.0%} of entries "
              f"missing; {args.locations} x {args.samples} readings")
        print(f"  {'method':<8}{'full RMSE':>11}{'missing':>10}{'ratio':>8}{'cov95':>8}")
        for method in METHODS:
            r = row[method]
            print(f"  {method:<8}{r['full_rmse']:>11.4f}{r['missing_rmse']:>10.4f}{r['ratio']:>8.3f}"
                  f"{r['missing_coverage95']:>8.3f}")
        g = row["goals"]
        print(f"  goals: bayes <= {GOAL_BAYES}x its full RMSE: {'met' if g['bayes_within_10pct'] else 'MISSED'}; "
              f"net <= {GOAL_NET}x bayes: {'met' if g['net_within_5pct_of_bayes'] else 'MISSED'}", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    args.json.write_text(json.dumps({"settings": settings, "rows": rows,
                                     "machine": {"cpus": os.cpu_count(), "python": platform.python_version()}},
                                    indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
