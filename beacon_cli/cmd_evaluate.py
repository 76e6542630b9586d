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
``beacon evaluate --layout L --method M``: Monte Carlo accuracy of a localizer on the layout's own model.

N test locations uniform over the free space (``--locations``, default 2000) x S noisy readings each (``--samples``,
default 20), estimated in batches. Reports Schaff et al.'s metrics: RMSE over all samples, worst-case RMSE
(sqrt of the mean over locations of the largest squared error of its samples), failure rates (fraction of samples
with an error above each threshold, in floor units: metres, or NBP map units), the beacon count and the batched
latency per estimate; also the median, p95, max error and the 95 % ellipse coverage of the reported covariances.

Readings as real receivers deliver them, besides: ``--missing P`` (each entry of each reading lost with probability
P) gives the same figures again for such readings; ``--dead K`` runs every set of K dead beacons (or, when there
are more than ``--dead-sets``, a seeded sample of that many) and reports the mean and the worst RMSE over the sets
(with ``--missing``, readings lose entries there too). The localizer is not told which beacons died, unless
``--told``: then it is rebuilt for each set on the layout without them, as ``localizer_node`` is when a layout
without the dead beacons is published (methods built from the layout: bayes, knn, sbl, lse).
Ctrl-C stops at the next chunk and reports the locations done (a second Ctrl-C aborts).
"""
from __future__ import annotations

import argparse
import math

from beacon_localizer.base import build_estimator, estimator_names
from beacon_localizer.evaluation import (DEFAULT_LOCATIONS, DEFAULT_SAMPLES, estimator_options, evaluate,
                                         evaluate_failures)
from beacon_localizer.metrics import DEFAULT_THRESHOLDS
from beacon_localizer.report import check_report_target, write_evaluation_report
from beacon_sim.errors import ConfigError
from beacon_sim.scene import load_scene

from .common import (ProgressBar, add_localizer_options, add_monte_carlo_arguments, add_propagation_argument,
                     add_receiver_z_argument, format_value, interrupts, localizer_options, positive_float, positive_int,
                     print_json, probability)


def register(subparsers) -> None:
    methods = estimator_names()
    p = subparsers.add_parser("evaluate", help="Monte Carlo accuracy and latency of a localizer for a layout",
                              description=__doc__.strip(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layout", required=True, metavar="L", help="layout file (or shipped name)")
    p.add_argument("--method", required=True, choices=methods, metavar="M", help=f"localizer ({', '.join(methods)})")
    p.add_argument("--floorplan", default=None, metavar="F", help="floor plan (default: the layout's reference)")
    p.add_argument("--scale", type=positive_float, default=None,
                   help="multiplier for NBP text map coordinates (default: the layout's, else 0.001)")
    add_propagation_argument(p, None, "the layout's reference")
    add_receiver_z_argument(p)
    add_monte_carlo_arguments(p, DEFAULT_LOCATIONS, DEFAULT_SAMPLES, list(DEFAULT_THRESHOLDS))
    p.add_argument("--missing", type=probability, default=None, metavar="P",
                   help="also evaluate readings whose entries are each lost with probability P")
    p.add_argument("--dead", type=positive_int, default=None, metavar="K",
                   help="also evaluate with K dead beacons: every set of K (or --dead-sets of them), mean and worst")
    p.add_argument("--dead-sets", type=positive_int, default=64, metavar="N",
                   help="at most this many sets of dead beacons (a seeded sample beyond; default %(default)s)")
    p.add_argument("--told", action="store_true",
                   help="with --dead: the localizer is told, rebuilt on the layout without the dead beacons")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="also write a report folder: report.json, report.md, layout / heat map / CDF pictures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_localizer_options(p)
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    if args.out:
        check_report_target(args.out)  # before the run, not after it
    if args.told and args.dead is None:
        raise ConfigError("--told", None, "needs --dead K (the beacons the localizer is told are dead)")
    if args.told and args.method == "net":
        raise ConfigError("--told", None, "a net is trained for its layout and cannot be rebuilt without it: "
                                          "use bayes, knn, sbl or lse")
    scene = load_scene(args.floorplan, args.propagation, args.layout, scale=args.scale, receiver_z=args.receiver_z)
    options = estimator_options(args.method, strict=True, **localizer_options(args))
    estimator = build_estimator(args.method, scene, **options)
    if args.missing is not None and args.missing >= 1.0:
        raise ConfigError("--missing", None, "must be below 1 (a reading keeps at least one entry)")
    # Before the intact run, not after it: missing entries, or dead log-distance beacons, make readings partial.
    partial_flag = "--missing" if args.missing else "--dead" if args.dead and scene.profile.kind == "log_distance" \
        else None
    if partial_flag and not estimator.accepts_partial:
        raise ConfigError(partial_flag, None,
                          f"{args.method} cannot take partial readings (its model was trained on full readings only)")
    if args.dead is not None and args.dead >= scene.layout.count:
        raise ConfigError("--dead", None, f"must leave a beacon: the layout has {scene.layout.count}")
    rebuild = (lambda survivors: build_estimator(args.method, survivors, **options)) if args.told else None
    with ProgressBar(f"evaluate {args.method}", enabled=not args.quiet) as bar, interrupts(bar):
        result = evaluate(scene, estimator, args.locations, args.samples, args.seed, args.thresholds, progress=bar)
        partial = failures = None
        if args.missing and not bar.cancelled():
            partial = evaluate(scene, estimator, result.locations, args.samples, args.seed, args.thresholds,
                               progress=bar, missing=args.missing)
        if args.dead and not bar.cancelled():
            failures = evaluate_failures(scene, estimator, args.dead, result.locations, args.samples, args.seed,
                                         args.thresholds, max_sets=args.dead_sets, missing=args.missing or 0.0,
                                         progress=bar, rebuild=rebuild)
    if not result.count:
        raise ConfigError("evaluate", None, "stopped before the first batch: nothing to report")
    report = result.to_dict()
    if partial is not None:
        report["missing"] = {"probability": args.missing, **partial.to_dict()}
    if failures is not None:
        report["failures"] = failures.to_dict()
    if args.out:
        write_evaluation_report(args.out, scene, result)
    if args.json:
        print_json(report)
        return 0
    note = "" if result.complete else f" (stopped early: {len(result.locations)} of {args.locations} locations)"
    print(f"{args.method} on {scene.plan.name} / {scene.profile.name}: {result.beacons} beacons, "
          f"{len(result.locations)} locations x {result.samples} samples{note}")
    rows = [("rmse", report["rmse"]), ("worst_rmse", report["worst_rmse"]), ("median", report["median"]),
            ("p95", report["p95"]), ("max", report["max"]),
            *((f"failure > {t}", v) for t, v in report["failure_rate"].items()),
            ("coverage95", report["coverage95"]), ("latency_ms", report["latency_ms"])]
    if partial is not None:
        rows += [(f"rmse, {args.missing:g} missing", partial.rmse), (f"worst_rmse, {args.missing:g} missing",
                                                                     partial.worst_rmse),
                 (f"coverage95, {args.missing:g} missing", report["missing"]["coverage95"])]
    if failures is not None:
        label = (f"{args.dead} dead ({len(failures.sets)} sets{', all' if failures.exhaustive else ', sampled'}"
                 f"{', told' if failures.told else ''})")
        rows += [(f"rmse, {label}: mean", failures.mean_rmse), (f"rmse, {label}: worst", failures.worst_rmse)]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"  {name.ljust(width)}  {'-' if value is None or not math.isfinite(value) else format_value(value)}")
    if failures is not None and failures.evaluations:
        print(f"  worst set: {', '.join(failures.worst_set)}")
    return 0
