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
A measured radio map: per-beacon corrections of the log-distance model, fitted from a survey.

A textbook path-loss model misses a real building by several dB, systematically (furniture, reflections, the
antenna's pattern). ``beacon calibrate`` measures that and stores it here; a log-distance profile that names a radio
map (``radio_map: site.npz``) then predicts, for the beacon with id ``b`` at receiver position v::

    mu_b(v) = P_T,b + offset_b - P_d0 - 10 eta_b log10(max(d, d_min) / d0) - wall_loss_db * walls(b, v) + R_b(v)

with ``offset_b`` the beacon's own reference power (relative to the profile's P_d0), ``eta_b`` its path-loss
exponent (NaN: the profile's) and ``R_b`` its smooth residual map: a grid over the floor, read by bilinear
interpolation (cells beyond the grid read the nearest edge value; the calibration lets R_b fall to 0 away from the
survey). A beacon whose id the map does not know (a beacon added by a planner) gets the profile's plain model.

File (``.npz``, read with ``allow_pickle=False``): ``ids`` (K,) str, ``offset_db`` (K,), ``eta`` (K,),
``origin`` (2,) the plan-frame position of cell (0, 0)'s centre (relative to the floor plan's corner, like its
walls), ``step`` () the cell size, ``residual_db`` (K, NX, NY).
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from .errors import ConfigError
from .fileio import atomic_write_bytes

MAX_CELLS = 50_000_000  # residual values (beacons x cells) a radio map may hold: 400 MB of float64


