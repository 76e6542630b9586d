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
A small process launcher for node graphs (the ``launch`` package is not available as a wheel).

A graph is a YAML file::

    domain: null                 # ROS_DOMAIN_ID for every node (null: inherit / chosen by the caller)
    nodes:
      - name: localizer_net      # node name (-r __node:=...)
        executable: localizer_node   # a console script of this package
        namespace: ""            # optional (-r __ns:=/...)
        parameters: [nodes/localizer_node.yaml]   # parameter files, relative to config/ (or absolute)
        params: {method: net, layout: "${layout}"}  # inline parameters (override the files)
        remaps: {pose: pose_net} # topic remappings
        stop_last: false         # stopped after every other node (a recorder)

``${name}`` in any string is replaced from the variables the caller passes. Every node runs as its own process
(``python -c 'from module import main; main()'``, so no PATH lookup is needed) with its output in
``<log_dir>/<name>.log``, in a session of its own: a Ctrl-C reaches the launcher, which stops the nodes in order
(SIGINT, then SIGTERM and SIGKILL after a grace period), recorders last. A node that dies early is reported.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_text, dump_yaml, read_yaml
from beacon_sim.resources import config_dir
from beacon_sim.validate import Fields

PACKAGE = "beacon_localization"
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


@dataclass(frozen=True)
class NodeSpec:
    name: str
    executable: str
    namespace: str = ""
    parameters: tuple[str, ...] = ()
    params: dict = field(default_factory=dict)
    remaps: dict = field(default_factory=dict)
    stop_last: bool = False


@dataclass(frozen=True)
class GraphSpec:
    nodes: tuple[NodeSpec, ...]
    domain: int | None = None
    source: str = ""


def entry_points() -> dict[str, str]:
    """Console scripts of this package: name -> 'module:function'."""
    found = {ep.name: ep.value for ep in metadata.entry_points(group="console_scripts")
             if re.split(r"[.:]", ep.value)[0] in ("beacon_sim", "beacon_planner", "beacon_localizer", "beacon_cli")}
    return found


def load_graph(path: str | Path, variables: dict[str, object] | None = None) -> GraphSpec:
    src = str(path)
    data = substitute(read_yaml(path), variables or {}, src)
    f = Fields(data, src)
    f.unknown_keys(["description", "domain", "nodes", "variables"])
    domain = f.integer("domain", None, minimum=0, maximum=232)
    executables = entry_points()
    nodes, names = [], set()
    for i, item in enumerate(f.sequence("nodes")):
        nf = Fields(item, src, f"nodes[{i}]")
        nf.unknown_keys(["name", "executable", "namespace", "parameters", "params", "remaps", "stop_last"])
        name = nf.string("name")
        ns = nf.string("namespace", "")
        if f"{ns}/{name}" in names:
            raise nf.error("name", f"duplicate node {name!r}")
        names.add(f"{ns}/{name}")
        exe = nf.string("executable")
        if exe not in executables:
            raise nf.error("executable", f"{exe!r} is not an executable of {PACKAGE} "
                                         f"(available: {', '.join(sorted(executables))})")
        files = nf.sequence("parameters", [])
        for j, pf in enumerate(files):
            if not isinstance(pf, str) or not resolve_param_file(pf).is_file():
                raise nf.error(f"parameters[{j}]", f"parameter file {pf!r} not found")
        params = nf.raw("params", {})
        remaps = nf.raw("remaps", {})
        if not isinstance(params, dict) or not isinstance(remaps, dict):
            raise nf.error("params", "params and remaps must be mappings")
        stop_last = nf.raw("stop_last", False)
        if not isinstance(stop_last, bool):
            raise nf.error("stop_last", f"expected true or false, got {stop_last!r}")
        nodes.append(NodeSpec(name, exe, ns, tuple(files), dict(params), {str(k): str(v) for k, v in remaps.items()},
                              stop_last))
    return GraphSpec(tuple(nodes), domain, src)


def resolve_param_file(value: str) -> Path:
    p = Path(value)
    return p if p.is_absolute() else config_dir() / p


def substitute(value, variables: dict[str, object], source: str):
    """Replace ``${name}`` in every string of a parsed YAML tree; a whole-string reference keeps the value's type."""
    if isinstance(value, dict):
        return {k: substitute(v, variables, source) for k, v in value.items()}
    if isinstance(value, list):
        return [substitute(v, variables, source) for v in value]
    if isinstance(value, str):
        missing = [m for m in _VAR.findall(value) if m not in variables]
        if missing:
            raise ConfigError(source, None, f"unset variable(s) {', '.join('${' + m + '}' for m in missing)}")
        whole = _VAR.fullmatch(value)
        if whole:
            return variables[whole.group(1)]
        return _VAR.sub(lambda m: str(variables[m.group(1)]), value)
    return value


def file_stem(spec: NodeSpec) -> str:
    """Return the node's file stem, unique per node of a graph (names repeat across namespaces): ``ns_name``."""
    ns = spec.namespace.strip("/").replace("/", "_")
    return f"{ns}_{spec.name}" if ns else spec.name


@dataclass
class RunningNode:
    spec: NodeSpec
    process: subprocess.Popen
    log_path: Path

    @property
    def label(self) -> str:
        return f"{self.spec.namespace.strip('/') + '/' if self.spec.namespace else ''}{self.spec.name}"

    def tail(self, lines: int = 5) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


