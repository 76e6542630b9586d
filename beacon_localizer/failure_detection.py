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
Which beacons died, from the readings alone (ROS-free).

On an interference profile a dead beacon does not fall silent: its channel still reads the sum of its co-channel
beacons (or the noise), so a localizer that is not told of the failure misreads that channel wherever the dead beacon
used to dominate it. The detector holds a verdict D, the set of beacons it reports dead (at first none), and weighs,
reading by reading, H_D (the beacons of D dead, the others alive) against each flip H_{D xor {j}} (j dies, or a
reported j transmits again) by their evidence under the bayes estimator's measurement model on a grid of cells p:

    log p(s | H) = log sum_p exp(log p(s | p, H)) - log P          (a uniform prior over the P cells)

The channels of a reading are independent given the position, so a flip of j differs from H_D in the column of j's
channel c alone: log p(s | p, H') = log p(s | p, H_D) - l_c(s_c | p) + l'_c(s_c | p), with l'_c the channel's
likelihood with j's state flipped. Absent entries of a partial reading contribute nothing (a flip whose channel is
absent has factor 0). The log Bayes factors B_j = log p(s | H_{D xor {j}}) - log p(s | H_D) accumulate as Page's
CUSUM, one statistic per flip, each factor clipped to +-``clip`` nats,

    S_j <- min(cap, max(0, S_j + clip(B_j)))                        (one update per reading)

and the flip of j is made (D <- D xor {j}, every statistic restarts from 0 against the new H_D) once S_j exceeds
``threshold`` nats and leads every other S by ``margin`` nats: two failures that read alike where the receiver is wait
for readings that tell them apart (readings along a path are not independent draws, and a robot standing still
repeats one place's evidence). Two beacons dead at once pass the threshold together without either leading; then the
pair (j, k) gets a statistic of its own, the CUSUM of

    log p(s | H_{D xor {j, k}}) - max(log p(s | H_{D xor {j}}), log p(s | H_{D xor {k}}))

(both flipped against the better of the two alone), and both flips are made once it passes the threshold. More dead
beacons come one flip or one pair at a time, as long as two beacons are left alive. The floor at 0 keeps the evidence
for H_D from piling up against a later change; readings far from beacon j carry B_j ~ 0, so a verdict holds while
the receiver is elsewhere; the cap (``cap_factor`` x threshold) bounds how long old evidence holds a statistic up.
The clip makes it robust: the likelihood is the bayes estimator's moment-matched gamma per channel, whose tails are
not the phasor sum's, and on a toy room of two beacons a channel, the rare readings in those tails (factors down to
-530 nats) turned the mean factor of a true failure negative while its median was positive; clipped at 3 nats every
true failure's mean factor is positive and every intact one negative.

Readings at different places are taken as independent given their positions (each with its own uniform prior): a
composite likelihood that a moving receiver's readings fit. A reading that completes a window of older entries (a
scanner's one channel at a time) is weighed given them: its factor is that of the window with it minus that of the
window without it, log p(s_new | s_old, H) = log p(s_new, s_old | H) - log p(s_old | H), so a window's entries are
counted once however many estimates it serves.

Log-distance readings name their beacons: a dead one is absent from them, and every estimator takes the presence
mask, so there is nothing to detect there.

