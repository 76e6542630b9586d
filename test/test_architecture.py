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
The import rules the package layout stands for, read from the code itself (every import, also inside functions).

* Layers: beacon_sim <- beacon_localizer <- beacon_planner <- beacon_cli / benchmarks; nothing imports upwards.
* No node module imports another node module; no CLI verb (``beacon_cli/cmd_*.py``) imports another verb or a node.
* The algorithm modules are free of ROS: only node files and the ROS glue import rclpy or message packages.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LAYERS = {"beacon_sim": 0, "beacon_localizer": 1, "beacon_planner": 2, "beacon_cli": 3}
ROS_GLUE = {"beacon_sim/ros_interface.py", "beacon_sim/ros_env.py", "beacon_cli/cmd_play.py", "beacon_cli/demo.py",
            "beacon_cli/launcher.py"}
ROS_PACKAGES = {"rclpy", "std_msgs", "sensor_msgs", "geometry_msgs", "nav_msgs", "diagnostic_msgs",
                "visualization_msgs", "rcl_interfaces", "builtin_interfaces", "std_srvs", "launch", "launch_ros"}


def imports_of(path: Path, root: Path = ROOT) -> list[str]:
    """Absolute module names imported by ``path`` (relative imports resolved against its package under ``root``)."""
    package = path.relative_to(root).parent.parts
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1])
                module = f"{base}.{node.module}" if node.module else base
                # "from . import x" imports the submodule x
                out += [f"{module}.{a.name}" for a in node.names] if node.module is None else [module]
            else:
                out.append(node.module)
    return out


def sources(*packages: str) -> list[Path]:
    return sorted(p for pkg in packages for p in (ROOT / pkg).rglob("*.py"))


ALL = sources(*LAYERS)


@pytest.mark.parametrize("path", ALL, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_import_runs_up_a_layer(path):
    own = LAYERS[path.relative_to(ROOT).parts[0]]
    upward = [m for m in imports_of(path) if LAYERS.get(m.split(".")[0], -1) > own]
    assert not upward, f"{path.relative_to(ROOT)} imports a higher layer: {upward}"


def test_no_node_imports_a_node_and_no_verb_a_verb_or_a_node():
    nodes = {p for p in ALL if p.name.endswith("_node.py")}
    node_modules = {".".join(p.relative_to(ROOT).with_suffix("").parts) for p in nodes}
    verbs = {p for p in ALL if p.parent.name == "beacon_cli" and p.name.startswith("cmd_")}
    verb_modules = {".".join(p.relative_to(ROOT).with_suffix("").parts) for p in verbs}
    bad = []
    for path in nodes | verbs:
        me = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        forbidden = node_modules | (verb_modules if path in verbs else set())
        bad += [f"{me} -> {m}" for m in imports_of(path) if m in forbidden - {me}]
    assert not bad, bad
    assert len(nodes) == 4 and len(verbs) >= 10  # the rule looked at the real files


def test_algorithms_are_free_of_ros():
    bad = []
    for path in ALL:
        rel = str(path.relative_to(ROOT))
        if path.name.endswith("_node.py") or rel in ROS_GLUE:
            continue
        ros = [m for m in imports_of(path) if m.split(".")[0] in ROS_PACKAGES]
        if ros:
            bad.append(f"{rel}: {ros}")
    assert not bad, bad


def test_the_import_reader_sees_relative_and_nested_imports(tmp_path):
    probe = tmp_path / "beacon_sim" / "probe.py"
    probe.parent.mkdir()
    probe.write_text("from .layout import Layout\nfrom . import scene\ndef f():\n    import beacon_cli.main\n")
    assert imports_of(probe, tmp_path) == ["beacon_sim.layout", "beacon_sim.scene", "beacon_cli.main"]
