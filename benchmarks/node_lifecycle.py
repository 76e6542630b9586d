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
Shutdown of the nodes as real processes: exit after SIGINT (and the process helpers the start-up figures use).

The start-up figures (first pose after process start) are part of ``localizer_latency.py``, which runs its
localizers through :func:`start` / :func:`stop` / :class:`Listener` here.

Shutdown (issue goal: every node exits within 1 s of SIGINT, over 20 stops, its last diagnostics flushed): each
node (field, localizer with traffic, planner, recorder) is started and sent SIGINT at seeded random moments from
0.2 s to 5 s after start, so stops land in the imports, the first build and the running node alike. Recorded: the
time from the signal to the exit (p50 / p90 / max), exit codes, tracebacks, and for the localizer whether its last
``/diagnostics`` ("stopped ...") arrived, counted over the stops where its diagnostics had reached this process
before the signal (a node stopped before discovery matched us cannot reach us).

    python benchmarks/node_lifecycle.py [--quick] [--stops N] [--nodes NODE ...] [--out FILE]

Prints tables and writes JSON (default ``benchmarks/results/node_lifecycle.json``). Wall-clock figures on whatever
else the machine runs: run it alone; the JSON records the load average.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from beacon_sim.fileio import atomic_write_text  # noqa: E402
from beacon_sim.ros_env import ensure_ros_environment  # noqa: E402

ensure_ros_environment()

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

DEFAULT_OUT = ROOT / "benchmarks" / "results" / "node_lifecycle.json"
DOMAIN_ID = 102  # outside the 1..100 the test fixtures hand out
STOP_GOAL_S = 1.0


def executable(name: str) -> list[str]:
    script = Path(sys.executable).parent / name
    return [str(script)] if script.is_file() else [sys.executable, "-c",
                                                   f"from beacon_sim.ros_env import run_entry_point; "
                                                   f"run_entry_point({ENTRY[name]!r})"]


ENTRY = {"field_node": "beacon_sim.field_node", "localizer_node": "beacon_localizer.localizer_node",
         "planner_node": "beacon_planner.planner_node", "recorder_node": "beacon_localizer.recorder_node"}


class Listener:
    """This process's side of the graph: collects poses and diagnostics."""

    def __init__(self, domain: int):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("lifecycle_bench", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.diagnostics: list[tuple[str, str]] = []  # (status name, message)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag,
                                      QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def _on_diag(self, msg) -> None:
        self.diagnostics += [(s.name, s.message) for s in msg.status]

    def poses(self, topic: str) -> list:
        got: list = []
        self.node.create_subscription(PoseWithCovarianceStamped, topic, got.append, QoSProfile(depth=100))
        return got

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


def start(name: str, env: dict, folder: Path, tag: str, params: dict, remaps: dict | None = None) -> subprocess.Popen:
    params_file = folder / f"{tag}.params.yaml"
    params_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    args = executable(name) + ["--ros-args", "--params-file", str(params_file), "-r", f"__node:={tag}"]
    for a, b in (remaps or {}).items():
        args += ["-r", f"{a}:={b}"]
    log = open(folder / f"{tag}.log", "wb")
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env)


def stop(proc: subprocess.Popen, timeout: float = 30.0) -> tuple[float, int]:
    """SIGINT, wait: (seconds to exit, exit status); a process still there after ``timeout`` is killed (inf)."""
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    try:
        code = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return float("inf"), proc.wait()
    return time.monotonic() - sent, code


def summary(values: list[float]) -> dict:
    a = np.asarray(values, dtype=float)
    return {"n": len(a), "p50": round(float(np.percentile(a, 50)), 3), "p90": round(float(np.percentile(a, 90)), 3),
            "max": round(float(a.max()), 3)}


