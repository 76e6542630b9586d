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
Tests of the report folders, the Markdown helpers, ``beacon compare`` and ``beacon show``.

Report folders (whole or nothing, replacing only earlier reports), the Markdown helpers, ``beacon compare`` and
``beacon show``.
"""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from beacon_cli.main import main
from beacon_localizer import plots
from beacon_localizer.base import build_estimator
from beacon_localizer.evaluation import evaluate
from beacon_localizer.report import markdown_table, write_report
from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout
from beacon_sim.scene import load_scene

from localizer_toys import single_torch_thread  # noqa: F401  (autouse: one torch thread)


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def small_figure():
    fig, (ax,) = plots.new_figure(size=(2, 1), dpi=50)
    ax.plot([0, 1], [0, 1])
    return fig


def test_write_report_folder_contents(tmp_path):
    summary = {"rmse": np.float64(1.5), "bad": float("nan"), "per": np.arange(3), "path": tmp_path}
    out = write_report(tmp_path / "rep", summary, {"line": small_figure, "again": small_figure()}, "# Title")
    assert sorted(p.name for p in out.iterdir()) == ["again.png", "line.png", "report.json", "report.md"]
    assert json.loads((out / "report.json").read_text()) == {"rmse": 1.5, "bad": None, "per": [0, 1, 2],
                                                             "path": str(tmp_path)}
    assert (out / "report.md").read_text() == "# Title\n"
    assert png_size(out / "line.png") == (100, 50)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_failed_report_leaves_nothing_and_keeps_the_previous_one(tmp_path):
    def broken():
        raise RuntimeError("figure failed")

    with pytest.raises(RuntimeError):
        write_report(tmp_path / "rep", {"a": 1}, {"fine": small_figure, "broken": broken}, "text")
    assert list(tmp_path.iterdir()) == []
    write_report(tmp_path / "rep", {"a": 1}, {"fine": small_figure}, "first")
    with pytest.raises(RuntimeError):
        write_report(tmp_path / "rep", {"a": 2}, {"broken": broken}, "second")
    assert json.loads((tmp_path / "rep" / "report.json").read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]
    write_report(tmp_path / "rep", {"a": 3}, {}, "third")  # a report replaces an earlier report whole
    assert sorted(p.name for p in (tmp_path / "rep").iterdir()) == ["report.json", "report.md"]
    assert (tmp_path / "rep" / "report.md").read_text() == "third\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_never_overwrites_what_is_not_a_report(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "keep.txt").write_text("mine")
    (tmp_path / "file").write_text("x")
    for target in ("data", "file"):
        with pytest.raises(ConfigError, match="--out"):
            write_report(tmp_path / target, {}, {}, "")
    assert (tmp_path / "data" / "keep.txt").read_text() == "mine"
    (tmp_path / "empty").mkdir()
    write_report(tmp_path / "empty", {}, {}, "ok")
    assert (tmp_path / "empty" / "report.md").exists()


def test_markdown_table():
    table = markdown_table(["name", "rmse", "n"], [["a|b", 1.23456, 3], ["c", float("nan"), None]])
    assert table.splitlines() == ["| name | rmse | n |", "|:---|---:|---:|", "| a\\|b | 1.235 | 3 |",
                                  "| c | - | - |"]


# ---- beacon compare --------------------------------------------------------------------------------------------------
@pytest.fixture
def toy_layouts(tmp_path):
    """Two layouts of the 40 m square under a 2 dB log-distance profile: 4 corner beacons and a 3 x 3 grid."""
    profile = tmp_path / "p.yaml"
    profile.write_text("name: p\nmodel: log_distance\np_d0_db: 37.0\nd0: 1.0\neta: 2.0\nsigma_db: 2.0\n")
    paths = []
    for name, coords in (("corners", [5.0, 35.0]), ("grid", [5.0, 20.0, 35.0])):
        xy = np.array([[x, y] for x in coords for y in coords])
        path = tmp_path / f"{name}.yaml"
        Layout(xy, np.zeros(len(xy), int), np.zeros(len(xy)), 1, floorplan="square40",
               propagation=str(profile)).save(path)
        paths.append(path)
    return paths


COMPARE = ["--floorplan", "square40", "--methods", "sbl", "bayes", "net", "--locations", "30", "--samples", "4",
           "--grid-step", "2", "--seed", "5", "--quiet"]


def test_compare_fills_every_cell_and_matches_evaluate(tmp_path, capsys, toy_layouts):
    out = tmp_path / "cmp"
    assert main(["compare", "--layouts", *map(str, toy_layouts), *COMPARE, "--json", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    cells = {(c["layout"], c["method"]): c for c in summary["cells"]}
    assert set(cells) == {(lay, m) for lay in ("corners", "grid") for m in ("sbl", "bayes", "net")}
    for lay in ("corners", "grid"):
        assert "model" in cells[(lay, "net")]["error"]  # no trained network for these layouts
        assert f"{lay} / net skipped" in captured.err
    scene = load_scene("square40", None, toy_layouts[1])
    for method, options in (("sbl", {"resolution": 2.0}), ("bayes", {"grid_step": 2.0})):
        direct = evaluate(scene, build_estimator(method, scene, **options), 30, 4, 5)
        cell = cells[("grid", method)]
        assert cell["rmse"] == pytest.approx(direct.rmse) and cell["worst_rmse"] == pytest.approx(direct.worst_rmse)
        assert cell["worst_rmse"] >= cell["rmse"] and cell["beacons"] == 9
        assert set(cell["failure_rate"]) == {"0.1", "0.2", "0.5"}
    assert cells[("corners", "bayes")]["beacons"] == 4
    assert cells[("grid", "bayes")]["rmse"] < cells[("corners", "bayes")]["rmse"]  # more beacons, smaller errors

    assert json.loads((out / "report.json").read_text()) == summary
    md = (out / "report.md").read_text()
    for lay in ("corners", "grid"):
        for method in ("sbl", "bayes", "net"):
            assert f"| {lay} | {method} |" in md
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["report.json", "report.md", "error_cdf.png", "layout_corners.png", "layout_grid.png",
                            *[f"heatmap_{lay}_{m}.png" for lay in ("corners", "grid") for m in ("sbl", "bayes")]])
    assert all(f"({n})" in md for n in names if n.endswith(".png"))


def test_compare_table_and_bad_input(tmp_path, capsys, toy_layouts):
    assert main(["compare", "--floorplan", "square40", "--layouts", str(toy_layouts[0]), str(toy_layouts[0]),
                 "--methods", "sbl", "--locations", "10", "--samples", "2", "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "| corners | sbl | 4 |" in table and "| corners-2 | sbl | 4 |" in table

    def error(*argv) -> str:
        assert main(["compare", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err
        return err

    assert "not found" in error("--floorplan", "square40", "--layouts", str(tmp_path / "nope.yaml"),
                                "--methods", "sbl")
    assert "--k" in error("--floorplan", "square40", "--layouts", str(toy_layouts[0]), "--methods", "sbl",
                          "--k", "3")
    assert "no cell" in error("--floorplan", "square40", "--layouts", str(toy_layouts[0]), "--methods", "net",
                              "--quiet")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("x")
    assert "not a report" in error("--floorplan", "square40", "--layouts", str(toy_layouts[0]), "--methods", "sbl",
                                   "--out", str(tmp_path / "notes"))


# ---- beacon show -----------------------------------------------------------------------------------------------------
def test_show_renders_panels(tmp_path, capsys, toy_layouts):
    plain = tmp_path / "plain.png"
    assert main(["show", "square40", "--out", str(plain), "--dpi", "40", "--size", "5", "4"]) == 0
    assert png_size(plain) == (200, 160)
    both = tmp_path / "both.png"
    assert main(["show", str(toy_layouts[1]), "--heatmap", "--method", "sbl", "--faces", "--locations", "20",
                 "--samples", "2", "--grid-step", "2", "--resolution", "1", "--out", str(both), "--dpi", "40",
                 "--size", "5", "4", "--quiet"]) == 0
    assert png_size(both) == (400, 160)  # two panels side by side
    on_plan = tmp_path / "on_plan.png"
    assert main(["show", "square40", "--layout", str(toy_layouts[0]), "--faces", "--out", str(on_plan),
                 "--dpi", "30"]) == 0
    assert on_plan.stat().st_size > 1000
    capsys.readouterr()
    for argv, needle in ((["square40", "--faces"], "needs a layout"),
                         ([str(toy_layouts[0]), "--heatmap"], "needs --method"),
                         ([str(toy_layouts[0]), "--layout", str(toy_layouts[1])], "is a layout already"),
                         ([str(tmp_path / "missing.yaml")], "not a file")):
        assert main(["show", *argv, "--out", str(tmp_path / "x.png")]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x.png").exists()


# ---- beacon evaluate --out ------------------------------------------------------------------------------------------
def test_evaluate_out_writes_the_same_numbers_as_json(tmp_path, capsys, toy_layouts):
    argv = ["evaluate", "--layout", str(toy_layouts[1]), "--method", "bayes", "--grid-step", "2", "--locations", "25",
            "--samples", "3", "--seed", "2", "--quiet", "--json"]
    assert main([*argv, "--out", str(tmp_path / "ev")]) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((tmp_path / "ev" / "report.json").read_text())
    assert {k: saved[k] for k in printed} == printed and saved["floorplan"] == "square40"
    assert sorted(p.name for p in (tmp_path / "ev").iterdir()) == ["error_cdf.png", "heatmap.png", "layout.png",
                                                                   "report.json", "report.md"]
    assert f"| RMSE | {printed['rmse']:.4g} |" in (tmp_path / "ev" / "report.md").read_text()
    (tmp_path / "taken").write_text("a file")
    assert main([*argv, "--out", str(tmp_path / "taken")]) == 2
    assert "not a folder" in capsys.readouterr().err
