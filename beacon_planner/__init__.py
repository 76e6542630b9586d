"""Layout optimisers (ROS-free) and the planner node. ``beacon_planner.base`` holds the common interface."""


# Console scripts (setup.py): a light entry that handles a stop during the node's heavy imports, see
# beacon_sim.ros_env.run_entry_point. Importing this package imports nothing else.


def planner_node_main() -> None:
    """Run the ``planner_node`` executable: :func:`beacon_planner.planner_node.main`."""
    from beacon_sim.ros_env import run_entry_point
    run_entry_point("beacon_planner.planner_node")
