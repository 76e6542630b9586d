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
Report folders: ``report.json`` (the numbers), ``report.md`` (a Markdown summary) and one PNG per figure.

A report folder appears whole or not at all: everything is built in a hidden temporary folder next to the target
and renamed into place; an exception on the way (a failing figure, a full disk, Ctrl-C) removes the temporary
folder and leaves any previous report untouched. An existing report folder (one holding ``report.json``) is
replaced: the old one is renamed aside, the new one renamed in, then the old one deleted, so a crash in between
leaves either the old or the new report (plus a hidden ``.<name>.old-*`` folder to remove by hand). A folder that is
not a report (or a file) is never overwritten.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Mapping, Sequence, Union

import numpy as np
from matplotlib.figure import Figure

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import make_staging_dir, plain_data

from .plots import png_bytes

SUMMARY_NAME = "report.json"
MARKDOWN_NAME = "report.md"
FigureSource = Union[Figure, Callable[[], Figure]]
_FIGURE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def check_report_target(out_dir: str | os.PathLike, flag: str = "--out") -> Path:
    """``out_dir`` may be created or replaced: it does not exist, is empty, or is a previous report folder."""
    out = Path(out_dir)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ConfigError(flag, None, f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / SUMMARY_NAME).is_file():
        raise ConfigError(flag, None, f"{out} is a folder that is not a report (no {SUMMARY_NAME}); "
                                      "pick a new or empty folder")
    return out


def write_report(out_dir: str | os.PathLike, summary: Mapping, figures: Mapping[str, FigureSource],
                 markdown: str, *, dpi: int | None = None, flag: str = "--out") -> Path:
    """
    Write ``summary`` (JSON), ``markdown`` and ``figures`` as the folder ``out_dir``, atomically.

    ``figures``: name -> Figure, or a callable making one, rendered as ``<name>.png``. Returns the folder's path.

    Callables are called inside the temporary folder's lifetime, so a figure that raises leaves no folder behind.
    """
    out = check_report_target(out_dir, flag)
    for name in figures:
        if not _FIGURE_NAME.match(name) or name.endswith(".png"):
            raise ValueError(f"bad figure name {name!r} (letters, digits, _ . -; no extension)")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(flag, None, f"cannot create {parent} ({exc.strerror})") from None
    staging = make_staging_dir(parent / out.name)
    try:
        text = json.dumps(plain_data(dict(summary), finite=True), indent=2, allow_nan=False)
        _write(staging / SUMMARY_NAME, text.encode() + b"\n")
        _write(staging / MARKDOWN_NAME, markdown.encode() if markdown.endswith("\n") else (markdown + "\n").encode())
        for name, source in figures.items():
            figure = source() if callable(source) else source
            _write(staging / f"{name}.png", png_bytes(figure, dpi))
        _fsync_dir(staging)
        _swap_into_place(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _swap_into_place(staging: Path, out: Path) -> None:
    if not out.exists():
        os.rename(staging, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    os.rename(out, old / "report")  # a rename within one folder tree: atomic, same file system
    try:
        os.rename(staging, out)
    except BaseException:
        os.rename(old / "report", out)  # put the previous report back
        shutil.rmtree(old, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)


# ---- Markdown helpers ------------------------------------------------------------------------------------------------
def format_number(value, digits: int = 4) -> str:
    """``-`` for missing/NaN, integers as they are, other numbers with ``digits`` significant digits."""
    if value is None:
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "-" if not math.isfinite(value) else f"{float(value):.{digits}g}"
    return str(value)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence], *, digits: int = 4) -> str:
    """Return a GitHub-flavoured Markdown table; text columns left-aligned, numeric columns right-aligned."""
    cells = [[format_number(v, digits) for v in row] for row in rows]
    numeric = [all(isinstance(row[i], (int, float, np.number)) or row[i] is None for row in rows) and bool(rows)
               for i in range(len(header))]

    def esc(text: str) -> str:
        return str(text).replace("|", "\\|")

    lines = ["| " + " | ".join(esc(h) for h in header) + " |",
             "|" + "|".join("---:" if num else ":---" for num in numeric) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in cells]
    return "\n".join(lines)


def figure_markdown(name: str, caption: str) -> str:
    """Return the Markdown that shows figure ``name`` of the same report folder."""
    return f"![{caption}]({name}.png)"


# ---- standard reports ------------------------------------------------------------------------------------------------
def write_evaluation_report(out_dir: str | os.PathLike, scene, result, *, flag: str = "--out") -> Path:
    """
    Write the ``beacon evaluate --out DIR`` report folder of one evaluation on ``scene``.

    The folder of one :class:`~beacon_localizer.evaluation.Evaluation` on ``scene``: its ``to_dict()`` numbers with
    the inputs, a metrics table, and the layout, RMSE heat map and error CDF.
    """
    from . import plots

    check_report_target(out_dir, flag)
    plan, layout = scene.plan, scene.layout
    numbers = result.to_dict()
    summary = {"floorplan": plan.name, "propagation": scene.profile.name, "layout": layout.source or None,
               "units": plan.units, "thresholds": list(result.thresholds), **numbers}
    rows = [["RMSE", numbers["rmse"]], ["worst-case RMSE", numbers["worst_rmse"]], ["median", numbers["median"]],
            ["p95", numbers["p95"]], ["max", numbers["max"]],
            *[[f"failure rate > {t}", v] for t, v in numbers["failure_rate"].items()],
            ["95 % ellipse coverage", numbers["coverage95"]], ["ms per estimate (batched)", numbers["latency_ms"]]]
    note = "" if result.complete else " (stopped early)"
    markdown = "\n".join([
        f"# {result.method} on {plan.name}", "",
        f"{layout.count} beacons on {layout.channels} channels, profile {scene.profile.name}; "
        f"{len(result.locations)} test locations x {result.samples} readings{note}; errors in {plan.units}.", "",
        markdown_table(["metric", "value"], rows), "",
        figure_markdown("layout", "layout"), "", figure_markdown("heatmap", "RMSE per test location"), "",
        figure_markdown("error_cdf", "error CDF")])
    figures = {
        "layout": lambda: plots.layout_figure(plan, layout),
        "heatmap": lambda: plots.heatmap_figure(plan, result.locations, result.location_rmse, layout,
                                                title=f"{result.method}: RMSE {result.rmse:.3g} {plan.units}"),
        "error_cdf": lambda: plots.cdf_figure({result.method: result.errors.reshape(-1)}, units=plan.units,
                                              thresholds=result.thresholds),
    }
    return write_report(out_dir, summary, figures, markdown, flag=flag)
