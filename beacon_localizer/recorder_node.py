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
``recorder_node``: records topics into a rosbag2 (version 9) directory that stays readable if interrupted.

Parameters (see ``config/nodes/recorder_node.yaml``):

* ``output`` (string): bag directory to create; empty = ``rosbag2_YYYY_MM_DD-HH_MM_SS`` in the working directory.
* ``topics`` (string array): topics to record, default ``rss ground_truth pose layout odom``; list every pose
  topic you run (e.g. ``pose_net pose_bayes``). A topic is subscribed as soon as a publisher shows up (the graph
  is polled), with that publisher's type and a QoS adapted to what the publishers offer (rosbag2's rule: reliable /
  transient-local only when every publisher offers it); the offered QoS is stored in the bag for replay.
* ``storage`` (``mcap`` | ``sqlite3``), ``poll_seconds`` (graph polling period).
* ``flush_seconds`` (default 1.0): everything received is made durable this often (MCAP: the open chunk is written
  and the file fsync'ed; sqlite3: a commit) and ``metadata.yaml`` rewritten, which bounds what a SIGKILL loses.
  The bag is written, flushed, split and closed by a thread of its own: a slow fsync (tens to hundreds of ms on a
  busy disk) holds up only that thread, never the executor that takes the messages from DDS.
* ``split_seconds`` / ``split_bytes`` (default 0 = no split: one storage file, like ``ros2 bag record``): start a
  new storage file once the open one spans this much bag time / holds this many bytes (rosbag2's
  ``--max-bag-duration`` / ``--max-bag-size``).

Messages are written as received (raw CDR) with the middleware's reception time as the bag time (the node clock
instead with ``use_sim_time``) and the publisher's source timestamp as MCAP's publish time; each topic's type hash
is the one its publishers report, as rosbag2 records it. SIGINT/SIGTERM finalize the bag and exit 0, after taking
what is still on its way of the messages sent before the signal (see :func:`_drain`). SIGKILL keeps every message
received before the last flush (at most ``flush_seconds``, plus however long a slow disk held the writer up, is
lost); the bag reads back with a warning naming the unfinished file. Bad parameters print one line on stderr and
exit 2.
"""
from __future__ import annotations

import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass
from functools import partial

from beacon_sim.errors import ConfigError
from beacon_sim.ros_env import ensure_ros_environment, init_ros, release_participant, run_entry_point

# Heavy imports (rosbags, rclpy) happen in main() after the signal handlers are up, so that a SIGINT during start-up
# still ends in a clean exit instead of a KeyboardInterrupt traceback.

DEFAULT_TOPICS = ("rss", "ground_truth", "pose", "layout", "odom")
SUBSCRIPTION_DEPTH = 1000  # a recorder must not drop bursts; history does not affect QoS compatibility
MAX_BACKLOG_BYTES = 512 * 2 ** 20  # handed to the writer and not yet written: beyond this the executor waits


@dataclass(frozen=True)
class RecorderConfig:
    output: str
    topics: tuple[str, ...]
    storage: str = "mcap"
    flush_seconds: float = 1.0
    split_seconds: float = 0.0
    split_bytes: int = 0
    poll_seconds: float = 0.5


def default_output() -> str:
    return time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


def offered_qos(profile):
    """Rclpy QoSProfile (as reported for a publisher) -> rosbags Qos for the bag's ``offered_qos_profiles``."""
    from .bagio import make_qos
    return make_qos(profile.history.value, profile.depth, profile.reliability.value, profile.durability.value,
                    profile.deadline.nanoseconds, profile.lifespan.nanoseconds, profile.liveliness.value,
                    profile.liveliness_lease_duration.nanoseconds, profile.avoid_ros_namespace_conventions)


def type_hash(infos, msgtype: str) -> str | None:
    """
    Return the type hash every publisher of ``msgtype`` reports.

    As rosbag2's ``type_description_hash_for_topic``: None when none reports one (the bag then takes the Jazzy
    definition's), "" when they disagree.
    """
    hashes = {str(i.topic_type_hash) for i in infos
              if i.topic_type == msgtype and getattr(i.topic_type_hash, "version", 0) > 0}
    if not hashes:
        return None
    return hashes.pop() if len(hashes) == 1 else ""


