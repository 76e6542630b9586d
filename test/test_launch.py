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

"""The graph launcher (real processes over DDS) and launch/demo.launch.py (checked statically: no `launch` here)."""
from __future__ import annotations

import ast
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import pytest
import yaml

from beacon_cli.launcher import (GraphSpec, Launcher, NodeDied, NodeSpec, RunningNode, load_graph, node_program,
                                 substitute)
from beacon_sim.errors import ConfigError
from beacon_sim.resources import config_dir

from ros_helpers import ros_graph  # noqa: F401 (fixture)

ROOT = Path(__file__).resolve().parent.parent
LAUNCH_FILE = ROOT / "launch" / "demo.launch.py"
DEMO_GRAPH = ROOT / "config" / "graphs" / "demo.yaml"


# ---- the launch file, statically -------------------------------------------------------------------------------


def launch_nodes() -> list[dict]:
    tree = ast.parse(LAUNCH_FILE.read_text())
    func = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description")
    configs, files = {}, {}
    for stmt in func.body:
        if isinstance(stmt, ast.Assign) and isinstance(stmt.value, ast.Call):
            call = stmt.value
            target = stmt.targets[0].id
            fname = getattr(call.func, "id", getattr(call.func, "attr", ""))
            if fname == "LaunchConfiguration":
                configs[target] = "${" + call.args[0].value + "}"
            elif fname == "join" and len(call.args) == 3:
                files[target] = f"{call.args[1].value}/{call.args[2].value}"

    def value(node):
        if isinstance(node, ast.Name):
            return configs[node.id]
        return ast.literal_eval(node)

    nodes = []
    for call in ast.walk(func):
        if isinstance(call, ast.Call) and getattr(call.func, "id", "") == "Node":
            kw = {k.arg: k.value for k in call.keywords}
            params = kw["parameters"].elts
            entry = {"name": value(kw["name"]), "executable": value(kw["executable"]),
                     "namespace": value(kw["namespace"]) if "namespace" in kw else "",
                     "parameters": [files[p.id] for p in params if isinstance(p, ast.Name)],
                     "params": {}, "remaps": {}}
            for p in params:
                if isinstance(p, ast.Dict):
                    entry["params"] = {ast.literal_eval(k): value(v) if not isinstance(v, ast.List)
                                       else [value(e) for e in v.elts] for k, v in zip(p.keys, p.values)}
            if "remappings" in kw:
                pairs = kw["remappings"].elts
                entry["remaps"] = {ast.literal_eval(t.elts[0]): ast.literal_eval(t.elts[1]) for t in pairs}
            nodes.append(entry)
    return nodes


def test_launch_file_parses_and_names_only_package_executables_and_existing_files():
    nodes = launch_nodes()
    assert len(nodes) >= 7
    executables = {ep.name for ep in metadata.entry_points(group="console_scripts")}
    for node in nodes:
        assert node["executable"] in executables, node
        for pf in node["parameters"]:
            assert (config_dir() / pf).is_file(), pf


def test_launch_file_describes_the_same_graph_as_the_demo_yaml():
    raw = yaml.safe_load(DEMO_GRAPH.read_text())
    expected = [{"name": n["name"], "executable": n["executable"], "namespace": n.get("namespace", ""),
                 "parameters": n.get("parameters", []), "params": n.get("params", {}), "remaps": n.get("remaps", {})}
                for n in raw["nodes"]]
    key = lambda n: (n["namespace"], n["name"])  # noqa: E731
    assert sorted(launch_nodes(), key=key) == sorted(expected, key=key)


def test_demo_graph_loads_with_every_variable_set():
    variables = {k: f"/tmp/{k}" for k in ("floorplan", "layout", "model", "ld_layout", "bag")}
    graph = load_graph(DEMO_GRAPH, {**variables, "seed": 3})
    assert [n.stop_last for n in graph.nodes].count(True) == 1
    field = next(n for n in graph.nodes if n.name == "field" and not n.namespace)
    assert field.params["seed"] == 3 and field.params["layout"] == "/tmp/layout"  # whole-string keeps the type


