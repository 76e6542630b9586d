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

"""ament_python package ``beacon_localization`` (colcon on a ROS 2 Jazzy install, or pip in a venv)."""
from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE = "beacon_localization"


def tree(folder):
    """data_files entries that install ``folder`` under share/<package>/ with its sub-folders."""
    out = {}
    for path in glob(os.path.join(folder, "**", "*"), recursive=True):
        if os.path.isfile(path):
            out.setdefault(os.path.join("share", PACKAGE, os.path.dirname(path)), []).append(path)
    return sorted(out.items())


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["beacon_sim*", "beacon_planner*", "beacon_localizer*", "beacon_cli*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        *tree("config"),
        *tree("launch"),
    ],
    install_requires=["setuptools", "numpy", "scipy", "shapely>=2", "PyYAML", "torch>=2.2", "matplotlib", "rosbags"],
    extras_require={"test": ["pytest", "pytest-timeout"]},
    zip_safe=True,
    maintainer="beacon_localization maintainers",
    maintainer_email="maintainers@users.noreply.beaconlocalization.example",
    description="Radio beacon placement and live localization nodes for ROS 2 Jazzy",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "field_node = beacon_sim:field_node_main",
            "planner_node = beacon_planner:planner_node_main",
            "localizer_node = beacon_localizer:localizer_node_main",
            "recorder_node = beacon_localizer:recorder_node_main",
            "beacon = beacon_cli.main:main",
        ],
    },
)
