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
Local search over a hard layout, scored by the grid-Bayes estimator (beyond the papers).

The soft relaxation of the joint planner (Schaff et al.) settles the beacon count and a rough layout early; its
argmax is then a good start, not a local optimum. This module improves it directly: a hard layout (sites of the
candidate grid and 0-based channels) is scored by the RMSE of the ``bayes`` estimator's posterior mean over a set of
test readings,

    score(layout) = sqrt( mean_n || E[v | s_n; layout] - v_n ||^2 ),   s_n ~ model(v_n; layout)

where the posterior lives on a grid of cells 1/50 of the floor's longer side (half the estimator's resolution: many
readings on a coarse grid rank layouts better than few on a fine one, see SearchConfig) and uses the model's own
measurement likelihood (:class:`beacon_localizer.bayes.MeasurementModel`). Each round of the search has its own test
points and one random draw of readings at them over all candidate sites (the model's ``draw_from_terms``; common
random numbers: every site keeps its phases and every channel its noise whatever the layout, so two layouts' scores
in a round differ by the layout, not by luck), of which a layout reads only its own sites' part. The network trained
for a layout ends close to this estimator on it or below (Map 1 layouts, RMSE net / bayes: 0.0469 / 0.0470,
0.0462 / 0.0476, 0.0368 / 0.0428), so a better score is a better planner output.

With ``robust`` = K > 0 a layout must also survive beacon failures: the score is the mean of the intact RMSE and
the RMSE with K beacons dead, the second over the sets of K (every single beacon for K = 1; one seeded set per
group otherwise), each set on its own share of the same test readings (every n-th; together they are the whole set,
so the failure term costs about what the intact one does). A dead beacon's signal leaves its channel's sum (the
readings keep their common random numbers) and the posterior is that of the layout without it: the information
the surviving beacons carry, which a localizer trained with beacon dropout approaches.

Moves: give one beacon another channel, move one beacon to a free candidate site within ``neighbour_radius``
candidate spacings, (while the layout has fewer than ``max_beacons``) add a beacon at a free site, or (while it has
more than ``min_beacons``) remove one: a beacon whose co-channel interference costs more than its signal gives is
dropped, so the count can only fall where accuracy rises. A move is kept when it lowers the score by more than
``accept_z`` standard errors of the paired difference on the round's readings (:meth:`LayoutScore.beats`). RMSE is
ruled by a few gross errors (on a Map 1 layout the worst 1 % of readings carry 39 % of the squared error, and the
RMSE of 6000 readings varies by 4.7 % between sets), so keeping every move that merely scores lower fills the layout
with moves that were lucky on one set of readings: from one Map 1 start, 1500 more such moves took a layout from
0.0354 to 0.0416 on 60,000 independent readings. Every ``refresh_every`` evaluations a new round starts (new test
points, a new draw seed) and the current layout is rescored, so the search cannot fit one set of points or readings.

Most moves lose (late in a Map 1 search about 98 % of them), and a loser shows it early: a trial is scored in stages
over growing prefixes of the round's readings (``futility``), and dropped at the first stage where it is worse than the
current layout by more than that stage's z paired standard errors, as a group-sequential test stops for futility. Only
survivors are scored on every reading and judged by the acceptance test above. Measured on Map 1 (a 25-beacon search
from a random layout, 900 moves scored in full, replayed): the stages (1/4, z 1) and (1/2, z 0) would have dropped 53 %
and 30 % of the moves, and 2 of the 31 accepted ones, both early in the search (none of 7 in its second half). Run for
50 s on this project's 2-core CPU: 46.6 evaluations a second instead of 22.6 (robust 1: 15.5 instead of 9.0), and a
layout of fresh-reading RMSE 0.036 instead of 0.041 (robust 1: 0.047 instead of 0.055).

The posterior's two products and its softmax run in float32 (``precision``; the tables are built in float64 and
centred over the grid, which leaves every posterior as it was): a reading's terms X_bk T_pk are rounded to 2^-24 of
their size, so a block of readings with a term above ``SINGLE_TERM_MAX`` (a gamma shape near its cap) is scored in
float64. On Map 1 (1500 evaluations from a random 25-beacon layout, 2 threads) float32 made 1.34-1.38x the
evaluations a second (1.33x under the AVX2 emulation) and the same search, move for move; about 1 % of the blocks
fell back, most of them early, on crowded layouts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from beacon_localizer.bayes import MeasurementModel
from beacon_localizer.grids import default_step, position_grid
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import path_features
from beacon_sim.propagation import BeaconTensors, PropagationModel, default_tx_power_db, one_hot


