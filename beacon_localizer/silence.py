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
Beacons that should be heard and are not: a log-distance beacon that died (ROS-free).

On a log-distance profile a dead beacon is simply absent from the readings, and every estimator takes the presence
mask, so the poses need no help; but the person who runs the building wants to know which battery to change. A
beacon is *expected* at a pose when the profile's mean RSS there, mu_j(x), clears the sensitivity floor by
``margin_sigmas`` shadowing deviations,

    mu_j(x) >= floor + margin_sigmas * sigma_db        (heard by an alive beacon's every scan with p >= Phi(margin))

and a beacon is reported *silent* once it has gone unheard for ``seconds`` of stream time during which it was
expected at the poses estimated meanwhile. Any reading of it (even one at the floor) clears it at once: a dead beacon
delivers nothing. Far beacons, out of range on a large floor, are never expected and so never reported; a pose
estimated in the wrong room can make a beacon expected that is not, which is why the report needs many seconds of
it. Poses are checked at most every ``every`` seconds of stream time (each check is one point's path geometry), and
a batch's readings and poses are taken in stamp order, so replaying a bag in batches of a thousand counts what a
node taking them one by one counts.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.scene import Scene


@dataclass(frozen=True)
class SilenceConfig:
    seconds: float = 10.0  # expected-but-unheard stream time before a beacon is reported silent
    margin_sigmas: float = 2.0  # expected: mean RSS at the pose this many sigma_db above the floor
    every: float = 0.5  # seconds of stream time between checks of a pose
    longest_gap: float = 2.0  # seconds: a longer gap between checks (a pause, a jump) counts this much at most


def applies(scene: Scene) -> bool:
    """Return True for a layout on a log-distance profile with a sensitivity floor (what is heard is local)."""
    model = scene.model
    return (scene.layout is not None and model.kind == "log_distance"
            and getattr(model, "sensitivity_db", None) is not None)


class SilenceMonitor:
    """The bookkeeping of the module docstring for one layout's beacons (entries in layout order)."""

    def __init__(self, scene: Scene, config: SilenceConfig = SilenceConfig()):
        if not applies(scene):
            raise ConfigError("silence", None, "needs a layout on a log-distance profile with a sensitivity floor")
        if not (config.seconds > 0 and config.every > 0 and config.longest_gap > 0):
            raise ConfigError("silence", None, f"seconds, every and longest_gap must be > 0, got {config.seconds}, "
                                               f"{config.every}, {config.longest_gap}")
        self.scene, self.config = scene, config
        self.ids = scene.layout.beacon_ids
        self._beacons = scene.beacons.to(dtype=torch.float64)
        model = scene.model
        self.threshold_db = model.sensitivity_db + config.margin_sigmas * model.sigma_db
        self.reset()

    def reset(self) -> None:
        self.unheard_s = np.zeros(len(self.ids))  # expected-but-unheard stream time of each beacon
        self._heard = np.zeros(len(self.ids), dtype=bool)  # heard since the last check
        self._last_check: int | None = None  # stamp (ns) of the last check
        self._pending: list[tuple[int, np.ndarray]] = []  # readings not yet placed among the poses

    def heard(self, present: np.ndarray, stamp_ns: int) -> None:
        """Note a reading of the beacons ``present`` (K,) at ``stamp_ns``; :meth:`advance` places it in time."""
        self._pending.append((int(stamp_ns), np.array(present, dtype=bool)))

    def advance(self, poses) -> None:
        """
        Take a batch's poses ((stamp_ns, position (2,)) in order) and the readings noted since the last batch.

        Readings count before the poses stamped at or after them, so a batch of any size gives what reading by
        reading would (a heard beacon restarts its count; then each pose is checked).
        """
        events = sorted(self._pending, key=lambda e: e[0])
        self._pending = []
        i = 0
        for stamp_ns, position in poses:
            while i < len(events) and events[i][0] <= stamp_ns:
                self._note(events[i][1])
                i += 1
            self.check(position, stamp_ns)
        for _, present in events[i:]:
            self._note(present)

    def _note(self, present: np.ndarray) -> None:
        self._heard |= present
        self.unheard_s[present] = 0.0

    def expected(self, position: np.ndarray) -> np.ndarray:
        """Return (K,) which beacons an alive scanner at ``position`` (2,) should hear (the module docstring)."""
        features = self.scene.features(np.asarray(position, dtype=np.float64).reshape(1, 2))
        mean = self.scene.model.mean_db(features.to(dtype=torch.float64), self._beacons)[0].numpy()
        return mean >= self.threshold_db

    def check(self, position: np.ndarray, stamp_ns: int) -> None:
        """Count the stream time since the last check against the beacons expected at ``position`` and not heard."""
        if self._last_check is not None and stamp_ns - self._last_check < self.config.every * 1e9:
            return
        if self._last_check is not None and np.all(np.isfinite(position)):
            dt = min(max(0.0, (stamp_ns - self._last_check) * 1e-9), self.config.longest_gap)
            self.unheard_s[self.expected(position) & ~self._heard] += dt
        self._last_check = stamp_ns
        self._heard[:] = False

    def silent(self) -> list[str]:
        """Return the ids of the beacons now reported silent."""
        return [self.ids[j] for j in np.flatnonzero(self.unheard_s >= self.config.seconds)]
