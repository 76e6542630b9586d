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
Process set-up of every node: the environment the ROS 2 pip wheels need, and the console-script entry.

Only unset variables are filled in, so an exported value (e.g. ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` to spread a
graph over several hosts) always wins.

:func:`run_entry_point` is what each node's console script runs (``ros2 run``, ``ros2 launch``, ``beacon launch``):
a stop during the imports (a second or more of torch / scipy / rclpy) ends the process at once, and a finished node
exits without the interpreter's teardown, so every node is gone within a second of SIGINT / SIGTERM. It also
creates the process's DDS participant before those imports (:func:`start_participant`), so that discovery of the
rest of the graph overlaps them instead of following them.
"""
from __future__ import annotations

import faulthandler
import importlib
import logging
import os
import signal
import sys
import tempfile
from typing import NoReturn


def ensure_ros_environment() -> None:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes and os.path.isdir(os.path.join(sys.prefix, "share", "ament_index")):
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join(prefixes + [sys.prefix])
    os.environ.setdefault("ROS_LOG_DIR", os.path.join(tempfile.gettempdir(), "beacon_localization_ros_log"))


def exit_process(status: int) -> NoReturn:
    """
    End the process with ``status`` now: flush Python's streams and logging, then ``os._exit``.

    Once a node has been destroyed and its context shut down (``run_node``), all the interpreter would still do is
    tear down every module and collect the garbage of torch, shapely and rclpy: 0.3-0.9 s measured on the office
    scene (more in a bigger process), which alone made a node miss a 1 s stop.
    """
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


# The hidden node that holds this process's DDS participant while the real node is still importing and building.
_EARLY_NODE: list = []


def start_participant(program: str) -> bool:
    """
    Initialise rclpy (default context, the process's own ``--ros-args``) and create a hidden, endpoint-free node.

    rmw creates a context's DDS participant with its first node. Made here, before a node's imports (torch alone is
    1.7 s on this project's 2-core CPU), the participant announces itself and discovers the graph while they run;
    the real node's topics are then matched as soon as it creates them. The placeholder is named
    ``_<program>_starting`` (a leading underscore hides it from node lists), ignores the process's remaps and
    parameters (``use_global_arguments=False``: an ``__node:=`` remap must not give it the real node's name) and has
    no rosout or parameter services. :func:`init_ros` reuses the context; :func:`release_participant` drops the
    placeholder once the real node exists. Returns False, changing nothing, when rclpy cannot start here (bad
    ``--ros-args``): the node's own start then reports it.
    """
    try:
        import rclpy
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    except Exception:  # noqa: BLE001 - rcl reports unusable --ros-args as RCLError/RuntimeError; reported later
        return False
    try:
        _EARLY_NODE.append(Node(f"_{program}_starting", enable_rosout=False, start_parameter_services=False,
                                use_global_arguments=False))
    except Exception:  # noqa: BLE001 - e.g. an unusable domain id: the node's own start reports it
        rclpy.try_shutdown()
        return False
    return True


def init_ros(args: list[str] | None) -> None:
    """
    Run ``rclpy.init`` for a node's ``main`` (no rclpy signal handlers); a no-op after :func:`start_participant`.

    The early context was made from the process's own arguments, so it serves a ``main`` called with ``args=None``
    (the console script); explicit ``args`` (tests) get a context of their own making.
    """
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    if _EARLY_NODE:
        if args is None and rclpy.ok():
            return
        release_participant()
        rclpy.try_shutdown()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)


def release_participant() -> None:
    """Destroy the placeholder node of :func:`start_participant` (the real node now holds the participant)."""
    while _EARLY_NODE:
        _EARLY_NODE.pop().destroy_node()


def _stopped_while_starting(*_) -> None:
    exit_process(0)  # nothing is open yet: a stop before the node runs is a clean, immediate stop


def run_entry_point(module: str, func: str = "main") -> NoReturn:
    """
    Start the DDS participant, import ``module`` and run ``func()`` (a node's ``main``, its exit status), exit at once.

    Until the node installs its own stop handling (``run_node``), SIGINT / SIGTERM end the process with status 0
    on the spot: no KeyboardInterrupt traceback from inside an import, no import lock callback swallowing it and
    the node running on as if never stopped. SIGUSR1 prints every thread's stack to stderr (a node that does not
    stop can be asked where it is).
    """
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stopped_while_starting)
    ensure_ros_environment()
    start_participant(module.rsplit(".", 1)[-1])
    status = getattr(importlib.import_module(module), func)()
    exit_process(int(status or 0))