:class:`FailureAware` puts a detector in front of an estimator (``detect_failures`` of the localizer node and of
replay): the stream shows it every reading once (:meth:`FailureAware.observe`), and while the verdict is D the
readings go to the same method built on the layout without D (built at the first such verdict, then kept).
"""
from __future__ import annotations

from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.propagation import BeaconTensors
from beacon_sim.scene import Scene

from .base import Estimate, Estimator
from .bayes import LikelihoodTables, MeasurementModel, default_grid_step
from .grids import PositionGrid, position_grid

_BLOCK = 16  # readings per (block, cells, beacons) tensor: 16 x 7,000 cells x 25 beacons is 22 MB
# Cell points x beacons of the path features (three float32 tables, 96 MB at this size; Map 1: 7,000 cells x 9
# points x 25 beacons, 1.6M): the likelihood tables are a ninth of that, and a reading costs about that many
# multiply-adds
MAX_PAIRS = 8_000_000
_KEPT_VERDICTS = 4  # tables (detector) and estimators (FailureAware) kept for verdicts besides "all alive"


@dataclass(frozen=True)
class DetectorConfig:
    # Nats of accumulated log Bayes factor for a verdict: e^20, odds of 5e8 to one (a CUSUM's mean run to a false
    # alarm is at least e^h independent readings per statistic, were the likelihood exact). Measured on the office
    # demo layout (16 beacons, 10 Hz along field_node's paths, seeds 0 and 1, 600 readings a failure): no verdict in
    # 6,000 intact readings; every one of the 32 single failures reported (median 61 readings, at most 570), 31
    # still so at the end; two runs named another beacon for a while (54 of 19,200 readings). At 15 nats with a
    # 10-nat margin (before flips and pairs), 24 of the intact readings carried a verdict.
    threshold: float = 20.0
    cap_factor: float = 4.0  # S_j stops at this many thresholds
    clip: float = 3.0  # nats: the most one reading moves a statistic
    margin: float = 10.0  # nats by which a single flip must lead the runner-up
    grid_step: float | None = None  # cells of the evidence (default: twice the bayes estimator's)
    # Points per cell side whose mixture a cell's likelihood is (MeasurementModel.cell_tables): with the centre alone,
    # a beacon alone on its channel gives a likelihood too sharp for the cell, and on the office demo layout 4 of 32
    # single failures got a second, wrong verdict against "that beacon dead" (1 at the estimator's own cells).
    subcells: int = 3


def cell_points(grid: PositionGrid, per_side: int) -> np.ndarray:
    """Return the points (P * S, 2) of each cell (S = per_side^2, cell by cell): centres of a per_side^2 split."""
    offsets = (np.arange(per_side) + 0.5) / per_side - 0.5
    ox, oy = np.meshgrid(offsets * grid.cell[0], offsets * grid.cell[1], indexing="ij")
    return (grid.points[:, None, :] + np.stack([ox.ravel(), oy.ravel()], 1)[None]).reshape(-1, 2)


@dataclass(frozen=True)
class _Reference:
    """The tables of one verdict D: every channel under H_D (P, C), and j's channel with j flipped (P, L)."""

    tables: LikelihoodTables
    flipped: LikelihoodTables