@dataclass(frozen=True)
class SearchConfig:
    # Many readings on a coarse posterior grid rank layouts better than few on a fine one: from one Map 1 layout, 3
    # minutes of search ended at a fresh bayes RMSE of 0.0363 (6000 readings, 1/50 grid) vs 0.0404 (1500, 1/100).
    test_points: int = 6000  # readings per evaluation
    refresh_every: int = 300  # evaluations between fresh test points and readings
    channel_move: float = 0.4  # probability that a move changes a channel (else: relocate, or add when allowed)
    add_move: float = 0.2  # probability of an add move while below max_beacons
    remove_move: float = 0.05  # probability of a remove move while above min_beacons
    min_beacons: int = 3  # fewest beacons a remove move leaves (three fix a position without ambiguity)
    neighbour_radius: float = 2.3  # relocation radius, in candidate-grid spacings
    grid_step: float | None = None  # the scoring posterior's grid (default: 1/50 of the floor's longer side)
    batch: int = 500  # readings per likelihood block
    robust: int = 0  # K: score the mean of the intact RMSE and the RMSE with K beacons dead (0: intact only)
    accept_z: float = 1.0  # a move is kept when it lowers the score by this many standard errors (0: at all)
    # (fraction of the round's readings, z): a trial worse than the current layout by more than z paired standard
    # errors on that first fraction of the readings is dropped there (a futility stop); () scores every trial in full
    futility: tuple[tuple[float, float], ...] = ((0.25, 1.0), (0.5, 0.0))
    # The posterior's products and softmax in float32 (see the module docstring), or "float64": the bayes
    # estimator's own arithmetic, to the bit
    precision: str = "float32"


@dataclass
class SearchResult:
    sites: np.ndarray  # (K,) candidate indices
    channels: np.ndarray  # (K,) 0-based
    initial_score: float
    score: float  # on the last set of test readings
    evaluations: int
    accepted: int

    def summary(self) -> dict:
        return {"evaluations": self.evaluations, "accepted": self.accepted, "beacons": int(len(self.sites)),
                "initial_score": round(self.initial_score, 6), "score": round(self.score, 6)}


@dataclass(frozen=True)
class LayoutScore:
    """
    A layout's score on one round of test readings, with the per-reading squared errors e_tn behind it.

    ``errors`` (T, n): one row per RMSE term (T = 1 intact; T = 2 with ``robust``: intact, beacons dead); the
    score is  S = (1/T) sum_t sqrt(mean_n e_tn).
    """

    errors: np.ndarray

    @property
    def value(self) -> float:
        """Return S."""
        return float(np.sqrt(self.errors.mean(1)).mean()) if self.errors.size else 0.0

    def beats(self, other: "LayoutScore", z: float) -> bool:
        """
        Tell whether this score is lower than ``other``'s (the same readings) by more than ``z`` standard errors.

        The paired difference of the two layouts on the same readings, to first order in e_tn:
        d_n = sum_t (e_tn - e'_tn) / (2 T sqrt(mean_n e'_tn)), with ' the other layout; its standard error is
        std(d) / sqrt(n). ``z`` = 0 is plain "lower". RMSE is ruled by a few gross errors, so a move that only
        seems better on one set of readings is more often luck than gain: z > 0 keeps those out.
        """
        delta = self.value - other.value
        if z <= 0 or delta >= 0:
            return delta < 0
        return delta < -z * self._paired_error(other)

    def worse_than(self, other: "LayoutScore", z: float) -> bool:
        """Tell whether this score is higher than ``other``'s (the same readings) by more than ``z`` standard errors."""
        delta = self.value - other.value
        return delta > 0 and (z <= 0 or delta > z * self._paired_error(other))

    def prefix(self, n: int) -> "LayoutScore":
        """Return the score on the first ``n`` readings."""
        return LayoutScore(self.errors[:, :n])

    def _paired_error(self, other: "LayoutScore") -> float:
        """Return the standard error of the paired difference d_n (see :meth:`beats`)."""
        t, n = self.errors.shape
        scale = 2.0 * t * np.sqrt(np.maximum(other.errors.mean(1, keepdims=True), 1e-300))
        d = ((self.errors - other.errors) / scale).sum(0)
        return float(d.std()) / math.sqrt(n)


