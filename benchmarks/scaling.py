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
Benchmark: cost against building size (issue 17): per-estimate latency, build time and peak memory.

Buildings: the synthetic offices of :mod:`beacon_sim.buildings` (6 m rooms along 3 m corridors, 1 m doors) of
30 x 15, 60 x 30, 120 x 60 and 240 x 120 m, the ``log_distance`` profile, a grid layout of one beacon per 100 m^2.
Per building and estimator, in a fresh process each (so that its peak memory is its own): the build time (path
geometry of every grid cell to every beacon, then the tables), the time per estimate over ``--readings`` seeded
noisy readings at uniform free positions (batched), the RMSE, and the peak resident memory above the process's
baseline after the scene and the readings. Estimators at ``--step`` (0.5 m): ``bayes`` (its default locality: the
tiled branch and bound past 4M pairs), ``bayes-dense`` (``locality: false``, up to ``--dense-max-area``), ``lse``,
``sbl`` (its default locality: faces of the beacons heard, by tile, past 4M pairs), ``sbl-dense`` (``locality:
false``, up to ``--sbl-dense-max-area``), ``knn`` (its model survey at ``--step``: fingerprints by tile past 4M
values; also timed on heard-only readings, what a scanner reports), ``knn-dense`` (``locality: false``, a kd-tree, up
to ``--dense-max-area``), ``bayes-local``, ``sbl-local`` and ``knn-local`` (``locality: true`` at every size:
the local method's own growth; not run by default), ``tracking`` (a particle filter of 2000 particles around
bayes, fed one reading every 0.5 s along a walk down the first corridor: ms per step), and ``joint`` (the joint
planner for ``--joint-minutes`` on floors up to ``--joint-max-area``, in zones of ``--joint-zones`` on larger floors:
"build" is its precompute, "ms" a training iteration, it/s the iterations per second of training within a zone, RMSE
the bayes RMSE of its layout).
Then the log-log slope of each cost against floor area.

Goals (240 x 120 m, 288 beacons, 0.5 m): bayes <= 2 ms an estimate batched and <= 1 GB peak, RMSE no worse than the
dense 0.5 m grid; lse <= 0.5 GB; tracking step <= 5 ms; costs at most linear in the floor area.

Prints a table and writes ``benchmarks/results/scaling.json``.

    .venv/bin/python benchmarks/scaling.py [--sizes 30x15,60x30,120x60,240x120] [--readings 1024]
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SIZES = ((30, 15), (60, 30), (120, 60), (240, 120))
DEFAULT_ESTIMATORS = ("bayes", "bayes-dense", "lse", "sbl", "sbl-dense", "knn", "knn-dense", "tracking", "joint")
ESTIMATORS = DEFAULT_ESTIMATORS + ("bayes-local", "sbl-local", "knn-local")  # -local: ``locality: true`` at any size
GOALS = {"bayes_ms": 2.0, "bayes_peak_gb": 1.0, "lse_peak_gb": 0.5, "tracking_ms": 5.0, "joint_it_per_s": 10.0,
         "joint_build_s": 60.0}
TRACK_STEPS = 60


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def scene_for(width: float, height: float):
    from beacon_sim.buildings import density_grid_target, office_building
    from beacon_sim.scene import Scene, default_layout, find_profile

    profile = find_profile("log_distance")
    plan = office_building(width, height)
    return Scene(plan, profile, default_layout(plan, profile, density_grid_target(plan)))


