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

"""Layout optimisers (ROS-free) and the planner node. ``beacon_planner.base`` holds the common interface."""


# Console scripts (setup.py): a light entry that handles a stop during the node's heavy imports, see
# beacon_sim.ros_env.run_entry_point. Importing this package imports nothing else.


def planner_node_main() -> None:
    """Run the ``planner_node`` executable: :func:`beacon_planner.planner_node.main`."""
    from beacon_sim.ros_env import run_entry_point
    run_entry_point("beacon_planner.planner_node")