# ---- the graph file format ---------------------------------------------------------------------------------------
def test_substitute_reports_unset_variables():
    with pytest.raises(ConfigError, match=r"g.yaml: unset variable\(s\) \$\{nope\}"):
        substitute({"a": ["x ${nope} y"]}, {}, "g.yaml")
    assert substitute({"a": "p/${v}/q", "b": "${n}"}, {"v": "V", "n": 7}, "g") == {"a": "p/V/q", "b": 7}


def _write(tmp_path, text) -> Path:
    p = tmp_path / "graph.yaml"
    p.write_text(text)
    return p


def test_bad_graph_files_give_one_line_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"nodes\[0\]\.executable: 'rm' is not an executable"):
        load_graph(_write(tmp_path, "nodes:\n  - {name: a, executable: rm}\n"))
    with pytest.raises(ConfigError, match=r"nodes\[0\]\.parameters\[0\]: parameter file 'nope.yaml' not found"):
        load_graph(_write(tmp_path, "nodes:\n  - {name: a, executable: field_node, parameters: [nope.yaml]}\n"))
    with pytest.raises(ConfigError, match=r"nodes\[1\]\.name: duplicate node 'a'"):
        load_graph(_write(tmp_path, "nodes:\n  - {name: a, executable: field_node}\n"
                                    "  - {name: a, executable: field_node}\n"))


# ---- running a graph ----------------------------------------------------------------------------------------------
@pytest.mark.ros
def test_launcher_runs_renamed_remapped_nodes_and_stops_them_cleanly(tmp_path, ros_graph):  # noqa: F811
    from sensor_msgs.msg import JointState
    from beacon_sim.ros_interface import stream_qos

    graph = load_graph(_write(tmp_path, "nodes:\n"
                                        "  - name: sim\n    executable: field_node\n    namespace: demo\n"
                                        "    parameters: [nodes/field_node.yaml]\n"
                                        "    params: {rate: 20.0, seed: 1}\n    remaps: {rss: rss_remapped}\n"))
    received = ros_graph.collect(JointState, "/demo/rss_remapped", stream_qos())
    with Launcher(graph, tmp_path / "logs") as launcher:
        assert ros_graph.wait_for_messages(received, 5, timeout=30.0), (tmp_path / "logs" / "demo_sim.log").read_text()
        assert not launcher.dead()
        names = ros_graph.node.get_node_names_and_namespaces()
        assert ("sim", "/demo") in names
        codes = launcher.stop()
    assert codes == {"demo/sim": 0}


# A node module whose import takes a SIGINT inside a weakref callback, where a KeyboardInterrupt is printed and
# swallowed ("Exception ignored in"), as it was inside importlib's module-lock callbacks; its main() leaves a mark.
_INTERRUPTED_IMPORT = """
import os, pathlib, signal, time, weakref
class _Held:
    pass
def _interrupted(_):
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(1.0)  # the Python-level handler runs here, inside the callback
_held = _Held()
_ref = weakref.ref(_held, _interrupted)
del _held
def main():
    pathlib.Path("main_ran").write_text("yes")
    return 0
"""


def test_a_sigint_during_the_imports_stops_the_node_even_inside_a_callback(tmp_path):
    (tmp_path / "interrupted_import.py").write_text(_INTERRUPTED_IMPORT)
    proc = subprocess.run([sys.executable, "-c", node_program("interrupted_import", "main")], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60, env={"PYTHONPATH": str(tmp_path)})
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0 and "Traceback" not in out, out
    assert not (tmp_path / "main_ran").exists()  # stopped before main(), not run as if never stopped


