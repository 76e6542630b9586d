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
``beacon plan --method M --floorplan F [--propagation P] [--beacons N] [--channels C] [--seed S] --out DIR``.

The parser is built from the planner registry (:mod:`beacon_planner.base`): the common flags above, then each
method's own options (:mod:`beacon_planner.options`) as flags in a group of their own. A flag only has to be given for
the method that owns it; giving another method's flag is an error. Two methods may declare the same option (same
type); each keeps its own default and checks.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from beacon_planner.base import PlanRequest, check_channel_count, failure_report, load_planners, run_planner
from beacon_planner.options import add_arguments as add_option_arguments
from beacon_planner.options import flag, option_names
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import check_output_dir
from beacon_sim.scene import with_receiver_z

from .common import (ProgressBar, add_floorplan_arguments, add_propagation_argument, add_receiver_z_argument,
                     format_fields, interrupts, load_plan_arg, load_profile_arg, positive_int, print_json)


@dataclass
class MethodOptions:
    """The options each method declared: method -> names; option -> methods, for the 'wrong method' message."""

    by_method: dict[str, list[str]] = field(default_factory=dict)
    owners: dict[str, list[str]] = field(default_factory=dict)


def register(subparsers) -> None:
    planners = load_planners()
    methods = sorted(planners)
    parser = subparsers.add_parser(
        "plan", help="place beacons with a planning method and write DIR/layout.yaml",
        description="Place beacons on a floor plan with one of the planning methods and write DIR/layout.yaml. "
                    "Methods: " + "; ".join(f"{m}: {planners[m].help}" for m in methods))
    parser.add_argument("--method", required=True, choices=methods, metavar="M",
                        help=f"planning method ({', '.join(methods)})")
    add_floorplan_arguments(parser)
    defaults = ", ".join(f"{m} {planners[m].default_propagation}" for m in methods)
    add_propagation_argument(parser, None,
                             f"the method's: {defaults}; nbp_paper becomes nbp_metric on floors in metres")
    add_receiver_z_argument(parser)
    parser.add_argument("--beacons", type=positive_int, default=None, metavar="N",
                        help="beacon budget (methods with a fixed pattern take it from the pattern)")
    parser.add_argument("--channels", type=positive_int, default=None, metavar="C",
                        help="channel count (default: the profile's)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (layout.yaml and artifacts)")
    parser.add_argument("--failures", type=positive_int, default=None, metavar="K",
                        help="then report how the layout localizes with K beacons dead (every set of K, or 64 of "
                             "them), with the method's own localizer; recorded in the layout's metadata")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    table = add_method_options(parser, {name: planners[name].options for name in methods})
    parser.set_defaults(func=handle, method_table=table)


def add_method_options(parser: argparse.ArgumentParser, options: dict[str, type | None]) -> MethodOptions:
    """
    Add each method's option flags in a group of its own.

    ``options`` maps method -> options dataclass; a flag two methods share is added once.
    """
    table = MethodOptions()
    for name, cls in options.items():
        if cls is not None:
            add_option_arguments(cls, parser.add_argument_group(f"--method {name}"), skip=set(table.owners))
            table.by_method[name] = option_names(cls)
            for option in table.by_method[name]:
                table.owners.setdefault(option, []).append(name)
    return table


def method_options(args: argparse.Namespace, method: str, table: MethodOptions) -> dict:
    """
    Return the options of ``method`` the user gave.

    The method checks them and fills in its defaults; another method's flags raise ConfigError.
    """
    own = set(table.by_method.get(method, []))
    for dest in vars(args):
        if dest in table.owners and dest not in own:
            raise ConfigError(flag(dest), None, f"applies to --method {', '.join(table.owners[dest])}, not {method}")
    return {dest: getattr(args, dest) for dest in sorted(own) if hasattr(args, dest)}


def handle(args: argparse.Namespace) -> int:
    table: MethodOptions = args.method_table
    options = method_options(args, args.method, table)
    out = check_output_dir(args.out)
    plan, plan_at = load_plan_arg(args.floorplan, args.scale)
    profile, profile_at = load_profile_arg(args.propagation or load_planners()[args.method].propagation_for(plan.units))
    check_channel_count(profile, args.channels)
    if args.receiver_z is not None:
        profile = with_receiver_z(profile, args.receiver_z)
    request = PlanRequest(plan=plan, profile=profile, floorplan_ref=plan_at.reference(out),
                          propagation_ref=profile_at.reference(out), out_dir=out, channels=args.channels,
                          beacons=args.beacons, seed=args.seed, options=options)
    with ProgressBar(f"plan {args.method}", enabled=not args.quiet) as bar, interrupts(bar):
        result = run_planner(args.method, request, bar)
    layout = result.layout
    if args.scale is not None:  # the layout must say how its NBP map was scaled to be read back the same way
        layout = layout.with_metadata(floorplan_scale=args.scale)
        layout.save(out / "layout.yaml")
    if args.failures and not bar.cancelled():
        failures = failure_report(args.method, result, request, args.failures)
        result.summary["failures"] = failures
        layout = layout.with_metadata(failures={k: v for k, v in failures.items() if k != "worst_set"})
        layout.save(out / "layout.yaml")
    report = {"layout": str(result.artifacts["layout"]), "method": args.method, "beacons": layout.count,
              "channels": layout.beacons_per_channel(), "stopped_early": bar.cancelled(),
              "artifacts": {k: str(v) for k, v in result.artifacts.items()}, "summary": result.summary}
    if args.json:
        print_json(report)
    else:
        print(f"wrote {report['layout']}: {layout.count} beacons on {layout.channels} channels "
              f"(per channel {report['channels']})" + (" - stopped early" if bar.cancelled() else ""))
        if result.summary:
            print(f"  {format_fields(result.summary)}")
        for name, path in result.artifacts.items():
            if name != "layout":
                print(f"  {name}: {path}")
    return 0
