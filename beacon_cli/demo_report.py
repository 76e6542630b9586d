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

"""The demo's report: bag-eval per localizer, report.json, report.md and pictures in the run folder."""
from __future__ import annotations

import json
from pathlib import Path

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_text, plain_data

METRE_THRESHOLDS = (1.0, 2.0, 5.0)
MAP_THRESHOLDS = (0.1, 0.2, 0.5)


def evaluate_run(bag: Path, truth_topics: dict[str, list[str]], rss_topics: dict[str, str], thresholds):
    """
    Evaluate the localizers recorded in ``bag``.

    Return (reports {pose topic: LocalizerReport}, recordings {truth topic: LocalizationRecording}).
    """
    from beacon_localizer.bagio import open_bag, read_localization
    from beacon_localizer.metrics import evaluate_localizer

    reports, recordings = {}, {}
    with open_bag(bag) as reader:
        for truth, poses in truth_topics.items():
            present = [p for p in poses if reader.find_topic(p) is not None]
            if reader.find_topic(truth) is None or not present:
                continue
            rec = read_localization(reader, truth, rss_topics[truth], present)
            recordings[truth] = rec
            for topic, stamped in rec.poses.items():
                reports[topic] = evaluate_localizer(stamped, rec.truth_stamp, rec.truth_position, rec.rss_stamp,
                                                    rec.rss_received, thresholds)
    return reports, recordings


def write_demo_report(run_dir: Path, truth_topics, rss_topics, inputs: dict, opts, *, elapsed: float,
                      interrupted: bool, exit_codes: dict) -> str:
    from beacon_localizer.metrics import format_table
    from beacon_localizer.plots import demo_figures
    from beacon_sim.layout import load_layout
    from beacon_sim.scene import load_scene

    scene = load_scene(layout=inputs["layout"])
    thresholds = METRE_THRESHOLDS if scene.plan.units == "m" else MAP_THRESHOLDS
    bag = run_dir / "bag"
    try:
        reports, recordings = evaluate_run(bag, truth_topics, rss_topics, thresholds)
    except ConfigError as exc:
        reports, recordings = {}, {}
        print(f"[report] the bag could not be evaluated: {exc}", flush=True)
    summary = {
        "floorplan": scene.plan.name, "duration_s": opts.duration, "elapsed_s": round(elapsed, 1),
        "interrupted": interrupted, "seed": opts.seed, "units": scene.plan.units,
        "layout": {"path": str(inputs["layout"]), "beacons": scene.layout.count, "channels": scene.layout.channels,
                   "planner": scene.layout.metadata.get("planner"),
                   "heldout_rmse": scene.layout.metadata.get("heldout_rmse")},
        "localizers": {topic: plain_data(r.to_dict(), finite=True) for topic, r in reports.items()},
        "exit_codes": exit_codes,
    }
    table = format_table(reports, thresholds) if reports else "(no poses recorded)"
    layouts = {"/ld/ground_truth": load_layout(inputs["ld_layout"])} if "ld_layout" in inputs else {}
    figures = demo_figures(run_dir, scene, recordings, reports, layouts)
    md = [f"# beacon demo — {scene.plan.name}", "",
          f"{opts.duration:g} s of robot motion, seed {opts.seed}; layout: {scene.layout.count} beacons on "
          f"{scene.layout.channels} channels ({summary['layout']['planner']}).", "",
          f"Errors in {scene.plan.units}; failure rates at {', '.join(f'{t:g}' for t in thresholds)}.", "",
          "```", table, "```", ""]
    md += [f"![{name}]({path.name})" for name, path in figures.items()]
    summary["figures"] = {k: v.name for k, v in figures.items()}
    atomic_write_text(run_dir / "report.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    atomic_write_text(run_dir / "report.md", "\n".join(md) + "\n")
    return table
