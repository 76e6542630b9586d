"""
``beacon plan --method M --floorplan F [--propagation P] [--beacons N] [--channels C] [--seed S] --out DIR``.

The parser is built from the planner registry (:mod:`beacon_planner.base`): the common flags above, then each
method's own flags (``add_arguments``) in a group of their own. A flag only has to be given for the method that owns
it; giving another method's flag is an error. Two methods may declare the same flag (same destination); each keeps
its own default.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from beacon_planner.base import PlanRequest, check_channel_count, failure_report, load_planners, run_planner
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import check_output_dir
from beacon_sim.scene import with_receiver_z

from .common import (ProgressBar, add_floorplan_arguments, add_propagation_argument, add_receiver_z_argument,
                     format_fields, interrupts, load_plan_arg, load_profile_arg, positive_int, print_json)


@dataclass
class MethodOption:
    dest: str
    flag: str
    default: object
    required: bool


@dataclass
class MethodOptions:
    """The flags each method declared: method -> options; flag owners for the 'wrong method' message."""

    by_method: dict[str, list[MethodOption]] = field(default_factory=dict)
    owners: dict[str, list[str]] = field(default_factory=dict)  # dest -> methods
    flags: dict[str, str] = field(default_factory=dict)  # option string -> dest


class _MethodArguments:
    """
    What a method's ``add_arguments`` sees: ``add_argument`` like a parser, recording the method's defaults.

    Each flag is added to the real parser once with ``default=SUPPRESS``, so after parsing an attribute exists only if
    the user gave the flag; the method's own default is filled in by :func:`method_options`.
    """

    def __init__(self, method: str, group: argparse._ArgumentGroup, table: MethodOptions):
        self.method = method
        self.group = group
        self.table = table

    def add_argument(self, *names: str, **kwargs):
        probe = argparse.ArgumentParser(add_help=False).add_argument(*names, **kwargs)  # dest and default, as argparse
        if not probe.option_strings:
            raise TypeError(f"planner {self.method!r}: method arguments must be --flags, got {names}")
        known = [self.table.flags[s] for s in probe.option_strings if s in self.table.flags]
        if known and any(d != probe.dest for d in known):
            raise TypeError(f"planner {self.method!r}: {names} clashes with another method's flag")
        if not known:
            real = dict(kwargs, default=argparse.SUPPRESS)
            real.pop("required", None)
            if probe.required:
                real["help"] = f"{kwargs.get('help', '')} (required for --method {self.method})".strip()
            self.group.add_argument(*names, **real)
            self.table.flags.update({s: probe.dest for s in probe.option_strings})
        self.table.by_method.setdefault(self.method, []).append(
            MethodOption(probe.dest, probe.option_strings[-1], probe.default, probe.required))
        self.table.owners.setdefault(probe.dest, []).append(self.method)
        return probe

    def add_argument_group(self, *args, **kwargs) -> "_MethodArguments":
        return self  # one group per method is enough

    def __getattr__(self, name):
        return getattr(self.group, name)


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
    table = MethodOptions()
    for name in methods:
        spec = planners[name]
        if spec.add_arguments is not None:
            group = parser.add_argument_group(f"--method {name}")
            spec.add_arguments(_MethodArguments(name, group, table))
    parser.set_defaults(func=handle, method_table=table)


def method_options(args: argparse.Namespace, method: str, table: MethodOptions) -> dict:
    """The options of ``method``: given flags, else the method's defaults. Other methods' flags raise ConfigError."""
    own = {o.dest: o for o in table.by_method.get(method, [])}
    for dest in vars(args):
        if dest in table.owners and dest not in own:
            flag = next(s for s, d in table.flags.items() if d == dest)
            raise ConfigError(flag, None, f"applies to --method {', '.join(table.owners[dest])}, not {method}")
    options = {}
    for dest, opt in own.items():
        if hasattr(args, dest):
            options[dest] = getattr(args, dest)
        elif opt.required:
            raise ConfigError(opt.flag, None, f"required for --method {method}")
        else:
            options[dest] = opt.default
    return options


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