@dataclass
class SearchState:
    """Where a search stands: enough to continue it exactly (same moves, same scores) after a checkpoint."""

    sites: np.ndarray
    channels: np.ndarray
    initial_score: float
    score: float
    evaluations: int = 0
    accepted: int = 0
    round: int = 0  # the scorer's round of test readings
    refreshed_at: int = 0  # evaluation count at the last fresh set of readings
    rng: dict | None = None  # the move generator's bit_generator.state

    def result(self) -> SearchResult:
        order = np.argsort(self.sites, kind="stable")
        return SearchResult(self.sites[order], self.channels[order], self.initial_score, self.score,
                            self.evaluations, self.accepted)

    def to_dict(self) -> dict:
        """
        Return plain data (lists, numbers, strings) for a ``weights_only`` checkpoint.

        The rng's 128-bit integers are stored as decimal strings.
        """
        return {"sites": self.sites.tolist(), "channels": self.channels.tolist(),
                "initial_score": self.initial_score, "score": self.score, "evaluations": self.evaluations,
                "accepted": self.accepted, "round": self.round, "refreshed_at": self.refreshed_at,
                "rng": _stringify(self.rng)}

    @classmethod
    def from_dict(cls, data: dict) -> "SearchState":
        return cls(np.asarray(data["sites"], dtype=np.int64), np.asarray(data["channels"], dtype=np.int64),
                   float(data["initial_score"]), float(data["score"]), int(data["evaluations"]),
                   int(data["accepted"]), int(data["round"]), int(data["refreshed_at"]), _numbers(data["rng"]))


def _stringify(value):
    if isinstance(value, dict):
        return {k: _stringify(v) for k, v in value.items()}
    return str(value) if isinstance(value, int) and not isinstance(value, bool) else value


def _numbers(value):
    if isinstance(value, dict):
        return {k: _numbers(v) for k, v in value.items()}
    return int(value) if isinstance(value, str) and value.lstrip("-").isdigit() else value


