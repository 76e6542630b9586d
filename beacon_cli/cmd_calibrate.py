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
``beacon calibrate``: fit the log-distance model to a survey.

``beacon calibrate --layout L [--floorplan F] (--survey S | --bag B) --out profile.yaml``: fit the log-distance
model to a survey.

Maximum likelihood in torch (per-beacon reference power, path-loss exponent shared or per beacon, shadowing sigma,
wall loss, receiver floor), then a smooth residual map per beacon (a Gaussian process); see
:mod:`beacon_localizer.calibration`. Writes the profile (``--out``), its radio map beside it (same name, ``.npz``)
and a picture of the residual maps (``--png``, default ``<out>_residuals.png``), and prints the fit per beacon.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from beacon_localizer.calibration import (CalibrationConfig, bag_observations, calibrate,
                                          load_survey_observations, save_calibration)
from beacon_sim.errors import ConfigError
from beacon_sim.scene import load_scene

from .common import add_propagation_argument, load_layout_arg, non_negative_float, positive_float, print_json


def register(subparsers) -> None:
    parser = subparsers.add_parser("calibrate", help="fit the log-distance model and residual maps to a survey",
                                   description=__doc__.strip().split("\n\n")[0])
    parser.add_argument("--layout", required=True, metavar="LAYOUT",
                        help="the installed beacons (ids as in the survey)")
    parser.add_argument("--floorplan", default=None, metavar="F",
                        help="floor plan YAML or Nav2 map YAML (default: the layout's)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--survey", metavar="S", help="fingerprints at known points: a histogram survey "
                        "(beacon_localization/survey_histogram) or a survey file with measured rss rows")
    source.add_argument("--bag", metavar="B", help="a recording with RSS and ground_truth poses")
    add_propagation_argument(parser, default="log_distance")
    parser.add_argument("--per-beacon-eta", action="store_true", help="one path-loss exponent per beacon")
    parser.add_argument("--no-residual-maps", action="store_true", help="fit the parametric model only")
    parser.add_argument("--map-step", type=positive_float, default=0.25, metavar="M",
                        help="residual map cell size (floor units, default 0.25)")
    parser.add_argument("--receiver-z", type=non_negative_float, default=None, metavar="Z",
                        help="receiver height (default: the median surveyed height, else the profile's)")
    parser.add_argument("--out", required=True, metavar="PROFILE", help="profile YAML to write (+ .npz radio map)")
    parser.add_argument("--png", default=None, metavar="FILE", help="residual map picture (default <out>_residuals.png;"
                        " 'none' for no picture)")
    parser.add_argument("--json", action="store_true", help="print the fit as one JSON object")
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise ConfigError("--out", None, f"give a profile file name ending in .yaml, got {out}")
    if out.is_dir():
        raise ConfigError("--out", None, f"{out} is a folder; give the profile file name")
    layout, _ = load_layout_arg(args.layout)
    scene = load_scene(args.floorplan, args.propagation, layout,
                       sources=("--floorplan", "--propagation", "--layout"))
    layout = scene.layout  # in the plan's frame, as the survey points below
    start = time.perf_counter()
    observations = (load_survey_observations(args.survey, layout, scene.plan) if args.survey
                    else bag_observations(args.bag, layout, scene.plan))
    config = CalibrationConfig(per_beacon_eta=args.per_beacon_eta, residual_maps=not args.no_residual_maps,
                               map_step=args.map_step, receiver_z=args.receiver_z)
    calibration = calibrate(scene.plan, layout, scene.profile, observations, config)
    paths = save_calibration(calibration, out)
    png = None
    if calibration.radio_map is not None and config.residual_maps and (args.png or "").lower() != "none":
        from beacon_localizer.plots import residual_maps_figure, save_png
        png = Path(args.png) if args.png else out.with_name(f"{out.stem}_residuals.png")
        rms = [(b.rms_before_db, b.rms_after_db) for b in calibration.beacons]
        save_png(residual_maps_figure(scene.plan, layout, calibration.radio_map, observations.points, rms), png)
    seconds = time.perf_counter() - start
    summary = {**calibration.summary(), **paths, "png": str(png) if png else None, "seconds": seconds}
    if args.json:
        print_json(summary)
        return 0
    print(f"calibrated {layout.count} beacons on {len(observations.points)} surveyed points "
          f"({calibration.observations} observations) in {seconds:.1f} s")
    print(f"  eta {summary['eta']:.3f}   P_d0 {summary['p_d0_db']:.2f} dB   wall {summary['wall_loss_db']:.2f} dB   "
          f"sigma {summary['sigma_db']:.2f} dB (parametric fit alone {summary['sigma_parametric_db']:.2f})   "
          f"floor {summary['sensitivity_db']:.1f} dBm   receiver_z {summary['receiver_z']:.2f}")
    if calibration.gp:
        gp = calibration.gp
        print(f"  residual GP: signal {gp['signal_db']:.2f} dB (RMS over beacons), length {gp['length']:.2f}, "
              f"noise {gp['noise_db']:.2f} dB")
    print(f"  {'beacon':20s} {'points':>6s} {'ref dB':>8s} {'eta':>6s} {'RMS before':>11s} {'after (LOO)':>12s}")
    for b in calibration.beacons:
        print(f"  {b.id:20s} {b.points:6d} {b.reference_db:8.2f} {b.eta:6.3f} {b.rms_before_db:11.2f} "
              f"{b.rms_after_db:12.2f}")
    print(f"  all {'':23s} {'':6s} {'':8s} {summary['rms_before_db']:11.2f} {summary['rms_after_db']:12.2f} dB")
    print(f"wrote {paths['profile']}" + (f", {paths['radio_map']}" if paths["radio_map"] else "")
          + (f", {png}" if png else ""))
    return 0
