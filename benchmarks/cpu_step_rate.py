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
The joint planner's training steps per budget on this CPU, natively and as an AVX2-only CPU would run it.

Issue 18's reference: on a 2-core AMD EPYC (AVX2, no AVX-512, no AMX) ``beacon plan --method joint`` on Map 1 with a
2-minute budget and 2 threads made 1,122 training iterations (1 thread: 758). This script runs the same command
twice in fresh processes, with the reference's 512-wide network (see REFERENCE_WORK): as this CPU runs it
(``--precision auto``), and emulating an AVX2-only CPU
(``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 --precision float32``), and prints
iterations, search evaluations, precision and the machine facts of each, and the emulation's iterations against
the reference (goal: within ~20 %, which makes the emulation a fair stand-in for an AVX2 machine of that class).
A faster CPU misses that goal by running its AVX2 kernels faster: the script then prints the budget that gives the
emulation the reference machine's steps (15 reference minutes = 15 / ratio minutes here), the budget to run
``reproduce_nbp.py`` with under the emulation.

    python benchmarks/cpu_step_rate.py [--minutes 2] [--threads 2] [--reference DIR] [--out FILE]

Writes JSON (default ``benchmarks/results/cpu_step_rate.json``). Wall-clock: run it alone on idle cores.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from beacon_sim.fileio import atomic_write_text  # noqa: E402

DEFAULT_REFERENCE = ROOT.parent / "shared" / "reference"
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "cpu_step_rate.json"
AVX2 = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}
REFERENCE_ITERATIONS = {1: 758, 2: 1122}  # issue 18: 2-core AMD EPYC (AVX2), Map 1, 2-minute budget
GOAL_FACTOR = 0.2


# The reference machine ran the code, whose fast profile trained the same 512-wide network in float32 as in
# bfloat16. Since 2026-12-25 a float32 CPU gets a 256-wide one, so the runs here put the profile's network back to
# 512 wide: the ratio then compares CPUs on the reference's work, not two networks (2026-12-25, under the emulation:
# 4,200 iterations with the 256-wide network at 12:35, 1,667 with the 512-wide one at 12:55).
REFERENCE_WORK = ("from dataclasses import replace; from beacon_planner.training import config; "
                  "config.PROFILES['fast'] = replace(config.PROFILES['fast'], float32_cpu_width=None); ")


def run(map_path: Path, minutes: float, threads: int, precision: str, env_extra: dict, out: Path) -> dict:
    program = ("import sys, torch; torch.set_num_threads(int(sys.argv[1])); " + REFERENCE_WORK
               + "from beacon_cli.main import main; sys.exit(main(sys.argv[2:]))")
    args = [sys.executable, "-c", program, str(threads), "plan", "--method", "joint", "--floorplan", str(map_path),
            "--propagation", "nbp_paper", "--minutes", f"{minutes:g}", "--precision", precision, "--out", str(out),
            "--quiet", "--json"]
    done = subprocess.run(args, capture_output=True, text=True, env={**os.environ, **env_extra}, cwd=ROOT)
    if done.returncode != 0:
        raise SystemExit(f"plan failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    summary = json.loads(done.stdout)["summary"]
    search = summary.get("search") or {}
    return {"iterations": summary["iterations"], "search_evaluations": search.get("evaluations"),
            "precision": summary["precision"], "machine": summary["machine"],
            "heldout_rmse": summary["heldout_rmse"], "beacons": summary["beacons"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--minutes", type=float, default=2.0, help="planning budget per run (the reference: 2)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (the reference: 1 and 2)")
    ap.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE, help="folder holding nbp_maps/")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    args = ap.parse_args(argv)
    map_path = args.reference / "nbp_maps" / "map1.txt"
    if not map_path.is_file():
        print(f"error: {map_path} not found", file=sys.stderr)
        return 2
    rows = {}
    with tempfile.TemporaryDirectory(prefix="cpu_step_rate_") as tmp:
        for name, precision, env in (("native", "auto", {}), ("avx2 emulation", "float32", AVX2)):
            rows[name] = run(map_path, args.minutes, args.threads, precision, env, Path(tmp) / name.split()[0])
            r = rows[name]
            print(f"{name:<16} {r['iterations']:>6} it  {r['search_evaluations'] or 0:>5} search evals  "
                  f"{r['precision']:<9} RMSE {r['heldout_rmse']:.4f}  {r['beacons']} beacons  [{r['machine']}]",
                  flush=True)
    reference = REFERENCE_ITERATIONS.get(args.threads) if args.minutes == 2.0 else None
    result = {"minutes": args.minutes, "threads": args.threads, "runs": rows, "reference_iterations": reference}
    if reference:
        ratio = rows["avx2 emulation"]["iterations"] / reference
        result["emulation_vs_reference"] = round(ratio, 3)
        result["meets_goal"] = abs(ratio - 1.0) <= GOAL_FACTOR
        print(f"emulation / reference AVX2 machine ({reference} it): {ratio:.2f} "
              f"({'within' if result['meets_goal'] else 'NOT within'} {GOAL_FACTOR:.0%})")
        # A faster CPU under the same caps still steps faster: the budget that gives it the reference machine's
        # steps is what stands in for that machine's 15 minutes.
        result["equivalent_minutes_for_15"] = round(15.0 / ratio, 2)
        print(f"15 minutes of the reference AVX2 machine = {15.0 / ratio:.1f} minutes of this emulation")
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