@pytest.mark.ros
def test_a_node_stopped_while_still_importing_exits_cleanly(tmp_path, ros_domain):
    graph = load_graph(_write(tmp_path, "nodes:\n  - {name: early, executable: field_node}\n"))
    launcher = Launcher(graph, tmp_path / "logs").start()
    time.sleep(0.3)  # the node is importing numpy/torch/scipy: SIGINT lands inside an import
    assert launcher.running[0].process.poll() is None
    codes = launcher.stop()
    log = (tmp_path / "logs" / "early.log").read_text()
    assert codes == {"early": 0} and "Traceback" not in log, log


@pytest.mark.ros
def test_launcher_reports_a_node_that_dies(tmp_path, ros_domain):
    graph = load_graph(_write(tmp_path, "nodes:\n  - name: broken\n    executable: field_node\n"
                                        "    params: {floorplan: /nonexistent/plan.yaml}\n"))
    with Launcher(graph, tmp_path / "logs") as launcher:
        deadline = time.monotonic() + 60
        while not launcher.dead() and time.monotonic() < deadline:
            time.sleep(0.1)
        with pytest.raises(NodeDied, match=r"(?s)node broken \(field_node\) exited with status 2.*plan.yaml"):
            launcher.check()


def test_nodes_sharing_a_name_across_namespaces_get_their_own_parameters(tmp_path):
    graph = load_graph(_write(tmp_path, "nodes:\n"
                              "  - {name: field, executable: field_node, params: {rate: 5.0}}\n"
                              "  - {name: field, namespace: ld, executable: field_node, params: {rate: 7.0}}\n"))
    launcher = Launcher(graph, tmp_path / "logs")
    files = [c[c.index("--params-file") + 1] for c in map(launcher.command, graph.nodes)]
    assert len(set(files)) == 2
    rates = [yaml.safe_load(Path(f).read_text())["/**"]["ros__parameters"]["rate"] for f in files]
    assert rates == [5.0, 7.0]


def test_a_node_that_ignores_sigint_leaves_its_stacks_in_its_log_before_escalation(tmp_path):
    # Stands in for a hung node: SIGINT ignored, SIGTERM default; faulthandler on SIGUSR1 as the launcher's program has.
    hung = ("import faulthandler, signal, time\nfaulthandler.register(signal.SIGUSR1, all_threads=True)\n"
            "signal.signal(signal.SIGINT, signal.SIG_IGN)\nprint('ready', flush=True)\n"
            "def stuck_in_cleanup():\n    while True:\n        time.sleep(1)\nstuck_in_cleanup()\n")
    log_path = tmp_path / "hung.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-c", hung], stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 30.0
    while "ready" not in log_path.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    launcher = Launcher(GraphSpec(()), tmp_path / "logs", grace_s=0.5)
    codes = launcher._stop_group([RunningNode(NodeSpec("hung", "field_node"), proc, log_path)])
    assert codes == {"hung": -signal.SIGTERM}
    assert "stuck_in_cleanup" in log_path.read_text()  # the stack dumped before SIGTERM


@pytest.mark.ros
def test_launched_nodes_dump_their_stacks_on_sigusr1_and_still_stop_cleanly(tmp_path, ros_domain):
    graph = load_graph(_write(tmp_path, "nodes:\n  - {name: probe, executable: field_node}\n"))
    launcher = Launcher(graph, tmp_path / "logs").start()
    log_path = tmp_path / "logs" / "probe.log"
    try:
        deadline = time.monotonic() + 60.0
        while "trajectory" not in log_path.read_text() and time.monotonic() < deadline:
            launcher.check()
            time.sleep(0.1)
        launcher._dump_stacks(launcher.running)
        while "run_node" not in log_path.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert launcher.running[0].process.poll() is None  # SIGUSR1 only prints
    finally:
        codes = launcher.stop()
    text = log_path.read_text()
    assert "run_node" in text and "most recent call first" in text, text
    assert codes == {"probe": 0}
