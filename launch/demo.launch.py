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

r"""
The demo node graph for a full ROS 2 Jazzy install: ``ros2 launch beacon_localization demo.launch.py``.

It describes the same graph as ``config/graphs/demo.yaml`` (what ``beacon demo`` runs without ROS installed; a test
checks the two agree). With no arguments it runs the shipped office demo layout (the two net localizers exit at
start for want of a model; the rest runs) and a regular log-distance grid. For the full demo plan a layout first, e.g.::

    beacon plan --method joint --floorplan office --propagation nbp_metric --minutes 3 --out plan_joint
    beacon plan --method grid --floorplan office --propagation log_distance --beacons 10 --channels 10 --out plan_ld
    ros2 launch beacon_localization demo.launch.py layout:=$PWD/plan_joint/layout.yaml \
        model:=$PWD/plan_joint/model.pt ld_layout:=$PWD/plan_ld/layout.yaml bag:=$PWD/demo_bag
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "beacon_localization"


def generate_launch_description():
    config = os.path.join(get_package_share_directory(PACKAGE), "config")
    field_params = os.path.join(config, "nodes", "field_node.yaml")
    localizer_params = os.path.join(config, "nodes", "localizer_node.yaml")
    recorder_params = os.path.join(config, "nodes", "recorder_node.yaml")
    floorplan = LaunchConfiguration("floorplan")
    layout = LaunchConfiguration("layout")
    model = LaunchConfiguration("model")
    ld_layout = LaunchConfiguration("ld_layout")
    bag = LaunchConfiguration("bag")
    seed = LaunchConfiguration("seed")
    return LaunchDescription([
        DeclareLaunchArgument("floorplan", default_value="office", description="floor plan (name or file)"),
        DeclareLaunchArgument("layout", default_value="office_demo",
                              description="interference layout (default: the shipped office demo layout; or the "
                                          "joint planner's layout.yaml)"),
        DeclareLaunchArgument("model", default_value="",
                              description="its trained network (model.pt; empty: the layout's own; without one "
                                          "the two net localizers exit at start, saying so, and the rest runs)"),
        DeclareLaunchArgument("ld_layout", default_value="",
                              description="log-distance layout for sbl and lse (empty: the field node's regular "
                                          "grid, which the localizers take from its layout topic)"),
        DeclareLaunchArgument("bag", default_value="demo_bag", description="bag directory to record"),
        DeclareLaunchArgument("seed", default_value="0", description="random seed"),
        Node(package=PACKAGE, executable="field_node", name="field",
             parameters=[field_params, {"floorplan": floorplan, "layout": layout, "propagation": "nbp_metric",
                                        "seed": seed, "rate": 10.0, "odom_noise": 0.02}]),
        Node(package=PACKAGE, executable="localizer_node", name="localizer_net",
             parameters=[localizer_params, {"floorplan": floorplan, "layout": layout, "propagation": "nbp_metric",
                                            "method": "net", "model_path": model}],
             remappings=[("pose", "pose_net")]),
        Node(package=PACKAGE, executable="localizer_node", name="localizer_net_tracked",
             parameters=[localizer_params, {"floorplan": floorplan, "layout": layout, "propagation": "nbp_metric",
                                            "method": "net", "model_path": model, "tracking": True, "seed": seed}],
             remappings=[("pose", "pose_net_tracked")]),
        Node(package=PACKAGE, executable="localizer_node", name="localizer_bayes",
             parameters=[localizer_params, {"floorplan": floorplan, "layout": layout, "propagation": "nbp_metric",
                                            "method": "bayes", "tracking": True, "seed": seed}],
             remappings=[("pose", "pose_bayes")]),
        Node(package=PACKAGE, executable="field_node", name="field", namespace="ld",
             parameters=[field_params, {"floorplan": floorplan, "layout": ld_layout, "propagation": "log_distance",
                                        "seed": seed, "rate": 10.0, "pose_topic": "/ground_truth",
                                        "pose_type": "pose_stamped", "publish_mode": "per_beacon",
                                        "detection": 0.9, "scan_jitter": 0.05}]),
        Node(package=PACKAGE, executable="localizer_node", name="localizer_sbl", namespace="ld",
             parameters=[localizer_params, {"floorplan": floorplan, "layout": ld_layout,
                                            "propagation": "log_distance", "method": "sbl", "window": 1.0,
                                            "publish_rate": 10.0}],
             remappings=[("pose", "pose_sbl")]),
        Node(package=PACKAGE, executable="localizer_node", name="localizer_lse", namespace="ld",
             parameters=[localizer_params, {"floorplan": floorplan, "layout": ld_layout,
                                            "propagation": "log_distance", "method": "lse", "window": 1.0,
                                            "publish_rate": 10.0}],
             remappings=[("pose", "pose_lse")]),
        Node(package=PACKAGE, executable="recorder_node", name="recorder",
             parameters=[recorder_params, {"output": bag, "topics": [
                 "/rss", "/ground_truth", "/odom", "/pose_net", "/pose_net_tracked", "/pose_bayes", "/ld/rss",
                 "/ld/ground_truth", "/ld/pose_sbl", "/ld/pose_lse"]}]),
    ])
