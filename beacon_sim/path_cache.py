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
An on-disk cache of path geometry (distances, wall crossings, wall attenuation) between point and site sets.

An estimator's tables on a large floor start from the path geometry of every grid cell to every beacon (240 x
120 m at 0.5 m: 115k cells, 288 beacons, 1291 walls, seconds of sweep), the same at every start of a node on the same
building and layout. The crossing counts (and weighted losses) of sweeps that took at least ``MIN_SECONDS`` are
kept (distances are recomputed, by the sweep's own formula), keyed by a hash of everything their result
depends on (the points, the sites, the wall segments and their weights, the output precision and the kernel's
``VERSION``), so the key is the floor plan's geometry itself, not its name. Entries are ``.npz`` files written
through a temporary file and a rename (a reader never sees a partial entry); a file that does not load is dropped and
recomputed. The oldest entries go once the folder passes ``BEACON_CACHE_MAX_MB`` (default 2048).

The same store keeps the sbl estimator's labelled face map (:meth:`beacon_localizer.facemap.FaceMapBuilder.build`,
keyed by its ranking values, grid and links; its own tag), which spares a restarted node scipy.sparse's import.

Where: ``BEACON_CACHE_DIR``, else ``$XDG_CACHE_HOME/beacon_localization/paths``, else
``~/.cache/beacon_localization/paths``. ``BEACON_PATH_CACHE=0`` turns it off.
"""
from __future__ import annotations

import hashlib
import math
import os
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

VERSION = "path-tables-1"  # bump when the crossing rule or the tables' layout changes
MIN_SECONDS = 0.1  # sweeps faster than this are not worth a file (lse sweeps its tiles at ~0.15 s each)
MIN_WORK = 50_000_000  # points x sites x walls below which a sweep is not even looked up (a few ms at most)
DEFAULT_MAX_MB = 2048


def cache_dir() -> Path | None:
    """Return the cache folder, or None when the cache is off."""
    if os.environ.get("BEACON_PATH_CACHE", "1").strip().lower() in ("0", "off", "false", "no"):
        return None
    explicit = os.environ.get("BEACON_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = str(Path.home() / ".cache")
        except (RuntimeError, KeyError):  # no home directory to find (a service account): no cache
            return None
    return Path(base) / "beacon_localization" / "paths"


def key_of(*arrays: np.ndarray, tag: str) -> str:
    """Hex digest of ``tag``, ``VERSION`` and each array's dtype, shape and bytes."""
    h = hashlib.sha256(f"{VERSION}|{tag}".encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"|{a.dtype.str}{a.shape}|".encode())
        h.update(a.data)
    return h.hexdigest()[:40]


def load(key: str) -> dict[str, np.ndarray] | None:
    """Return the arrays of entry ``key``, or None (no cache, no entry, or one that does not load: then removed)."""
    folder = cache_dir()
    if folder is None:
        return None
    path = folder / f"{key}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        os.utime(path)  # recently used: kept longest
        return arrays
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        path.unlink(missing_ok=True)
        return None


def store(key: str, arrays: dict[str, np.ndarray]) -> None:
    """Keep ``arrays`` under ``key`` (atomically), then trim the folder to its size budget. Failures are ignored."""
    folder = cache_dir()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key}.", suffix=".tmp", dir=folder)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)
            os.replace(tmp, folder / f"{key}.npz")
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        _trim(folder)
    except OSError:
        pass  # a full or read-only disk costs the next run a recomputation, nothing else


def _budget_mb() -> float:
    """``BEACON_CACHE_MAX_MB``, or the default with a one-line warning on stderr when it is not a number >= 0."""
    raw = os.environ.get("BEACON_CACHE_MAX_MB")
    if raw is None:
        return float(DEFAULT_MAX_MB)
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not (math.isfinite(value) and value >= 0):
        print(f"BEACON_CACHE_MAX_MB: expected megabytes (a number >= 0), got {raw!r}: using {DEFAULT_MAX_MB}",
              file=sys.stderr)
        return float(DEFAULT_MAX_MB)
    return value


def _trim(folder: Path) -> None:
    """Remove the least recently used entries while the folder holds more than its budget."""
    budget = _budget_mb() * 2 ** 20
    entries = []
    for path in folder.glob("*.npz"):
        try:
            st = path.stat()
        except FileNotFoundError:  # another process trimmed it
            continue
        entries.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in entries)
    for _, size, path in sorted(entries, key=lambda e: e[0]):
        if total <= budget:
            break
        path.unlink(missing_ok=True)
        total -= size
