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
The reference text format for layouts on a candidate grid: one beacon per line, ``ix iy channel``.

This is how the handcrafted layouts of Schaff et al. are kept as data (``nbp_layouts/handcrafted_{a,b}.txt``)::

    # comment lines and blank lines are ignored
    0 0 0
    1 0 0

``ix``, ``iy`` index the floor plan's candidate grid (``candidate_grid = (nx, ny)``; the site of cell (ix, iy) is
``linspace(0, W, nx+2)[1:-1][ix], linspace(0, H, ny+2)[1:-1][iy]``, see :func:`beacon_sim.floorplan.interior_grid`);
``channel`` is 0-based. A *cell array* below is an int array (K, 3) of such rows.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import read_text
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout

FLOORPLAN_HASH_CHARS = 16  # layouts record this prefix of FloorPlan.content_hash
_SITE_TOLERANCE = 1e-6  # relative to the floor's larger side: a beacon "is on" a site within this distance


def floorplan_hash(plan: FloorPlan) -> str:
    """Return the ``floorplan_hash`` a layout records for ``plan``."""
    return plan.content_hash[:FLOORPLAN_HASH_CHARS]


def parse_nbp_layout(text: str, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse ``ix iy channel`` lines: (cells (K, 3) int, line numbers (K,)). Bad lines raise ConfigError(file, line)."""
    cells, lines = [], []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        body = raw.split("#", 1)[0].strip()
        if not body:
            continue
        parts = body.split()
        if len(parts) != 3:
            raise ConfigError(source, f"line {lineno}", f"expected 3 integers 'ix iy channel', got {body!r}")
        try:
            values = [int(p) for p in parts]
        except ValueError:
            raise ConfigError(source, f"line {lineno}",
                              f"expected 3 integers 'ix iy channel', got {body!r}") from None
        if min(values) < 0:
            raise ConfigError(source, f"line {lineno}", f"indices and channel must be >= 0, got {body!r}")
        cells.append(values)
        lines.append(lineno)
    if not cells:
        raise ConfigError(source, None, "no beacons (expected lines 'ix iy channel')")
    return np.array(cells, dtype=int).reshape(-1, 3), np.array(lines, dtype=int)


def read_nbp_layout(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """:func:`parse_nbp_layout` of a file."""
    return parse_nbp_layout(read_text(path), str(path))


def site_lookup(plan: FloorPlan, source: str) -> dict[tuple[int, int], int]:
    """(ix, iy) -> row of ``plan.candidates``, for plans whose candidates come from a grid."""
    if plan.candidate_grid is None or plan.candidate_index is None:
        raise ConfigError(source, "floorplan",
                          f"floor plan {plan.name!r} has no candidate grid (needs candidates: {{grid: [nx, ny]}} "
                          "or {spacing: s}, or an NBP map)")
    return {(int(ix), int(iy)): k for k, (ix, iy) in enumerate(plan.candidate_index)}


def layout_from_cells(plan: FloorPlan, cells: np.ndarray, channels: int, *, source: str,
                      lines: np.ndarray | None = None, skip_missing: bool = False,
                      tx_power_db: float = 0.0, **layout_fields) -> Layout:
    """
    Beacons at the candidate sites named by ``cells`` (K, 3) = (ix, iy, channel).

    A cell outside the grid, a channel >= ``channels`` or a repeated cell raises ConfigError naming ``source`` and the
    line (``lines[k]``, else the row). A cell whose site was removed by an obstacle raises too, unless
    ``skip_missing`` (the handcrafted patterns skip such cells). ``layout_fields`` go to :class:`Layout`.
    """
    sites = site_lookup(plan, source)
    nx, ny = plan.candidate_grid
    where = (lambda k: f"line {lines[k]}") if lines is not None else (lambda k: f"row {k}")
    keep, seen = [], {}
    for k, (ix, iy, ch) in enumerate(np.asarray(cells, dtype=int).reshape(-1, 3)):
        if ix >= nx or iy >= ny:
            raise ConfigError(source, where(k), f"cell ({ix}, {iy}) is outside the {nx} x {ny} candidate grid "
                                                f"of {plan.name}")
        if ch >= channels:
            raise ConfigError(source, where(k), f"channel {ch} is not below the channel count {channels}")
        if (ix, iy) in seen:
            raise ConfigError(source, where(k), f"cell ({ix}, {iy}) is repeated (first at {where(seen[ix, iy])})")
        seen[ix, iy] = k
        if (ix, iy) not in sites:
            if skip_missing:
                continue
            raise ConfigError(source, where(k), f"cell ({ix}, {iy}) is not a candidate site of {plan.name} "
                                                "(removed by an obstacle)")
        keep.append((sites[ix, iy], ch))
    rows = np.array(keep, dtype=int).reshape(-1, 2)
    return Layout(positions=plan.candidates[rows[:, 0]], channel=rows[:, 1],
                  tx_power_db=np.full(len(rows), float(tx_power_db)), channels=channels,
                  **{"origin": plan.origin, **layout_fields})


def cells_from_layout(plan: FloorPlan, layout: Layout) -> np.ndarray:
    """Inverse of :func:`layout_from_cells`: (N, 3) (ix, iy, channel); every beacon must sit on a grid site."""
    source = layout.source or "layout"
    site_lookup(plan, source)
    if layout.count == 0:
        return np.zeros((0, 3), dtype=int)
    gap = np.linalg.norm(layout.positions[:, None, :] - plan.candidates[None, :, :], axis=-1)
    nearest = gap.argmin(axis=1)
    off = gap[np.arange(layout.count), nearest] > _SITE_TOLERANCE * max(plan.width, plan.height)
    if off.any():
        i = int(np.flatnonzero(off)[0])
        x, y = layout.positions[i]
        raise ConfigError(source, f"beacons[{i}]", f"({x:g}, {y:g}) is not on a candidate site of {plan.name}")
    return np.concatenate([plan.candidate_index[nearest], layout.channel[:, None]], axis=1).astype(int)


def format_nbp_layout(cells: np.ndarray, header: str = "") -> str:
    """``ix iy channel`` text (with ``header`` as ``#`` comment lines)."""
    out = [f"# {line}" for line in header.splitlines()]
    out += [f"{ix} {iy} {ch}" for ix, iy, ch in np.asarray(cells, dtype=int).reshape(-1, 3)]
    return "\n".join(out) + "\n"
