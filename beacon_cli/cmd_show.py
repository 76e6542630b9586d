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
``beacon show FILE``: a PNG of a floor plan or a layout, optionally with an error heat map and the SBL face map.

FILE is a floor plan (YAML, NBP text map or shipped name) or a layout (YAML). A floor plan is drawn with the layout
given by ``--layout`` if any; a layout with the floor plan it refers to (or ``--floorplan``). ``--heatmap`` adds a
panel with the RMSE per test location of ``--method`` (Monte Carlo as in ``beacon evaluate``, on fewer locations by
default), ``--faces`` a panel with the face map (the regions sharing one RSS ranking, what ``sbl`` matches against).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from beacon_localizer.base import build_estimator, estimator_names
from beacon_localizer.evaluation import estimator_options, evaluate
from beacon_localizer.sbl import SequenceEstimator
from beacon_localizer import plots
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import read_yaml
from beacon_sim.layout import FORMAT as LAYOUT_FORMAT
from beacon_sim.resources import find_input
from beacon_sim.scene import Scene, find_floorplan, load_scene

from .common import (ProgressBar, add_localizer_options, add_propagation_argument, interrupts, localizer_options,
                     positive_float, positive_int)

HEATMAP_LOCATIONS = 400
HEATMAP_SAMPLES = 10


def register(subparsers) -> None:
    methods = estimator_names()
    p = subparsers.add_parser("show", help="draw a floor plan / layout (+ error heat map, + face map) as a PNG",
                              description=__doc__.strip(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="floor plan or layout (file or shipped name)")
    p.add_argument("--layout", default=None, metavar="L", help="layout to draw on the floor plan FILE")
    p.add_argument("--floorplan", default=None, metavar="F",
                   help="floor plan for the layout FILE (default: the layout's reference)")
    p.add_argument("--scale", type=positive_float, default=None,
                   help="multiplier for NBP text map coordinates (default: the layout's, else 0.001)")
    add_propagation_argument(p, None, "the layout's reference")
    p.add_argument("--heatmap", action="store_true", help="add the RMSE-per-location map of --method")
    p.add_argument("--method", choices=methods, default=None, metavar="M",
                   help=f"localizer of the heat map ({', '.join(methods)})")
    p.add_argument("--locations", type=positive_int, default=HEATMAP_LOCATIONS, metavar="N",
                   help="heat map test locations (default %(default)s)")
    p.add_argument("--samples", type=positive_int, default=HEATMAP_SAMPLES, metavar="S",
                   help="noisy readings per location (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, metavar="X", help="seed of locations and noise (default 0)")
    p.add_argument("--faces", action="store_true", help="add the SBL face map")
    p.add_argument("--resolution", type=positive_float, default=None, metavar="R",
                   help="face-map cell size (default sbl's: 1/200 of the longer side, at most 0.5 m on metre plans)")
    p.add_argument("--out", default=None, metavar="PNG", help="output picture (default: FILE's name + .png here)")
    p.add_argument("--dpi", type=positive_int, default=plots.DEFAULT_DPI, help="pixels per inch (default %(default)s)")
    p.add_argument("--size", type=positive_float, nargs=2, default=list(plots.PANEL_SIZE), metavar=("W", "H"),
                   help="inches per panel (default %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_localizer_options(p)  # of the heat map's --method
    p.set_defaults(func=handle)


def is_layout_file(path: Path) -> bool:
    if path.suffix.lower() not in (".yaml", ".yml"):
        return False
    data = read_yaml(path)
    return isinstance(data, dict) and (data.get("format") == LAYOUT_FORMAT or "beacons" in data)


def load_inputs(args: argparse.Namespace) -> tuple[Path, Scene | None, object]:
    """(FILE's path, the scene when there is a layout, the floor plan)."""
    path = find_input(args.file)
    if is_layout_file(path):
        if args.layout:
            raise ConfigError("--layout", None, f"{args.file} is a layout already")
        scene = load_scene(args.floorplan, args.propagation, path, scale=args.scale)
        return path, scene, scene.plan
    if args.floorplan:
        raise ConfigError("--floorplan", None, f"{args.file} is a floor plan already (use --layout for a layout)")
    if args.layout:
        scene = load_scene(str(path), args.propagation, args.layout, scale=args.scale)
        return path, scene, scene.plan
    return path, None, find_floorplan(path, scale=args.scale)


def handle(args: argparse.Namespace) -> int:
    path, scene, plan = load_inputs(args)
    if (args.heatmap or args.faces) and scene is None:
        raise ConfigError("--heatmap" if args.heatmap else "--faces", None,
                          "needs a layout (give a layout FILE or --layout)")
    if args.heatmap and not args.method:
        raise ConfigError("--heatmap", None, "needs --method (the localizer whose errors are mapped)")
    if args.method and not args.heatmap:
        raise ConfigError("--method", None, "only used with --heatmap")
    out = Path(args.out) if args.out else Path(f"{path.stem}.png")
    if out.is_dir():
        raise ConfigError("--out", None, f"{out} is a folder (give a .png file name)")
    layout = scene.layout if scene is not None else None
    panels = [name for name, wanted in (("heatmap", args.heatmap), ("faces", args.faces)) if wanted] or ["layout"]
    size = tuple(args.size)
    fig, axes = plots.new_figure(len(panels), size=size, dpi=args.dpi)
    for panel, ax in zip(panels, axes):
        if panel == "heatmap":
            result = _heatmap_errors(scene, args)
            plots.draw_error_heatmap(ax, plan, result.locations, result.location_rmse)
            ax.set_title(f"{args.method}: RMSE {result.rmse:.3g} {plan.units} "
                         f"({len(result.locations)} locations x {result.samples})")
        elif panel == "faces":
            # sbl's own map: its default cell, and on a large floor the faces of the beacons that can be heard
            face_map = SequenceEstimator(scene, resolution=args.resolution, calibration_samples=0,
                                         locality=args.locality or "auto").face_map
            plots.draw_face_map(ax, face_map, seed=args.seed)
            ax.set_title(f"{face_map.face_count} faces, mean area {face_map.mean_area:.3g} {plan.units}^2")
        plots.draw_floorplan(ax, plan)
        if layout is not None:
            plots.draw_beacons(ax, layout, legend=ax is axes[-1], labels=layout.count <= 40 and panel == "layout")
        if panel == "layout":
            ax.set_title(plots.layout_title(plan, layout))
    if len(panels) > 1 or panel != "layout":
        fig.suptitle(plots.layout_title(plan, layout))
    plots.save_png(fig, out)
    print(out)
    return 0


def _heatmap_errors(scene: Scene, args: argparse.Namespace):
    options = estimator_options(args.method, strict=True, **localizer_options(args))
    estimator = build_estimator(args.method, scene, **options)
    with ProgressBar(f"show {args.method}", enabled=not args.quiet) as bar, interrupts(bar):
        result = evaluate(scene, estimator, args.locations, args.samples, args.seed, progress=bar)
    if not result.count:
        raise ConfigError("show", None, "stopped before the first batch: no errors to map")
    return result
