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
``beacon compare --floorplan F --layouts L1 L2 ... --methods M1 M2 ...``: layouts x localizers side by side.

Every cell (layout, method) is a ``beacon evaluate`` Monte Carlo run on the same test locations and the same seed:
RMSE, worst-case RMSE, failure rates, 95 % ellipse coverage, beacon count and batched latency per estimate. Prints a
Markdown table (or ``--json``); ``--out DIR`` writes a report folder with the table, the error CDF of every cell,
a picture per layout and an RMSE heat map per cell. A method that cannot run on a layout (e.g. ``lse`` on an
interference profile, ``net`` without a trained model) leaves its cell empty with the reason; Ctrl-C stops after
the running cell's current chunk and reports the cells done.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from beacon_localizer.base import build_estimator, estimator_names
from beacon_localizer.evaluation import (DEFAULT_LOCATIONS, DEFAULT_SAMPLES, Evaluation, check_method_options,
                                         estimator_options, evaluate)
from beacon_localizer.metrics import DEFAULT_THRESHOLDS
from beacon_sim.errors import ConfigError
from beacon_sim.scene import Scene, load_scene

from .common import (ProgressBar, add_localizer_options, add_monte_carlo_arguments, add_propagation_argument,
                     add_receiver_z_argument, interrupts, localizer_options, positive_float, print_json)


