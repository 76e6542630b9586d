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
Seeded simulated annealing with restarts, for planners whose objective is cheap to update after a small move.

Schedule (one restart, ``K = iterations`` moves):

* Initial temperature from the spread of objective changes of random moves (White 1984 / Kirkpatrick): ``probe_moves``
  full-size moves from the start state, uphill changes d+ > 0, and

      T0 = mean(d+) / ln(1 / chi0),

  so that the average uphill move is accepted with probability ``chi0`` (``initial_acceptance``) at the start. With
  no uphill probe (a flat start) T0 falls back to the mean absolute change, else to ``1e-9 (1 + |cost|)``.
* Geometric cooling from T0 to ``final_ratio * T0``:  T_k = T0 * final_ratio^(k / (K - 1)).
* Move sizes shrinking with temperature: the proposal gets ``step_k = s0 (T_k / T0)^gamma`` (s0 = ``first_step``,
  1 by default, also the probe moves' size), with gamma = ln(min_step / s0) / ln(final_ratio), so the step falls
  geometrically from s0 to ``min_step`` with T.
* Metropolis acceptance: a move changing the cost by d is taken if d <= 0, else with probability exp(-d / T_k).

Restart r starts from ``start(r, rng)`` with its own temperature probe; the best state over all restarts wins. The
walk follows the cost; "best" is by the problem's ``score()`` when it has one (the true objective of the last
``reset``/``trial``, when the cost is a smoothed surrogate of it), ties broken by the cost. Every random number comes
from the generator handed in, so a seed reproduces the run exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Generic, Protocol, TypeVar

import numpy as np

from beacon_sim.errors import ConfigError

State = TypeVar("State")


class AnnealingProblem(Protocol[State]):
    """What the annealer needs. ``trial`` may be incremental with respect to the current state."""

    def reset(self, state: State) -> float:
        """Make ``state`` current; its cost."""

    def trial(self, state: State) -> float:
        """Cost of ``state`` (a proposal from the current state); does not change the current state."""

    def accept(self) -> None:
        """Make the state of the last ``trial`` current."""

    def propose(self, state: State, rng: np.random.Generator, step: float) -> State:
        """Return a random neighbour of ``state``; ``step`` in (0, 1] scales the move size."""

    # Optional: ``score() -> float``, the objective the best state is chosen by (default: the cost).


@dataclass(frozen=True)
class Schedule:
    iterations: int = 3000  # moves per restart
    restarts: int = 2
    initial_acceptance: float = 0.5  # chi0 (0.8, the textbook value, spent most moves in a random walk here)
    probe_moves: int = 48
    final_ratio: float = 1e-3  # T_end / T0
    min_step: float = 0.03  # move size at T_end, relative to full-size moves
    first_step: float = 1.0  # move size of the probe and the first moves (< 1: a refinement from a good state)

    def __post_init__(self):
        checks = [("--iterations", self.iterations >= 1 and float(self.iterations).is_integer(), ">= 1"),
                  ("--restarts", self.restarts >= 1 and float(self.restarts).is_integer(), ">= 1"),
                  ("initial_acceptance", 0.0 < self.initial_acceptance < 1.0, "in (0, 1)"),
                  ("probe_moves", self.probe_moves >= 1, ">= 1"),
                  ("final_ratio", 0.0 < self.final_ratio < 1.0, "in (0, 1)"),
                  ("min_step", 0.0 < self.min_step <= 1.0, "in (0, 1]"),
                  ("first_step", self.min_step <= self.first_step <= 1.0, "in [min_step, 1]")]
        for name, ok, what in checks:
            if not ok:
                raise ConfigError(name, None, f"must be {what}, got {getattr(self, name.strip('-'), None)!r}")

    def temperature(self, t0: float, k: int) -> float:
        return t0 * self.final_ratio ** (k / max(1, self.iterations - 1))

    def step(self, k: int) -> float:
        return self.first_step * (self.min_step / self.first_step) ** (k / max(1, self.iterations - 1))


@dataclass
class AnnealResult(Generic[State]):
    state: State
    cost: float
    start_cost: float  # cost of the first restart's start state
    score: float = math.nan  # score of ``state`` (= cost without a score())
    start_score: float = math.nan
    evaluations: int = 0
    accepted: int = 0
    cancelled: bool = False
    restart_costs: list[float] = field(default_factory=list)  # best cost reached by each restart
    temperatures: list[float] = field(default_factory=list)  # T0 of each restart


def initial_temperature(deltas: np.ndarray, cost: float, acceptance: float) -> float:
    """T0 = mean uphill change / ln(1 / chi0); fallbacks for a flat probe (see the module docstring)."""
    deltas = np.asarray(deltas, dtype=float)
    deltas = deltas[np.isfinite(deltas)]
    uphill = deltas[deltas > 0]
    if len(uphill):
        return float(uphill.mean() / math.log(1.0 / acceptance))
    if len(deltas) and np.abs(deltas).mean() > 0:
        return float(np.abs(deltas).mean() / math.log(1.0 / acceptance))
    return 1e-9 * (1.0 + abs(cost))


# report(restart, iteration, best_cost, current_cost) -> True to stop early
Reporter = Callable[[int, int, float, float], bool]


def anneal(problem: AnnealingProblem[State], start: Callable[[int, np.random.Generator], State], schedule: Schedule,
           rng: np.random.Generator, report: Reporter | None = None, *, report_every: int | None = None
           ) -> AnnealResult[State]:
    """Anneal ``problem`` from ``start(r, rng)`` for each restart r; the best state found (see module docstring)."""
    every = report_every or max(1, schedule.iterations // 100)
    scored = getattr(problem, "score", None)

    def rank(cost: float) -> tuple[float, float]:
        return (scored() if scored is not None else cost, cost)

    result: AnnealResult | None = None
    for r in range(schedule.restarts):
        state = start(r, rng)
        cost = problem.reset(state)
        key = rank(cost)
        if result is None:
            result = AnnealResult(state, cost, cost, key[0], key[0])
            best_overall = key
        result.evaluations += 1
        probes = [problem.trial(problem.propose(state, rng, schedule.first_step)) - cost
                  for _ in range(schedule.probe_moves)]
        result.evaluations += len(probes)
        t0 = initial_temperature(np.array(probes), cost, schedule.initial_acceptance)
        result.temperatures.append(t0)
        best_state, best_key = state, key
        for k in range(schedule.iterations):
            temperature = schedule.temperature(t0, k)
            candidate = problem.propose(state, rng, schedule.step(k))
            new_cost = problem.trial(candidate)
            result.evaluations += 1
            delta = new_cost - cost
            if delta <= 0 or rng.random() < math.exp(-delta / temperature):
                new_key = rank(new_cost)
                problem.accept()
                state, cost = candidate, new_cost
                result.accepted += 1
                if new_key < best_key:
                    best_state, best_key = state, new_key
            if report is not None and (k % every == every - 1 or k == schedule.iterations - 1):
                if report(r, k + 1, min(best_key[0], best_overall[0]), cost):
                    result.cancelled = True
                    break
        result.restart_costs.append(best_key[0])
        if best_key <= best_overall:
            result.state, result.score, result.cost = best_state, best_key[0], best_key[1]
            best_overall = best_key
        if result.cancelled:
            break
    return result
