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

"""``beacon launch GRAPH.yaml [--set name=value ...] [--domain D] [--duration S]``: run a node graph as processes."""
from __future__ import annotations

import signal
import time
from pathlib import Path

from beacon_sim.errors import ConfigError
from beacon_sim.resources import config_dir

from .common import positive_float


def register(subparsers) -> None:
    p = subparsers.add_parser("launch", help="run a node graph described in YAML (see config/graphs/)",
                              description="Start every node of a graph YAML as its own process, forward Ctrl-C/"
                                          "SIGTERM, report a node that dies, stop them all (recorders last).")
    p.add_argument("graph", help="graph YAML file, or a shipped graph name (config/graphs/NAME.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="set a ${NAME} variable")
    p.add_argument("--domain", type=int, default=None, help="ROS_DOMAIN_ID for every node")
    p.add_argument("--duration", type=positive_float, default=None, help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--logs", default=None, help="folder for node logs (default runs/launch-<time>/logs)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .launcher import NodeDied, load_graph, run_graph

    path = Path(args.graph)
    if not path.is_file():
        shipped = config_dir() / "graphs" / f"{args.graph}.yaml"
        if not shipped.is_file():
            raise ConfigError(args.graph, None, "graph file not found (nor a shipped graph of that name)")
        path = shipped
    variables = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError("--set", None, f"expected NAME=VALUE, got {item!r}")
        variables[name] = value
    graph = load_graph(path, variables)
    logs = Path(args.logs) if args.logs else Path("runs") / time.strftime("launch-%Y%m%d-%H%M%S") / "logs"
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    print(f"launching {len(graph.nodes)} nodes from {path} (logs in {logs})", flush=True)
    try:
        codes = run_graph(graph, logs, duration=args.duration, domain=args.domain)
    except NodeDied as exc:
        print(f"beacon launch: {exc}", flush=True)
        return 1
    print("stopped: " + ", ".join(f"{k}={v}" for k, v in codes.items()), flush=True)
    return 0
