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

"""package.xml declares what the code imports, under keys rosdep knows (a real ROS 2 install's `rosdep install`)."""
from __future__ import annotations

import ast
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("beacon_sim", "beacon_localizer", "beacon_planner", "beacon_cli")

# Top-level import -> the package.xml key that provides it. ROS packages are their own keys.
IMPORT_KEYS = {
    "numpy": "python3-numpy", "torch": "python3-torch", "shapely": "python3-shapely", "scipy": "python3-scipy",
    "yaml": "python3-yaml", "matplotlib": "python3-matplotlib", "PIL": "python3-pil", "rosbags": "python3-rosbags-pip",
    "mcap": "mcap-ros2-support",  # no rosdep key for mcap itself; mcap-ros2-support (pip) requires mcap>=1.6.0
    "pytest": "python3-pytest",
}
ROS_PACKAGES = {"rclpy", "std_msgs", "geometry_msgs", "sensor_msgs", "nav_msgs", "visualization_msgs",
                "diagnostic_msgs", "std_srvs", "rosgraph_msgs", "rcl_interfaces", "builtin_interfaces",
                "ament_index_python", "launch", "launch_ros", "ros2launch", "ament_flake8", "ament_pep257"}
# Keys of ros/rosdistro rosdep/python.yaml this package uses (checked against rosdistro of 2026-08-22); a key
# outside this list makes `rosdep install` fail, as `python3-rosbags` did.
ROSDEP_PYTHON_KEYS = {"python3-numpy", "python3-torch", "python3-shapely", "python3-scipy", "python3-yaml",
                      "python3-matplotlib", "python3-pil", "python3-rosbags-pip", "mcap-ros2-support",
                      "python3-pytest", "python3-pytest-timeout"}
STDLIB_EXTRA = {"__future__"}
OPTIONAL = {"apsw"}  # rosbags' own sqlite3 dependency, imported only to catch its errors (guarded)


def declared() -> dict[str, set[str]]:
    root = ET.parse(ROOT / "package.xml").getroot()
    out: dict[str, set[str]] = {}
    for tag in ("depend", "exec_depend", "build_depend", "test_depend"):
        out[tag] = {e.text.strip() for e in root.findall(tag)}
    return out


def imports(paths) -> set[str]:
    names = set()
    for path in paths:
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def third_party(names: set[str]) -> set[str]:
    import sys
    return {n for n in names if n not in sys.stdlib_module_names and n not in STDLIB_EXTRA | OPTIONAL
            and n not in PACKAGES}


def test_every_import_of_the_package_is_declared():
    code = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")] + list((ROOT / "launch").glob("*.py"))
    deps = declared()
    runtime = deps["exec_depend"] | deps["depend"]
    missing = []
    for name in sorted(third_party(imports(code))):
        key = IMPORT_KEYS.get(name, name if name in ROS_PACKAGES else None)
        assert key is not None, f"{name}: imported by the package but not in this test's table: add its rosdep key"
        if key not in runtime:
            missing.append(f"{name} -> {key}")
    assert not missing, f"package.xml lacks exec_depend for: {', '.join(missing)}"


def test_test_imports_and_pytest_plugins_are_declared():
    deps = declared()
    tests = deps["test_depend"] | deps["exec_depend"] | deps["depend"]
    for name in third_party(imports(list((ROOT / "test").glob("*.py")))):
        key = IMPORT_KEYS.get(name, name if name in ROS_PACKAGES else None)
        if key is not None:
            assert key in tests, f"{name} -> {key} missing from package.xml"
    if "timeout" in (ROOT / "pytest.ini").read_text():
        assert "python3-pytest-timeout" in tests


def test_declared_python_keys_are_rosdep_keys():
    deps = declared()
    keys = {k for tag in deps.values() for k in tag if k not in ROS_PACKAGES}  # python3-* and pip-only keys alike
    unknown = keys - ROSDEP_PYTHON_KEYS
    assert not unknown, f"not rosdep keys: {sorted(unknown)}"
    assert keys == ROSDEP_PYTHON_KEYS, f"keys in the list but not declared: {sorted(ROSDEP_PYTHON_KEYS - keys)}"
