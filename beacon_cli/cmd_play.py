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
``beacon play BAG``: republish a recorded bag into the live ROS graph with its original timing.

Messages are published as recorded (raw CDR) at ``bag time / rate``; each topic is offered the QoS its recording
publishers offered (reliability and durability; rosbag2's rule: when the recorded offers disagree, the default
reliable/volatile profile). ``--clock [HZ]`` also publishes the bag time on ``/clock`` (rosgraph_msgs/Clock) so
nodes started with ``use_sim_time`` follow the bag. Nodes discover the player only after a moment: ``--wait-for``
holds playback until the named topics have a subscriber.
"""
from __future__ import annotations

import argparse
import sys
import time

from beacon_localizer.bagio import BagReader, open_bag, qos_duration_ns
from beacon_sim.errors import ConfigError
from beacon_sim.ros_env import ensure_ros_environment

CLOCK_TOPIC = "/clock"
REPLAY_DEPTH = 10


def register(subparsers) -> None:
    p = subparsers.add_parser("play", help="republish a bag into the live ROS graph (optionally with /clock)",
                              description=__doc__.strip(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", help="rosbag2 directory (or a single .mcap / .db3 file)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default: %(default)s)")
    p.add_argument("--clock", type=float, nargs="?", const=40.0, default=None, metavar="HZ",
                   help="publish the bag time on /clock at HZ (default 40 when given without a value)")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics (default: all)")
    p.add_argument("--wait-for", nargs="+", default=[], metavar="TOPIC",
                   help="start once each of these topics has a subscriber")
    p.add_argument("--wait-timeout", type=float, default=30.0,
                   help="give up waiting for --wait-for after this many seconds (default: %(default)s)")
    p.add_argument("--delay", type=float, default=0.2,
                   help="seconds between creating the publishers (and --wait-for) and the first message, so "
                        "subscribers finish matching (default: %(default)s)")
    p.set_defaults(func=run)


def replay_policies(offers) -> tuple[int, int, int | None]:
    """
    Return the QoS policies to offer for a topic recorded with ``offers`` (rosbags Qos).

    The result is (reliability, durability, finite deadline ns or None). Mirrors rosbag2's
    adapt_offer_to_recorded_offers: use the recorded offer when all offers agree on the compatibility-relevant
    policies, else the default reliable / volatile offer.
    """
    reliable, volatile = 1, 2  # rmw enum values
    keys = {(o.reliability.value, o.durability.value, qos_duration_ns(o.deadline)) for o in offers}
    if len(keys) != 1:
        return reliable, volatile, None
    reliability, durability, deadline = keys.pop()
    if reliability not in (1, 2):  # system default / unknown / best available: offer what matches everyone
        reliability = reliable
    if durability not in (1, 2):
        durability = volatile
    return reliability, durability, deadline if 0 < deadline < 2 ** 63 - 1 else None


def _check_args(args) -> None:
    if not args.rate > 0:
        raise ConfigError("--rate", None, f"must be > 0, got {args.rate:g}")
    if args.clock is not None and not args.clock > 0:
        raise ConfigError("--clock", None, f"must be > 0 Hz, got {args.clock:g}")
    if args.delay < 0 or args.wait_timeout < 0:
        raise ConfigError("--delay/--wait-timeout", None, "must be >= 0")


def _select_topics(bag: BagReader, wanted, skip_clock: bool) -> list[str]:
    if wanted is None:
        topics = list(bag.topics)
    else:
        topics = []
        for name in wanted:
            found = bag.find_topic(name)
            if found is None:
                raise ConfigError(bag.source, name, f"topic not in the bag (topics: {', '.join(sorted(bag.topics))})")
            topics.append(found)
    return [t for t in topics if not (skip_clock and t == CLOCK_TOPIC)]


def run(args) -> int:
    _check_args(args)
    with open_bag(args.bag) as bag:
        topics = _select_topics(bag, args.topics, skip_clock=args.clock is not None)
        return _play(bag, topics, args)


def _play(bag: BagReader, topics: list[str], args) -> int:
    ensure_ros_environment()
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from beacon_sim.ros_messages import message_class

    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)  # Ctrl-C: KeyboardInterrupt
    try:
        node = rclpy.create_node("beacon_play", context=context)
        publishers = {}
        for topic in topics:
            info = bag.topics[topic]
            reliability, durability, deadline = replay_policies(info.offered_qos)
            qos = QoSProfile(depth=REPLAY_DEPTH, reliability=ReliabilityPolicy(reliability),
                             durability=DurabilityPolicy(durability))
            if deadline is not None:
                qos.deadline = Duration(nanoseconds=deadline)
            publishers[topic] = node.create_publisher(message_class(info.msgtype), topic, qos)
        clock_pub = clock_msg = None
        if args.clock is not None:
            from rosgraph_msgs.msg import Clock
            clock_pub, clock_msg = node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(depth=REPLAY_DEPTH)), Clock()

        _wait_for_subscribers(node, args.wait_for, args.wait_timeout)
        time.sleep(args.delay)

        def publish_clock(bag_ns: int) -> None:
            clock_msg.clock.sec, clock_msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
            clock_pub.publish(clock_msg)

        clock_period = 1.0 / args.clock if args.clock else None
        t0 = wall0 = None
        next_tick = 0.0
        count = 0
        for message in bag.messages(topics):
            if t0 is None:
                t0, wall0 = message.timestamp, time.monotonic()
                if clock_pub is not None:
                    publish_clock(t0)
                    next_tick = wall0 + clock_period
            target = wall0 + max(0, message.timestamp - t0) / args.rate * 1e-9
            while True:
                now = time.monotonic()
                if clock_pub is not None and now >= next_tick:
                    publish_clock(t0 + (now - wall0) * args.rate * 1e9)
                    next_tick += clock_period * max(1, int((now - next_tick) / clock_period) + 1)
                if now >= target:
                    break
                time.sleep(min(target, next_tick) - now if clock_pub is not None else target - now)
            publishers[message.topic].publish(message.data)
            count += 1
        for pub in publishers.values():  # reliable subscribers get the tail before the publishers go away
            pub.wait_for_all_acked(Duration(seconds=2.0))
        print(f"played {count} messages on {len(topics)} topic(s)", file=sys.stderr)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    return 0


def _wait_for_subscribers(node, topics, timeout: float) -> None:
    if not topics:
        return
    names = [node.resolve_topic_name(t) for t in topics]
    by_name = {p.topic_name: p for p in node.publishers}
    missing = [t for t in names if t not in by_name]
    if missing:
        raise ConfigError("--wait-for", None, f"{', '.join(missing)} is not played from this bag")
    deadline = time.monotonic() + timeout
    waiting = names
    while time.monotonic() < deadline:
        waiting = [t for t in names if by_name[t].get_subscription_count() < 1]
        if not waiting:
            return
        time.sleep(0.05)
    print(f"beacon play: warning: no subscriber on {', '.join(waiting)} after {timeout:g} s; playing anyway",
          file=sys.stderr)
