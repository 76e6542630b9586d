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
Which beacon died, from the readings alone (ROS-free).

On an interference profile a dead beacon does not fall silent: its channel still reads the sum of its co-channel
beacons (or the noise), so a localizer that is not told of the failure misreads that channel wherever the dead beacon
used to dominate it. The detector weighs, reading by reading, H_0 (every beacon alive) against H_j (beacon j dead,
the others alive) by their evidence under the bayes estimator's measurement model on a grid of cells p:

    log p(s | H) = log sum_p exp(log p(s | p, H)) - log P          (a uniform prior over the P cells)

The channels of a reading are independent given the position, so H_j differs from H_0 in the column of j's channel
c alone: log p(s | p, H_j) = log p(s | p, H_0) - l_c(s_c | p) + l'_c(s_c | p), with l'_c the channel's likelihood
without beacon j. The log Bayes factors B_j = log p(s | H_j) - log p(s | H_0) accumulate as Page's CUSUM, one
statistic per hypothesis, each factor clipped to +-``clip`` nats,

    S_j <- min(cap, max(0, S_j + clip(B_j)))                        (one update per reading)

and beacon j is reported dead while S_j exceeds ``threshold`` nats and leads every other S by ``margin`` nats (two
failures that read alike where the receiver is wait for readings that tell them apart: readings along a path are not
independent draws, and a robot standing still repeats one place's evidence). The floor at 0 keeps the evidence for
"all alive" from piling up against a later failure; readings far from beacon j carry B_j ~ 0, so a verdict holds while
the receiver is elsewhere; the cap (``cap_factor`` x threshold) bounds how long a revived beacon stays reported (its
B_j is negative again). The clip makes it robust: the likelihood is the bayes estimator's moment-matched gamma per
channel, whose tails are not the phasor sum's, and on a toy room of two beacons a channel, the rare readings in those
tails (factors down to -530 nats) turned the mean factor of a true failure negative while its median was positive;
clipped at 3 nats every true failure's mean factor is positive and every intact one negative. Readings at different
places are taken as independent given their positions (each with its own uniform prior): a composite likelihood that a
moving receiver's readings fit.

Log-distance readings name their beacons: a dead one is absent from them, and every estimator takes the presence
mask, so there is nothing to detect there.

:class:`FailureAware` puts a detector in front of an estimator (``detect_failures`` of the localizer node and of
replay): every complete reading updates the detector, and while beacon j is reported dead the readings go to
the same method built on the layout without j (built at the first such verdict, then kept).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.propagation import BeaconTensors
from beacon_sim.scene import Scene

from .base import Estimate, Estimator, presence_mask
from .bayes import LikelihoodTables, MeasurementModel, default_grid_step
from .grids import position_grid

_BLOCK = 16  # readings per (block, cells, beacons) tensor: 16 x 7,000 cells x 25 beacons is 22 MB
# Cells x beacons of the tables without each beacon: four float64 tables, 256 MB at this size, and about that many
# multiply-adds a reading (Map 1: 7,000 cells x 25 beacons, 175,000)
MAX_PAIRS = 8_000_000


@dataclass(frozen=True)
class DetectorConfig:
    # Nats of accumulated log Bayes factor for a verdict: e^20, odds of 5e8 to one (a CUSUM's mean run to a false
    # alarm is at least e^h independent readings per statistic). Measured on the office demo layout (16 beacons, 10 Hz
    # along field_node's paths, seeds 0 and 1): no verdict in 6,000 intact readings, every one of the 32 single
    # failures reported (median 60 readings, at most 592), never the wrong beacon; at 15 nats with a 10-nat margin,
    # 24 of the intact readings carried a verdict.
    threshold: float = 20.0
    cap_factor: float = 4.0  # S_j stops at this many thresholds
    clip: float = 3.0  # nats: the most one reading moves a statistic
    margin: float = 10.0  # nats by which the reported failure must lead the runner-up
    grid_step: float | None = None  # cells of the evidence (default: twice the bayes estimator's)


class FailureDetector:
    """The sequential test of the module docstring for one layout: H_0 against each single failure H_j."""

    def __init__(self, scene: Scene, config: DetectorConfig = DetectorConfig()):
        if scene.profile.kind != "interference":
            raise ConfigError("detector", None, "log-distance readings name their beacons: a dead one is absent, "
                                                "nothing to detect")
        if scene.layout is None or scene.layout.count < 2:
            raise ConfigError("detector", None, "needs a layout of at least two beacons")
        if not (config.threshold > 0 and config.cap_factor >= 1.0 and config.clip > 0 and config.margin >= 0):
            raise ConfigError("detector", None, f"threshold and clip must be > 0, margin >= 0 and cap_factor >= 1, "
                                                f"got {config.threshold}, {config.clip}, {config.margin}, "
                                                f"{config.cap_factor}")
        self.scene, self.config = scene, config
        step = config.grid_step or 2.0 * default_grid_step(scene.plan)
        cells = max(1, round(scene.plan.width / step)) * max(1, round(scene.plan.height / step))  # before allocating
        if cells * scene.layout.count > MAX_PAIRS:
            raise ConfigError("detector", None, f"{cells:,} cells x {scene.layout.count:,} beacons exceed its "
                                                f"budget of {MAX_PAIRS:,} pairs (a coarser grid_step, fewer "
                                                "beacons)")
        grid = position_grid(scene.plan, step)
        features = scene.features(grid.points)
        beacons = scene.beacons.to(dtype=torch.float64)
        self.measurement = MeasurementModel(scene.model, beacons)
        self.tables = self.measurement.tables(features)  # (P, C)
        self.channel = np.asarray(scene.layout.channel, dtype=np.int64)
        columns = []
        for j, c in enumerate(self.channel):
            others = np.flatnonzero((self.channel == c) & (np.arange(len(self.channel)) != j))
            index = torch.as_tensor(others, dtype=torch.long)
            survivors = BeaconTensors(beacons.positions[index], beacons.assignment[index][:, [int(c)]],
                                      beacons.tx_power_db[index],
                                      None if beacons.heights is None else beacons.heights[index])
            columns.append(MeasurementModel(scene.model, survivors).tables(features.columns(index)))
        self.without = LikelihoodTables(*(torch.cat([getattr(t, name) for t in columns], 1)
                                          for name in ("linear", "log_term", "constant", "censored")))  # (P, L)
        self.scores = np.zeros(len(self.channel))

    @property
    def beacons(self) -> int:
        return int(len(self.channel))

    def _per_entry(self, s: torch.Tensor, tables: LikelihoodTables) -> torch.Tensor:
        """
        Return l_k(s_bk | p), (B, P, K): each entry's log-likelihood at each cell, not summed over the entries.

        The bayes estimator's own terms (:meth:`MeasurementModel.design`: X = [keep s | keep | censored | keep log s],
        against the stacked [linear | constant | censored | log_term]), block by block per entry.
        """
        x, _ = self.measurement.design(s, tables)  # interference: no row term
        k = tables.linear.shape[1]
        return torch.einsum("bck,pck->bpk", x.view(len(s), 4, k), tables.stacked.view(-1, 4, k))

    @torch.no_grad()
    def log_factors(self, rss: np.ndarray) -> np.ndarray:
        """Return B_bj = log p(s_b | H_j) - log p(s_b | H_0) of readings (B, C), (B, L)."""
        s_all = torch.as_tensor(np.asarray(rss, dtype=np.float64).reshape(-1, self.tables.linear.shape[1]))
        channel = torch.as_tensor(self.channel)
        out = []
        for start in range(0, len(s_all), _BLOCK):
            s = s_all[start:start + _BLOCK]
            per_channel = self._per_entry(s, self.tables)  # (B, P, C)
            total = per_channel.sum(2)  # (B, P)
            alt = self._per_entry(s[:, channel], self.without)  # (B, P, L): hypothesis j reads j's channel
            hypotheses = total[:, :, None] - per_channel[:, :, channel] + alt
            evidence0 = torch.logsumexp(total, 1)  # the common -log P cancels
            out.append((torch.logsumexp(hypotheses, 1) - evidence0[:, None]).numpy())
        return np.concatenate(out) if out else np.zeros((0, self.beacons))

    def update(self, rss: np.ndarray) -> int | None:
        """Take readings (B, C) in order; return the beacon now reported dead (layout index), or None."""
        cap = self.config.cap_factor * self.config.threshold
        for factors in self.log_factors(rss):
            self.scores = np.clip(self.scores + np.clip(factors, -self.config.clip, self.config.clip), 0.0, cap)
        return self.suspect()

    def suspect(self) -> int | None:
        """Return the beacon whose statistic passes the threshold and leads by the margin (None: all alive)."""
        scores = self.scores  # one read: /diagnostics asks from another thread while readings replace the array
        order = np.argsort(scores)
        j = int(order[-1])
        runner_up = scores[order[-2]] if len(order) > 1 else 0.0
        return j if scores[j] > self.config.threshold and scores[j] - runner_up > self.config.margin else None

    def reset(self) -> None:
        self.scores = np.zeros(self.beacons)


# What a tracker asks of its estimator besides estimate(): answered by the estimator serving the current verdict.
SERVED = ("log_likelihood", "log_likelihood_at", "posterior_support", "grid", "sensor_model")


class FailureAware(Estimator):
    """
    ``estimator`` behind a :class:`FailureDetector` of its scene (see the module docstring).

    ``rebuild(scene)`` makes the same method for a scene without a dead beacon. Building it takes what the method's
    first build took (bayes on Map 1: ~0.1 s), once per beacon ever reported dead, on the thread that estimates.
    A tracker wrapped around it sees the estimator serving the current verdict (its likelihood, its grid), and
    feeds the detector through :meth:`observe` where it takes readings without estimates (bayes + tracking).
    """

    def __init__(self, estimator: Estimator, rebuild: Callable[[Scene], Estimator],
                 config: DetectorConfig = DetectorConfig()):
        super().__init__(estimator.scene)
        self.name = estimator.name
        self.accepts_partial = estimator.accepts_partial
        self.intact = estimator
        self.detector = FailureDetector(estimator.scene, config)
        self._rebuild = rebuild
        self._without: dict[int, Estimator] = {}

    def __getattr__(self, name: str):
        # Only for the names a tracker probes with hasattr (and only once built): the serving estimator's.
        if name in SERVED and "intact" in self.__dict__:
            return getattr(self.serving(), name)
        raise AttributeError(name)

    @property
    def dead(self) -> int | None:
        """Return the layout index of the beacon now reported dead, or None."""
        return self.detector.suspect()

    @property
    def dead_id(self) -> str:
        """Return the id of the beacon now reported dead, or ""."""
        j = self.dead
        return "" if j is None else self.scene.layout.beacon_ids[j]

    def serving(self) -> Estimator:
        """Return the estimator that the current verdict sends readings to."""
        from .evaluation import scene_without  # evaluation imports this module for its detection figures

        j = self.dead
        if j is None:
            return self.intact
        if j not in self._without:
            self._without[j] = self._rebuild(scene_without(self.scene, [j]))
        return self._without[j]

    def observe(self, rss: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Update the detector with the complete rows of ``rss`` (B, K); return (rss (B, K) float64, its mask)."""
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        complete = rss if mask is None else rss[mask.all(1)]
        if len(complete):
            self.detector.update(complete)
        return rss, mask

    def estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        """Observe the complete rows of ``rss``, then estimate every row with :meth:`serving`."""
        rss, mask = self.observe(rss, mask)
        return self.serving().estimate(rss, mask)