def register(subparsers) -> None:
    methods = estimator_names()
    p = subparsers.add_parser("compare", help="side-by-side accuracy of several layouts x localizers",
                              description=__doc__.strip(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--floorplan", required=True, metavar="F", help="floor plan shared by the layouts")
    p.add_argument("--scale", type=positive_float, default=None,
                   help="multiplier for NBP text map coordinates (default: the layouts', else 0.001)")
    p.add_argument("--layouts", required=True, nargs="+", metavar="L", help="layout files (or shipped names)")
    p.add_argument("--methods", required=True, nargs="+", choices=methods, metavar="M",
                   help=f"localizers ({', '.join(methods)})")
    add_propagation_argument(p, None, "each layout's reference")
    add_receiver_z_argument(p)
    add_monte_carlo_arguments(p, DEFAULT_LOCATIONS, DEFAULT_SAMPLES, list(DEFAULT_THRESHOLDS))
    p.add_argument("--out", default=None, metavar="DIR", help="report folder (JSON, Markdown, PNGs)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_localizer_options(p, model_path=False)  # net takes each layout's own model
    p.set_defaults(func=handle)


@dataclass
class Cell:
    layout: str
    method: str
    result: Evaluation | None = None
    error: str | None = None

    def to_dict(self) -> dict:
        if self.result is None:
            return {"layout": self.layout, "method": self.method, "error": self.error}
        return {"layout": self.layout, **self.result.to_dict()}


def layout_names(values: list[str]) -> list[str]:
    """Short unique names: the file stem, with ``-2``, ``-3`` ... for repeats."""
    names: list[str] = []
    for value in values:
        stem = Path(value).stem if Path(value).suffix in (".yaml", ".yml") else Path(value).name
        name, k = stem, 2
        while name in names:
            name, k = f"{stem}-{k}", k + 1
        names.append(name)
    return names


@dataclass
class CellProgress:
    """One cell's progress as a share of the whole comparison: cell k of n at fraction f shows (k + f) / n."""

    bar: ProgressBar
    index: int
    total: int
    name: str

    def __call__(self, fraction: float, message: str = "", **values) -> None:
        self.bar((self.index + fraction) / self.total, f"{self.name} {message}", **values)

    def cancelled(self) -> bool:
        return self.bar.cancelled()


def compare(scenes: dict[str, Scene], methods: list[str], *, locations: int, samples: int, seed: int,
            thresholds, options: dict, progress_for=None) -> tuple[list[Cell], bool]:
    """Evaluate every (layout, method) cell; returns (cells in layout-major order, complete)."""
    cells = []
    for name, scene in scenes.items():
        for method in methods:
            cell = Cell(name, method)
            cells.append(cell)
            try:
                estimator = build_estimator(method, scene, **estimator_options(method, **options))
            except ConfigError as exc:
                cell.error = str(exc)
                continue
            progress = progress_for(name, method) if progress_for else None
            cell.result = evaluate(scene, estimator, locations, samples, seed, thresholds, progress=progress)
            if not cell.result.complete:
                return cells, False
    return cells, True


def results_summary(args, scenes: dict[str, Scene], cells: list[Cell], complete: bool) -> dict:
    first = next(iter(scenes.values()))
    return {"floorplan": first.plan.name, "units": first.plan.units, "locations": args.locations,
            "samples": args.samples, "seed": args.seed, "thresholds": list(args.thresholds),
            "methods": list(dict.fromkeys(args.methods)), "complete": complete,
            "layouts": {name: {"path": value, "beacons": s.layout.count, "channels": s.layout.channels,
                               "propagation": s.profile.name}
                        for (name, s), value in zip(scenes.items(), args.layouts)},
            "cells": [c.to_dict() for c in cells]}


def markdown(summary: dict, *, figures: dict | None = None) -> str:
    from beacon_localizer.report import figure_markdown, markdown_table

    thresholds = summary["thresholds"]
    header = ["layout", "method", "beacons", "RMSE", "worst RMSE", *[f"> {t:g}" for t in thresholds], "cov95",
              "ms/estimate"]
    rows, notes = [], []
    for c in summary["cells"]:
        if "error" in c:
            rows.append([c["layout"], c["method"], summary["layouts"][c["layout"]]["beacons"], None, None,
                         *[None] * len(thresholds), None, None])
            notes.append(f"- {c['layout']} / {c['method']}: {c['error']}")
            continue
        rows.append([c["layout"], c["method"], c["beacons"], c["rmse"], c["worst_rmse"],
                     *[c["failure_rate"][f"{t:g}"] for t in thresholds], c["coverage95"], c["latency_ms"]])
    layouts = list(summary["layouts"])
    methods = summary["methods"]
    by_cell = {(c["layout"], c["method"]): c.get("rmse") for c in summary["cells"]}
    matrix = [[name, *[by_cell.get((name, m)) for m in methods]] for name in layouts]
    lines = [f"# Layouts x localizers on {summary['floorplan']}", "",
             f"{summary['locations']} test locations x {summary['samples']} readings, seed {summary['seed']}; "
             f"errors in {summary['units']}; failure rate = fraction of errors above the threshold.", "",
             markdown_table(header, rows), ""]
    if not summary["complete"]:
        lines += ["Stopped early: the last cell covers fewer locations, later cells are missing.", ""]
    if notes:
        lines += ["Cells that could not run:", "", *notes, ""]
    lines += ["## RMSE", "", markdown_table(["layout", *methods], matrix), ""]
    for name, caption in (figures or {}).items():
        lines += [figure_markdown(name, caption), ""]
    return "\n".join(lines)


def report_figures(scenes: dict[str, Scene], cells: list[Cell], thresholds) -> dict[str, tuple[str, object]]:
    """Name -> (caption, figure factory): error CDF of all cells, each layout, each cell's heat map."""
    from beacon_localizer import plots

    plan = next(iter(scenes.values())).plan
    done = [c for c in cells if c.result is not None and c.result.count]
    out: dict[str, tuple[str, object]] = {}
    errors = {f"{c.layout} / {c.method}": c.result.errors.reshape(-1) for c in done}
    if errors:
        out["error_cdf"] = ("error CDF per layout and method",
                            lambda: plots.cdf_figure(errors, units=plan.units, thresholds=thresholds))
    for name, scene in scenes.items():
        out[f"layout_{name}"] = (f"layout {name}",
                                 lambda scene=scene, name=name: plots.layout_figure(scene.plan, scene.layout,
                                                                                    title=name))
    for c in done:
        scene = scenes[c.layout]
        out[f"heatmap_{c.layout}_{c.method}"] = (
            f"RMSE per location, {c.layout} / {c.method}",
            lambda c=c, scene=scene: plots.heatmap_figure(
                scene.plan, c.result.locations, c.result.location_rmse, scene.layout,
                title=f"{c.layout} / {c.method}: RMSE {c.result.rmse:.3g} {scene.plan.units}"))
    return out


def handle(args: argparse.Namespace) -> int:
    if args.out:
        from beacon_localizer.report import check_report_target
        check_report_target(args.out)
    methods = list(dict.fromkeys(args.methods))
    options = localizer_options(args)
    check_method_options(methods, options)
    scenes: dict[str, Scene] = {}
    for name, value in zip(layout_names(args.layouts), args.layouts):
        scenes[name] = load_scene(args.floorplan, args.propagation, value, scale=args.scale,
                                  receiver_z=args.receiver_z)
    bar = ProgressBar("compare", enabled=not args.quiet)
    total = len(scenes) * len(methods)
    started: list[str] = []

    def progress_for(layout: str, method: str) -> CellProgress:
        started.append(f"{layout}/{method}")
        return CellProgress(bar, len(started) - 1, total, started[-1])

    with bar, interrupts(bar):
        cells, complete = compare(scenes, methods, locations=args.locations, samples=args.samples, seed=args.seed,
                                  thresholds=args.thresholds, options=options, progress_for=progress_for)
    if not any(c.result is not None and c.result.count for c in cells):
        reasons = "; ".join(f"{c.layout}/{c.method}: {c.error}" for c in cells if c.error)
        raise ConfigError("compare", None, f"no cell could be evaluated ({reasons or 'stopped before the first'})")
    summary = results_summary(args, scenes, cells, complete)
    for c in cells:
        if c.error:
            print(f"beacon compare: {c.layout} / {c.method} skipped: {c.error}", file=sys.stderr)
    if args.out:
        from beacon_localizer.report import write_report
        figures = report_figures(scenes, cells, args.thresholds)
        write_report(args.out, summary, {name: make for name, (_, make) in figures.items()},
                     markdown(summary, figures={name: caption for name, (caption, _) in figures.items()}))
    if args.json:
        print_json(summary)
    else:
        print(markdown(summary))
        if args.out:
            print(f"report: {args.out}")
    return 0