@dataclass(frozen=True, eq=False)
class RadioMap:
    """Per-beacon corrections (see the module docstring). ``eq=False``: compared by identity (it holds arrays)."""

    ids: tuple[str, ...]
    offset_db: np.ndarray  # (K,)
    eta: np.ndarray  # (K,), NaN: the profile's eta
    origin: np.ndarray  # (2,) floor position of the centre of cell (0, 0)
    step: float
    residual_db: np.ndarray  # (K, NX, NY)
    source: str = ""

    @property
    def count(self) -> int:
        return len(self.ids)

    @cached_property
    def _row(self) -> dict[str, int]:
        """Beacon id -> row of the arrays (built once: every model mean looks beacons up)."""
        return {b: i for i, b in enumerate(self.ids)}

    def columns(self, ids) -> tuple[np.ndarray, np.ndarray]:
        """For beacons ``ids`` (L,): the map's row of each (-1: unknown) and a mask of the known ones."""
        rows = np.array([self._row.get(b, -1) for b in (ids or ())], dtype=np.int64)
        return rows, rows >= 0

    def terms(self, ids, points: torch.Tensor | None, like: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """
        Return the radio map's terms for beacons ``ids`` at receiver ``points`` (P, 2).

        The terms are (offset (L,), eta (L,) or None when every beacon uses the profile's, residual (P, L) or None);
        zeros / NaN for beacons the map does not know. ``like`` gives dtype and device.
        """
        rows, known = self.columns(ids)
        opts = dict(dtype=like.dtype, device=like.device)
        offset = torch.zeros(len(rows), **opts)
        if not known.any():
            return offset, None, None
        offset[torch.as_tensor(np.flatnonzero(known))] = torch.as_tensor(self.offset_db[rows[known]], **opts)
        eta_values = np.full(len(rows), np.nan)
        eta_values[known] = self.eta[rows[known]]
        eta = None if np.isnan(eta_values).all() else torch.as_tensor(eta_values, **opts)
        residual = None
        if points is not None:
            residual = torch.zeros((points.shape[0], len(rows)), **opts)
            residual[:, torch.as_tensor(np.flatnonzero(known))] = self.interpolate(points, rows[known], like)
        return offset, eta, residual

    def interpolate(self, points: torch.Tensor, rows: np.ndarray, like: torch.Tensor) -> torch.Tensor:
        """R_b(v) for map rows ``rows`` (L,) at points (P, 2): bilinear between cell centres, (P, L)."""
        grid = torch.as_tensor(self.residual_db[rows], dtype=like.dtype, device=like.device)  # (L, NX, NY)
        nx, ny = grid.shape[1:]
        pts = points.to(dtype=like.dtype, device=like.device)
        origin = torch.as_tensor(self.origin, dtype=like.dtype, device=like.device)
        u = ((pts - origin) / self.step)  # continuous cell index of each point, (P, 2)
        ux = u[:, 0].clamp(0, nx - 1)
        uy = u[:, 1].clamp(0, ny - 1)
        x0 = ux.floor().long().clamp(max=max(nx - 2, 0))
        y0 = uy.floor().long().clamp(max=max(ny - 2, 0))
        x1 = (x0 + 1).clamp(max=nx - 1)
        y1 = (y0 + 1).clamp(max=ny - 1)
        fx = (ux - x0).clamp(0, 1)[:, None]
        fy = (uy - y0).clamp(0, 1)[:, None]
        g = grid.permute(1, 2, 0)  # (NX, NY, L)
        return ((1 - fx) * (1 - fy) * g[x0, y0] + fx * (1 - fy) * g[x1, y0]
                + (1 - fx) * fy * g[x0, y1] + fx * fy * g[x1, y1])

    def peak_db(self, ids) -> np.ndarray:
        """
        Return the largest correction (offset + max residual) per beacon ``ids``, 0 for unknown ones.

        It bounds readings.
        """
        rows, known = self.columns(ids)
        out = np.zeros(len(rows))
        if known.any():
            out[known] = self.offset_db[rows[known]] + self.residual_db[rows[known]].reshape(known.sum(), -1).max(1)
        return out

    def summary(self) -> dict:
        return {"file": self.source, "beacons": self.count, "step": self.step,
                "grid": list(self.residual_db.shape[1:])}


def save_radio_map(path: str | Path, radio_map: RadioMap) -> None:
    """Write atomically as ``.npz`` (plain arrays only: loads without pickle)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, ids=np.array(radio_map.ids, dtype=str), offset_db=radio_map.offset_db,
                        eta=radio_map.eta, origin=radio_map.origin, step=np.array(radio_map.step),
                        residual_db=radio_map.residual_db)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_radio_map(path: str | Path) -> RadioMap:
    """Read a radio map; a missing, malformed or oversized file raises :class:`ConfigError` naming the array."""
    src = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("ids", "offset_db", "eta", "origin", "step", "residual_db") if k not in data.files]
            if missing:
                raise ConfigError(src, missing[0], "missing array in the radio map")
            shape = data["residual_db"].shape if hasattr(data["residual_db"], "shape") else ()
            if len(shape) != 3 or math.prod(shape) > MAX_CELLS:
                raise ConfigError(src, "residual_db", f"expected (beacons, NX, NY) of at most {MAX_CELLS} values, "
                                  f"got shape {shape}")
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise ConfigError(src, None, "file not found") from None
    except ConfigError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise ConfigError(src, None, f"cannot read the radio map ({exc})") from None
    ids = tuple(str(v) for v in arrays["ids"].reshape(-1))
    k = len(ids)
    if len(set(ids)) != k or k == 0:
        raise ConfigError(src, "ids", "expected unique beacon ids")
    checks = {"offset_db": (k,), "eta": (k,), "origin": (2,), "step": ()}
    for key, shape in checks.items():
        if arrays[key].shape != shape or not np.issubdtype(arrays[key].dtype, np.number):
            raise ConfigError(src, key, f"expected numbers of shape {shape}, got {arrays[key].shape}")
    residual = arrays["residual_db"]
    if residual.shape[0] != k or not np.issubdtype(residual.dtype, np.number) or not np.isfinite(residual).all():
        raise ConfigError(src, "residual_db", f"expected finite numbers of shape ({k}, NX, NY)")
    step = float(arrays["step"])
    if not (step > 0 and math.isfinite(step)):
        raise ConfigError(src, "step", f"must be a positive number, got {step}")
    eta = arrays["eta"].astype(np.float64)
    if not (np.isnan(eta) | (eta > 0)).all() or not np.isfinite(arrays["offset_db"]).all():
        raise ConfigError(src, "eta", "eta must be positive (or NaN) and offsets finite")
    return RadioMap(ids, arrays["offset_db"].astype(np.float64), eta, arrays["origin"].astype(np.float64), step,
                    residual.astype(np.float64), src)