def stops(env: dict, folder: Path, listener: Listener, count: int, seed: int, log,
          nodes: list[str] | None = None) -> list[dict]:
    rng = np.random.default_rng(seed)
    field = start("field_node", env, folder, "traffic", {"layout": "office_demo", "rate": 10.0})
    cases = {
        "field_node": ("field_node", {"layout": "office_demo", "rate": 10.0}, {"rss": "rss_stop", "ground_truth":
                                                                               "truth_stop"}),
        "localizer_node": ("localizer_node", {"layout": "office_demo", "diagnostics_period": 0.2},
                           {"pose": "pose_stop"}),
        "planner_node": ("planner_node", {"floorplan": "office", "method": "grid", "output_dir": str(folder / "plans")},
                         {"layout": "layout_stop"}),
        "recorder_node": ("recorder_node", {"topics": ["rss", "ground_truth"]}, {}),
    }
    rows = []
    try:
        for case, (exe, params, remaps) in cases.items():
            if nodes and case not in nodes:
                continue
            times, codes, tracebacks, final_diag, up_stops = [], [], 0, 0, 0
            for i in range(count):
                tag = f"{case.split('_')[0]}_stop_{i}"
                p = dict(params)
                if exe == "recorder_node":
                    p["output"] = str(folder / "bags" / f"bag{i}")
                delay = float(rng.uniform(0.2, 5.0))
                listener.diagnostics.clear()
                proc = start(exe, env, folder, tag, p, remaps)
                listener.spin_until(lambda: False, delay)
                # Its diagnostics reached us before the stop (it runs, and we are matched): the last one must come.
                heard = any(name.startswith(f"{tag}:") for name, _ in listener.diagnostics)
                seconds, code = stop(proc)

                def stopped() -> bool:
                    return any(name.startswith(f"{tag}:") and m.startswith("stopped")
                               for name, m in listener.diagnostics)

                listener.spin_until(stopped, 1.0)
                out = (folder / f"{tag}.log").read_text(errors="replace")
                times.append(seconds)
                codes.append(code)
                tracebacks += "Traceback" in out
                if exe == "localizer_node" and heard:
                    up_stops += 1
                    final_diag += stopped()
            row = {"node": case, **summary(times), "goal_s": STOP_GOAL_S, "exit_codes": sorted(set(codes)),
                   "tracebacks": tracebacks}
            row["meets_goal"] = row["max"] <= STOP_GOAL_S and row["exit_codes"] == [0] and not tracebacks
            if case == "localizer_node":
                row["final_diagnostics"] = f"{final_diag}/{up_stops}"
            rows.append(row)
            log(f"  {case:<16}{row['p50']:>8.2f}{row['p90']:>8.2f}{row['max']:>8.2f}   {row['exit_codes']}"
                f"{row['tracebacks']:>11}  {row.get('final_diagnostics', '-'):>8}  "
                f"{'yes' if row['meets_goal'] else 'NO'}")
    finally:
        stop(field)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 stops per node")
    ap.add_argument("--stops", type=int, default=None, help="stops per node (20, quick 8)")
    ap.add_argument("--domain", type=int, default=DOMAIN_ID, help="ROS_DOMAIN_ID of the runs")
    ap.add_argument("--seed", type=int, default=0, help="seed of the stop moments")
    ap.add_argument("--nodes", nargs="+", default=None, choices=["field_node", "localizer_node", "planner_node",
                                                                 "recorder_node"], help="stop only these nodes")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    args = ap.parse_args(argv)
    count = args.stops or (8 if args.quick else 20)
    env = {**os.environ, "ROS_DOMAIN_ID": str(args.domain), "PYTHONUNBUFFERED": "1"}
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "loadavg_1m_start": round(os.getloadavg()[0], 2)}}
    listener = Listener(args.domain)
    with tempfile.TemporaryDirectory(prefix="node_lifecycle_") as tmp:
        try:
            print(f"exit after SIGINT, s ({count} stops each, at seeded moments 0.2-5 s after start)")
            print(f"  {'node':<16}{'p50':>8}{'p90':>8}{'max':>8}   codes  tracebacks  last diag  meets")
            result["stop"] = stops(env, Path(tmp), listener, count, args.seed, lambda s: print(s, flush=True),
                                   args.nodes)
        finally:
            listener.close()
    result["machine"]["loadavg_1m_end"] = round(os.getloadavg()[0], 2)
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out} (load average {result['machine']['loadavg_1m_start']} -> "
          f"{result['machine']['loadavg_1m_end']} on {os.cpu_count()} cpus)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