def measure(job: dict) -> dict:
    """One (building, estimator) measurement; runs in its own process."""
    import numpy as np
    import torch

    torch.set_num_threads(job["threads"])
    scene = scene_for(job["width"], job["height"])
    rng = np.random.default_rng(job["seed"])
    plan = scene.plan
    pts = rng.uniform((0, 0), (plan.width, plan.height), (4 * job["readings"], 2))
    pts = pts[plan.is_free(pts)][:job["readings"]]
    rss = scene.sample_rss(pts, torch.Generator().manual_seed(job["seed"]))
    base = _peak_mb()
    name, step = job["estimator"], job["step"]
    start = time.perf_counter()
    if name == "joint":
        return _measure_joint(job, scene, pts, base)
    locality = {"dense": False, "local": True}.get(name.rsplit("-", 1)[-1], "auto")
    if name == "lse":
        from beacon_localizer.lse import LeastSquaresEstimator
        est = LeastSquaresEstimator(scene, grid_step=step)
    elif name.startswith("sbl"):
        from beacon_localizer.sbl import SequenceEstimator
        est = SequenceEstimator(scene, resolution=step, locality=locality)
    elif name.startswith("knn"):
        from beacon_localizer.knn import FingerprintEstimator
        est = FingerprintEstimator(scene, survey_step=step, locality=locality)
    else:
        from beacon_localizer.bayes import GridBayesEstimator
        est = GridBayesEstimator(scene, grid_step=step, locality=locality)
    build = time.perf_counter() - start
    grid = est.builder.grid if name.startswith("sbl") else None if name.startswith("knn") else est.grid
    out = {"build_s": build, "cells": int(len(est.survey.points) if grid is None else grid.count)}
    if name == "tracking":
        from beacon_localizer.tracking import ParticleFilter
        y = 6.0 * plan.height / (15.0 * max(1, round(plan.height / 15.0))) + 0.75  # inside the first corridor
        walk = np.stack([np.linspace(1.0, min(plan.width - 1.0, 1.0 + 0.5 * TRACK_STEPS), TRACK_STEPS),
                         np.full(TRACK_STEPS, y)], 1)
        walk_rss = scene.sample_rss(walk, torch.Generator().manual_seed(job["seed"] + 1))
        pf = ParticleFilter(est, seed=job["seed"])
        pf.step(walk_rss[0], 0.0)  # the start draws from one posterior; steps after it are what a track costs
        # The first moving step also builds bayes's particle-lookup table once (scipy.ndimage's import alone is
        # ~0.3 s): reported on its own, not spread over the steps.
        start = time.perf_counter()
        first = pf.step(walk_rss[1], 0.5).position
        out["first_step_ms"] = 1e3 * (time.perf_counter() - start)
        start = time.perf_counter()
        track = np.concatenate([first] + [pf.step(r, 0.5).position for r in walk_rss[2:]])
        out["ms"] = 1e3 * (time.perf_counter() - start) / (TRACK_STEPS - 2)
        out["rmse_m"] = float(np.sqrt(((track - walk[1:]) ** 2).sum(1).mean()))
    else:
        est.estimate(rss[:8])  # warm-up
        start = time.perf_counter()
        result = est.estimate(rss)
        out["ms"] = 1e3 * (time.perf_counter() - start) / len(rss)
        out["rmse_m"] = float(np.sqrt(((result.position - pts) ** 2).sum(1).mean()))
        if name.startswith("sbl"):
            out["faces"] = est.face_map.face_count
        elif name.startswith("knn"):  # what a scanner reports: the beacons it heard
            heard = rss > scene.model.sensitivity_db
            # Warm-up: the calibrated covariance of each count of entries is fitted once, when it first comes.
            est.estimate(np.where(heard, rss, np.nan), heard)
            start = time.perf_counter()
            result = est.estimate(np.where(heard, rss, np.nan), heard)
            out["heard_ms"] = 1e3 * (time.perf_counter() - start) / len(rss)
            out["heard_rmse_m"] = float(np.sqrt(((result.position - pts) ** 2).sum(1).mean()))
        if not name.startswith("sbl") and getattr(est, "tiled", None) is not None:
            out["tiled_pairs_share"] = est.tiled.stored_pairs / (out["cells"] * scene.rss_length)
    out["peak_mb"] = _peak_mb()
    out["above_baseline_mb"] = out["peak_mb"] - base
    out["tiled"] = getattr(est, "tiled", None) is not None
    return out


