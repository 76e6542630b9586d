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

"""The ``beacon`` CLI: info, plan, import-layout, bad input handling, progress and Ctrl-C."""
from __future__ import annotations

import argparse
import io
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from beacon_cli import cmd_plan
from beacon_cli.common import ProgressBar, interrupts, locate
from beacon_cli.main import main
from beacon_planner import base
from beacon_planner.nbp_text import cells_from_layout, read_nbp_layout
from beacon_sim.layout import Layout, load_layout
from beacon_sim.scene import load_scene

BEACON = Path(sys.executable).parent / "beacon"


def run_beacon(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run the installed console script, as a user runs it."""
    return subprocess.run([str(BEACON), *map(str, args)], capture_output=True, text=True, timeout=120, cwd=cwd)


def run_main(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], lines[0]


def cell_set(cells) -> set:
    return {tuple(int(v) for v in row) for row in cells}


# ---- info --------------------------------------------------------------------------------------------------------
def test_info_on_an_nbp_map_via_the_console_script(nbp_maps):
    proc = run_beacon("info", nbp_maps / "map1.txt", "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert (info["walls"], info["candidates"], info["width"], info["height"]) == (89, 625, 1.0, 0.7)
    assert info["type"] == "floorplan"


def test_info_accepts_shipped_names(capsys):
    code, out, _ = run_main(capsys, "info", "office", "--json")
    info = json.loads(out)
    assert code == 0 and info["type"] == "floorplan" and info["width"] == 30 and len(info["regions"]) == 12
    code, out, _ = run_main(capsys, "info", "nbp_paper", "--json")
    info = json.loads(out)
    assert info["type"] == "propagation" and info["channels"] == 8 and info["p0"] == pytest.approx(6.25e-4)
    code, out, _ = run_main(capsys, "info", "office")
    assert code == 0 and "walls       22" in out and "grid 16 x 10" in out


def test_info_on_a_layout_gives_beacons_per_channel(tmp_path, capsys):
    path = tmp_path / "layout.yaml"
    Layout(positions=np.array([[1.0, 1.0], [5.0, 5.0], [9.0, 3.0], [20.0, 15.0]]), channel=np.array([0, 2, 2, 5]),
           tx_power_db=np.zeros(4), channels=8, floorplan="office", propagation="nbp_paper").save(path)
    code, out, _ = run_main(capsys, "info", path, "--json")
    info = json.loads(out)
    assert code == 0 and info["type"] == "layout"
    assert info["beacons"] == 4 and info["channels"] == [1, 0, 2, 0, 0, 1, 0, 0]
    assert info["checked_against"] == ["floorplan", "propagation"]
    code, out, _ = run_main(capsys, "info", path)
    assert "4 on 8 channels: ch0=1 ch1=0 ch2=2" in out


def test_info_on_a_text_layout_counts_channels(nbp_layouts, capsys):
    code, out, _ = run_main(capsys, "info", nbp_layouts / "handcrafted_b.txt", "--json")
    info = json.loads(out)
    cells, _ = read_nbp_layout(nbp_layouts / "handcrafted_b.txt")
    assert info["type"] == "nbp_layout" and info["beacons"] == 180
    assert info["channels"] == np.bincount(cells[:, 2]).tolist()


# ---- bad input -----------------------------------------------------------------------------------------------------
BAD_PLANS = {
    "missing_extent.yaml": ("walls: []\ncandidates: {grid: [4, 4]}\n", "extent"),
    "wall_outside.yaml": ("extent: {width: 10, height: 5}\nwalls: [[0, 0, 12, 0]]\ncandidates: {grid: [4, 4]}\n",
                          "walls[0]"),
    "nan_width.yaml": ("extent: {width: .nan, height: 5}\ncandidates: {grid: [4, 4]}\n", "extent.width"),
    "wrong_type.yaml": ("extent: {width: ten, height: 5}\ncandidates: {grid: [4, 4]}\n", "extent.width"),
}


def test_bad_floor_plan_via_the_console_script(tmp_path):
    (tmp_path / "wall_outside.yaml").write_text(BAD_PLANS["wall_outside.yaml"][0])
    proc = run_beacon("plan", "--method", "grid", "--floorplan", tmp_path / "wall_outside.yaml", "--beacons", "4",
                      "--out", tmp_path / "out")
    assert_one_line_error(proc.returncode, proc.stderr, "wall_outside.yaml", "walls[0]", "outside the extent")
    assert not (tmp_path / "out" / "layout.yaml").exists()


@pytest.mark.parametrize("name", sorted(BAD_PLANS))
def test_bad_floor_plans_name_file_and_field(name, tmp_path, capsys):
    text, field = BAD_PLANS[name]
    (tmp_path / name).write_text(text)
    code, _, err = run_main(capsys, "info", tmp_path / name)
    assert_one_line_error(code, err, name, field)


@pytest.mark.parametrize("text, field", [
    ("channels: 8\nbeacons: [{x: 1, y: 2, channel: one}]\n", "beacons[0].channel"),
    ("channels: 8\nbeacons: [{x: .nan, y: 2}]\n", "beacons[0].x"),
    ("channels: 8\n", "beacons"),
    ("floorplan: office\nchannels: 8\nbeacons: [{x: 31, y: 2}]\n", "beacons[0]"),
    ("floorplan: no_such_plan\nchannels: 8\nbeacons: [{x: 1, y: 2}]\n", "floorplan"),
    ("floorplan: office\npropagation: nbp_paper\nchannels: 4\nbeacons: [{x: 1, y: 2}]\n", "channels"),
])
def test_bad_layouts_name_file_and_field(text, field, tmp_path, capsys):
    (tmp_path / "bad_layout.yaml").write_text(text)
    code, _, err = run_main(capsys, "info", tmp_path / "bad_layout.yaml")
    assert_one_line_error(code, err, "bad_layout.yaml", field)


@pytest.mark.parametrize("text, field", [
    ("model: interference\nbeta: 1.5\n", "beta"),
    ("model: interference\nchannels: 2.5\n", "channels"),
    ("model: teleport\n", "model"),
    ("model: interference\nnoise_var: .nan\n", "noise_var"),
])
def test_bad_profiles_name_file_and_field(text, field, tmp_path, capsys):
    (tmp_path / "bad_profile.yaml").write_text(text)
    code, _, err = run_main(capsys, "info", tmp_path / "bad_profile.yaml")
    assert_one_line_error(code, err, "bad_profile.yaml", field)
    code, _, err = run_main(capsys, "plan", "--method", "grid", "--floorplan", "office", "--beacons", 4,
                            "--propagation", tmp_path / "bad_profile.yaml", "--out", tmp_path / "out")
    assert_one_line_error(code, err, "bad_profile.yaml", field)


def test_unknown_files_and_names_are_one_line_errors(tmp_path, capsys):
    code, _, err = run_main(capsys, "info", "no_such_thing")
    assert_one_line_error(code, err, "no_such_thing")
    (tmp_path / "what.yaml").write_text("colour: blue\n")
    code, _, err = run_main(capsys, "info", tmp_path / "what.yaml")
    assert_one_line_error(code, err, "what.yaml", "cannot tell")
    (tmp_path / "broken.yaml").write_text("extent: {width: 3\n")
    code, _, err = run_main(capsys, "info", tmp_path / "broken.yaml")
    assert_one_line_error(code, err, "broken.yaml", "invalid YAML")


# ---- plan --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method, reference", [("grid-a", "handcrafted_a"), ("grid-b", "handcrafted_b")])
def test_plan_handcrafted_reproduces_the_reference(method, reference, nbp_maps, nbp_layouts, tmp_path, capsys):
    code, out, _ = run_main(capsys, "plan", "--method", method, "--floorplan", nbp_maps / "map1.txt",
                            "--out", tmp_path, "--json", "--quiet")
    assert code == 0
    report = json.loads(out)
    scene = load_scene(layout=report["layout"])  # the layout's own references resolve
    expected, _ = read_nbp_layout(nbp_layouts / f"{reference}.txt")
    assert cell_set(cells_from_layout(scene.plan, scene.layout)) == cell_set(expected)
    assert scene.layout.floorplan == str((nbp_maps / "map1.txt").resolve())
    assert scene.layout.propagation == "nbp_paper"
    assert report["channels"] == np.bincount(expected[:, 2]).tolist()


def test_plan_grid_on_office_via_the_console_script(tmp_path):
    proc = run_beacon("plan", "--method", "grid", "--floorplan", "office", "--beacons", "24", "--channels", "8",
                      "--out", tmp_path / "run", "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    layout = load_layout(report["layout"])
    assert layout.count == 24 and layout.floorplan == "office" and report["channels"] == [3] * 8
    assert layout.metadata["planner"] == "grid"
    assert "100%" in proc.stderr  # the progress bar finished


def test_plan_floorplan_reference_is_relative_inside_the_output_folder(tmp_path, capsys):
    out = tmp_path / "run"
    (out / "maps").mkdir(parents=True)
    (out / "maps" / "room.yaml").write_text("extent: {width: 8, height: 6}\ncandidates: {grid: [6, 4]}\n")
    code, _, _ = run_main(capsys, "plan", "--method", "grid-b", "--floorplan", out / "maps" / "room.yaml",
                          "--out", out, "--quiet")
    assert code == 0
    layout = load_layout(out / "layout.yaml")
    assert layout.floorplan == "maps/room.yaml"
    assert load_scene(layout=out / "layout.yaml").plan.width == 8


def test_plan_with_an_nbp_scale_records_it(nbp_maps, tmp_path, capsys):
    code, _, _ = run_main(capsys, "plan", "--method", "grid", "--floorplan", nbp_maps / "map2.txt", "--scale", 1,
                          "--beacons", 16, "--out", tmp_path, "--quiet")
    assert code == 0
    layout = load_layout(tmp_path / "layout.yaml")
    assert layout.metadata["floorplan_scale"] == 1 and layout.positions.max() > 100
    code, out, _ = run_main(capsys, "info", tmp_path / "layout.yaml", "--json")
    assert code == 0 and json.loads(out)["checked_against"] == ["floorplan", "propagation"]


def test_plan_rejects_another_methods_flag_and_bad_numbers(tmp_path, capsys):
    code, _, err = run_main(capsys, "plan", "--method", "grid-a", "--floorplan", "office", "--snap", "free",
                            "--out", tmp_path)
    assert_one_line_error(code, err, "--snap", "applies to --method grid")
    code, _, err = run_main(capsys, "plan", "--method", "grid", "--floorplan", "office", "--out", tmp_path)
    assert_one_line_error(code, err, "--beacons")
    code, _, err = run_main(capsys, "plan", "--method", "grid-a", "--floorplan", "office", "--channels", 4,
                            "--out", tmp_path)
    assert_one_line_error(code, err, "--channels", "profile nbp_metric has 8")
    with pytest.raises(SystemExit) as exit_:
        main(["plan", "--method", "grid", "--floorplan", "office", "--beacons", "0", "--out", str(tmp_path)])
    assert exit_.value.code == 2
    assert "positive integer" in capsys.readouterr().err


def test_method_flags_keep_their_own_defaults_when_shared():
    from dataclasses import dataclass

    from beacon_planner.options import option, options_from

    @dataclass(frozen=True)
    class Fast:
        steps: int = option(10, "steps", minimum=1)

    @dataclass(frozen=True)
    class Slow:
        steps: int = option(1000, "steps", minimum=100)
        deep: bool = option(False, "go deep")

    parser = argparse.ArgumentParser()
    table = cmd_plan.add_method_options(parser, {"fast": Fast, "slow": Slow})
    assert cmd_plan.method_options(parser.parse_args([]), "fast", table) == {}
    assert options_from(Fast).steps == 10 and options_from(Slow).steps == 1000  # each its own default
    given = parser.parse_args(["--steps", "5"])
    assert cmd_plan.method_options(given, "fast", table) == {"steps": 5}
    assert options_from(Fast, {"steps": 5}).steps == 5
    with pytest.raises(Exception, match="--steps: must be >= 100, got 5"):  # and its own checks
        options_from(Slow, cmd_plan.method_options(given, "slow", table))
    with pytest.raises(Exception, match="--deep: applies to --method slow, not fast"):
        cmd_plan.method_options(parser.parse_args(["--deep"]), "fast", table)
    assert "(default 10)" in parser.format_help()  # help from the declaration, with its default


# ---- import-layout -------------------------------------------------------------------------------------------------
def test_import_layout_round_trip(nbp_maps, nbp_layouts, tmp_path, capsys):
    out = tmp_path / "imported" / "layout.yaml"
    code, text, _ = run_main(capsys, "import-layout", nbp_layouts / "handcrafted_b.txt",
                             "--floorplan", nbp_maps / "map3.txt", "--out", out, "--json")
    assert code == 0
    assert json.loads(text)["beacons"] == 180
    scene = load_scene(layout=out)
    expected, _ = read_nbp_layout(nbp_layouts / "handcrafted_b.txt")
    assert cell_set(cells_from_layout(scene.plan, scene.layout)) == cell_set(expected)
    assert scene.plan.name == "map3" and scene.layout.channels == 8
    # the grid-b planner on the same map writes the same beacons
    code, _, _ = run_main(capsys, "plan", "--method", "grid-b", "--floorplan", nbp_maps / "map3.txt",
                          "--out", tmp_path / "planned", "--quiet")
    planned = load_layout(tmp_path / "planned" / "layout.yaml")
    order = lambda lay: np.lexsort((lay.channel, lay.positions[:, 1], lay.positions[:, 0]))  # noqa: E731
    np.testing.assert_allclose(planned.positions[order(planned)], scene.layout.positions[order(scene.layout)])


def test_import_layout_bad_lines_name_file_and_line(nbp_maps, tmp_path, capsys):
    cases = {"short.txt": ("# header\n0 0 0\n1 2\n", "line 3"),
             "offgrid.txt": ("0 0 0\n30 1 1\n", "line 2"),
             "channel.txt": ("0 0 9\n", "line 1")}
    for name, (text, where) in cases.items():
        (tmp_path / name).write_text(text)
        code, _, err = run_main(capsys, "import-layout", tmp_path / name, "--floorplan", nbp_maps / "map1.txt",
                                "--out", tmp_path / "x.yaml")
        assert_one_line_error(code, err, name, where)
    proc = run_beacon("import-layout", tmp_path / "short.txt", "--floorplan", nbp_maps / "map1.txt",
                      "--out", tmp_path / "x.yaml")
    assert_one_line_error(proc.returncode, proc.stderr, "short.txt", "line 3", "expected 3 integers")
    assert not (tmp_path / "x.yaml").exists()


# ---- references, progress, Ctrl-C --------------------------------------------------------------------------------
def test_located_references(tmp_path, nbp_maps):
    assert locate("office", "floorplan").reference(tmp_path) == "office"
    inside = tmp_path / "sub" / "p.yaml"
    inside.parent.mkdir()
    inside.write_text("x")
    assert locate(inside, "floorplan").reference(tmp_path) == "sub/p.yaml"
    assert locate(nbp_maps / "map1.txt", "floorplan").reference(tmp_path) == str((nbp_maps / "map1.txt").resolve())


def test_progress_bar_renders_eta_and_fields():
    now = [100.0]
    stream = io.StringIO()
    bar = ProgressBar("plan joint", stream=stream, clock=lambda: now[0], tty=False, line_interval=5.0)
    now[0] = 110.0
    bar(0.25, "training", loss=0.123456, step=40)
    assert bar.eta() == pytest.approx(30.0)
    line = stream.getvalue().strip()
    assert line.startswith("plan joint [######------------------]  25% 0:10 eta 0:30 training")
    assert line.endswith("loss=0.1235 step=40")
    now[0] = 111.0
    bar(0.3)  # within line_interval: not printed again
    assert len(stream.getvalue().splitlines()) == 1
    bar(1.0, "done")  # the end is always shown
    assert stream.getvalue().splitlines()[-1].startswith("plan joint [" + "#" * 24 + "] 100% 0:11 done")


def test_first_ctrl_c_cancels_second_raises():
    bar = ProgressBar("job", stream=io.StringIO(), tty=False)
    # What was there before comes back: Python's default handler, or SIG_IGN where pytest runs as a background job.
    before = signal.getsignal(signal.SIGINT)
    with interrupts(bar):
        os.kill(os.getpid(), signal.SIGINT)
        assert bar.cancelled()
        # The handler only queues its note (a write from a handler may land inside the stream's own write, where a
        # second one raises "reentrant call"); the next update writes it.
        assert bar.stream.getvalue() == ""
        bar(0.5)
        assert "Ctrl-C again" in bar.stream.getvalue()
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
    assert "Ctrl-C again" in bar.stream.getvalue()


def _interrupting_planner(times: int):
    def plan(request, progress):
        for _ in range(times):
            os.kill(os.getpid(), signal.SIGINT)
        assert progress.cancelled()
        return base.PlanResult(Layout(positions=np.array([[1.0, 1.0]]), channel=np.array([0]),
                                      tx_power_db=np.zeros(1), channels=8, floorplan=request.floorplan_ref,
                                      propagation=request.propagation_ref))
    return base.PlannerSpec("interrupted", plan, "test planner")


@pytest.mark.parametrize("times, code", [(1, 0), (2, 130)])
def test_ctrl_c_during_plan(times, code, monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(base.PLANNERS, "interrupted", _interrupting_planner(times))
    result, out, err = run_main(capsys, "plan", "--method", "interrupted", "--floorplan", "office",
                                "--out", tmp_path, "--json", "--quiet")
    assert result == code and "Traceback" not in err
    if code == 0:
        assert json.loads(out)["stopped_early"] is True
        assert load_layout(tmp_path / "layout.yaml").count == 1
    else:
        assert "interrupted" in err and not (tmp_path / "layout.yaml").exists()
