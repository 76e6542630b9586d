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
Helpers for tests that run nodes as real processes over real DDS (on the test's own ROS_DOMAIN_ID, loopback).

* :class:`NodeProcess` -- start a node executable with parameters, capture its stderr, stop it with SIGINT/SIGTERM
  and return its exit status.
* :class:`Graph` -- the test's own rclpy Context, node and executor: subscribe and collect, publish, wait for
  publishers/subscribers by count, spin until a condition holds. Always closed (``with`` or the ``ros_graph``
  fixture), so a failing test never leaves an initialised context behind to poison later tests.

Waits are conditions with timeouts (>= 10 s: discovery under load can take ~3 s), never fixed sleeps.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import pytest
import yaml

from beacon_sim.ros_env import ensure_ros_environment

ensure_ros_environment()

import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
WAIT_S = 20.0  # default timeout of every wait: generous for a loaded 2-core machine
ENTRY_MODULES = {"field_node": "beacon_sim.field_node", "planner_node": "beacon_planner.planner_node",
                 "localizer_node": "beacon_localizer.localizer_node",
                 "recorder_node": "beacon_localizer.recorder_node", "beacon": "beacon_cli.main"}


def node_command(executable: str) -> list[str]:
    """Return the installed console script next to this interpreter, else ``python -m <module>``."""
    script = Path(sys.executable).parent / executable
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    found = shutil.which(executable)
    if found:
        return [found]
    return [sys.executable, "-m", ENTRY_MODULES[executable]]


def write_params(path: Path, params: dict[str, Any]) -> Path:
    """Write a ROS 2 parameter file applying ``params`` to any node (``/**:``)."""
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}, sort_keys=False))
    return path


