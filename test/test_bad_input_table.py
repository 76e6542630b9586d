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

"""Bad input that once got a traceback, a hang, a runaway allocation or a silent yes: exit 2 and one line naming it."""
from __future__ import annotations

import pytest

from beacon_sim.fileio import atomic_write_text, dump_yaml

from test_cli import assert_one_line_error, run_main

PLAN = {"name": "p", "extent": {"width": 10, "height": 10}, "candidates": {"grid": [4, 4]}}
LAYOUT = {"format": "beacon_localization/layout", "floorplan": "office", "propagation": "log_distance",
          "channels": 1, "beacons": [{"x": 1, "y": 1}]}


def write(tmp_path, name, data) -> str:
    path = tmp_path / name
    atomic_write_text(path, dump_yaml(data) if not isinstance(data, str) else data)
    return str(path)


CASES = [
    # (file name, content, extra CLI args (FILE = the written file), words the one line must hold)
    ("huge_grid.yaml", {**PLAN, "candidates": {"grid": [1000000000, 1000000000]}}, ["info", "FILE"],
     ["candidates.grid", "budget"]),
    ("tiny_spacing.yaml", {**PLAN, "extent": {"width": 1e300, "height": 1e300}, "candidates": {"spacing": 1e-300}},
     ["info", "FILE"], ["width"]),
    ("small_spacing.yaml", {**PLAN, "candidates": {"spacing": 1e-5}}, ["info", "FILE"], ["candidates.spacing"]),
    ("huge_extent.yaml", {**PLAN, "extent": {"width": 1e308, "height": 10}}, ["info", "FILE"], ["width"]),
    ("empty_layout.yaml", {**LAYOUT, "beacons": []}, ["evaluate", "--layout", "FILE", "--method", "bayes"],
     ["beacons", "no beacons"]),
    ("int_hash.yaml", "format: beacon_localization/layout\nfloorplan: office\nchannels: 1\n"
     "floorplan_hash: 0000000000000000\nbeacons: [{x: 1, y: 1}]\n", ["info", "FILE"], ["floorplan_hash", "quote"]),
    (None, None, ["plan", "--method", "grid", "--floorplan", "office", "--beacons", "1000000000", "--out", "OUT"],
     ["--beacons", "budget"]),
    (None, None, ["plan", "--method", "nope", "--out", "OUT"], ["--method", "invalid choice"]),
    (None, None, ["evaluate", "--locations", "-3"], ["--locations"]),
    (None, None, ["plan", "--method", "joint", "--floorplan", "office", "--checkpoint-seconds", "0", "--out", "OUT"],
     ["--checkpoint-seconds", "must be in [0.1, 86400], got 0"]),
    (None, None, ["plan", "--method", "joint", "--floorplan", "office", "--zones", "0.0001", "--out", "OUT"],
     ["--zones", "zones, more than"]),
    (None, None, ["plan", "--method", "joint", "--floorplan", "office", "--zones", "-5", "--out", "OUT"],
     ["--zones", ">= 0"]),
    (None, None, ["plan", "--method", "joint", "--floorplan", "office", "--zones", "15", "--zone-jobs", "0",
                  "--out", "OUT"], ["--zone-jobs", "must be in [1, 64], got 0"]),
    (None, None, ["plan", "--method", "joint", "--floorplan", "office", "--full-body-from", "1.5", "--out", "OUT"],
     ["--full-body-from", "must be in [0, 1], got 1.5"]),
    (None, None, ["evaluate", "--layout", "office_demo", "--method", "bayes", "--locality", "sometimes"],
     ["--locality", "invalid choice"]),
    (None, None, ["evaluate", "--layout", "office_demo", "--method", "net", "--locality", "true"],
     ["--locality", "bayes, knn, lse, sbl"]),
    (None, None, ["evaluate", "--layout", "office_demo", "--method", "knn", "--locality", "true"],
     ["locality", "not heard"]),  # interference fingerprints have no floor value to leave out
    (None, None, ["evaluate", "--layout", "office_demo", "--method", "sbl", "--grid-step", "0.0005"],
     ["grid_step", "budget"]),  # 60,000 x 40,000 cells: 18 GB of index arrays before the check
    (None, None, ["evaluate", "--layout", "office_demo", "--method", "sbl", "--locality", "true"],
     ["locality", "log_distance"]),  # office_demo is an interference layout
    (None, None, ["plan", "--method", "joint", "--floorplan", "office", "--propagation", "log_distance",
                  "--channels", "4", "--iterations", "10", "--out", "OUT"], ["--channels", "one entry per beacon"]),
]


@pytest.mark.parametrize("name, content, args, words", CASES, ids=[c[0] or c[2][0] + ":" + c[2][2] for c in CASES])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, name, content, args, words):
    path = write(tmp_path, name, content) if name else None
    argv = [path if a == "FILE" else str(tmp_path / "out") if a == "OUT" else a for a in args]
    try:
        code, _, err = run_main(capsys, *argv)
    except SystemExit as exc:  # argparse exits itself
        code, err = exc.code, capsys.readouterr().err
    assert_one_line_error(code, err, *words)


def test_oversized_layouts_are_refused_before_parsing(tmp_path):
    """A 1e5-beacon layout message (5.6 MB) once blocked a localizer for 100 s and grew it to 8 GB."""
    import time

    import pytest as _pytest

    from beacon_sim.errors import ConfigError
    from beacon_sim.layout import MAX_LAYOUT_BEACONS, layout_from_yaml, load_layout

    beacons = "".join(f"- {{x: {i % 30}.5, y: {i % 20}.5}}\n" for i in range(100_000))
    text = f"format: beacon_localization/layout\nchannels: 1\nbeacons:\n{beacons}"
    start = time.perf_counter()
    with _pytest.raises(ConfigError, match="budget"):
        layout_from_yaml(text)
    assert time.perf_counter() - start < 1.0  # refused by size, not after parsing 100k entries
    many = "- {x: 1, y: 1}\n" * (MAX_LAYOUT_BEACONS + 1)
    with _pytest.raises(ConfigError, match="beacons"):
        layout_from_yaml(f"channels: 1\nbeacons:\n{many}")
    path = tmp_path / "big.yaml"
    path.write_text(text)
    with _pytest.raises(ConfigError, match="big.yaml"):
        load_layout(path)


@pytest.mark.parametrize("flag, value, words", [
    ("--input-dropout", "1.5", "must be in [0, 1], got 1.5"),
    ("--search", "2", "must be in [0, 1], got 2"),
    ("--full-body-from", "1.5", "must be in [0, 1], got 1.5"),
    ("--reg", "fixed:x", "is not a number"),
])
def test_reproduce_nbp_checks_planner_flags_before_training(capsys, flag, value, words):
    """The Table I benchmark refuses a bad planner flag at once (it used to fail after the first plan's start)."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "reproduce_nbp.py"
    spec = importlib.util.spec_from_file_location("reproduce_nbp", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    code = module.main(["--minutes", "0.01", flag, value, "--out", "unused"])
    assert_one_line_error(code, capsys.readouterr().err, flag, words)