def request_qos(offers):
    """rosbag2's ``adapt_request_to_offers``: the QoS that connects to every publisher and keeps what they give."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    reliable = all(o.reliability == ReliabilityPolicy.RELIABLE for o in offers)
    latched = all(o.durability == DurabilityPolicy.TRANSIENT_LOCAL for o in offers)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SUBSCRIPTION_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class BagWriterThread:
    """
    The thread that writes the bag, so that slow fsyncs never hold up the executor.

    Once started it owns a :class:`~beacon_localizer.bagio.SplitBagWriter`: it does, in order, what the executor
    hands over (writes, and :meth:`call` for anything else) and flushes every ``flush_seconds``, so that the fsyncs
    of flushes, splits and the close block this thread only. :meth:`close` writes what is left and finalizes the bag.
    """

    def __init__(self, bag, flush_seconds: float):
        self.bag = bag
        self.flush_seconds = flush_seconds
        self.error: BaseException | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._backlog = 0  # bytes handed over, not yet written
        self._room = threading.Condition()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bag_writer", daemon=True)

    def start(self) -> "BagWriterThread":
        self._thread.start()
        return self

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def write(self, topic: str, timestamp: int, data: bytes, publish_time: int) -> None:
        with self._room:
            while self._backlog > MAX_BACKLOG_BYTES and self.alive:  # the disk cannot keep up: DDS queues instead
                self._room.wait(0.1)
            self._backlog += len(data)
        self._queue.put((topic, timestamp, data, publish_time))

    def call(self, fn, *args):
        """
        Run ``fn(*args)`` in the writer thread, after everything handed over before.

        Waits for it, returns its result or raises its exception.
        """
        done, outcome = threading.Event(), {}

        def run():
            try:
                outcome["value"] = fn(*args)
            except BaseException as exc:  # handed back to the caller
                outcome["error"] = exc
            finally:
                done.set()

        self._queue.put(run)
        while not done.wait(0.1):
            if not self.alive:
                raise RuntimeError("the bag writer has stopped") from self.error
        if "error" in outcome:
            raise outcome["error"]
        return outcome.get("value")

    def close(self) -> None:
        """
        Write everything handed over, finalize the bag and wait for that.

        No flush before: the close makes it all durable. Raises what made the writer fail, if anything did.
        """
        self._closing.set()
        self._queue.put(None)
        self._thread.join()
        if self.error is not None:
            raise self.error

    def _run(self) -> None:
        period = self.flush_seconds
        next_flush = time.monotonic() + period
        try:
            while True:
                try:
                    item = self._queue.get(timeout=max(0.0, next_flush - time.monotonic()))
                except queue.Empty:
                    item = ()
                if item is None:
                    break
                if callable(item):
                    item()
                elif item:
                    self.bag.write(*item)
                    with self._room:
                        self._backlog -= len(item[2])
                        self._room.notify()
                if time.monotonic() >= next_flush and not self._closing.is_set():
                    self.bag.flush()
                    next_flush = max(next_flush + period, time.monotonic())
        except BaseException as exc:  # raised again by close() in the main thread
            self.error = exc
        finally:
            try:
                self.bag.close()
            except BaseException as exc:
                if self.error is None:
                    self.error = exc
            with self._room:
                self._room.notify_all()


def _make_node_class():
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
    from rclpy.node import Node

    from beacon_sim.ros_messages import message_class

    from .bagio import STORAGES, SplitBagWriter

    class RecorderNode(Node):
        """Subscribes to the configured topics as their publishers appear and writes everything to the bag."""

        def __init__(self, **kwargs):
            super().__init__("recorder_node", **kwargs)
            period = FloatingPointRange(from_value=0.01, to_value=3600.0)
            split_range = FloatingPointRange(from_value=0.0, to_value=1e9)
            self.declare_parameter("output", "", ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING, read_only=True,
                description="bag directory to create (empty: rosbag2_<date>-<time>)"))
            self.declare_parameter("topics", list(DEFAULT_TOPICS), ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True, description="topics to record"))
            self.declare_parameter("storage", "mcap", ParameterDescriptor(
                type=ParameterType.PARAMETER_STRING, read_only=True, description="mcap or sqlite3"))
            self.declare_parameter("flush_seconds", 1.0, ParameterDescriptor(
                type=ParameterType.PARAMETER_DOUBLE, read_only=True, floating_point_range=[period],
                description="make everything received durable this often (bounds the loss on SIGKILL)"))
            self.declare_parameter("split_seconds", 0.0, ParameterDescriptor(
                type=ParameterType.PARAMETER_DOUBLE, read_only=True, floating_point_range=[split_range],
                description="start a new storage file after this much bag time (0: no split)"))
            self.declare_parameter("split_bytes", 0, ParameterDescriptor(
                type=ParameterType.PARAMETER_INTEGER, read_only=True,
                integer_range=[IntegerRange(from_value=0, to_value=2 ** 62, step=1)],
                description="start a new storage file at this size in bytes (0: no split)"))
            self.declare_parameter("poll_seconds", 0.5, ParameterDescriptor(
                type=ParameterType.PARAMETER_DOUBLE, read_only=True, floating_point_range=[period],
                description="how often the graph is polled for publishers of topics not yet recorded"))
            self.config = self._read_config()
            self._use_sim_time = bool(self.get_parameter("use_sim_time").value)
            self.bag = SplitBagWriter(self.config.output, self.config.storage, split_seconds=self.config.split_seconds,
                                      split_bytes=self.config.split_bytes).open()
            self.writer = BagWriterThread(self.bag, self.config.flush_seconds).start()
            self.received = 0  # messages taken from DDS
            self.heard: dict[str, tuple[float, int]] = {}  # topic -> (monotonic time taken, source timestamp in ns)
            self.pending = {self.resolve_topic_name(t): t for t in self.config.topics}
            self.recorded: dict[str, object] = {}
            self._ignored: set[str] = set()
            self.get_logger().info(f"recording {', '.join(self.pending)} to {self.config.output} "
                                   f"({self.config.storage})")
            self._discover()
            self._poll_timer = self.create_timer(self.config.poll_seconds, self._discover)

        def _read_config(self) -> RecorderConfig:
            get = lambda name: self.get_parameter(name).value  # noqa: E731
            storage = get("storage")
            if storage not in STORAGES:
                raise ConfigError("storage", None, f"unknown storage {storage!r} (choose {', '.join(STORAGES)})")
            topics = tuple(get("topics"))
            if not topics or any(not t.strip() for t in topics):
                raise ConfigError("topics", None, "needs one or more non-empty topic names")
            for topic in topics:
                try:
                    self.resolve_topic_name(topic)
                except Exception as exc:  # rclpy raises several types for invalid names
                    raise ConfigError("topics", topic, f"invalid topic name ({exc.__class__.__name__})") from None
            return RecorderConfig(output=get("output") or default_output(), topics=topics, storage=storage,
                                  flush_seconds=float(get("flush_seconds")),
                                  split_seconds=float(get("split_seconds")), split_bytes=int(get("split_bytes")),
                                  poll_seconds=float(get("poll_seconds")))

        def _discover(self) -> None:
            for name in list(self.pending):
                infos = self.get_publishers_info_by_topic(name)
                if infos:
                    self._subscribe(name, infos)

        def _subscribe(self, name: str, infos) -> None:
            msgtype = infos[0].topic_type
            others = sorted({i.topic_type for i in infos} - {msgtype})
            if others:
                self.get_logger().warning(f"{name}: publishers of several types; recording {msgtype}, "
                                          f"ignoring {', '.join(others)}")
            offers = [i.qos_profile for i in infos if i.topic_type == msgtype]
            try:
                cls = message_class(msgtype)
                self.writer.call(self.bag.add_topic, name, msgtype, [offered_qos(o) for o in offers],
                                 type_hash(infos, msgtype))
            except ConfigError as exc:
                if name not in self._ignored:
                    self.get_logger().error(f"{name}: not recorded: {exc}")
                    self._ignored.add(name)
                return
            del self.pending[name]
            qos = request_qos(offers)
            self.recorded[name] = self.create_subscription(cls, name, partial(self._on_message, name), qos,
                                                           raw=True)
            self.get_logger().info(f"recording {name} ({msgtype}, {qos.reliability.name.lower()}, "
                                   f"{qos.durability.name.lower()}, {len(offers)} publisher(s))")

        def _on_message(self, topic: str, data: bytes, info: dict) -> None:
            stamp = self.get_clock().now().nanoseconds if self._use_sim_time else info["received_timestamp"]
            source = info.get("source_timestamp") or 0
            self.writer.write(topic, stamp, data, source or stamp)
            self.received += 1
            self.heard[topic] = (time.monotonic(), source or info["received_timestamp"])

        def stop_timers(self) -> None:
            self._poll_timer.cancel()

        def take_all(self) -> None:
            """
            Take what DDS holds for every recorded topic, until its queue is empty (at most a queue's depth).

            Each take is the executor's ``_take_subscription``: this tells an empty queue from a busy one.
            """
            for topic, sub in list(self.recorded.items()):
                for _ in range(SUBSCRIPTION_DEPTH):
                    with sub.handle:
                        got = sub.handle.take_message(sub.msg_type, sub.raw)
                    if got is None:
                        break
                    self._on_message(topic, *got)

        def settled(self, since_ns: int, quiet_s: float) -> bool:
            """
            Tell whether every topic has nothing left in flight from before ``since_ns``.

            True when each has delivered a message sent at or after ``since_ns`` (wall clock; a publisher's messages
            come in order, so none sent before can still come), or has been silent for ``quiet_s`` (meaningful right
            after :meth:`take_all`: an untaken backlog is no silence).
            """
            now = time.monotonic()
            return all(source >= since_ns or now - taken >= quiet_s for taken, source in self.heard.values())

        def close_bag(self, note: str = "") -> None:
            self.writer.close()
            self.get_logger().info(f"closed {self.config.output}: {self.bag.message_count} messages in "
                                   f"{len(self.bag.files)} file(s){note}")

    return RecorderNode


DRAIN_S = 0.5  # after a stop, messages sent before it are still taken for at most this long
QUIET_S = 0.2  # a topic silent this long (DDS queues empty) has nothing in flight: tolerates a descheduled publisher


def _drain(node, since_ns: int) -> tuple[int, float]:
    """
    Take, after a stop at ``since_ns`` (wall clock), what DDS holds or still receives of the messages sent before it.

    That is a backlog, and messages in flight (a publisher or this process descheduled on a loaded machine). Takes
    until every topic has delivered a message sent at or after the stop (by its source timestamp: a publisher on
    another host whose clock runs ahead ends this early) or, its DDS queue empty, has been silent for ``QUIET_S``;
    for at most ``DRAIN_S``. Timers no longer run (the close makes everything durable). Returns (messages taken,
    seconds).
    """
    node.stop_timers()
    start, received = time.monotonic(), node.received
    while True:
        node.take_all()
        if node.settled(since_ns, QUIET_S) or time.monotonic() - start >= DRAIN_S:
            return node.received - received, time.monotonic() - start
        time.sleep(0.002)


def _note_signals(stop: threading.Event, stopped_at: list[int]) -> None:
    """
    Make SIGINT/SIGTERM set ``stop`` and note the wall-clock time when the signal came.

    The main thread runs Python
    signal handlers only once the executor's wait returns (up to 0.1 s later, often at the next message: it would
    count as sent before the stop); a thread woken through ``signal.set_wakeup_fd`` notes the time as it comes.
    """
    def handler(*_):
        stopped_at.append(time.time_ns())
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    wake_read, wake_write = os.pipe()
    os.set_blocking(wake_write, False)
    signal.set_wakeup_fd(wake_write)

    def watch():
        while os.read(wake_read, 1):
            handler()

    threading.Thread(target=watch, name="signal_watch", daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    stop = threading.Event()
    stopped_at: list[int] = []  # wall clock of the signal, in ns (the earliest counts)
    ensure_ros_environment()
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import SingleThreadedExecutor

    from .bagio import typestore

    typestore()  # load the message definitions before any message can arrive
    try:
        init_ros(argv)
    except Exception as exc:
        print(f"recorder_node: error: bad ROS arguments ({exc})".splitlines()[0], file=sys.stderr)
        return 2
    node, note = None, ""
    # From here on signals only raise a flag: the bag is finalized by the main loop, never from inside a write.
    # (Before, as the console script runs it, a stop ends the process at once: there is no bag yet.)
    _note_signals(stop, stopped_at)
    try:
        try:
            node = _make_node_class()()
            release_participant()
        except ConfigError as exc:
            print(f"recorder_node: error: {exc}", file=sys.stderr)
            return 2
        except ParameterException as exc:
            print(f"recorder_node: error: {str(exc).splitlines()[0]}", file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok() and node.writer.alive:
            executor.spin_once(timeout_sec=0.1)
        if node.writer.alive:
            taken, seconds = _drain(node, min(stopped_at, default=time.time_ns()))
            note = f" ({taken} taken in the {seconds:.2f} s after the stop)"
    finally:
        if node is not None:
            node.close_bag(note)
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    run_entry_point(__name__)
