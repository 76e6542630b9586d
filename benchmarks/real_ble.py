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
Benchmark: localization on a real BLE installation (ble_tetam: 12 fixed sensors, camera ground truth).

1. ``benchmarks/datasets/ble_tetam.py`` turns the dataset into the product's generic files (layout with ids and
   heights, Nav2 map, histogram survey, a readings CSV per walk).
2. ``beacon calibrate``'s library fits the log-distance model and the residual maps to the fingerprints only (never
   to the walks).
3. Every method localizes each walk's readings one by one, as ``localizer_node`` receives them (the same
   :class:`~beacon_localizer.stream.StreamLocalizer`, window ``--window`` s, a pose per message). From 1 s after
   the walk's first reading to its last, every 0.5 s, the latest pose published so far is scored against the ground
   truth interpolated at that time (2-D error).

Methods: ``centroid`` (the free area's centroid, the floor anyone must beat), ``strongest`` (the position of the
sensor with the strongest reading in the window), bayes, bayes + tracking (the particle filter), bayes + grid (the
grid filter), knn (on the survey's fingerprint means), lse, sbl, net (trained on the calibrated model for
``--net-minutes``; 0 skips it). Per walk and pooled: mean, median, RMSE, p90 error (m), estimate count, latency (mean
processing time per published pose, ms).

Goals (pooled, five walks): the best method <= 1.0 m mean, <= 1.8 m p90, <= 5 ms per estimate; bayes + tracking is
that method or within 10 % of it.

    .venv/bin/python benchmarks/real_ble.py [--tracks FILE.mbd ...] [--json OUT] [--net-minutes 3]
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
DATA = ROOT.parent / "shared" / "reference" / "ble_tetam"
EVAL_START_S, EVAL_STEP_S = 1.0, 0.5
GOAL_MEAN, GOAL_P90, GOAL_MS, GOAL_TRACKING = 1.0, 1.8, 5.0, 1.10
METHODS = ("bayes", "bayes+tracking", "bayes+grid", "knn", "lse", "sbl", "net", "net+tracking")


def read_walk(path: Path) -> dict:
    """Read (stamp s, beacon id, rssi) in file order and the ground truth (stamp, x, y) of each reading."""
    stamps, beacons, rssi, xy = [], [], [], []
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            stamps.append(float(row["stamp"]))
            beacons.append(row["beacon"])
            rssi.append(float(row["rssi"]))
            xy.append((float(row["x"]), float(row["y"])))
    order = np.argsort(np.array(stamps), kind="stable")
    return {"stamp": np.array(stamps)[order], "beacon": [beacons[i] for i in order], "rssi": np.array(rssi)[order],
            "truth": np.array(xy)[order]}


def eval_times(walk: dict) -> np.ndarray:
    t0, t1 = walk["stamp"][0], walk["stamp"][-1]
    return np.arange(t0 + EVAL_START_S, t1 + 1e-9, EVAL_STEP_S)


def truth_at(walk: dict, times: np.ndarray) -> np.ndarray:
    s, xy = walk["stamp"], walk["truth"]
    return np.stack([np.interp(times, s, xy[:, 0]), np.interp(times, s, xy[:, 1])], 1)