class LayoutScorer:
    """Scores hard layouts over a fixed candidate set (path features to every candidate computed once)."""

    def __init__(self, plan: FloorPlan, model: PropagationModel, candidates: np.ndarray, channels: int,
                 config: SearchConfig = SearchConfig(), *, seed: int = 0, device: str | torch.device = "cpu"):
        self.plan, self.model, self.channels, self.config = plan, model, channels, config
        self.device = torch.device(device)
        self.candidates = np.asarray(candidates, dtype=float).reshape(-1, 2)
        if config.precision not in ("float32", "float64"):
            raise ConfigError("search", "precision", f"must be float32 or float64, got {config.precision!r}")
        grid = position_grid(plan, config.grid_step or 2.0 * default_step(plan))
        self.grid_points = torch.as_tensor(grid.points, dtype=torch.float64, device=self.device)
        self._grid_points32_t = self.grid_points.T.to(torch.float32).contiguous()  # (2, P)
        self.grid_features = path_features(plan, grid.points, self.candidates, dtype=torch.float64,
                                           device=self.device)
        if model.kind == "log_distance" and config.robust:
            raise ConfigError("--robust", None, "the layout search scores dead beacons on interference profiles "
                                                "only; use --search 0 with --robust on a log_distance profile")
        self._power = default_tx_power_db(model)
        self._everywhere = BeaconTensors(
            torch.as_tensor(self.candidates, dtype=torch.float64, device=self.device),
            torch.zeros((len(self.candidates), channels), dtype=torch.float64, device=self.device),
            torch.full((len(self.candidates),), self._power, dtype=torch.float64, device=self.device))
        self.seed = seed
        self.round = 0
        self._round_set: tuple | None = None  # (round, points, path terms, draw): this round's, see _current

    def next_round(self) -> None:
        """Switch to the next round: fresh test points and a fresh draw seed."""
        self.round += 1

    def _current(self) -> tuple:
        """
        Return this round's test points (n, 2), their path terms to every candidate site and the round's draw.

        Each round draws its own points (seeded by the round: a resumed search sees the same ones), so a long search
        cannot fit its layout to one set of hard points. The draw's generator is re-seeded per round too: each site
        keeps its random phase whatever the layout (common random numbers), so layouts differ by placement, not luck;
        and a layout's readings cost only its own beacons.
        """
        if self._round_set is None or self._round_set[0] != self.round:
            points = self.plan.sample_free(self.config.test_points, np.random.default_rng([self.seed, 31, self.round]))
            terms = self.model.path_terms(path_features(self.plan, points, self.candidates, dtype=torch.float64,
                                                        device=self.device), self._everywhere)
            generator = torch.Generator(device=self.device)
            generator.manual_seed(self.seed * 1_000_003 + self.round)
            draw = self.model.draw_from_terms(terms, self.channels, generator)
            self._round_set = (self.round, torch.as_tensor(points, dtype=torch.float64, device=self.device), terms,
                               draw)
        return self._round_set[1:]

    @property
    def points(self) -> torch.Tensor:
        """Return this round's test points, (test_points, 2)."""
        return self._current()[0]

    @property
    def terms(self):
        """Return this round's path terms from every candidate site to its test points (``path_terms``)."""
        return self._current()[1]

    def score(self, sites: np.ndarray, channels: np.ndarray) -> float:
        """
        Return the posterior-mean RMSE of the layout on this round's test readings.

        ``sites`` are candidate indices, ``channels`` 0-based. With ``robust`` K, the score is the mean of that RMSE
        and the RMSE with K beacons dead.
        """
        return self.evaluate(sites, channels).value

    def evaluate(self, sites: np.ndarray, channels: np.ndarray) -> "LayoutScore":
        """Return the layout's :class:`LayoutScore` on this round's test readings (``score`` is its value)."""
        trial = _Trial(self, sites, channels)
        return LayoutScore(trial.errors(0, len(self.points)))

    def challenge(self, current: LayoutScore, sites: np.ndarray, channels: np.ndarray) -> LayoutScore | None:
        """
        Score a trial layout against ``current`` (this round's score of the layout it would replace) in stages.

        Returns None where a stage of ``futility`` finds it worse by more than that stage's z; else its full
        :class:`LayoutScore`, the same as :meth:`evaluate`'s.
        """
        trial = _Trial(self, sites, channels)
        n = len(self.points)
        done, parts = 0, []
        for fraction, z in self.config.futility:
            upto = int(round(fraction * n))
            if not done < upto < n:  # stages must grow and stop short of the whole round
                continue
            parts.append(trial.errors(done, upto))
            done = upto
            if LayoutScore(np.concatenate(parts, 1)).worse_than(current.prefix(done), z):
                return None
        parts.append(trial.errors(done, n))
        return LayoutScore(np.concatenate(parts, 1))

    def _tables(self, sites: np.ndarray, channels: np.ndarray, columns: np.ndarray | None = None):
        """
        Build the measurement model of the beacons at ``sites`` on ``channels`` and its tables.

        The tables are over the scoring grid (for the channels ``columns`` only, when given).
        """
        index = torch.as_tensor(sites, device=self.device)
        assignment = one_hot(torch.as_tensor(channels, device=self.device), self.channels, torch.float64)
        if columns is not None:
            assignment = assignment[:, torch.as_tensor(columns, device=self.device)]
        beacons = BeaconTensors(torch.as_tensor(self.candidates[sites].reshape(-1, 2), dtype=torch.float64,
                                                device=self.device),
                                assignment, torch.full((len(index),), self._power, dtype=torch.float64,
                                                       device=self.device))
        measurement = MeasurementModel(self.model, beacons, device=self.device)
        return measurement, measurement.tables(self.grid_features.columns(index))

    def _readings(self, sites: np.ndarray, channels: np.ndarray, rows: slice = slice(None),
                  alive: torch.Tensor | None = None) -> torch.Tensor:
        """
        Return the layout's readings at this round's test points ``rows``, from the round's draw.

        ``alive`` (rows, len(sites)) scales each beacon's amplitude per reading (0: dead; interference profiles, the
        model's ``scale``).
        """
        index = torch.as_tensor(sites, device=self.device)
        assignment = one_hot(torch.as_tensor(channels, device=self.device), self.channels, torch.float64)
        draw = tuple(t[..., rows, :] for t in self._current()[2])  # every part of a draw is (..., points, columns)
        if alive is None:
            return self.model.readings_from_draw(draw, assignment, index)
        return self.model.readings_from_draw(draw, assignment, index, scale=alive)

    def _squared_errors(self, rss: torch.Tensor, truth: torch.Tensor, measurement: MeasurementModel,
                        tables) -> np.ndarray:
        """Per-reading squared error of the posterior mean over ``rss`` under ``measurement``'s ``tables``, (n,)."""
        single = _single_precision_tables(tables) if self.config.precision == "float32" else None
        out = []
        for start in range(0, len(rss), self.config.batch):
            rows = slice(start, start + self.config.batch)
            x = None
            if single is not None:
                x, _ = measurement.design(rss[rows], tables)  # the row term is free of the point: the softmax drops it
                if not x.shape[1] or float((x.abs().amax(0) * single[1][:x.shape[1]]).max()) > SINGLE_TERM_MAX:
                    x = None
            if x is not None:
                # linear (X T^T), not X @ T.T: 2-3x faster for these shapes (and for the (P, 2) mean)
                w = torch.softmax(torch.nn.functional.linear(x.to(torch.float32), single[0][:, :x.shape[1]]), dim=1)
                mean = torch.nn.functional.linear(w, self._grid_points32_t).to(torch.float64)
            else:
                w = torch.softmax(measurement.log_likelihood(rss[rows], tables), dim=1)
                mean = w @ self.grid_points
            out.append(((mean - truth[rows]) ** 2).sum(1))
        return torch.cat(out).cpu().numpy() if out else np.zeros(0)


