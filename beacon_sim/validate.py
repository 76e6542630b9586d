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

"""Field accessors for parsed YAML mappings that raise :class:`ConfigError` naming the file and the field."""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from .errors import ConfigError

_MISSING = object()


class Fields:
    """Typed access to one mapping of a config file: ``Fields(data, source, prefix)``."""

    def __init__(self, data: Any, source: str, prefix: str = ""):
        self.source = source
        self.prefix = prefix
        if not isinstance(data, dict):
            kind = "empty" if data is None else type(data).__name__
            raise ConfigError(source, prefix or None, f"expected a mapping, got {kind}")
        self.data = data

    def name(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, key: str | None, message: str) -> ConfigError:
        return ConfigError(self.source, self.name(key) if key else (self.prefix or None), message)

    def has(self, key: str) -> bool:
        return key in self.data and self.data[key] is not None

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        if key not in self.data or self.data[key] is None:
            if default is _MISSING:
                raise self.error(key, "missing required field")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = _MISSING, *, minimum: float | None = None,
               maximum: float | None = None, exclusive_minimum: bool = False) -> float:
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        return check_number(value, self.source, self.name(key), minimum=minimum, maximum=maximum,
                            exclusive_minimum=exclusive_minimum)

    def integer(self, key: str, default: Any = _MISSING, *, minimum: int | None = None,
                maximum: int | None = None) -> int:
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(key, f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.error(key, f"must be <= {maximum}, got {value}")
        return value

    def string(self, key: str, default: Any = _MISSING, *, choices: Sequence[str] | None = None) -> str:
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def mapping(self, key: str, default: Any = _MISSING) -> "Fields":
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        return Fields(value, self.source, self.name(key))

    def sequence(self, key: str, default: Any = _MISSING) -> list:
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, list):
            raise self.error(key, f"expected a list, got {type(value).__name__}")
        return value

    def unknown_keys(self, allowed: Sequence[str]) -> None:
        extra = sorted(set(self.data) - set(allowed))
        if extra:
            raise self.error(None if not self.prefix else None,
                             f"unknown field(s) {', '.join(map(str, extra))} (allowed: {', '.join(allowed)})")


def check_number(value: Any, source: str, field: str, *, minimum: float | None = None,
                 maximum: float | None = None, exclusive_minimum: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(source, field, f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(source, field, f"must be finite, got {value}")
    if minimum is not None:
        if exclusive_minimum and value <= minimum:
            raise ConfigError(source, field, f"must be > {minimum:g}, got {value:g}")
        if not exclusive_minimum and value < minimum:
            raise ConfigError(source, field, f"must be >= {minimum:g}, got {value:g}")
    if maximum is not None and value > maximum:
        raise ConfigError(source, field, f"must be <= {maximum:g}, got {value:g}")
    return value


def number_array(value: Any, source: str, field: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``value``, a nested list of finite numbers with the given shape (``None`` = any length), as an array."""
    try:
        if isinstance(value, (str, bytes, dict)) or value is None:
            raise TypeError
        arr = np.asarray(value)
        if arr.dtype == object or arr.dtype.kind not in "iuf" or arr.dtype == bool:
            raise TypeError
        arr = arr.astype(float)
    except (TypeError, ValueError):
        raise ConfigError(source, field, f"expected numbers shaped {_shape_text(shape)}, got {value!r}"[:300]) from None
    if arr.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, arr.shape)):
        raise ConfigError(source, field, f"expected numbers shaped {_shape_text(shape)}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(source, field, "values must be finite (found NaN or inf)")
    return arr


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return " x ".join("N" if n is None else str(n) for n in shape)
