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
Reproduce NU-SBL (Deora & Krishnamachari): Table I (Max-Area) and Fig. 7 (worst-case expected error vs fading).

Setting: the 40 m x 40 m open square (``square40``), profile ``sbl_paper`` (log-distance, eta = 2, powers in
[-10, 10] dBm).

* Table I: Max-Area (largest SBL face, m^2) for N = 8 and 16 beacons: a regular grid at equal power, powers only on
  that grid, positions only at equal power, and joint positions + powers, each annealed by the ``nu-sbl`` planner's
  :func:`beacon_planner.nusbl.optimise` at ``resolution`` (refined on a grid twice as fine, then polished by the
  minimax linear programs on ``polish_resolution``) and measured on ``check_resolution``, a grid the optimisation
  never judged a layout on ("ours"; the anneal and polish grids' values beside it). Next to it the face count and
  the paper's bounds on the number of faces of n beacons in the whole plane:
  n^4/8 - 5n^3/12 + 7n^2/8 - 7n/12 + 1 (equal power), n^4/4 - n^3/2 - n^2/4 + n/2 + 2 (unequal).
* Fig. 7: for eta = 2, 2.5, 3 and fading sigma = 0..10 dB, the worst-case expected location error: the largest, over
  the test points of a regular grid, of the mean error over ``samples`` noisy readings per point, for LSE and SBL on
  the grid layout, SBL at the position-optimised layout (equal power: the faces do not depend on eta), NU-SBL (joint
  layout annealed at that eta) and NU-SBL-ZOOM (the joint layout plus one power vector per quadrant, annealed for
  Max-Area inside the quadrant). ZOOM localizes in two stages: NU-SBL picks the quadrant, then a fresh reading under
  that quadrant's powers is matched on the quadrant's face map; "known zone" skips the first stage (the receiver's
  quadrant is given, the setting of a region of interest). All methods see the same standard-normal draws per
  sigma (common random numbers).

    python benchmarks/reproduce_nusbl.py [--quick] [--jobs J] [--seed S] [--cells N:METHOD ...]
                                         [--out benchmarks/results/reproduce_nusbl.json]

``--quick`` (about a minute): coarse grids and short anneals, Fig. 7 for eta = 2 only and few samples; the numbers
show the pipeline, not the paper's values. The full mode is budgeted to about 30 min on 2 cores with ``--jobs 2``.
``--cells 16:joint 8:power`` anneals and measures only those Table I cells (one at a time unless ``--jobs``), to
time or tune one configuration.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's packages, not an installed copy

from beacon_localizer.base import build_estimator  # noqa: E402
from beacon_planner.handcrafted import regular_grid  # noqa: E402
from beacon_planner.nusbl import BeaconState, FaceAreaObjective, NusblConfig, optimise  # noqa: E402
from beacon_sim.fileio import atomic_write_text  # noqa: E402
from beacon_sim.layout import Layout  # noqa: E402
from beacon_sim.propagation import Profile  # noqa: E402
from beacon_sim.scene import Scene, find_floorplan, find_profile  # noqa: E402

ROOT = Path(__file__).resolve().parent
PAPER_TABLE1 = {8: {"grid": 55.7, "power": 33.15, "position": 26.55, "joint": 15.4},
                16: {"grid": 16.9, "power": 3.9, "position": 3.6, "joint": 1.9}}
METHODS = ("grid", "power", "position", "joint")
FIG7_METHODS = ("LSE", "SBL grid", "SBL optimised locations", "NU-SBL", "NU-SBL-ZOOM", "NU-SBL-ZOOM known zone")


@dataclasses.dataclass(frozen=True)
class Budget:
    resolution: float  # annealing face grid (m)
    check_resolution: float  # Max-Area re-measured here
    iterations: dict  # N or (N, method) -> moves per restart
    restarts: dict  # N or (N, method) -> annealing runs (the first from the grid); ZOOM zones use one
    refine_iterations: dict  # N or (N, method) -> moves of the final anneal on a grid twice as fine
    target_moves: dict  # N or (N, method) -> share of the moves aimed at the largest face
    polish_steps: dict  # N or (N, method) -> linear programs of the final minimax polish (ZOOM zones: N's)
    polish_resolution: float  # its grid (m)
    zone_resolution: float
    zone_iterations: int
    etas: tuple
    sigmas: tuple
    samples: int  # noisy readings per test point
    test_step: float  # test point spacing (m)
    fig7_beacons: int
    sbl_resolution: float  # face map of the sbl estimators
    lse_step: float

    def for_cell(self, field: str, n: int, method: str) -> int:
        """``field``'s value for Table I cell (n, method): its own entry, else N's."""
        values = getattr(self, field)
        return values.get((n, method), values[n])


# Measured (seed 0, 0.4 m anneal grid, Max-Area on a 0.1 m grid, under CPU contention): N = 16 gains little from
# restarts and keeps improving with the length of one run (joint: 2.82 m^2 after 20000 moves, 2.44 after 60000); N = 8
# joint is multimodal (18.5-23.6 m^2 for single 40000-move runs of different seeds and smoothings, 17.2 as the best of
# 4 x 20000), so it gets restarts. N = 8 power is multimodal too, and with half the moves aimed at the largest face
# (target_moves) 5000-move runs reach what 20000 did (8 seeds: 31.0-37.4 m^2, mean 33.9; 36.2 without): 16 x 5000
# gave 31.93 (35.7 for 4 x 20000 without). N = 16 position barely moved with the schedule (chi0 0.2, T_end 1e-4 T0,
# min_step 0.01), the smoothing (p = 0, 4, 8: 5.0, 4.5, 5.1 against 4.5-4.9 at p = 2) or top-k / weighted-max costs
# (20000 moves each). The refinement (refine_iterations, a 0.2 m grid) closes part of the 5-17 % by which the anneal
# grid's Max-Area understates the check grid's. Longer runs (seed 0, 180000 moves + 20000 refining): N = 16 position
# 4.16 -> 3.92 m^2 (kept), joint 2.44 -> 2.47 (not kept). Seeds 1 and 2 of the 60000-move position run: 4.91, 4.27.
# Neither a further anneal on the 0.1 m check grid (4000 moves) nor one with p = 8 on the 0.2 m grid (10000), nor
# basin hopping (kick 3 beacons by 3 m, 3000-move re-anneal) moved the N = 16 optima at all: their largest faces
# are many of nearly equal area (the last full run's N = 16 layouts: 10 (position) and 4 (joint) faces within 10 % of
# the largest, most of them on the square's edge), which no single-beacon move shrinks together. Targeted moves hurt
# N = 8 position and joint (seed 0: 24.43 and 16.66-16.69 m^2 with a share of 0.5, 23.42 and 14.98 without; the
# refinement changes neither), so they are off there. The minimax polish (polish_steps, 0.05 m grid; each restart
# is polished, the best polished layout wins) is what closed N = 16: on the previous full run's layouts, position
# 3.92 -> 3.23 m^2 and joint 2.44 -> 1.92 (check grid). Polished N = 16 joint runs from the grid, seeds 0-4: 1.92,
# 2.27, 2.09, 1.88, 1.85 (the basin matters more than the annealed score), so that cell gets 4 restarts: 1.90
# (polished restarts 1.91, 2.10, 1.89, 2.21 on the polish grid; 6 restarts add 1.96 and 1.97 and change nothing).
# N = 8 joint with 4 polished restarts: 12.70 (14.98 unpolished).
QUICK = Budget(resolution=0.5, check_resolution=0.25, iterations={8: 8000, 16: 5000}, restarts={8: 1, 16: 1},
               refine_iterations={8: 0, 16: 0}, target_moves={8: 0.3, 16: 0.3},
               polish_steps={8: 3, 16: 3}, polish_resolution=0.125,
               zone_resolution=0.4, zone_iterations=1500, etas=(2.0,), sigmas=(0.0, 2.0, 4.0, 6.0, 8.0, 10.0),
               samples=30, test_step=4.0, fig7_beacons=8, sbl_resolution=0.4, lse_step=2.0)
FULL = Budget(resolution=0.4, check_resolution=0.1,
              iterations={8: 20000, (8, "power"): 5000, 16: 60000, (16, "position"): 180000},
              restarts={8: 4, (8, "power"): 16, 16: 1, (16, "joint"): 4},
              refine_iterations={8: 5000, 16: 10000, (16, "position"): 20000},
              target_moves={8: 0.0, (8, "power"): 0.5, 16: 0.5},
              polish_steps={8: 40, 16: 60}, polish_resolution=0.05,
              zone_resolution=0.2, zone_iterations=10000, etas=(2.0, 2.5, 3.0),
              sigmas=tuple(float(s) for s in range(11)), samples=150, test_step=2.0, fig7_beacons=8,
              sbl_resolution=0.2, lse_step=1.0)


def bound_equal(n: int) -> float:
    return n ** 4 / 8 - 5 * n ** 3 / 12 + 7 * n ** 2 / 8 - 7 * n / 12 + 1


def bound_unequal(n: int) -> float:
    return n ** 4 / 4 - n ** 3 / 2 - n ** 2 / 4 + n / 2 + 2


def sbl_profile(eta: float, sigma: float | None = None) -> Profile:
    base = find_profile("sbl_paper")
    model = dataclasses.replace(base.model, eta=eta, **({} if sigma is None else {"sigma_db": sigma}))
    return Profile(f"sbl_paper_eta{eta:g}", model, base.source)


def grid_state(n: int) -> BeaconState:
    plan = find_floorplan("square40")
    return BeaconState(regular_grid(plan, n, max_cell_aspect=2.0), np.zeros(n))


# ---- annealing jobs (top-level functions: they run in worker processes) -------------------------------------------
def anneal_job(n: int, optimize: str, eta: float, budget: Budget, seed: int, start=None, box=None) -> dict:
    """One Table I cell (or Fig. 7 layout, or ZOOM zone with ``box``): anneal, then measure on the check grid."""
    torch.set_num_threads(1)
    plan, model = find_floorplan("square40"), sbl_profile(eta).model
    start = start or grid_state(n)
    t = time.perf_counter()
    resolution = budget.resolution if box is None else budget.zone_resolution
    method = optimize if optimize != "grid" else "power"
    config = NusblConfig(optimize=method, resolution=resolution,
                         target_moves=budget.for_cell("target_moves", n, method),
                         iterations=budget.for_cell("iterations", n, method) if box is None else budget.zone_iterations,
                         restarts=budget.for_cell("restarts", n, method) if box is None else 1,
                         refine_iterations=budget.for_cell("refine_iterations", n, method) if box is None else 0,
                         polish_steps=budget.for_cell("polish_steps", n, method if box is None else "zone"),
                         polish_resolution=budget.polish_resolution, seed=seed)
    if optimize == "grid":
        state, evaluations = start, 1
    else:
        objective = FaceAreaObjective(plan, model, resolution, box, smoothing=config.smoothing)
        result = optimise(plan, model, start, config, optimize=optimize, objective=objective,
                          rng=np.random.default_rng([seed, n, int(eta * 10), METHODS.index(optimize)]))
        state, evaluations = result.state, result.evaluations
    seconds = time.perf_counter() - t
    coarse = FaceAreaObjective(plan, model, resolution, box).face_map(state)
    fine = FaceAreaObjective(plan, model, budget.check_resolution, box).face_map(state)
    polished = FaceAreaObjective(plan, model, budget.polish_resolution, box).face_map(state)
    return {"beacons": n, "optimize": optimize, "eta": eta, "box": box, "max_area": fine.max_area,
            "max_area_anneal_grid": coarse.max_area, "max_area_polish_grid": polished.max_area,
            "face_count": fine.face_count, "mean_area": fine.mean_area,
            "seconds": round(seconds, 1), "evaluations": evaluations, "positions": state.positions.tolist(),
            "tx_power_db": state.power_db.tolist()}


def _state(row: dict) -> BeaconState:
    return BeaconState(np.array(row["positions"]), np.array(row["tx_power_db"]))


# ---- Fig. 7 ------------------------------------------------------------------------------------------------------
def quadrants(width: float, height: float) -> list[tuple]:
    return [(x0, y0, x0 + width / 2, y0 + height / 2) for x0 in (0.0, width / 2) for y0 in (0.0, height / 2)]


def fig7_eta(eta: float, layouts: dict, zone_powers: list, budget: Budget, seed: int) -> dict:
    """Worst-case (and mean) expected error per method and sigma, at one eta."""
    torch.set_num_threads(1)
    plan = find_floorplan("square40")
    step = budget.test_step
    axis = np.arange(step / 2, 40.0, step)
    points = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    truth = np.repeat(points, budget.samples, axis=0)
    n = budget.fig7_beacons
    z = np.random.default_rng([seed, int(eta * 10), 77]).standard_normal((len(truth), n))
    z_zoom = np.random.default_rng([seed, int(eta * 10), 78]).standard_normal((len(truth), n))
    boxes = quadrants(plan.width, plan.height)
    profile = sbl_profile(eta)

    def scene(state: BeaconState) -> Scene:
        layout = Layout(state.positions, np.arange(n), state.power_db, n)
        return Scene(plan, profile, layout)

    def readings(sc: Scene, noise: np.ndarray, sigma: float) -> np.ndarray:
        mean = sc.model.mean_db(sc.features(truth), sc.beacons).numpy()
        return sc.model.apply_floor(torch.from_numpy(mean + sigma * noise)).numpy()

    def sbl(state, box=None):
        return build_estimator("sbl", scene(state), resolution=budget.sbl_resolution, box=box,
                               calibration_samples=0)

    grid, located, joint = layouts["grid"], layouts["position"], layouts["joint"]
    estimators = {"SBL grid": (scene(grid), sbl(grid)), "SBL optimised locations": (scene(located), sbl(located)),
                  "NU-SBL": (scene(joint), sbl(joint))}
    lse = build_estimator("lse", scene(grid), grid_step=budget.lse_step)
    zoom = [(scene(BeaconState(joint.positions, np.array(p))), sbl(BeaconState(joint.positions, np.array(p)), box))
            for p, box in zip(zone_powers, boxes)]
    true_zone = np.array([_zone_of(p, boxes) for p in truth])
    curves = {m: {"worst": [], "mean": []} for m in FIG7_METHODS}
    for sigma in budget.sigmas:
        estimates = {}
        estimates["LSE"] = np.concatenate([lse.estimate(r).position for r in
                                           np.array_split(readings(scene(grid), z, sigma), max(1, len(truth) // 4000))])
        for name, (sc, est) in estimators.items():
            estimates[name] = est.estimate(readings(sc, z, sigma)).position
        for name, zone in (("NU-SBL-ZOOM", np.array([_zone_of(p, boxes) for p in estimates["NU-SBL"]])),
                           ("NU-SBL-ZOOM known zone", true_zone)):
            second = np.empty_like(truth)
            for k, (sc, est) in enumerate(zoom):
                rows = np.flatnonzero(zone == k)
                if len(rows):
                    second[rows] = est.estimate(readings(sc, z_zoom, sigma)[rows]).position
            estimates[name] = second
        for name in FIG7_METHODS:
            err = np.linalg.norm(estimates[name] - truth, axis=1).reshape(len(points), budget.samples).mean(1)
            curves[name]["worst"].append(round(float(err.max()), 3))
            curves[name]["mean"].append(round(float(err.mean()), 3))
    return curves


def _zone_of(p: np.ndarray, boxes: list[tuple]) -> int:
    for k, (x0, y0, x1, y1) in enumerate(boxes):
        if x0 <= p[0] <= x1 and y0 <= p[1] <= y1:
            return k
    return int(np.argmin([np.hypot(p[0] - (b[0] + b[2]) / 2, p[1] - (b[1] + b[3]) / 2) for b in boxes]))


# ---- driver ------------------------------------------------------------------------------------------------------
def run_all(jobs, workers: int) -> list:
    if workers <= 1:
        return [fn(*a, **k) for fn, a, k in jobs]
    with ProcessPoolExecutor(workers) as pool:
        futures = [pool.submit(fn, *a, **k) for fn, a, k in jobs]
        return [f.result() for f in futures]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="coarse grids, short anneals, eta = 2 only (~1 min)")
    parser.add_argument("--jobs", type=int, default=1, help="worker processes for the independent runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cells", nargs="+", type=cell, metavar="N:METHOD",
                        help="only these Table I cells (e.g. 16:joint 8:power), no ZOOM or Fig. 7; written to "
                             "results/reproduce_nusbl_cells.json unless --out is given")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    budget = QUICK if args.quick else FULL
    out = args.out or ROOT / "results" / ("reproduce_nusbl_cells.json" if args.cells else "reproduce_nusbl.json")
    started = time.perf_counter()

    # Table I and the Fig. 7 layouts (independent anneals)
    cells = args.cells or [(n, m) for n in (8, 16) for m in METHODS]
    jobs = [(anneal_job, (n, m, 2.0, budget, args.seed), {}) for n, m in cells]
    n7 = budget.fig7_beacons
    fig7_joint = [] if args.cells else [eta for eta in budget.etas if not (eta == 2.0 and n7 in (8, 16))]
    jobs += [(anneal_job, (n7, "joint", eta, budget, args.seed), {}) for eta in fig7_joint]
    rows = run_all(jobs, args.jobs)
    table = {(r["beacons"], r["optimize"]): r for r in rows[:len(cells)]}
    joint_by_eta = {2.0: table[(n7, "joint")]} if (n7, "joint") in table else {}
    joint_by_eta.update({r["eta"]: r for r in rows[len(cells):]})

    print(f"Table I: Max-Area (m^2) in the 40 m x 40 m square, eta = 2 (annealed at {budget.resolution} m, "
          f"measured at {budget.check_resolution} m)")
    print(f"{'N':>3} {'method':>9} {'ours':>8} {'paper':>7} {'anneal grid':>12} {'polish grid':>12} {'faces':>6} "
          f"{'bound':>7} {'time s':>7}")
    for (n, m), r in table.items():
        bound = bound_equal(n) if m in ("grid", "position") else bound_unequal(n)
        r["face_bound"] = bound
        r["paper_max_area"] = PAPER_TABLE1[n][m]
        print(f"{n:>3} {m:>9} {r['max_area']:>8.2f} {PAPER_TABLE1[n][m]:>7.2f} {r['max_area_anneal_grid']:>12.2f} "
              f"{r['max_area_polish_grid']:>12.3f} {r['face_count']:>6} {bound:>7.0f} {r['seconds']:>7.1f}")
    if args.cells:
        return write_result(out, {"mode": "quick" if args.quick else "full", "seed": args.seed, "jobs": args.jobs,
                                  "cells": [f"{n}:{m}" for n, m in cells], "budget": budget_dict(budget),
                                  "seconds": round(time.perf_counter() - started, 1),
                                  "table1": [dict(r) for r in table.values()]})

    # ZOOM: the powers of each eta's joint layout per quadrant
    boxes = quadrants(40.0, 40.0)
    zone_jobs = [(anneal_job, (n7, "power", eta, budget, args.seed), {"start": _state(joint_by_eta[eta]), "box": box})
                 for eta in budget.etas for box in boxes]
    zone_rows = run_all(zone_jobs, args.jobs)
    zones = {eta: zone_rows[i * len(boxes):(i + 1) * len(boxes)] for i, eta in enumerate(budget.etas)}
    print(f"\nNU-SBL-ZOOM (N = {n7}): Max-Area inside each quadrant, joint layout's powers -> zone powers")
    for eta in budget.etas:
        base = _state(joint_by_eta[eta])
        plan, model = find_floorplan("square40"), sbl_profile(eta).model
        before = [FaceAreaObjective(plan, model, budget.check_resolution, b).face_map(base).max_area for b in boxes]
        for r, b in zip(zones[eta], before):
            r["max_area_before"] = b
        print(f"  eta {eta:g}: " + ", ".join(f"{b:.2f} -> {r['max_area']:.2f}" for r, b in zip(zones[eta], before)))

    # Fig. 7 curves
    layouts = {"grid": grid_state(n7), "position": _state(table[(n7, "position")])}
    fig7_jobs = [(fig7_eta, (eta, {**layouts, "joint": _state(joint_by_eta[eta])},
                             [r["tx_power_db"] for r in zones[eta]], budget, args.seed), {}) for eta in budget.etas]
    curves = dict(zip(budget.etas, run_all(fig7_jobs, args.jobs)))
    for eta, by_method in curves.items():
        print(f"\nFig. 7, eta = {eta:g}: worst-case expected error (m) over the {budget.test_step:g} m test grid, "
              f"{budget.samples} samples per point, N = {n7}")
        print(f"{'sigma dB':>24} " + " ".join(f"{s:>5g}" for s in budget.sigmas))
        for name in FIG7_METHODS:
            print(f"{name:>24} " + " ".join(f"{v:>5.2f}" for v in by_method[name]["worst"]))

    return write_result(out, {"mode": "quick" if args.quick else "full", "seed": args.seed, "jobs": args.jobs,
                              "seconds": round(time.perf_counter() - started, 1), "budget": budget_dict(budget),
                              "table1": [dict(r) for r in table.values()],
                              "zoom": {str(eta): rows for eta, rows in zones.items()},
                              "fig7": {str(eta): c for eta, c in curves.items()},
                              "fig7_joint_layouts": {str(eta): r for eta, r in joint_by_eta.items()}})


def cell(text: str) -> tuple[int, str]:
    """``N:METHOD`` -> (N, METHOD), N in 8, 16 and METHOD one of Table I's columns."""
    n, _, method = text.partition(":")
    if n not in ("8", "16") or method not in METHODS:
        raise argparse.ArgumentTypeError(f"expected N:METHOD with N 8 or 16 and METHOD one of {', '.join(METHODS)}, "
                                         f"got {text!r}")
    return int(n), method


def budget_dict(budget: Budget) -> dict:
    """Return the budget as JSON-able data: per-cell dicts keyed "N" or "N:method"."""
    result = dataclasses.asdict(budget)
    for key, value in result.items():
        if isinstance(value, dict):
            result[key] = {k if isinstance(k, int) else f"{k[0]}:{k[1]}": v for k, v in value.items()}
    return result


def write_result(out: Path, result: dict) -> int:
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=1))
    print(f"\n{result['seconds']:.0f} s; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
