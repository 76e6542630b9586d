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
Nav2 map round trip of the shipped office, and the import time of a 250 m x 250 m map.

Nav2 map round trip: the shipped office -> the field node's ``map`` cells -> PGM/YAML -> ``import-map`` -> wall
crossings, and the import time of a 250 m x 250 m map at 0.05 m (5000 x 5000 cells).

Agreement (:func:`beacon_sim.occupancy.crossing_agreement`), per (point, site) pair over ``--points`` uniform free
points x the office's 160 candidate sites (both kept where the import is free too): ``c`` = walls the office path
crosses (each wall once: the grid carries no attenuation), ``c'`` = occupied regions the imported path traverses
(wall loss / (2 x 0.5)). ``line of sight`` = share with ``(c > 0) == (c' > 0)`` (the requirement: >= 99 %), ``count``
= share with ``c == c'``, ``within 1`` = share with ``|c - c'| <= 1``; ``crossing`` = share of pairs with ``c > 0``
(what always answering "a wall" scores on line of sight). Count mismatches sit within a wall's thickness of a wall end
or junction, so they shrink with the cell size.

The large case tiles the office cells to 5000 x 5000 and adds 20,000 one-cell specks, 200 round pillars, a diagonal
wall and an unknown border, writes it as PGM and times read + import (and the peak RSS of this process).

    python benchmarks/map_roundtrip.py [--quick] [--points N] [--resolutions R ...] [--json OUT]

Prints a table and writes JSON (default ``benchmarks/results/map_roundtrip.json``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from beacon_sim.fileio import atomic_write_text  # noqa: E402
from beacon_sim.floorplan import load_floorplan  # noqa: E402
from beacon_sim.occupancy import (OCCUPIED, UNKNOWN, crossing_agreement, floorplan_from_occupancy,  # noqa: E402
                                  occupancy_cells, read_map_yaml, write_cells, write_map_yaml)
from beacon_sim.resources import config_dir  # noqa: E402

DEFAULT_OUT = ROOT / "benchmarks" / "results" / "map_roundtrip.json"


def office_case(resolution: float, points: int, seed: int, folder: Path) -> dict:
    office = load_floorplan(config_dir() / "floorplans" / "office.yaml")
    files = write_map_yaml(office, resolution, folder / f"office_{resolution:g}.yaml")
    t0 = time.perf_counter()
    imported = floorplan_from_occupancy(read_map_yaml(files.yaml))
    seconds = time.perf_counter() - t0
    fig = crossing_agreement(office, imported, points=points, seed=seed)
    return {"resolution": resolution, "cells": imported.meta["import"]["cells"], "import_s": round(seconds, 3),
            "obstacles": len(imported.obstacles), "walls": int(len(imported.walls)), **fig}


def large_map(size: int, seed: int) -> np.ndarray:
    office = load_floorplan(config_dir() / "floorplans" / "office.yaml")
    tile = occupancy_cells(office, 0.05)
    cells = np.tile(tile, (size // tile.shape[0] + 1, size // tile.shape[1] + 1))[:size, :size].copy()
    rng = np.random.default_rng(seed)
    specks = rng.integers(0, size, size=(20_000, 2))
    cells[specks[:, 0], specks[:, 1]] = OCCUPIED
    yy, xx = np.ogrid[:size, :size]
    for cx, cy in rng.integers(200, size - 200, size=(200, 2)):
        cells[(yy - cy) ** 2 + (xx - cx) ** 2 < 64] = OCCUPIED
    cells[np.abs(yy - xx) < 2] = OCCUPIED
    cells[:100] = UNKNOWN
    cells[:, :100] = UNKNOWN
    return cells


def large_case(size: int, seed: int, folder: Path) -> dict:
    files = write_cells(large_map(size, seed), 0.05, folder / "large.yaml", origin=(-125.0, -125.0))
    t0 = time.perf_counter()
    occ = read_map_yaml(files.yaml)
    t1 = time.perf_counter()
    plan = floorplan_from_occupancy(occ)
    t2 = time.perf_counter()
    stats = plan.meta["import"]
    return {"cells": [size, size], "resolution": 0.05, "read_s": round(t1 - t0, 3), "import_s": round(t2 - t1, 3),
            "total_s": round(t2 - t0, 3), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024,
            "obstacles": len(plan.obstacles), "walls": int(len(plan.walls)), "candidates": int(len(plan.candidates)),
            "occupied_polygons": stats["occupied_polygons"], "unknown_polygons": stats["unknown_polygons"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="0.05 m only, 2,000 points, no large map")
    ap.add_argument("--points", type=int, default=None, help="random free points (default 10,000; quick 2,000)")
    ap.add_argument("--resolutions", type=float, nargs="+", default=None, help="cell sizes (default 0.1 0.05 0.025)")
    ap.add_argument("--size", type=int, default=5000, help="cells per side of the large map")
    ap.add_argument("--json", type=Path, default=DEFAULT_OUT, metavar="OUT", help="JSON output file")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    points = args.points or (2_000 if args.quick else 10_000)
    resolutions = args.resolutions or ([0.05] if args.quick else [0.1, 0.05, 0.025])
    rows = []
    header = (f"{'res m':>7}{'cells':>11}{'pairs':>10}{'line of sight':>15}{'count':>9}{'within 1':>10}"
              f"{'crossing':>10}{'import s':>10}{'obstacles':>11}{'walls':>7}")
    print(header)
    print("-" * len(header))
    with tempfile.TemporaryDirectory() as tmp:
        for res in resolutions:
            r = office_case(res, points, args.seed, Path(tmp))
            rows.append(r)
            print(f"{res:>7g}{'x'.join(map(str, r['cells'])):>11}{r['pairs']:>10}{r['line_of_sight']:>15.2%}"
                  f"{r['count']:>9.2%}{r['within_one']:>10.2%}{r['crossing_share']:>10.1%}{r['import_s']:>10.2f}"
                  f"{r['obstacles']:>11}{r['walls']:>7}", flush=True)
        large = None if args.quick else large_case(args.size, args.seed, Path(tmp))
    if large:
        print(f"\nlarge map {large['cells'][0]} x {large['cells'][1]} at 0.05 m: read {large['read_s']:.2f} s, "
              f"import {large['import_s']:.2f} s, peak RSS {large['peak_rss_mb']} MB; {large['obstacles']} obstacles, "
              f"{large['walls']} walls, {large['candidates']} candidates")
    result = {
        "benchmark": "map_roundtrip", "quick": args.quick, "points": points, "seed": args.seed,
        "agreement": "per (point, site) pair: c = office walls crossed, c' = occupied regions traversed in the import",
        "machine": {"cpus": os.cpu_count(), "loadavg_1m": round(os.getloadavg()[0], 2),
                    "python": platform.python_version(), "numpy": np.__version__},
        "office": rows, "large": large,
    }
    atomic_write_text(args.json, json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0 if all(r["line_of_sight"] >= 0.99 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
