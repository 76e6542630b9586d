"""
The world: floor plans, wall geometry, propagation models, layouts and the simulated beacon field node.

Everything in this package except ``field_node`` and ``ros_interface`` is free of ROS.
"""


# Console scripts (setup.py): a light entry that handles a stop during the node's heavy imports, see
# beacon_sim.ros_env.run_entry_point. Importing this package imports nothing else.


def field_node_main() -> None:
    """Run the ``field_node`` executable: :func:`beacon_sim.field_node.main`."""
    from beacon_sim.ros_env import run_entry_point
    run_entry_point("beacon_sim.field_node")
