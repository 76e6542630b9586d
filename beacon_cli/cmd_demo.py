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

"""``beacon demo``: the main job — plan, run the node graph, record, evaluate, report (see beacon_cli.demo)."""
from __future__ import annotations

import signal
from pathlib import Path

from .common import ProgressBar, interrupts, positive_float


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="plan a layout, run the whole node graph, evaluate, write a report",
                              description="Plan a layout for the floor plan (joint planner, cached), run field, "
                                          "localizer and recorder nodes as processes on their own ROS domain, drive "
                                          "the robot, then evaluate the bag and write runs/<timestamp>/.")
    p.add_argument("--floorplan", default="office", help="floor plan: shipped name or file (default office)")
    p.add_argument("--duration", type=positive_float, default=60.0,
                   help="seconds to run once every localizer is publishing (default 60)")
    p.add_argument("--startup-timeout", type=positive_float, default=180.0,
                   help="longest wait for every localizer's first pose before the run starts anyway (default 180)")
    p.add_argument("--skip-plan", action="store_true",
                   help="reuse the cached joint plan, or the shipped demo layout with a quickly trained network")
    p.add_argument("--plan-minutes", type=positive_float, default=3.0, help="joint planner budget (default 3)")
    p.add_argument("--out", default=None, help="report folder (default runs/<timestamp>)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--domain", type=int, default=None, help="ROS_DOMAIN_ID (default: a free-looking one)")
    p.add_argument("--cache", default="runs/.cache", help="plan cache folder (default runs/.cache)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .demo import DemoOptions, run_demo

    # SIGTERM behaves like Ctrl-C: every node is stopped and what was finished is kept.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    opts = DemoOptions(floorplan=args.floorplan, duration=args.duration, skip_plan=args.skip_plan,
                       out=Path(args.out) if args.out else None, plan_minutes=args.plan_minutes, seed=args.seed,
                       domain=args.domain, cache=Path(args.cache),
                       startup_timeout=args.startup_timeout)

    def progress_factory(label):
        bar = ProgressBar(label)
        return _Both(bar, interrupts(bar))

    run_demo(opts, progress_factory)
    return 0


class _Both:
    """Enter a progress bar and its Ctrl-C handler together."""

    def __init__(self, bar, guard):
        self.bar, self.guard = bar, guard

    def __enter__(self):
        self.bar.__enter__()
        self.guard.__enter__()
        return self.bar

    def __exit__(self, *exc):
        try:
            return self.guard.__exit__(*exc)
        finally:
            self.bar.__exit__(*exc)
