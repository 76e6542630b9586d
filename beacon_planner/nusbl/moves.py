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
The layouts being annealed and the annealer's moves of one beacon.

:class:`BeaconState` holds the positions and transmit powers of the n beacons; :class:`MoveSet` makes the moves of
one beacon (random moves of its position or power, and moves aimed at a cell of the largest face,
:meth:`MoveSet.toward`), with :func:`reflect` folding a move back into its bounds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from beacon_sim.floorplan import FloorPlan
from beacon_sim.propagation import BeaconTensors


@dataclass(frozen=True, eq=False)
class BeaconState:
    """Positions (n, 2) and transmit powers (n,) dBm of the n beacons."""

    positions: np.ndarray
    power_db: np.ndarray

    @property
    def count(self) -> int:
        return int(len(self.power_db))

    def changed(self, other: "BeaconState") -> np.ndarray:
        """Indicate of the beacons whose position or power differs from ``other``."""
        moved = np.any(self.positions != other.positions, axis=1) | (self.power_db != other.power_db)
        return np.flatnonzero(moved)

    def tensors(self) -> BeaconTensors:
        n = self.count
        return BeaconTensors(torch.as_tensor(self.positions, dtype=torch.float64), torch.eye(n, dtype=torch.float64),
                             torch.as_tensor(self.power_db, dtype=torch.float64))


@dataclass(frozen=True)
class MoveSet:
    """
    Random moves of one beacon.

    A move changes its position (Gaussian, std ``step * position_step``, resampled until it lands in the free space),
    its power (Gaussian, std ``step * power_step``, reflected into ``bounds``), or either (joint).
    """

    plan: FloorPlan
    optimize: str
    bounds: tuple[float, float]
    position_step: float
    power_step: float
    eta: float = 2.0  # path-loss exponent: how far a beacon moves for a given change of its RSS (targeted moves)

    def propose(self, state: BeaconState, rng: np.random.Generator, step: float) -> BeaconState:
        k = int(rng.integers(state.count))
        move_power = self._move_power(rng)
        if move_power:
            power = state.power_db.copy()
            power[k] = reflect(power[k] + rng.normal() * step * self.power_step, *self.bounds)
            return BeaconState(state.positions, power)
        positions = state.positions.copy()
        for _ in range(32):
            trial = positions[k] + rng.normal(size=2) * step * self.position_step
            trial = np.array([reflect(trial[0], 0.0, self.plan.width), reflect(trial[1], 0.0, self.plan.height)])
            if self.plan.is_free(trial[None])[0]:
                positions[k] = trial
                break
        return BeaconState(positions, state.power_db)

    def _move_power(self, rng: np.random.Generator) -> bool:
        return self.optimize == "power" or (self.optimize == "joint" and rng.random() < 0.5)

    def toward(self, state: BeaconState, rng: np.random.Generator, point: np.ndarray, rss: np.ndarray,
               step: float) -> BeaconState:
        """
        Return a move that cuts the face around ``point``.

        ``rss`` (n,) is the mean dB at ``point``. A random beacon k and a beacon j next to it in the ranking at
        ``point`` are made equal there, so their equal-RSS locus passes through it. k gains d = rss_j - rss_k dB at
        ``point``: its power rises by d (else j's falls by d, if k's would leave the bounds), or it moves along the
        ray from ``point`` to distance |b_k - point| 10^(-d / (10 eta)) (exact without walls). A move that would
        leave the bounds or the free space is a random move instead.
        """
        n = state.count
        k = int(rng.integers(n))
        order = np.argsort(-rss, kind="stable")
        rank = int(np.flatnonzero(order == k)[0])
        neighbours = [int(order[r]) for r in (rank - 1, rank + 1) if 0 <= r < n]
        j = neighbours[int(rng.integers(len(neighbours)))]
        gain = float(rss[j] - rss[k])
        low, high = self.bounds
        if self._move_power(rng):
            power = state.power_db.copy()
            for beacon, change in ((k, gain), (j, -gain)):
                if low <= power[beacon] + change <= high:
                    power[beacon] += change
                    return BeaconState(state.positions, power)
            return self.propose(state, rng, step)
        offset = state.positions[k] - point
        distance = float(np.hypot(*offset))
        if distance > 0:
            trial = point + offset * 10.0 ** (-gain / (10.0 * self.eta))
            if 0 <= trial[0] <= self.plan.width and 0 <= trial[1] <= self.plan.height \
                    and self.plan.is_free(trial[None])[0]:
                positions = state.positions.copy()
                positions[k] = trial
                return BeaconState(positions, state.power_db)
        return self.propose(state, rng, step)


def reflect(value: float, low: float, high: float) -> float:
    """``value`` folded back into [low, high] (mirror at the bounds), so moves near a bound stay unbiased."""
    if high <= low:
        return float(low)
    span = high - low
    t = (value - low) % (2.0 * span)
    return float(low + (t if t <= span else 2.0 * span - t))
