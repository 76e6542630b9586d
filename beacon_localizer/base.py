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
The estimator interface and the registry of estimators by method name.

An estimator, built from a :class:`~beacon_sim.scene.Scene`, maps a batch of RSS vectors to positions and a 2x2
covariance per estimate. Estimators register under a method name; :func:`build_estimator` makes one.

Readings may be partial: ``estimate(rss, mask)`` takes values (B, K) and a presence mask (B, K) (True = the entry was
received). Absent entries carry no information (their values are ignored, NaN or not); ``mask=None`` means every
entry is present. Every estimator uses only the present entries of each row.
"""
from __future__ import annotations

import importlib
import inspect
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import numpy as np

from beacon_sim.errors import ConfigError
from beacon_sim.scene import Scene


@dataclass(frozen=True)
class Estimate:
    position: np.ndarray  # (B, 2)
    covariance: np.ndarray  # (B, 2, 2)


class Estimator(ABC):
    """Subclasses set ``name`` and implement :meth:`estimate`. Construction does the heavy precomputation."""

    name: str = ""
    accepts_partial: bool = True  # takes readings with entries absent (a net trained on full ones does not)

    def __init__(self, scene: Scene):
        if scene.layout is None:
            raise ConfigError("layout", None, f"the {self.name or 'estimator'} needs a beacon layout")
        self.scene = scene

    @property
    def input_length(self) -> int:
        return self.scene.rss_length

    @abstractmethod
    def estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        """
        Map ``rss`` (B, K) and ``mask`` (B, K) bool (None: all present) to an :class:`Estimate`.

        Inputs are assumed checked (right length, every present entry finite, at least one present per row), as
        :class:`beacon_sim.readings.ReadingSchema` leaves them.
        """


def presence_mask(rss: np.ndarray, mask) -> np.ndarray | None:
    """``mask`` as a (B, K) bool array shaped like ``rss``, or None when every entry is present (the fast path)."""
    if mask is None:
        return None
    m = np.asarray(mask, dtype=bool).reshape(np.shape(rss))
    return None if m.all() else m


def filled(rss: np.ndarray, mask: np.ndarray | None, value: float = 0.0) -> np.ndarray:
    """``rss`` with every absent entry replaced by ``value`` (so that masked arithmetic never meets a NaN)."""
    if mask is None:
        return rss
    return np.where(mask, rss, value)


def group_rows(mask: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rows of a (B, K) mask grouped by their pattern: [(pattern (K,), row indices)], for per-subset work."""
    patterns, inverse = np.unique(mask, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    return [(patterns[g], np.flatnonzero(inverse == g)) for g in range(len(patterns))]


ESTIMATORS: dict[str, Callable[..., Estimator]] = {}


def register(name: str):
    def deco(cls):
        cls.name = name
        ESTIMATORS[name] = cls
        return cls
    return deco


# The shipped methods, each registered by the import of the beacon_localizer module of its name. Imported one at a
# time, on demand: a node starting bayes does not pay for sbl's and knn's scipy (0.8 s of imports measured).
ESTIMATOR_MODULES = ("sbl", "lse", "knn", "bayes", "net")


def estimator_names() -> list[str]:
    """Every available method, without importing any estimator module."""
    return sorted(set(ESTIMATOR_MODULES) | set(ESTIMATORS))


def estimator_class(method: str) -> Callable[..., Estimator] | None:
    """Return the class registered as ``method`` (importing only its module); None when there is no such method."""
    if method not in ESTIMATORS and method in ESTIMATOR_MODULES:
        importlib.import_module(f"beacon_localizer.{method}")
    return ESTIMATORS.get(method)


def load_estimators() -> dict[str, Callable[..., Estimator]]:
    """Import every estimator module; the registry (method -> class)."""
    for method in ESTIMATOR_MODULES:
        estimator_class(method)
    return ESTIMATORS


def build_estimator(method: str, scene: Scene, **options) -> Estimator:
    cls = estimator_class(method)
    if cls is None:
        raise ConfigError("method", None, f"unknown localizer method {method!r} "
                          f"(available: {', '.join(estimator_names())})")
    if scene.layout is not None and scene.layout.count == 0:
        raise ConfigError(scene.layout.source or "layout", "beacons", "the layout has no beacons: nothing to "
                          "localize from")
    accepted = inspect.signature(cls.__init__).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in accepted.values()):
        unknown = sorted(set(options) - set(accepted))
        if unknown:
            names = sorted(k for k, p in accepted.items() if k not in ("self", "scene")
                           and p.kind is not inspect.Parameter.VAR_POSITIONAL)
            raise ConfigError(method, None, f"unknown option(s) {', '.join(unknown)} "
                                            f"(the {method} estimator takes: {', '.join(names) or 'none'})")
    return cls(scene, **options)
