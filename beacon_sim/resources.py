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

"""Where the shipped configuration lives, and how a name like ``office`` or ``nbp_paper`` becomes a file."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from .errors import ConfigError

PACKAGE = "beacon_localization"
KIND_DIRS = {"floorplan": "floorplans", "propagation": "propagation", "layout": "layouts", "node": "nodes"}
DEFAULTS = {"floorplan": "office", "propagation": "nbp_paper"}


def config_dir() -> Path:
    """``share/beacon_localization/config`` of an installed package, else the source tree's ``config/``."""
    source_tree = Path(__file__).resolve().parent.parent / "config"
    if source_tree.is_dir():
        return source_tree
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(PACKAGE)) / "config"
    except Exception:  # noqa: BLE001 - any ament failure means "not installed that way"
        pass
    prefix = Path(os.environ.get("VIRTUAL_ENV", "/usr")) / "share" / PACKAGE / "config"
    return prefix


def resolve(value: str | os.PathLike, kind: str, *, base: Path | None = None, source: str | None = None) -> Path:
    """
    Return a path as given (relative to ``base`` if set), or a shipped config by name.

    A shipped name such as ``office`` gives floorplans/office.yaml.

    ``source`` names what supplied the value (a parameter, a file field) for the error message.
    """
    text = str(value)
    if not text:
        raise ConfigError(source or kind, None, f"empty {kind} path")
    candidates = []
    p = Path(text).expanduser()
    if base is not None and not p.is_absolute():
        candidates.append(base / p)
    candidates.append(p)
    if os.sep not in text and "/" not in text:
        folder = config_dir() / KIND_DIRS[kind]
        candidates += [folder / text, folder / f"{text}.yaml"]
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(source or text, None,
                      f"{kind} {text!r} not found (not a file, nor a shipped {kind} in "
                      f"{config_dir() / KIND_DIRS[kind]})")


def interference_profile_for(units: str) -> str:
    """
    Return the paper's interference settings in a floor's units.

    ``nbp_paper`` for the NBP maps' units (1 unit = the map width), ``nbp_metric`` (the same model with 1 unit =
    30 m) for floors in metres.
    """
    return "nbp_metric" if units == "m" else "nbp_paper"


def shipped(kind: str) -> list[str]:
    folder = config_dir() / KIND_DIRS[kind]
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


@dataclass(frozen=True)
class Located:
    """A resolved input file; ``shipped`` is its config name when it was given by name (``office``)."""

    path: Path
    shipped: str | None = None

    def reference(self, from_dir: Path) -> str:
        """
        Return how a file in ``from_dir`` should name this input.

        That is the shipped name, else a relative path when the input lies under ``from_dir`` (the pair moves together),
        else the absolute path.
        """
        if self.shipped:
            return self.shipped
        target = self.path.resolve()
        try:
            return str(target.relative_to(Path(from_dir).resolve()))
        except ValueError:
            return str(target)


def locate(value: str | os.PathLike, kind: str) -> Located:
    """Resolve a CLI value of ``kind`` (floorplan, propagation, layout): an existing path, else a shipped name."""
    path = resolve(value, kind)
    text = str(value)
    by_name = ("/" not in text and os.sep not in text and not Path(text).is_file()
               and path.resolve().parent == (config_dir() / KIND_DIRS[kind]).resolve())
    return Located(path, path.stem if by_name else None)


INPUT_KINDS = ("floorplan", "propagation", "layout")


def find_input(value: str) -> Path:
    """Return an existing file, else the first shipped config of that name (floor plan, then profile, then layout)."""
    path = Path(value).expanduser()
    if path.is_file():
        return path
    for kind in INPUT_KINDS:
        try:
            return resolve(value, kind)
        except ConfigError:
            continue
    raise ConfigError(value, None, "not a file, nor a shipped floor plan, propagation profile or layout")