def node_program(module: str, func: str) -> str:
    """
    Return the ``python -c`` program that runs node entry point ``module:func`` under the launcher.

    The program runs it through :func:`beacon_sim.ros_env.run_entry_point`, as the console scripts do (a stop during
    the imports is a clean, immediate stop; SIGUSR1 prints every thread's stack into the log: the launcher sends it to a
    node that ignored SIGINT for the whole grace period, before escalating). The first line covers the interpreter's own
    start.
    """
    return ("import os, signal\nfor s in (signal.SIGINT, signal.SIGTERM):\n"
            "    signal.signal(s, lambda *_: os._exit(0))\n"
            f"from beacon_sim.ros_env import run_entry_point\nrun_entry_point({module!r}, {func!r})")


class Launcher:
    """Start a :class:`GraphSpec`, watch it, stop it. Use as a context manager (stops on exit, also on errors)."""

    def __init__(self, graph: GraphSpec, log_dir: str | Path, *, domain: int | None = None,
                 env: dict[str, str] | None = None, grace_s: float = 10.0):
        self.graph = graph
        self.log_dir = Path(log_dir)
        self.domain = domain if domain is not None else graph.domain
        self.env = dict(os.environ if env is None else env)
        if self.domain is not None:
            self.env["ROS_DOMAIN_ID"] = str(self.domain)
        self.env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.env.setdefault("ROS_LOG_DIR", str(self.log_dir / "ros"))
        self.env["PYTHONUNBUFFERED"] = "1"
        self.grace_s = grace_s
        self.running: list[RunningNode] = []

    def command(self, spec: NodeSpec) -> list[str]:
        module, func = entry_points()[spec.executable].split(":")
        program = node_program(module, func)
        cmd = [sys.executable, "-c", program, "--ros-args", "-r", f"__node:={spec.name}"]
        if spec.namespace:
            cmd += ["-r", f"__ns:=/{spec.namespace.strip('/')}"]
        for pf in spec.parameters:
            cmd += ["--params-file", str(resolve_param_file(pf))]
        if spec.params:
            inline = self.log_dir / f"{file_stem(spec)}.params.yaml"
            atomic_write_text(inline, dump_yaml({"/**": {"ros__parameters": spec.params}}))
            cmd += ["--params-file", str(inline)]
        for src, dst in spec.remaps.items():
            cmd += ["-r", f"{src}:={dst}"]
        return cmd

    def start(self) -> "Launcher":
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for spec in self.graph.nodes:
            log_path = self.log_dir / f"{file_stem(spec)}.log"
            log = open(log_path, "wb")
            proc = subprocess.Popen(self.command(spec), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=self.env, start_new_session=True)
            log.close()
            self.running.append(RunningNode(spec, proc, log_path))
        return self

    def dead(self) -> list[RunningNode]:
        """Nodes that have exited on their own."""
        return [n for n in self.running if n.process.poll() is not None]

    def check(self) -> None:
        """Raise :class:`NodeDied` naming the first node that exited, with the end of its log."""
        for node in self.dead():
            raise NodeDied(node)

    def stop(self) -> dict[str, int | None]:
        """Stop every node (stop_last ones after the rest); returns exit codes by node label."""
        codes: dict[str, int | None] = {}
        first = [n for n in self.running if not n.spec.stop_last]
        last = [n for n in self.running if n.spec.stop_last]
        for group in (first, last):
            codes.update(self._stop_group(group))
        self.running = []
        return codes

    def _stop_group(self, nodes: list[RunningNode]) -> dict[str, int | None]:
        for sig, wait in ((signal.SIGINT, self.grace_s), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            alive = [n for n in nodes if n.process.poll() is None]
            if not alive:
                break
            if sig == signal.SIGTERM:
                self._dump_stacks(alive)
            for n in alive:
                try:
                    n.process.send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(n.process.poll() is None for n in alive):
                time.sleep(0.05)
        return {n.label: n.process.poll() for n in nodes}

    @staticmethod
    def _dump_stacks(nodes: list[RunningNode], settle_s: float = 0.5) -> None:
        """
        Ask nodes that did not stop on SIGINT for their threads' stacks.

        The stacks come from faulthandler (see :meth:`command`): it needs neither the GIL nor the main thread, so it
        shows where a hung node is stuck.
        """
        for n in nodes:
            try:
                n.process.send_signal(signal.SIGUSR1)
            except ProcessLookupError:
                pass
        time.sleep(settle_s)

    def __enter__(self) -> "Launcher":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class NodeDied(RuntimeError):
    def __init__(self, node: RunningNode):
        self.node = node
        code = node.process.returncode
        super().__init__(f"node {node.label} ({node.spec.executable}) exited with status {code}; "
                         f"its log {node.log_path} ends with:\n{node.tail()}")


def run_graph(graph: GraphSpec, log_dir: Path, *, duration: float | None = None, domain: int | None = None,
              poll_s: float = 0.2, on_tick=None) -> dict[str, int | None]:
    """Run until ``duration`` elapses (None: until Ctrl-C) or a node dies; always stops the graph."""
    with Launcher(graph, log_dir, domain=domain) as launcher:
        t0 = time.monotonic()
        try:
            while duration is None or time.monotonic() - t0 < duration:
                launcher.check()
                if on_tick is not None:
                    on_tick(time.monotonic() - t0)
                time.sleep(poll_s)
        except KeyboardInterrupt:
            pass
        return launcher.stop()


def save_graph(graph: GraphSpec, path: Path) -> None:
    """Write a resolved graph (variables substituted) next to a run, for the record."""
    atomic_write_text(path, dump_yaml({"domain": graph.domain, "nodes": [
        {"name": n.name, "executable": n.executable, "namespace": n.namespace, "parameters": list(n.parameters),
         "params": n.params, "remaps": n.remaps, "stop_last": n.stop_last} for n in graph.nodes]}))
