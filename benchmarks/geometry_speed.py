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
Speed of the path-geometry kernel: ``path_features`` (distances, wall counts, wall loss) for P points x L sites.

Cases: NBP Map 1/2/3 (625 candidate sites, 10,000 uniform points; the requirement is "well under a second" on
Map 1), the shipped ``office`` plan, and a few other sizes. Each case is timed after one warm-up call (best and
median wall time, and process CPU time, which stays meaningful when other jobs share the cores). The counts of every
case are checked against a brute-force segment-intersection test on a random subset of pairs.

    python benchmarks/geometry_speed.py [--quick] [--repeats N] [--threads T] [--reference DIR] [--out FILE]

Prints a table and writes JSON (default ``benchmarks/results/geometry_speed.json``). NBP maps come from
``../shared/reference/nbp_maps`` next to the repository (``--reference`` overrides); missing maps are skipped.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from beacon_sim.errors import ConfigError  # noqa: E402
from beacon_sim.fileio import atomic_write_text  # noqa: E402
from beacon_sim.floorplan import FloorPlan, load_floorplan  # noqa: E402
from beacon_sim.geometry import grid_shape, path_features  # noqa: E402
from beacon_sim.resources import config_dir  # noqa: E402

DEFAULT_REFERENCE = ROOT.parent / "shared" / "reference"
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "geometry_speed.json"


def brute_force_counts(points: np.ndarray, sites: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Crossings of the paired paths points[i] -> sites[i]: strictly opposite sides both ways (ties have measure 0)."""
    p, s = points[:, None, :], sites[:, None, :]
    a, b = segments[None, :, :2], segments[None, :, 2:]

    def orient(o, u, v):
        return np.sign((u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1])
                       - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0]))

    return ((orient(a, b, p) * orient(a, b, s) < 0) & (orient(p, s, a) * orient(p, s, b) < 0)).sum(1)


def time_case(name: str, plan: FloorPlan, n_points: int, sites: np.ndarray, repeats: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    points = plan.sample_free(n_points, rng)
    path_features(plan, points, sites)  # warm-up (allocator, first-call costs)
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        feats = path_features(plan, points, sites)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    check = rng.integers(0, [len(points), len(sites)], size=(min(20000, len(points) * len(sites)), 2))
    expected = brute_force_counts(points[check[:, 0]], sites[check[:, 1]], plan.segments)
    got = feats.walls[check[:, 0], check[:, 1]].numpy().astype(int)
    return {
        "case": name, "floorplan": plan.name, "points": int(len(points)), "sites": int(len(sites)),
        "segments": int(len(plan.segments)), "grid": list(grid_shape(max(len(points), len(sites)))),
        "wall_best_s": round(min(walls), 4), "wall_median_s": round(float(np.median(walls)), 4),
        "cpu_best_s": round(min(cpus), 4), "repeats": repeats,
        "pairs_per_s": round(len(points) * len(sites) / min(walls)),
        "mean_crossings": round(float(feats.walls.mean()), 4),
        "checked_pairs": int(len(check)), "mismatches": int((expected != got).sum()),
    }


def cases(reference: Path, quick: bool) -> list[tuple[str, Path | None, int, int | None]]:
    """(name, NBP map path or None for a shipped plan, points, sites (None = the plan's candidates))."""
    maps = reference / "nbp_maps"
    out = [("map1 625x10k", maps / "map1.txt", 10_000, None)]
    out.append(("office 10k", None, 10_000, None))
    if quick:
        return out
    out += [
        ("map2 625x10k", maps / "map2.txt", 10_000, None),
        ("map3 625x10k", maps / "map3.txt", 10_000, None),
        ("map1 625x1k", maps / "map1.txt", 1_000, None),
        ("map1 625x50k", maps / "map1.txt", 50_000, None),
        ("map1 64x10k", maps / "map1.txt", 10_000, 64),
        ("map1 1x10k", maps / "map1.txt", 10_000, 1),
        ("warehouse 10k", None, 10_000, None),
    ]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="Map 1 and office only, 2 repeats")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per case (default 5, quick 2)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (the kernel uses up to 2)")
    ap.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE, help="folder holding nbp_maps/")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    repeats = args.repeats or (2 if args.quick else 5)
    rows = []
    header = (f"{'case':<16}{'pairs':>10}{'walls':>7}{'grid':>9}{'best s':>9}{'median s':>10}{'cpu s':>8}"
              f"{'Mpairs/s':>10}{'mismatch':>10}")
    print(header)
    print("-" * len(header))
    for name, nbp, n_points, n_sites in cases(args.reference, args.quick):
        try:
            if nbp is None:
                plan = load_floorplan(config_dir() / "floorplans" / f"{name.split()[0]}.yaml")
            elif nbp.is_file():
                plan = load_floorplan(nbp)
            else:
                print(f"{name:<16}skipped: {nbp} not found")
                continue
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        sites = plan.candidates if n_sites is None else plan.candidates[
            np.random.default_rng(args.seed).choice(len(plan.candidates), n_sites, replace=False)]
        row = time_case(name, plan, n_points, sites, repeats, args.seed)
        rows.append(row)
        print(f"{name:<16}{row['points'] * row['sites']:>10}{row['segments']:>7}{'x'.join(map(str, row['grid'])):>9}"
              f"{row['wall_best_s']:>9.3f}{row['wall_median_s']:>10.3f}{row['cpu_best_s']:>8.3f}"
              f"{row['pairs_per_s'] / 1e6:>10.1f}{row['mismatches']:>10}", flush=True)
    result = {
        "benchmark": "geometry_speed", "quick": args.quick,
        "machine": {"cpus": os.cpu_count(), "loadavg_1m": round(os.getloadavg()[0], 2),
                    "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
                    "numpy": np.__version__, "torch": torch.__version__, "processor": platform.processor()},
        "cases": rows,
    }
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out} (load average {result['machine']['loadavg_1m']} on {os.cpu_count()} cpus)")
    return 1 if any(r["mismatches"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
