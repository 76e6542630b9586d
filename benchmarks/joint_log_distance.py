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
Benchmark: the joint planner on a log-distance profile against the grid layout (issue 17).

On the shipped office floor with the ``log_distance`` profile, per seed: a joint plan of ``--minutes`` (every
candidate site a potential beacon, presence learnt with the network, the count penalty annealed as for the
interference model), then the bayes RMSE of its layout and of the smallest grid layout (``default_layout``) with at
least as many beacons, on the same ``--readings`` seeded noisy readings at uniform free positions, and the joint
plan's own net.

Goal: the joint layout beats the grid layout's bayes RMSE with no more beacons, every seed.
Prints a table and writes ``benchmarks/results/joint_log_distance.json``.

    .venv/bin/python benchmarks/joint_log_distance.py [--minutes 3] [--seeds 0,1,2] [--reg anneal]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def grid_with_at_least(plan, profile, count: int):
    """Return the smallest default grid layout with at least ``count`` beacons."""
    from beacon_sim.scene import default_layout

    target = count
    while True:
        layout = default_layout(plan, profile, target)
        if layout.count >= count or target > 4 * count + 8:
            return layout
        target += 1


def rmse_of(scene, estimator: str, points, seed: int) -> float:
    import numpy as np
    import torch

    from beacon_localizer.base import build_estimator

    rss = scene.sample_rss(points, torch.Generator().manual_seed(seed))
    est = build_estimator(estimator, scene).estimate(rss)
    return float(np.sqrt(((est.position - points) ** 2).sum(1).mean()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--reg", default="anneal")
    ap.add_argument("--readings", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "joint_log_distance")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "joint_log_distance.json")
    args = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        ap.error(f"--seeds: expected integers separated by commas, got {args.seeds!r}")
    if not (0 < args.minutes <= 120 and 1 <= args.readings <= 100_000 and seeds):
        ap.error("--minutes must be in (0, 120], --readings in [1, 100000], and --seeds non-empty")

    import numpy as np
    import torch

    from beacon_planner.base import PlanRequest, run_planner
    from beacon_sim.layout import load_layout
    from beacon_sim.machine import describe_machine, machine_facts
    from beacon_sim.scene import Scene, find_floorplan, find_profile

    torch.set_num_threads(2)
    facts = machine_facts()
    print(f"machine: {describe_machine(facts)}; one plan at a time", flush=True)
    plan, profile = find_floorplan("office"), find_profile("log_distance")
    points = plan.sample_free(args.readings, np.random.default_rng(11))
    rows = []
    for seed in seeds:
        out = args.out / f"seed{seed}"
        start = time.monotonic()
        result = run_planner("joint", PlanRequest(plan, profile, "office", "log_distance", out, seed=seed,
                                                  options={"minutes": args.minutes, "reg": args.reg}))
        layout = load_layout(out / "layout.yaml")
        joint_scene = Scene(plan, profile, layout)
        grid = grid_with_at_least(plan, profile, layout.count)
        row = {"seed": seed, "beacons": layout.count, "grid_beacons": grid.count,
               "iterations": result.summary["iterations"], "seconds": round(time.monotonic() - start, 1),
               "joint_bayes_m": rmse_of(joint_scene, "bayes", points, 12),
               "grid_bayes_m": rmse_of(Scene(plan, profile, grid), "bayes", points, 12),
               "joint_net_m": rmse_of(joint_scene, "net", points, 12)}
        row["beats_grid"] = row["joint_bayes_m"] < row["grid_bayes_m"] and layout.count <= grid.count
        rows.append(row)
        print(f"seed {seed}: joint {layout.count} beacons, bayes {row['joint_bayes_m']:.3f} m (net "
              f"{row['joint_net_m']:.3f} m) vs grid {grid.count} beacons, bayes {row['grid_bayes_m']:.3f} m "
              f"after {row['iterations']} iterations", flush=True)

    from beacon_localizer.report import markdown_table
    print(markdown_table(["seed", "joint beacons", "joint bayes m", "joint net m", "grid beacons", "grid bayes m",
                          "goal"],
                         [[r["seed"], r["beacons"], f"{r['joint_bayes_m']:.3f}", f"{r['joint_net_m']:.3f}",
                           r["grid_beacons"], f"{r['grid_bayes_m']:.3f}", "met" if r["beats_grid"] else "MISSED"]
                          for r in rows]))
    met = all(r["beats_grid"] for r in rows)
    print(f"goal (joint beats the grid's bayes RMSE with no more beacons, every seed): {'met' if met else 'MISSED'}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.json.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"settings": {"minutes": args.minutes, "seeds": seeds, "reg": args.reg,
                                            "readings": args.readings, "floorplan": "office",
                                            "profile": "log_distance"},
                               "machine": facts, "rows": rows, "goal_met": met}, indent=1) + "\n")
    tmp.replace(args.json)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