def _measure_joint(job: dict, scene, pts, base: float) -> dict:
    """
    Measure the joint planner on the building for ``job['minutes']``.

    It reports its precompute (everything but the training budget), ms per training iteration, beacons, and the bayes
    RMSE of its layout on the benchmark's readings.
    """
    import tempfile

    import numpy as np
    import torch

    from beacon_localizer.bayes import GridBayesEstimator
    from beacon_planner.base import PlanRequest, run_planner
    from beacon_sim.scene import Scene

    area = scene.plan.width * scene.plan.height
    cap = math.ceil(job["density"] * area / 100.0) if job["density"] > 0 else None
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        result = run_planner("joint", PlanRequest(scene.plan, scene.profile, scene.plan.name, "log_distance",
                                                  Path(tmp), seed=job["seed"], beacons=cap,
                                                  options={"minutes": job["minutes"], "zones": job["zones"],
                                                           "zone_jobs": job["zone_jobs"]}))
    wall = time.perf_counter() - start
    summary = result.summary
    # Zones in parallel train at once: the wall clock spent training is the budget, not the zones' sum.
    training_wall = summary["training_seconds"] if job["zone_jobs"] == 1 else 60.0 * job["minutes"]
    planned = Scene(scene.plan, scene.profile, result.layout)
    rss = planned.sample_rss(pts, torch.Generator().manual_seed(job["seed"]))
    est = GridBayesEstimator(planned, grid_step=job["step"]).estimate(rss)
    return {"build_s": wall - training_wall, "wall_s": wall, "zone_jobs": job["zone_jobs"],
            "it_per_wall_s": summary["iterations"] / max(training_wall, 1e-9),
            "ms": 1e3 * summary["training_seconds"] /
            max(1, summary["iterations"]), "iterations": summary["iterations"],
            "it_per_s": summary["iterations"] / max(summary["training_seconds"], 1e-9),
            "beacons": result.layout.count, "sites": int(len(scene.plan.candidates)), "beacon_cap": cap,
            "beacons_per_100m2": 100.0 * result.layout.count / area,
            "zones": len(summary.get("zones", [])) or 1,
            "rmse_m": float(np.sqrt(((est.position - pts) ** 2).sum(1).mean())), "cells": int(len(pts)),
            "peak_mb": _peak_mb(), "above_baseline_mb": _peak_mb() - base, "tiled": False}


def slope(xs, ys) -> float | None:
    """Least-squares slope of log y against log x (None with fewer than two positive points)."""
    pairs = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y and y > 0]
    if len(pairs) < 2:
        return None
    mx = sum(p[0] for p in pairs) / len(pairs)
    my = sum(p[1] for p in pairs) / len(pairs)
    den = sum((p[0] - mx) ** 2 for p in pairs)
    return sum((p[0] - mx) * (p[1] - my) for p in pairs) / den if den else None