# float32 keeps a product term to within 2^-24 of its size: below 2^22 (a rounding of at most 1/8 nat a term) the
# search's posterior takes it in float32, above it (a gamma shape near its cap, a likelihood sharper than the grid)
# in float64.
SINGLE_TERM_MAX = float(2 ** 22)


def _single_precision_tables(tables) -> tuple[torch.Tensor, torch.Tensor]:
    """
    Return the stacked tables centred over the points, in float32, and the largest magnitude of each column.

    Centring subtracts sum_k X_bk mean_p T_pk from reading b's log-likelihood at every point alike: the posterior is
    unchanged, and the terms float32 rounds are the tables' variation over the floor, not their offset.
    """
    centred = tables.stacked - tables.stacked.mean(0, keepdim=True)
    return centred.to(torch.float32), centred.abs().amax(0)


class _Trial:
    """
    One layout on a scorer's round: its likelihood tables, built once, and its squared errors on any range of readings.

    With ``robust`` K, reading n of the round is scored intact and with the beacons of failure set n mod G dead (G
    sets: every single beacon for K = 1, seeded sets otherwise). The dead beacons' amplitudes are zeroed row by row,
    so one draw with the intact draw's random numbers gives every set its readings; a dead beacon changes only its
    channel's column of the likelihood tables.
    """

    @torch.no_grad()
    def __init__(self, scorer: LayoutScorer, sites: np.ndarray, channels: np.ndarray):
        self.scorer = scorer
        self.sites = np.asarray(sites, dtype=np.int64)
        self.channels = np.asarray(channels, dtype=np.int64)
        self.measurement, self.tables = scorer._tables(self.sites, self.channels)
        k, n = scorer.config.robust, len(self.sites)
        self.sets: list[np.ndarray] = []
        if k and n > k:
            if k == 1:
                self.sets = [np.array([j]) for j in range(n)]
            else:
                rng = np.random.default_rng([scorer.seed, 53, scorer.round])
                self.sets = [rng.choice(n, size=k, replace=False) for _ in range(n)]
        self._failed_tables: dict[int, object] = {}

    @torch.no_grad()
    def errors(self, start: int, stop: int) -> np.ndarray:
        """Return the squared errors of readings ``start:stop``, (T, stop - start): intact (and, robust, failed)."""
        sc, rows = self.scorer, slice(start, stop)
        truth = sc.points[rows]
        intact = sc._squared_errors(sc._readings(self.sites, self.channels, rows), truth, self.measurement,
                                    self.tables)
        if not self.sets:
            return intact[None]
        groups = len(self.sets)
        group = np.arange(start, stop) % groups
        alive = torch.ones((stop - start, len(self.sites)), dtype=torch.float64, device=sc.device)
        for g, dead in enumerate(self.sets):
            alive[torch.as_tensor(np.flatnonzero(group == g), device=sc.device)[:, None],
                  torch.as_tensor(dead, device=sc.device)[None, :]] = 0.0
        rss = sc._readings(self.sites, self.channels, rows, alive)
        failed = np.empty(stop - start)
        for g in np.unique(group):
            local = np.flatnonzero(group == g)
            index = torch.as_tensor(local, device=sc.device)
            failed[local] = sc._squared_errors(rss[index], truth[index], self.measurement, self._failed(int(g)))
        return np.stack([intact, failed])

    def _failed(self, g: int):
        """Return the likelihood tables of the layout with failure set ``g`` dead (built once per trial)."""
        if g not in self._failed_tables:
            sc, dead = self.scorer, self.sets[g]
            keep = np.ones(len(self.sites), dtype=bool)
            keep[dead] = False
            hit = np.unique(self.channels[dead])
            # The surviving beacons of the channels hit (none: the channel measures noise alone).
            survivors = keep & np.isin(self.channels, hit)
            _, sub_tables = sc._tables(self.sites[survivors], self.channels[survivors], columns=hit)
            self._failed_tables[g] = self.tables.with_columns(torch.as_tensor(hit, device=sc.device), sub_tables)
        return self._failed_tables[g]


