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
The schedules of a run, as functions of the budget fraction f in [0, 1].

They are the softmax temperature (:class:`TemperatureSchedule`), the regularizer weight (:class:`RegSchedule`, parsed
from ``--reg``) and the budget itself (:class:`Budget`: iterations and/or minutes, whichever ends first, and the
fraction spent).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from beacon_sim.errors import ConfigError


@dataclass(frozen=True)
class TemperatureSchedule:
    """alpha(f) = alpha0 * (1 + growth * f^2)."""

    alpha0: float = 1.0
    growth: float = 125.0

    def at(self, f: float) -> float:
        return self.alpha0 * (1.0 + self.growth * f * f)


@dataclass(frozen=True)
class RegSchedule:
    """
    Regularizer weight lambda(f) and the regularizer R it weighs.

    lambda(f): ``fixed`` (weight), ``anneal`` (weight * decay^(periods * f)) or ``none``; R is the mean beacon
    probability (``reduction="mean"``, the authors' code) or the expected beacon count (``"sum"``).
    """

    kind: str = "anneal"
    weight: float = 0.2
    decay: float = 0.25
    periods: float = 10.0
    reduction: str = "mean"

    def at(self, f: float) -> float:
        if self.kind == "none":
            return 0.0
        if self.kind == "fixed":
            return self.weight
        return self.weight * self.decay ** (self.periods * f)

    @classmethod
    def parse(cls, text: str, source: str = "--reg") -> "RegSchedule":
        """``anneal``, ``anneal:LAMBDA0``, ``fixed:LAMBDA`` or ``none``."""
        kind, _, value = str(text).partition(":")
        if kind not in ("anneal", "fixed", "none"):
            raise ConfigError(source, None, f"expected fixed:LAMBDA, anneal[:LAMBDA0] or none, got {text!r}")
        if kind == "none":
            if value:
                raise ConfigError(source, None, f"'none' takes no value, got {text!r}")
            return cls(kind="none", weight=0.0)
        if kind == "fixed" and not value:
            raise ConfigError(source, None, "fixed needs a weight, e.g. fixed:0.05")
        if not value:
            return cls(kind=kind)
        try:
            weight = float(value)
        except ValueError:
            raise ConfigError(source, None, f"weight {value!r} is not a number") from None
        if not (math.isfinite(weight) and weight >= 0):
            raise ConfigError(source, None, f"weight must be a finite number >= 0, got {value}")
        return cls(kind=kind, weight=weight)


@dataclass(frozen=True)
class Budget:
    """Stop after ``iterations`` steps and/or ``minutes`` of training (whichever comes first)."""

    iterations: int | None = None
    minutes: float | None = None

    def __post_init__(self):
        if self.iterations is None and self.minutes is None:
            raise ConfigError("budget", None, "give --iterations or --minutes")
        if self.iterations is not None and self.iterations < 1:
            raise ConfigError("--iterations", None, f"must be >= 1, got {self.iterations}")
        if self.minutes is not None and not (self.minutes > 0 and math.isfinite(self.minutes)):
            raise ConfigError("--minutes", None, f"must be a positive number, got {self.minutes}")

    def fraction(self, iteration: int, seconds: float) -> float:
        f = 0.0
        if self.iterations is not None:
            f = max(f, iteration / self.iterations)
        if self.minutes is not None:
            f = max(f, seconds / (60.0 * self.minutes))
        return min(f, 1.0)