class NodeProcess:
    """A node running as a subprocess; ``with NodeProcess(...) as proc:`` stops it (SIGINT) on exit."""

    def __init__(self, executable: str, tmp_path: Path, *, params: dict[str, Any] | None = None,
                 ros_args: Sequence[str] = (), name: str | None = None, env: dict[str, str] | None = None):
        self.name = name or executable
        tmp_path = Path(tmp_path)
        args = list(node_command(executable)) + ["--ros-args"]
        if params:
            args += ["--params-file", str(write_params(tmp_path / f"{self.name}.params.yaml", params))]
        args += list(ros_args)
        self.args = args
        self.stderr_path = tmp_path / f"{self.name}.stderr"
        self.stdout_path = tmp_path / f"{self.name}.stdout"
        # The whole environment goes through (the wheels' LD_LIBRARY_PATH bootstrap needs it), ROS_DOMAIN_ID included.
        full_env = {**os.environ, **(env or {}), "PYTHONUNBUFFERED": "1"}
        with open(self.stderr_path, "wb") as err, open(self.stdout_path, "wb") as out:
            self.proc = subprocess.Popen(args, stdout=out, stderr=err, env=full_env, cwd=ROOT)
        self.returncode: int | None = None

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def output(self) -> str:
        """Stdout + stderr (ROS logging goes to stderr; kept apart for one-line error checks)."""
        return self.stdout_path.read_text(errors="replace") + self.stderr()

    def wait(self, timeout: float = WAIT_S) -> int:
        """Wait for the process to exit by itself; returns the exit status."""
        self.returncode = self.proc.wait(timeout=timeout)
        return self.returncode

    def stop(self, sig: int = signal.SIGINT, timeout: float = WAIT_S) -> int:
        """Send ``sig`` and wait; a process that ignores it is killed and the test fails."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                pytest.fail(f"{self.name} did not exit within {timeout} s of signal {sig}:\n{self.stderr()[-2000:]}")
        self.returncode = self.proc.returncode
        return self.returncode

    def __enter__(self) -> "NodeProcess":
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=WAIT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def run_to_exit(executable: str, tmp_path: Path, *, timeout: float = 60.0, **kwargs) -> NodeProcess:
    """Start a node expected to stop by itself (bad configuration) and wait for it."""
    proc = NodeProcess(executable, tmp_path, **kwargs)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.stop(signal.SIGKILL)
        pytest.fail(f"{proc.name} still running after {timeout} s:\n{proc.stderr()[-2000:]}")
    return proc


class Graph:
    """The test process's side of the ROS graph, in its own rclpy Context."""

    def __init__(self, name: str = "test_graph", domain_id: int | None = None):
        self.context = rclpy.Context()
        domain = int(os.environ["ROS_DOMAIN_ID"]) if domain_id is None else domain_id
        rclpy.init(context=self.context, domain_id=domain)
        try:
            self.node = rclpy.create_node(name, context=self.context)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            self.context.try_shutdown()
            raise

    def collect(self, msg_type, topic: str, qos, *, raw: bool = False) -> list:
        """Subscribe and return the list every received message is appended to."""
        received: list = []
        self.node.create_subscription(msg_type, topic, received.append, qos, raw=raw)
        return received

    def publisher(self, msg_type, topic: str, qos):
        return self.node.create_publisher(msg_type, topic, qos)

    def spin_until(self, condition: Callable[[], bool], timeout: float = WAIT_S) -> bool:
        """Process callbacks until ``condition()`` holds (True) or ``timeout`` passes (False)."""
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def publish_until(self, publisher, make_msg: Callable[[], Any], condition: Callable[[], bool],
                      period: float = 0.1, timeout: float = WAIT_S) -> bool:
        """
        Publish ``make_msg()`` every ``period`` s until ``condition()`` holds.

        Publish ``make_msg()`` every ``period`` s until ``condition()`` holds: for streams (poses, RSS), where
        the first messages after matching may still be dropped while the other side finishes discovery.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            publisher.publish(make_msg())
            if self.spin_until(condition, period):
                return True
        return False

    def wait_for_count(self, what: Callable[[], int], count: int, timeout: float = WAIT_S) -> bool:
        return self.spin_until(lambda: what() >= count, timeout)

    def wait_for_publishers(self, topic: str, count: int = 1, timeout: float = WAIT_S) -> bool:
        return self.wait_for_count(lambda: self.node.count_publishers(topic), count, timeout)

    def wait_for_subscribers(self, topic: str, count: int = 1, timeout: float = WAIT_S) -> bool:
        return self.wait_for_count(lambda: self.node.count_subscribers(topic), count, timeout)

    def wait_for_matched(self, endpoint, count: int = 1, timeout: float = WAIT_S) -> bool:
        """
        Wait until a publisher of ours has ``count`` matched subscriptions.

        Until a publisher of ours has ``count`` matched subscriptions (or a subscription ``count`` matched
        publishers). Stronger than the graph counts: a message published after this is delivered (reliable).
        """
        counter = getattr(endpoint, "get_subscription_count", None) or endpoint.get_publisher_count
        return self.wait_for_count(counter, count, timeout)

    def wait_for_messages(self, received: list, count: int = 1, timeout: float = WAIT_S) -> bool:
        return self.wait_for_count(lambda: len(received), count, timeout)

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            self.context.try_shutdown()

    def __enter__(self) -> "Graph":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@pytest.fixture
def ros_graph(ros_domain):
    """Yield a :class:`Graph` on this test's domain, closed whatever happens. Import it into a test module to use it."""
    graph = Graph(domain_id=ros_domain)
    try:
        yield graph
    finally:
        graph.close()


# ---- reading messages back ---------------------------------------------------------------------------------------
def stamp_of(msg) -> int:
    """Return a stamped message's header stamp in nanoseconds."""
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def xy_of(msg):
    """(x, y) of a PoseStamped / PoseWithCovarianceStamped / Odometry."""
    import numpy as np
    from beacon_sim.ros_interface import pose_from_msg
    p = pose_from_msg(msg)
    return np.array([p.x, p.y])


def covariance_of(msg):
    """Return the 6 x 6 covariance of a PoseWithCovarianceStamped."""
    import numpy as np
    return np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)