class FailureDetector:
    """The sequential test of the module docstring for one layout: the verdict H_D against each flip of it."""

    def __init__(self, scene: Scene, config: DetectorConfig = DetectorConfig()):
        if scene.profile.kind != "interference":
            raise ConfigError("detector", None, "log-distance readings name their beacons: a dead one is absent, "
                                                "nothing to detect")
        if scene.layout is None or scene.layout.count < 2:
            raise ConfigError("detector", None, "needs a layout of at least two beacons")
        if not (config.threshold > 0 and config.cap_factor >= 1.0 and config.clip > 0 and config.margin >= 0
                and 1 <= config.subcells <= 5):
            raise ConfigError("detector", None, f"threshold and clip must be > 0, margin >= 0, cap_factor >= 1 and "
                                                f"subcells 1-5, got {config.threshold}, {config.clip}, "
                                                f"{config.margin}, {config.cap_factor}, {config.subcells}")
        self.scene, self.config = scene, config
        step = config.grid_step or 2.0 * default_grid_step(scene.plan)
        cells = max(1, round(scene.plan.width / step)) * max(1, round(scene.plan.height / step))  # before allocating
        points = cells * config.subcells ** 2
        if points * scene.layout.count > MAX_PAIRS:
            raise ConfigError("detector", None, f"{points:,} cell points x {scene.layout.count:,} beacons exceed its "
                                                f"budget of {MAX_PAIRS:,} pairs (a coarser grid_step, fewer "
                                                "subcells or beacons)")
        self.features = scene.features(cell_points(position_grid(scene.plan, step), config.subcells))
        self._subpoints = config.subcells ** 2
        self._beacons = scene.beacons.to(dtype=torch.float64)
        self.measurement = MeasurementModel(scene.model, self._beacons)
        self.channel = np.asarray(scene.layout.channel, dtype=np.int64)
        self._channel_index = torch.as_tensor(self.channel)
        self._references: OrderedDict[frozenset, _Reference] = OrderedDict()
        self._pair_columns: dict[tuple, LikelihoodTables] = {}
        self.reset()

    @property
    def beacons(self) -> int:
        return int(len(self.channel))

    # ---- tables ---------------------------------------------------------------------------------------------------
    def _column(self, c: int, alive: np.ndarray) -> LikelihoodTables:
        """Channel ``c``'s tables (P, 1) with the beacons ``alive`` (L,) transmitting (none: the noise alone)."""
        index = torch.as_tensor(np.flatnonzero(alive & (self.channel == c)), dtype=torch.long)
        b = self._beacons
        on_channel = BeaconTensors(b.positions[index], b.assignment[index][:, [int(c)]], b.tx_power_db[index],
                                   None if b.heights is None else b.heights[index])
        model = MeasurementModel(self.scene.model, on_channel)
        return model.cell_tables(self.features.columns(index), self._subpoints)

    def _alive(self, dead) -> np.ndarray:
        alive = np.ones(self.beacons, dtype=bool)
        alive[list(dead)] = False
        return alive

    def _reference(self, dead: frozenset) -> _Reference:
        if dead in self._references:
            self._references.move_to_end(dead)
            return self._references[dead]
        alive = self._alive(dead)
        index = torch.as_tensor(np.flatnonzero(alive), dtype=torch.long)
        tables = MeasurementModel(self.scene.model, self._beacons.select(index)).cell_tables(
            self.features.columns(index), self._subpoints)
        columns = []
        for j, c in enumerate(self.channel):
            flipped = alive.copy()
            flipped[j] = not flipped[j]
            columns.append(self._column(int(c), flipped))
        flipped = LikelihoodTables(*(torch.cat([getattr(t, name) for t in columns], 1)
                                     for name in ("linear", "log_term", "constant", "censored")))
        self._references[dead] = reference = _Reference(tables, flipped)
        while len(self._references) > _KEPT_VERDICTS + 1:  # "all alive" stays: reset() and revivals go back to it
            oldest = next(k for k in self._references if k)
            del self._references[oldest]
        return reference

    def _pair_column(self, j: int, k: int) -> LikelihoodTables:
        """Their shared channel's tables with both j and k flipped against the verdict."""
        key = (self.dead, j, k)
        if key not in self._pair_columns:
            alive = self._alive(self.dead)
            alive[[j, k]] = ~alive[[j, k]]
            self._pair_columns = {key: self._column(int(self.channel[j]), alive)}  # one pair is watched at a time
        return self._pair_columns[key]

    # ---- evidence -------------------------------------------------------------------------------------------------
    def _per_entry(self, s: torch.Tensor, mask: np.ndarray | None, tables: LikelihoodTables) -> torch.Tensor:
        """
        Return l_k(s_bk | p), (B, P, K): each entry's log-likelihood at each cell, not summed over the entries.

        The bayes estimator's own terms (:meth:`MeasurementModel.design`: X = [keep s | keep | censored | keep log s],
        against the stacked [linear | constant | censored | log_term]), block by block per entry; absent entries 0.
        """
        x, _ = self.measurement.design(s, tables, mask)  # interference: no row term
        k = tables.linear.shape[1]
        x, t = x.view(len(s), 4, k), tables.stacked.view(-1, 4, k)
        out = x[:, 0, None, :] * t[:, 0]  # four multiply-adds: a third of einsum's time for these shapes
        for block in range(1, 4):
            out.addcmul_(x[:, block, None, :], t[:, block])
        return out

    def _relative_evidence(self, s: torch.Tensor, mask: np.ndarray | None, pair: tuple[int, int] | None
                           ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Return log p(s | H') - log p(s | H_D) of each flip (B, L), and of the pair's double flip (B,) or None."""
        reference = self._reference(frozenset(self.dead))
        ch = self._channel_index
        per_channel = self._per_entry(s, mask, reference.tables)  # (B, P, C)
        total = per_channel.sum(2)  # (B, P)
        alt = self._per_entry(s[:, ch], None if mask is None else mask[:, self.channel], reference.flipped)
        delta = alt - per_channel[:, :, ch]  # each flip's change of log p(s | p)
        evidence = torch.logsumexp(total, 1)  # the common -log P cancels
        singles = torch.logsumexp(total[:, :, None] + delta, 1) - evidence[:, None]
        if pair is None:
            return singles, None
        j, k = pair
        if self.channel[j] != self.channel[k]:
            both = total + delta[:, :, j] + delta[:, :, k]
        else:
            c = int(self.channel[j])
            column = self._per_entry(s[:, [c]], None if mask is None else mask[:, [c]], self._pair_column(j, k))
            both = total - per_channel[:, :, c] + column[:, :, 0]
        return singles, torch.logsumexp(both, 1) - evidence

    @torch.no_grad()
    def log_factors(self, rss: np.ndarray, mask: np.ndarray | None = None, context: np.ndarray | None = None,
                    pair: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """
        Return the flips' log Bayes factors against the verdict, (B, L), and the pair's statistic's increment (B,).

        ``mask`` (B, C): the entries present (None: the finite ones). ``context`` (B, C): of those, the ones already
        weighed (a window's older entries): the factors are then of the other entries given them.
        """
        c = self.measurement.entries
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, c)
        present = np.isfinite(rss) if mask is None else np.asarray(mask, dtype=bool).reshape(rss.shape)
        s_all = torch.as_tensor(np.where(present, rss, 0.0))
        m_all = None if present.all() else present  # None: the design's fast path
        c_all = None if context is None else np.asarray(context, dtype=bool).reshape(-1, c) & present
        singles, pairs = [], []
        for start in range(0, len(s_all), _BLOCK):
            block = slice(start, start + _BLOCK)
            m_block = None if m_all is None else m_all[block]
            one, both = self._relative_evidence(s_all[block], m_block, pair)
            if c_all is not None:
                weighed = (one, both)
                if bool(c_all[block].any()):
                    # One reading given the entries before it in its round: those entries alone are what the
                    # stream's previous reading was weighed with, so their evidence is usually the one just computed.
                    one_old, both_old = (self._remembered(s_all[block], c_all[block], pair)
                                         or self._relative_evidence(s_all[block], c_all[block], pair))
                    one, both = one - one_old, None if both is None else both - both_old
                self._remember(s_all[block], m_block, pair, weighed)
            singles.append(one.numpy())
            if both is not None:
                j, k = pair
                pairs.append((both - torch.maximum(one[:, j], one[:, k])).numpy())
        if not singles:
            return np.zeros((0, self.beacons)), (np.zeros(0) if pair else None)
        return np.concatenate(singles), (np.concatenate(pairs) if pair else None)

    def _memo_key(self, s: torch.Tensor, mask: np.ndarray | None, pair) -> tuple | None:
        if len(s) != 1:
            return None
        present = np.ones(s.shape[1], dtype=bool) if mask is None else np.asarray(mask[0], dtype=bool)
        return self.dead, pair, present.tobytes(), s[0].numpy()[present].tobytes()

    def _remember(self, s: torch.Tensor, mask: np.ndarray | None, pair, evidence) -> None:
        key = self._memo_key(s, mask, pair)
        self._memo = None if key is None else (key, evidence)

    def _remembered(self, s: torch.Tensor, mask: np.ndarray, pair):
        key = self._memo_key(s, mask, pair)
        return self._memo[1] if key is not None and self._memo is not None and self._memo[0] == key else None

    # ---- the test -------------------------------------------------------------------------------------------------
    def update(self, rss: np.ndarray, mask: np.ndarray | None = None,
               context: np.ndarray | None = None) -> tuple[int, ...]:
        """Take readings (B, C) in order (``mask``, ``context``: :meth:`log_factors`); return the verdict."""
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.measurement.entries)
        rows = np.arange(len(rss))
        mask = None if mask is None else np.asarray(mask, dtype=bool).reshape(rss.shape)
        context = None if context is None else np.asarray(context, dtype=bool).reshape(rss.shape)
        i = 0
        while i < len(rss):
            part = rows[i:i + _BLOCK]
            pair = self._pair
            factors, pair_factors = self.log_factors(rss[part], None if mask is None else mask[part],
                                                     None if context is None else context[part], pair)
            for r in range(len(part)):
                i += 1
                if self._step(factors[r], None if pair_factors is None else pair_factors[r]) or self._pair != pair:
                    break  # a new verdict or a new pair: the rest of the block is weighed against it
        return self.dead

    def _step(self, factors: np.ndarray, pair_factor: float | None) -> bool:
        """One reading's CUSUM update; True when it changes the verdict."""
        cfg = self.config
        cap = cfg.cap_factor * cfg.threshold
        self.scores = np.clip(self.scores + np.clip(factors, -cfg.clip, cfg.clip), 0.0, cap)
        if pair_factor is not None:
            self.pair_score = float(np.clip(self.pair_score + np.clip(pair_factor, -cfg.clip, cfg.clip), 0.0, cap))
        if len(self.dead) >= self.beacons - 2:  # two beacons left: a further death could not be served
            self.scores[self._alive(self.dead)] = 0.0
        order = np.argsort(self.scores)
        j, k = int(order[-1]), int(order[-2])
        first, second = self.scores[j], self.scores[k]
        if first > cfg.threshold and first - second > cfg.margin:
            self._flip({j})
            return True
        if first > cfg.threshold and second > cfg.threshold and len(set(self.dead) ^ {j, k}) <= self.beacons - 2:
            pair = (min(j, k), max(j, k))
            if pair != self._pair:
                self._pair, self.pair_score = pair, 0.0
            elif self.pair_score > cfg.threshold:
                self._flip(set(pair))
                return True
        else:
            self._pair, self.pair_score = None, 0.0
        return False

    def _flip(self, beacons: set[int]) -> None:
        self.dead = tuple(sorted(set(self.dead) ^ beacons))
        self._restart()

    def _restart(self) -> None:
        self._memo: tuple | None = None  # the last single reading's evidence, for the next one of its round
        self.scores = np.zeros(self.beacons)
        self._pair, self.pair_score = None, 0.0
        self._reference(frozenset(self.dead))

    def reset(self) -> None:
        """Back to "all alive", every statistic at 0."""
        self.dead: tuple[int, ...] = ()
        self._restart()


# What a tracker asks of its estimator besides estimate(): answered by the estimator serving the current verdict.
SERVED = ("log_likelihood", "log_likelihood_at", "posterior_support", "grid", "sensor_model")


class FailureAware(Estimator):
    """
    ``estimator`` behind a :class:`FailureDetector` of its scene (see the module docstring).

    ``rebuild(scene)`` makes the same method for a scene without the dead beacons. Building it takes what the
    method's first build took (bayes on Map 1: ~0.1 s, sbl ~0.4 s), once per verdict (the last few are kept). With
    ``background`` (the localizer node) it is built on a thread of its own while the readings go on to the
    estimator of the verdict before; without (replay, evaluation), on the thread that estimates, so that a seeded run
    gives the same numbers. A tracker wrapped around it sees the estimator serving the current verdict (its
    likelihood, its grid). The stream shows the detector each reading once, through :meth:`observe`.
    """

    def __init__(self, estimator: Estimator, rebuild: Callable[[Scene], Estimator],
                 config: DetectorConfig = DetectorConfig(), *, background: bool = False):
        super().__init__(estimator.scene)
        self.name = estimator.name
        self.accepts_partial = estimator.accepts_partial
        self.intact = estimator
        self.detector = FailureDetector(estimator.scene, config)
        self._rebuild = rebuild
        self._built: OrderedDict[tuple[int, ...], Estimator] = OrderedDict({(): estimator})
        self._served: tuple[int, ...] = ()
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="rebuild") if background else None
        self._building: dict[tuple[int, ...], Future] = {}
        self._failed: set[tuple[int, ...]] = set()  # verdicts whose rebuild raised: not tried again
        self.rebuild_error = ""

    def __getattr__(self, name: str):
        # Only for the names a tracker probes with hasattr (and only once built): the serving estimator's.
        if name in SERVED and "intact" in self.__dict__:
            return getattr(self.serving(), name)
        raise AttributeError(name)

    @property
    def dead(self) -> tuple[int, ...]:
        """Return the layout indices of the beacons now reported dead."""
        return self.detector.dead

    @property
    def dead_id(self) -> str:
        """Return the ids of the beacons now reported dead, comma-separated ("" while all read alive)."""
        ids = self.scene.layout.beacon_ids
        return ",".join(ids[j] for j in self.dead)

    @property
    def served_dead(self) -> tuple[int, ...]:
        """Return the verdict whose estimator the last reading went to (behind :attr:`dead` while one is built)."""
        return self._served

    def serving(self) -> Estimator:
        """Return the estimator for the current verdict (in the background: the last one until it is built)."""
        from .evaluation import scene_without  # evaluation imports this module for its detection figures

        key = self.dead
        if key in self._failed:
            return self._built[self._served]
        if key not in self._built:
            if self._executor is None:
                job: Future = Future()
                try:
                    job.set_result(self._rebuild(scene_without(self.scene, key)))
                except Exception as exc:  # noqa: BLE001 - reported like a failed background build
                    job.set_exception(exc)
            else:
                job = self._building.get(key)
                if job is None:
                    job = self._building[key] = self._executor.submit(self._rebuild, scene_without(self.scene, key))
                if not job.done():
                    return self._built[self._served]
                del self._building[key]
            if job.exception() is not None:  # keep serving the verdict before, and say why
                self._failed.add(key)
                self.rebuild_error = f"rebuild without {self.dead_id} failed: {job.exception()}"
                return self._built[self._served]
            self._keep(key, job.result())
        self._built.move_to_end(key)
        self._served = key
        return self._built[key]

    def _keep(self, key: tuple[int, ...], estimator: Estimator) -> None:
        self._built[key] = estimator
        while len(self._built) > _KEPT_VERDICTS + 1:
            del self._built[next(k for k in self._built if k and k != self._served)]

    def observe(self, rss: np.ndarray, mask: np.ndarray | None = None, context: np.ndarray | None = None
                ) -> tuple[int, ...]:
        """Weigh readings (B, K) with presence ``mask`` whose ``context`` entries were weighed before; the verdict."""
        return self.detector.update(rss, mask, context)

    def estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        """Estimate every row with :meth:`serving` (the stream has shown the detector the readings)."""
        return self.serving().estimate(rss, mask)