def latest_before(stamps: np.ndarray, positions: np.ndarray, times: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Return the last published position at or before each time (``fallback`` before the first)."""
    idx = np.searchsorted(stamps, times, side="right") - 1
    out = np.where(idx[:, None] >= 0, positions[np.maximum(idx, 0)], fallback[None])
    return out


def run_stream(scene, method: str, walk: dict, args, model_path: str = "") -> tuple[np.ndarray, np.ndarray, float]:
    """(pose stamps s, positions (n, 2), mean ms per pose) of one method over the walk, message by message."""
    from beacon_localizer.pipeline import EstimatorConfig, build_pipeline
    from beacon_localizer.stream import Incoming, StreamLocalizer

    base, _, tracked = method.partition("+")  # tracking: the particle filter; grid: the grid filter
    config = EstimatorConfig(method=base, tracking=bool(tracked), tracker="grid" if tracked == "grid" else "particles",
                             particles=args.particles, seed=args.seed, model_path=model_path, k=args.k,
                             max_speed=args.max_speed)
    if base == "knn":  # on the survey's fingerprints, which EstimatorConfig has no field for: built here, once
        from beacon_localizer.knn import FingerprintEstimator
        from beacon_localizer.pipeline import Pipeline
        from beacon_sim.readings import ReadingSchema
        estimator = FingerprintEstimator(scene, k=args.k, survey=args.survey, seed=args.seed)
        pipeline = Pipeline(scene, config, estimator, None, ReadingSchema.for_scene(scene), 0.0)
    else:
        pipeline = build_pipeline(scene, config)
    stream = StreamLocalizer(pipeline, window_s=args.window, publish_rate=0.0)
    stamps, positions = [], []
    busy = 0.0
    for s, b, v in zip(walk["stamp"], walk["beacon"], walk["rssi"]):
        stamp = int(round(s * 1e9))
        start = time.perf_counter()
        out = stream.process([Incoming([b], np.array([v]), stamp, 0.0)])
        busy += time.perf_counter() - start
        for o in out:
            stamps.append(o.stamp_ns * 1e-9)
            positions.append(scene.plan.to_map(o.position))  # the walk's truth is in the map frame
    n = max(len(stamps), 1)
    return np.array(stamps), np.array(positions).reshape(-1, 2), 1e3 * busy / n


def strongest(scene, walk: dict, window: float) -> tuple[np.ndarray, np.ndarray, float]:
    """
    Return the position of the beacon with the strongest reading among the latest readings within ``window``.

    Readings the calibrated profile cannot produce are dropped, as the localizer drops them (:class:`ReadingSchema`).
    """
    from beacon_sim.readings import ReadingSchema
    layout = scene.layout
    schema = ReadingSchema.for_scene(scene)
    index = {b: i for i, b in enumerate(layout.beacon_ids)}
    latest = np.full(layout.count, -np.inf)
    seen = np.full(layout.count, -np.inf)
    stamps, positions = [], []
    start = time.perf_counter()
    for s, b, v in zip(walk["stamp"], walk["beacon"], walk["rssi"]):
        i = index.get(b)
        if i is None or not (schema.low[i] <= v <= schema.high[i]):
            continue
        latest[i], seen[i] = v, s
        live = np.where(seen >= s - window, latest, -np.inf)
        stamps.append(s)
        positions.append(scene.plan.to_map(layout.positions[int(np.argmax(live))]))
    ms = 1e3 * (time.perf_counter() - start) / max(len(stamps), 1)
    return np.array(stamps), np.array(positions), ms


def errors_row(err: np.ndarray, count: int, ms: float) -> dict:
    return {"mean": float(err.mean()), "median": float(np.median(err)), "rmse": float(np.sqrt((err ** 2).mean())),
            "p90": float(np.percentile(err, 90)), "estimates": int(count), "ms": float(ms)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DATA, help="the ble_tetam folder")
    ap.add_argument("--tracks", type=Path, nargs="*", default=None, help="walk files (.mbd); default: the five")
    ap.add_argument("--work", type=Path, default=None, help="folder for the converted files (default: a temp dir)")
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--window", type=float, default=1.0, help="localizer window (s)")
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--max-speed", type=float, default=0.0,
                    help="tracking's speed bound (m/s; default 0: the node's default, 2 m/s on metric plans)")
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--net-minutes", type=float, default=3.0, help="net training time (0: no net)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-residual-maps", action="store_true", help="calibrate the parametric model only")
    ap.add_argument("--per-beacon-eta", action="store_true", help="calibrate one path-loss exponent per beacon")
    ap.add_argument("--floorplan", type=Path, default=None,
                    help="floor plan to use instead of the dataset's occupancy map (e.g. a wall-free extent)")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "real_ble.json")
    args = ap.parse_args(argv)
    if not (args.data / "cnf" / "tetam.dev").is_file():
        print(f"real_ble: skipped, {args.data} is not the ble_tetam dataset", file=sys.stderr)
        return 2

    from datasets.ble_tetam import convert

    from beacon_localizer.calibration import (CalibrationConfig, calibrate, load_survey_observations,
                                              save_calibration)
    from beacon_sim.layout import load_layout
    from beacon_sim.scene import find_floorplan, find_profile, load_scene

    torch.manual_seed(args.seed)
    work = args.work or Path(tempfile.mkdtemp(prefix="real_ble_"))
    info = convert(args.data, work, tracks=args.tracks)
    layout_path, survey_path = work / "layout.yaml", work / "survey.yaml"
    args.survey = str(survey_path)
    plan_path = args.floorplan or work / "map.yaml"
    plan = find_floorplan(plan_path)
    layout = load_layout(layout_path)
    start = time.perf_counter()
    observations = load_survey_observations(survey_path, layout, plan)
    calibration = calibrate(plan, layout, find_profile("log_distance"), observations,
                            CalibrationConfig(residual_maps=not args.no_residual_maps,
                                              per_beacon_eta=args.per_beacon_eta))
    paths = save_calibration(calibration, work / "calibrated.yaml")
    cal_s = time.perf_counter() - start
    summary = calibration.summary()
    print(f"calibrated on {info['survey_points']} surveyed points in {cal_s:.1f} s: eta {summary['eta']:.2f}, "
          f"wall {summary['wall_loss_db']:.1f} dB, sigma {summary['sigma_db']:.2f} dB, residual RMS "
          f"{summary['rms_before_db']:.2f} -> {summary['rms_after_db']:.2f} dB (leave-one-out)", flush=True)
    scene = load_scene(plan_path, paths["profile"], layout_path)

    model_path = ""
    wanted = list(args.methods)
    if any(m.startswith("net") for m in wanted):
        if args.net_minutes > 0:
            from beacon_planner.joint import config_from_options, train_localizer
            start = time.perf_counter()
            train_localizer(scene, config_from_options({"minutes": args.net_minutes}, args.seed),
                            out_dir=work / "net")
            model_path = str(work / "net" / "model.pt")
            print(f"net trained on the calibrated model in {time.perf_counter() - start:.0f} s", flush=True)
        else:
            wanted = [m for m in wanted if not m.startswith("net")]

    centroid = plan.to_map(plan.free_space.centroid.coords[0])
    walks = {p.stem: read_walk(p) for p in sorted((work / "walks").glob("*.csv"))}
    errors: dict[str, list[np.ndarray]] = {}
    rows = []
    for name, walk in walks.items():
        times = eval_times(walk)
        truth = truth_at(walk, times)
        results = {"centroid": (np.array([walk["stamp"][0]]), centroid[None], 0.0),
                   "strongest": strongest(scene, walk, args.window)}
        for method in wanted:
            results[method] = run_stream(scene, method, walk, args, model_path)
        for method, (stamps, positions, ms) in results.items():
            est = latest_before(stamps, positions, times, centroid)
            err = np.linalg.norm(est - truth, axis=1)
            errors.setdefault(method, []).append(err)
            rows.append({"walk": name, "method": method, **errors_row(err, len(stamps), ms)})
            r = rows[-1]
            print(f"{name:30s} {method:15s} mean {r['mean']:5.2f}  median {r['median']:5.2f}  rmse {r['rmse']:5.2f}  "
                  f"p90 {r['p90']:5.2f}  n {r['estimates']:5d}  {r['ms']:6.2f} ms", flush=True)
    ms = {m: float(np.mean([r["ms"] for r in rows if r["method"] == m])) for m in errors}
    pooled = {m: errors_row(np.concatenate(e), sum(r["estimates"] for r in rows if r["method"] == m), ms[m])
              for m, e in errors.items()}
    print(f"\npooled over {len(walks)} walks ({sum(len(e) for e in errors['centroid'])} scored times each):")
    print(f"{'method':16s} {'mean':>6s} {'median':>7s} {'rmse':>6s} {'p90':>6s} {'estimates':>9s} {'ms':>7s}")
    for m, r in pooled.items():
        print(f"{m:16s} {r['mean']:6.2f} {r['median']:7.2f} {r['rmse']:6.2f} {r['p90']:6.2f} {r['estimates']:9d} "
              f"{r['ms']:7.2f}")
    candidates = {m: r for m, r in pooled.items() if m not in ("centroid", "strongest")}
    best = min(candidates, key=lambda m: candidates[m]["mean"]) if candidates else None
    goals = {}
    if best:
        b = candidates[best]
        goals = {"best": best, "mean_met": b["mean"] <= GOAL_MEAN, "p90_met": b["p90"] <= GOAL_P90,
                 "ms_met": b["ms"] <= GOAL_MS}
        if "bayes+tracking" in candidates:
            goals["tracking_ratio"] = candidates["bayes+tracking"]["mean"] / b["mean"]
            goals["tracking_met"] = goals["tracking_ratio"] <= GOAL_TRACKING
        print(f"\nbest: {best} (mean {b['mean']:.2f} m, goal <= {GOAL_MEAN}: "
              f"{'met' if goals['mean_met'] else 'MISSED'};"
              f" p90 {b['p90']:.2f} m, goal <= {GOAL_P90}: {'met' if goals['p90_met'] else 'MISSED'}; "
              f"{b['ms']:.2f} ms, goal <= {GOAL_MS}: {'met' if goals['ms_met'] else 'MISSED'})")
        if "tracking_ratio" in goals:
            print(f"bayes + tracking / best: {goals['tracking_ratio']:.2f}x (goal <= {GOAL_TRACKING}: "
                  f"{'met' if goals['tracking_met'] else 'MISSED'})")
    settings = {"machine": f"{platform.machine()} {os.cpu_count()} cores", "torch_threads": torch.get_num_threads(),
                "window_s": args.window, "particles": args.particles, "max_speed": args.max_speed, "k": args.k,
                "seed": args.seed,
                "net_minutes": args.net_minutes, "residual_maps": not args.no_residual_maps,
                "per_beacon_eta": args.per_beacon_eta,
                "walks": list(walks), "calibration": summary, "calibration_s": cal_s}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"settings": settings, "rows": rows, "pooled": pooled, "goals": goals},
                                    indent=1, default=float))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
