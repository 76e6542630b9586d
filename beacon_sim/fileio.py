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

"""Small file helpers: safe YAML reading with clear errors, atomic writes (nothing half-written is ever visible)."""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import ConfigError


def read_text(path: str | os.PathLike) -> str:
    """Return the text of a file; a missing or unreadable file raises :class:`ConfigError`."""
    path = Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise ConfigError(path, None, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(path, None, f"cannot read file ({exc.__class__.__name__}: {exc})") from None


def read_yaml(path: str | os.PathLike) -> Any:
    """Parse a YAML file with ``yaml.safe_load``; unreadable or invalid files raise :class:`ConfigError`."""
    return parse_yaml(read_text(path), str(path))


def parse_yaml(text: str, source: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(source, where, f"invalid YAML ({problem})") from None


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~UMASK)  # mkstemp makes 0600; the user's files get the usual permissions
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


UMASK = _read_umask()  # read once at import: os.umask can only be read by setting it, which races with threads


def make_staging_dir(target: Path) -> Path:
    """
    Make a hidden temporary folder next to ``target`` with the usual permissions.

    The folder is on the same file system, for an atomic rename, and has the usual permissions (``mkdtemp`` makes
    0700).
    """
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    staging.chmod(0o777 & ~UMASK)
    return staging


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def plain_data(value: Any, *, finite: bool = False) -> Any:
    """
    Return ``value`` as plain YAML/JSON types.

    The types are mappings (str keys), lists (from tuples, sets, arrays), Python numbers (from numpy scalars), strings
    (from paths). With ``finite``, NaN and inf become None (JSON has no NaN).
    """
    if isinstance(value, dict):
        return {str(k): plain_data(v, finite=finite) for k, v in value.items()}
    if isinstance(value, (list, tuple, set)):
        return [plain_data(v, finite=finite) for v in value]
    if isinstance(value, np.ndarray):
        return plain_data(value.tolist(), finite=finite)
    if isinstance(value, np.generic):
        value = value.item()
    if finite and isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def dump_yaml(data: Any) -> str:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Return the arrays of an ``.npz`` file, read without pickle; a missing or unreadable file raises ConfigError."""
    src = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise ConfigError(src, None, "file not found") from None
    except (OSError, ValueError, EOFError) as exc:
        raise ConfigError(src, None, f"cannot read NPZ ({exc})") from None


def check_output_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(flag, None, f"{out} exists and is not a folder")
    return out
