"""Estimators (ROS-free: RSS batch -> positions + covariances) and the localizer node."""


# Console scripts (setup.py): a light entry that handles a stop during the node's heavy imports, see
# beacon_sim.ros_env.run_entry_point. Importing this package imports nothing else.


def localizer_node_main() -> None:
    """Run the ``localizer_node`` executable: :func:`beacon_localizer.localizer_node.main`."""
    from beacon_sim.ros_env import run_entry_point
    run_entry_point("beacon_localizer.localizer_node")


def recorder_node_main() -> None:
    """Run the ``recorder_node`` executable: :func:`beacon_localizer.recorder_node.main`."""
    from beacon_sim.ros_env import run_entry_point
    run_entry_point("beacon_localizer.recorder_node")