def neighbour_table(candidates: np.ndarray, radius: float) -> list[np.ndarray]:
    """
    Return, for each candidate, the other candidates within ``radius`` candidate spacings.

    A candidate spacing is the smallest pairwise distance.
    """
    tree = cKDTree(candidates)
    spacing = float(tree.query(candidates, k=2)[0][:, 1].min()) if len(candidates) > 1 else 1.0
    return [np.array(sorted(set(n) - {i}), dtype=np.int64)
            for i, n in enumerate(tree.query_ball_point(candidates, radius * spacing))]


def search_layout(scorer: LayoutScorer, sites: np.ndarray, channels: np.ndarray, *, seed: int,
                  max_beacons: int | None = None, evaluations: int | None = None,
                  should_stop: Callable[[], bool] = lambda: False,
                  report: Callable[[SearchState], None] | None = None,
                  resume: SearchState | None = None) -> SearchState:
    """
    Run a local search from (``sites``, ``channels``), keeping the moves that pass :meth:`LayoutScore.beats`.

    The search runs until ``evaluations`` scores in all (None: no limit) or ``should_stop()`` (a deadline, a cancel
    flag). ``report`` sees the state after every evaluation (the caller checkpoints it); ``resume`` continues from
    such a state exactly as if the search had not stopped (``sites`` and ``channels`` are then ignored).
    Deterministic for a given seed and evaluation count.
    """
    cfg = scorer.config
    rng = np.random.default_rng([seed, 41])
    neighbours = neighbour_table(scorer.candidates, cfg.neighbour_radius)
    if resume is None:
        sites, channels = np.asarray(sites, dtype=np.int64).copy(), np.asarray(channels, dtype=np.int64).copy()
        current = scorer.evaluate(sites, channels)
        state = SearchState(sites, channels, current.value, current.value, round=scorer.round)
    else:
        state = SearchState(**{**resume.__dict__, "sites": resume.sites.copy(), "channels": resume.channels.copy()})
        scorer.round = state.round
        rng.bit_generator.state = state.rng
        current = scorer.evaluate(state.sites, state.channels)  # the readings of its round again: the same errors
    while (evaluations is None or state.evaluations < evaluations) and not should_stop() and len(state.sites):
        sites, channels = state.sites, state.channels
        if state.evaluations % cfg.refresh_every == 0 and state.refreshed_at != state.evaluations:
            scorer.next_round()
            current = scorer.evaluate(sites, channels)
            state.round, state.score = scorer.round, current.value
            state.refreshed_at = state.evaluations
        trial_sites, trial_channels = sites.copy(), channels.copy()
        occupied = set(sites.tolist())
        can_add = max_beacons is not None and len(sites) < max_beacons and len(sites) < len(scorer.candidates)
        if can_add and rng.random() < cfg.add_move:
            free = np.setdiff1d(np.arange(len(scorer.candidates)), sites)
            trial_sites = np.append(trial_sites, rng.choice(free))
            trial_channels = np.append(trial_channels, rng.integers(scorer.channels))
        elif len(sites) > cfg.min_beacons and rng.random() < cfg.remove_move:
            i = rng.integers(len(sites))
            trial_sites, trial_channels = np.delete(trial_sites, i), np.delete(trial_channels, i)
        elif scorer.channels > 1 and rng.random() < cfg.channel_move:
            i = rng.integers(len(sites))
            trial_channels[i] = (trial_channels[i] + rng.integers(1, scorer.channels)) % scorer.channels
        else:
            i = rng.integers(len(sites))
            options = [j for j in neighbours[sites[i]] if j not in occupied]
            if not options:
                continue
            trial_sites[i] = rng.choice(options)
        trial = scorer.challenge(current, trial_sites, trial_channels)  # None: dropped at a futility stage
        state.evaluations += 1
        if trial is not None and trial.beats(current, cfg.accept_z):
            current, state.score, state.sites, state.channels = trial, trial.value, trial_sites, trial_channels
            state.accepted += 1
        state.rng = rng.bit_generator.state
        if report is not None:
            report(state)
    state.rng = rng.bit_generator.state
    return state