def parse_sizes(text: str) -> list[tuple[float, float]]:
    out = []
    for part in text.split(","):
        try:
            w, h = (float(v) for v in part.lower().split("x"))
        except ValueError:
            raise SystemExit(f"scaling.py: error: --sizes: expected WxH[,WxH...] in metres, got {part!r}") from None
        if not (0 < w <= 2000 and 0 < h <= 2000):
            raise SystemExit(f"scaling.py: error: --sizes: {part!r} outside (0, 2000] m")
        out.append((w, h))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--sizes", default=",".join(f"{w}x{h}" for w, h in SIZES))
    ap.add_argument("--estimators", default=",".join(DEFAULT_ESTIMATORS),
                    help=f"comma-separated, of {', '.join(ESTIMATORS)}")
    ap.add_argument("--step", type=float, default=0.5, help="grid cell (m)")
    ap.add_argument("--readings", type=int, default=1024)
    ap.add_argument("--dense-max-area", type=float, default=30000.0,
                    help="largest floor (m^2) bayes-dense runs on (240 x 120 m needs ~4 GB)")
    ap.add_argument("--sbl-dense-max-area", type=float, default=8000.0,
                    help="largest floor (m^2) sbl-dense runs on (every cell ranks every beacon: 240 x 120 m at 0.5 m "
                         "would hold ~100k faces of 41k pairs each)")
    ap.add_argument("--joint-minutes", type=float, default=1.0, help="the joint planner's training budget")
    ap.add_argument("--joint-zones", type=float, default=30.0,
                    help="the joint planner's --zones: floors larger than this are planned in zones (0: whole)")
    ap.add_argument("--joint-zone-jobs", type=int, default=1,
                    help="the joint planner's --zone-jobs: zones planned at once, each in its own process")
    ap.add_argument("--joint-density", type=float, default=0.0,
                    help="the joint plan's most beacons per 100 m^2 (0: the planner's own count): compare floors at "
                         "equal density")
    ap.add_argument("--joint-max-area", type=float, default=30000.0,
                    help="largest floor (m^2) the joint planner runs on (without zones, 240 x 120 m has 7200 sites "
                         "and a 3.5 GB pool)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "scaling.json")
    args = ap.parse_args(argv)
    sizes = parse_sizes(args.sizes)
    names = [n for n in args.estimators.split(",") if n]
    if any(n not in ESTIMATORS for n in names):
        ap.error(f"--estimators: choose from {', '.join(ESTIMATORS)}")
    if not (0 < args.step <= 5 and 1 <= args.readings <= 100_000):
        ap.error("--step must be in (0, 5] m and --readings in [1, 100000]")
    if not (1 <= args.joint_zone_jobs <= 64):
        ap.error("--joint-zone-jobs must be in [1, 64]")
    if not (0 <= args.joint_density <= 100):
        ap.error("--joint-density must be in [0, 100] beacons per 100 m^2")

    from beacon_sim.machine import describe_machine, machine_facts

    facts = machine_facts()
    print(f"machine: {describe_machine(facts)}; one measurement at a time, each in a fresh process", flush=True)
    ctx = multiprocessing.get_context("spawn")
    rows = []
    for width, height in sizes:
        scene = scene_for(width, height)
        row = {"size": f"{width:g} x {height:g} m", "area_m2": width * height, "walls": int(len(scene.plan.walls)),
               "beacons": scene.rss_length}
        for name in names:
            if name in ("bayes-dense", "knn-dense") and width * height > args.dense_max_area:
                continue
            if name == "sbl-dense" and width * height > args.sbl_dense_max_area:
                continue
            if name == "joint" and width * height > args.joint_max_area:
                continue
            job = dict(width=width, height=height, estimator=name, step=args.step, readings=args.readings,
                       seed=args.seed, threads=args.threads, minutes=args.joint_minutes,
                       zones=args.joint_zones, density=args.joint_density, zone_jobs=args.joint_zone_jobs)
            # A worker the OOM killer takes breaks the executor (a Pool would wait for it forever).
            with ProcessPoolExecutor(1, mp_context=ctx) as pool:
                try:
                    row[name] = pool.submit(measure, job).result()
                except BrokenProcessPool:
                    print(f"  {row['size']:>12} {name:<12} its process died (out of memory?): left out", flush=True)
                    row.setdefault("died", []).append(name)
                    continue
            r = row[name]
            extra = ""
            if name == "joint":
                extra = (f"  ({r['iterations']} iterations, {r['it_per_s']:.1f} it/s in a zone, "
                         f"{r['it_per_wall_s']:.1f} per wall-clock s, {r['beacons']} beacons of "
                         f"{r['sites']} sites, {r['beacons_per_100m2']:.2f} per 100 m^2, {r['zones']} zone(s))")
            elif name.startswith("sbl"):
                extra = f"  ({r['faces']} faces)"
            elif name.startswith("knn"):
                extra = f"  (heard-only readings {r['heard_ms']:.3f} ms, RMSE {r['heard_rmse_m']:.2f} m)"
            elif name == "tracking":
                extra = f"  (first moving step {r['first_step_ms']:.0f} ms: the particle-lookup table, once)"
            print(f"  {row['size']:>12} {name:<12} build {r['build_s']:6.1f} s  {r['ms']:7.3f} ms  RMSE "
                  f"{r['rmse_m']:5.2f} m  peak {r['peak_mb']:6.0f} MB (+{r['above_baseline_mb']:.0f}){extra}",
                  flush=True)
        rows.append(row)

    from beacon_localizer.report import markdown_table
    columns = ("ms", "RMSE m", "peak MB", "build s")
    header = ["building", "walls", "beacons"] + [f"{n} {what}" for n in names for what in columns]
    table = []
    for row in rows:
        line = [row["size"], row["walls"], row["beacons"]]
        for n in names:
            r = row.get(n)
            line += ["-"] * 4 if r is None else [f"{r['ms']:.3f}", f"{r['rmse_m']:.2f}", f"{r['peak_mb']:.0f}",
                                                 f"{r['build_s']:.1f}"]
        table.append(line)
    print(markdown_table(header, table))
    slopes = {}
    areas = [row["area_m2"] for row in rows]
    for n in names:
        got = [(row["area_m2"], row[n]) for row in rows if n in row]
        slopes[n] = {"ms": slope([a for a, _ in got], [r["ms"] for _, r in got]),
                     "memory": slope([a for a, _ in got], [r["above_baseline_mb"] for _, r in got]),
                     "build": slope([a for a, _ in got], [r["build_s"] for _, r in got])}
        s = {k: "-" if v is None else f"{v:.2f}" for k, v in slopes[n].items()}
        print(f"log-log slope against floor area, {n}: time per estimate {s['ms']}, memory above baseline "
              f"{s['memory']}, build {s['build']}")
    biggest = max(rows, key=lambda r: r["area_m2"])
    goals = {}
    if "bayes" in biggest:
        b = biggest["bayes"]
        goals["bayes_ms"] = [b["ms"], GOALS["bayes_ms"], b["ms"] <= GOALS["bayes_ms"]]
        goals["bayes_peak_gb"] = [b["peak_mb"] / 1024, GOALS["bayes_peak_gb"], b["peak_mb"] / 1024 <= 1.0]
    if "lse" in biggest:
        lse = biggest["lse"]["peak_mb"] / 1024
        goals["lse_peak_gb"] = [lse, GOALS["lse_peak_gb"], lse <= GOALS["lse_peak_gb"]]
    if "tracking" in biggest:
        t = biggest["tracking"]["ms"]
        goals["tracking_ms"] = [t, GOALS["tracking_ms"], t <= GOALS["tracking_ms"]]
    if "joint" in biggest:
        j = biggest["joint"]
        goals["joint_it_per_s"] = [j["it_per_s"], GOALS["joint_it_per_s"], j["it_per_s"] >= GOALS["joint_it_per_s"]]
        goals["joint_build_s"] = [j["build_s"], GOALS["joint_build_s"], j["build_s"] <= GOALS["joint_build_s"]]
    for key, (got, goal, ok) in goals.items():
        sense = ">=" if key == "joint_it_per_s" else "<="
        print(f"goal on {biggest['size']}: {key} {got:.3g} (goal {sense} {goal:g}): {'met' if ok else 'MISSED'}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.json.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"settings": {"sizes": [list(s) for s in sizes], "step": args.step,
                                            "readings": args.readings, "seed": args.seed, "threads": args.threads,
                                            "profile": "log_distance", "beacon_area_m2": 100},
                               "machine": facts, "rows": rows, "slopes": slopes, "goals": goals,
                               "areas": areas}, indent=1) + "\n")
    tmp.replace(args.json)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
