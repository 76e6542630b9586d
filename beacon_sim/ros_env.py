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
exits without the interpreter's teardown, so every node is gone within a second of SIGINT / SIGTERM.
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


def _stopped_while_starting(*_) -> None:
    exit_process(0)  # nothing is open yet: a stop before the node runs is a clean, immediate stop


def run_entry_point(module: str, func: str = "main") -> NoReturn:
    """
    Import ``module`` and run ``func()`` (a node's ``main``, returning its exit status), then exit at once.

    Until the node installs its own stop handling (``run_node``), SIGINT / SIGTERM end the process with status 0
    on the spot: no KeyboardInterrupt traceback from inside an import, no import lock callback swallowing it and
    the node running on as if never stopped. SIGUSR1 prints every thread's stack to stderr (a node that does not
    stop can be asked where it is).
    """
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stopped_while_starting)
    status = getattr(importlib.import_module(module), func)()
    exit_process(int(status or 0))
