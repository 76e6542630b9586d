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
The training loop.

:class:`Trainer` (joint placement + localizer, or the localizer for a fixed layout) steps, hardens the placement,
runs the layout search, evaluates on a fixed held-out set into :class:`TrainingRow` rows, and writes, loads and checks
its checkpoints against the run's fingerprint.
"""
from __future__ import annotations

import hashlib
import io
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from beacon_localizer.networks import Localizer, build_localizer, fork_optimizer_state, restrict_inputs
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_bytes, plain_data
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import path_features
from beacon_sim.propagation import BeaconTensors, PropagationModel, default_tx_power_db, one_hot

from ..base import NullProgress, Progress
from ..layout_search import LayoutScorer, SearchResult, SearchState, search_layout
from .config import CHECKPOINT_COST_FACTOR, CHECKPOINT_FORMAT, TrainConfig
from .interrupt import _DeferredInterrupt
from .pool import SiteWeights, beacon_dropout, build_pool, random_presence

# Share of training readings with beacons dead under --robust. Map 1, 15 minutes: 0.25 gave intact 0.0420 and mean
# single failure 0.0534; 0.5 gave 0.0456 / 0.0563 and 0.0412 / 0.0587 (two runs).
ROBUST_ROWS = 0.25
# Gated (log-distance) joint training: a site's presence is sigmoid(alpha (w_1 - w_0) + log GATED_OPTIONS), as if it
# chose among that many channels (an interference site with C channels has exactly this form, log C), so every site
# starts present with probability 8 / 9 whatever the temperature. Measured on the office, 1500 steps: with no prior
# (1 / 2) the count penalty closed every gate before the network had learnt to use a site (0 beacons); a prior put
# into the weights instead grows with the temperature and kept all 160.
GATED_OPTIONS = 8
# With a wall-clock budget the search gives up budget to the final training where steps are slow, so that the
# localizer gets about this many steps on the searched layout. Map 1 on a 2-core AMD EPYC: in bfloat16 (~95 steps/s,
# the configured split stands) the network reached the search's bayes score (0.0337 against 0.0330) after 26k
# steps; under the AVX2 emulation at the reference AVX2 machine's budget (6.9 minutes, seed 0) the configured split
# left the network 3.5k steps and RMSE 0.0409 (worst-case 0.115) on a layout that scored 0.0365, this rule (search
# 0.2) 6.8k steps and 0.0351 (0.090).
HARD_PHASE_STEPS = 20_000
MIN_SEARCH_SHARE = 0.5  # the search keeps at least this share of its configured budget fraction
# Steps on the frozen layout timed before the split is settled: the rule budgets steps of that phase, and a step of
# the joint phase (which samples every candidate site) is not one. Map 1, bfloat16, 2 threads: shares 0.34-0.35 from
# the probe, 0.30-0.35 from the joint phase's mean rate (the VM's speed drifts between such runs). 200 steps: 2-8 s.
RATE_PROBE_STEPS = 200
# The profile's site learning rate moves a gate by about site_lr per step, and the gates of a plan must move about
# site_lr x SITE_SOFT_STEPS before hardening for the count penalty to close the ones that do not pay. A plan with
# fewer soft-phase steps (a short budget, a zone of a large floor on a slow CPU) scales its site learning rate up to
# make that movement, by at most SITE_LR_MAX_FACTOR. Measured on a 37.5 m zone of the synthetic offices in 28 s (its
# share of 15 minutes on 240 x 120 m), seeds 0 / 1, 324 sites: with fast bfloat16 (~270 soft steps) the profile's
# rate kept 86 / 48; in float32 under the AVX2 emulation (~120 soft steps) it kept 323 / 320, with 200 here 198 /
# 198, with 400 95 / 94 (and 64 / 36 with bfloat16). Map 1 in 15 minutes has thousands of soft steps: factor 1.
SITE_SOFT_STEPS = 400
SITE_LR_MAX_FACTOR = 10.0
SITE_RATE_PROBE_STEPS = 20  # steps timed before a wall-clock budget's step count is estimated


@dataclass
class TrainingRow:
    iteration: int
    seconds: float
    fraction: float
    temperature: float
    reg_weight: float
    loss: float
    mse: float
    expected_beacons: float
    hard_beacons: int
    heldout_rmse: float
    phase: str


class Trainer:
    """
    Joint placement + localizer training, or localizer training for a fixed layout.

    Joint training has ``site_positions`` = candidate sites and ``fixed=None``; training for a fixed layout has
    ``fixed`` = its hard BeaconTensors and ``site_positions`` = its beacon positions.
    """

    def __init__(self, plan: FloorPlan, model: PropagationModel, site_positions: np.ndarray, channels: int,
                 config: TrainConfig, *, fixed: BeaconTensors | None = None, transform: str | None = None,
                 report: Callable[[float, str], None] | None = None):
        self.plan, self.model, self.config, self.channels = plan, model, config, channels
        self.loss_scale = max(plan.width, plan.height)  # errors in "floor widths", the unit of the paper's lambda
        self.device = torch.device(config.device)
        self.autocast = config.autocast_dtype()
        self.sites = torch.as_tensor(np.asarray(site_positions, float), dtype=torch.float32, device=self.device)
        self.joint = fixed is None
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(config.seed)
        prof = config.profile
        report = report or (lambda f, m: None)
        eval_pts = plan.sample_free(config.eval_points, np.random.default_rng([config.seed, 1]))
        self.eval_points = torch.as_tensor(eval_pts, dtype=torch.float32, device=self.device)
        self.eval_features = path_features(plan, eval_pts, site_positions, dtype=torch.float32, device=self.device)
        # Joint placement on a log-distance profile: every candidate site is a potential beacon and its own entry of
        # a masked network, present in each training reading with the site's probability (see batch_loss).
        self.gated = self.joint and model.kind == "log_distance"
        if self.joint:
            self.site_weights = SiteWeights(len(self.sites), channels, prof.site_init_std, self.generator)
            if self.gated:
                self.site_weights.presence_bias = math.log(GATED_OPTIONS)
            self.fixed = None
            inputs = len(self.sites) if self.gated else channels
        else:
            self.site_weights = None
            self.fixed = fixed.to(device=self.device, dtype=torch.float32)  # heights and ids (a radio map) kept
            inputs = model.num_channels(self.fixed)
        site_tensors = self.fixed if self.fixed is not None else self._beacons(
            None, torch.zeros((len(self.sites), channels), device=self.device))
        self.pool = build_pool(plan, model, site_tensors, config.pool, config.seed, device=self.device,
                               report=lambda f: report(f, "computing wall crossings of the training locations"))
        # dBm readings are already logarithmic: only linear interference power gets the profile's transform.
        masked = self.gated or (config.input_dropout > 0 and inputs > 1)
        # A gated network's complete readings (every candidate site) never occur: no complete-readings body there.
        spec = prof.network_spec(inputs, transform or (None if model.kind == "interference" else "identity"),
                                 masked=masked, full_body=masked and not self.gated and config.full_body_from < 1.0,
                                 float32_cpu=config.float32_cpu)
        self.network: Localizer = build_localizer(spec, plan.width, plan.height, seed=config.seed, device=self.device)
        groups = [{"params": list(self.network.parameters()), "lr": prof.lr, "base_lr": prof.lr}]
        if self.joint:
            groups.append({"params": [self.site_weights.weight], "lr": prof.site_lr, "base_lr": prof.site_lr})
        if prof.optimizer == "adam":
            self.optimizer = torch.optim.Adam(groups)
        elif prof.optimizer == "sgd":
            self.optimizer = torch.optim.SGD(groups, momentum=prof.momentum)
        else:
            raise ConfigError("profile", "optimizer", f"must be adam or sgd, got {prof.optimizer!r}")
        self.iteration = 0
        self.seconds = 0.0
        self.hard_sites: torch.Tensor | None = None if self.joint else torch.arange(len(self.sites), device=self.device)
        self.hard_channels: torch.Tensor | None = None
        self.history: list[TrainingRow] = []
        self._recent: list[tuple[float, float]] = []
        self.search_result: SearchResult | None = None  # the finished search
        self.search_fraction = config.search_fraction  # the search's budget share, settled when hardening
        self.split_settled = True  # False from hardening until RATE_PROBE_STEPS hard steps have set search_fraction
        self.hard_start: tuple[int, float] | None = None  # (iteration, seconds) at hardening
        # Budget fraction of the first step on the final layout (after the search; 0 for a fixed layout): the
        # complete-readings body forks at a share of the training from there (see full_body_fork)
        self.final_start: float | None = None if self.joint else 0.0
        self.search_state: SearchState | None = None  # a search under way (checkpointed, resumed exactly)
        self._checkpoint_cost = 0.0  # seconds the last checkpoint took to write

    # ---- state ---------------------------------------------------------------------------------------------------
    @property
    def fraction(self) -> float:
        return self.config.budget.fraction(self.iteration, self.seconds)

    @property
    def searched(self) -> bool:
        """No search is due: a fixed layout, the search switched off, or finished (a stopped one is under way)."""
        return not self.joint or self.search_fraction <= 0 or self.search_result is not None

    @property
    def search_summary(self) -> dict | None:
        """
        Return the search's evaluations, scores, beacon count and budget share for records.

        ``finished`` is False while the search is under way.
        """
        share = {"budget_fraction": round(self.search_fraction, 4)}
        if self.search_result is not None:
            return {**self.search_result.summary(), "finished": True, **share}
        if self.search_state is not None:
            return {**self.search_state.result().summary(), "finished": False, **share}
        return None

    @property
    def hardened(self) -> bool:
        return not self.joint or self.hard_channels is not None

    @property
    def full_body_fork(self) -> float | None:
        """
        Return the budget fraction at which the complete-readings body forks (None: the final layout is not reached).

        That is ``full_body_from`` of the way through the training on the final layout, f0 + r (1 - f0) with f0 =
        :attr:`final_start`: a fixed layout trains on it from f0 = 0, a joint plan from the end of its search.
        """
        if self.final_start is None:
            return None
        return self.final_start + self.config.full_body_from * (1.0 - self.final_start)

    def current_hard_layout(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(site indices, channels) of the layout the run would output now."""
        if not self.joint:
            return self.hard_sites, torch.argmax(self.fixed.assignment, 1)
        if self.hard_channels is not None:
            return self.hard_sites, self.hard_channels
        return self.site_weights.hard(self.config.max_beacons, self.config.temperature.at(self.fraction))

    def _beacons(self, sites: torch.Tensor | None, assignment: torch.Tensor) -> BeaconTensors:
        pos = self.sites if sites is None else self.sites[sites]
        return BeaconTensors(pos, assignment, torch.full((len(pos),), default_tx_power_db(self.model),
                                                         device=self.device))

    def _site_mask(self, sites: torch.Tensor) -> torch.Tensor:
        """(L,) float: 1 at the candidate sites ``sites``, 0 elsewhere (a gated network's presence of a layout)."""
        mask = torch.zeros(len(self.sites), device=self.device)
        mask[sites] = 1.0
        return mask

    def harden(self) -> None:
        """Freeze the placement to its argmax; from now on only the localizer trains."""
        if self.hardened:
            return
        self.hard_sites, self.hard_channels = self.site_weights.hard(self.config.max_beacons,
                                                                     self.config.temperature.at(self.fraction))
        self.site_weights.weight.requires_grad_(False)
        self.hard_start = (self.iteration, self.seconds)
        # A wall-clock budget's split waits for the hard steps' rate (settle_split); an iteration budget's stands.
        self.split_settled = not self._split_adapts

    @property
    def _split_adapts(self) -> bool:
        """Whether the search's share follows the step rate: a search, and a wall-clock budget only."""
        budget = self.config.budget
        return self.config.search_fraction > 0 and budget.minutes is not None and budget.iterations is None

    def settle_split(self) -> None:
        """Set the search's share from the rate of the hard steps since hardening (see RATE_PROBE_STEPS)."""
        it0, s0 = self.hard_start
        rate = (self.iteration - it0) / (self.seconds - s0) if self.seconds > s0 else None
        self.search_fraction = self.adapted_search_fraction(rate)
        self.split_settled = True

    def adapted_search_fraction(self, rate: float | None = None) -> float:
        """
        Return the search's budget share for a step rate (steps per second; None: the mean rate so far).

        With a wall-clock budget, the final training (after the search) should get ``HARD_PHASE_STEPS`` steps at
        that rate; where the configured split gives it fewer (a CPU without fast bfloat16 runs ~3x fewer), the search
        hands over budget, keeping at least ``MIN_SEARCH_SHARE`` of its share. An iteration budget splits by
        iterations, the same on every CPU: there the configured split stands.
        """
        cfg = self.config
        share = cfg.search_fraction
        if not self._split_adapts or self.seconds <= 0:
            return share
        if rate is None:
            rate = self.iteration / self.seconds
        wanted_final = HARD_PHASE_STEPS / (rate * 60.0 * cfg.budget.minutes)
        return float(min(share, max(MIN_SEARCH_SHARE * share, 1.0 - cfg.hard_fraction - wanted_final)))

    def search_evaluations(self) -> int | None:
        """
        Return the search's budget in evaluations, or None with a time budget.

        With an iteration-only budget the search is counted in evaluations (one costs about ten steps on an NBP map),
        so a seed still fixes the result; with a time budget it runs until its share of the time is spent.
        """
        budget = self.config.budget
        if budget.minutes is not None:
            return None
        return max(1, round(self.search_fraction * budget.iterations / 10))

    def run_search(self, progress: Progress, should_stop: Callable[[], bool],
                   save: Callable[[], None] | None = None) -> None:
        """
        Improve the hard layout with the Bayes-scored local search.

        The search starts from where a checkpoint left it if it was under way. It is finished when its evaluations or
        its share of the budget are spent; stopped earlier (Ctrl-C, cancel) it stays under way, with its best layout
        as the hard layout, and ``--resume`` continues it. ``save`` (a checkpoint) runs every ``checkpoint_seconds``
        while it searches.
        """
        cfg = self.config
        scorer = LayoutScorer(self.plan, self.model, self.sites.cpu().numpy().astype(float), self.channels,
                              cfg.search, seed=cfg.seed, device=self.device)
        last_report, last_save = [0.0], [time.monotonic()]

        def report(state: SearchState) -> None:
            self.search_state = state
            now = time.monotonic()
            if now - last_report[0] >= 1.0:
                last_report[0] = now
                progress(self.fraction, f"layout search: {state.evaluations} evaluations, bayes RMSE "
                                        f"{state.score:.4f}")
            if save is not None and self.checkpoint_due(last_save[0], now):
                self._adopt(state)
                save()
                last_save[0] = time.monotonic()

        evaluations = self.search_evaluations()
        state = search_layout(scorer, self.hard_sites.cpu().numpy(), self.hard_channels.cpu().numpy(),
                              seed=cfg.seed, max_beacons=cfg.max_beacons, evaluations=evaluations,
                              should_stop=should_stop, report=report, resume=self.search_state)
        self._adopt(state)
        end = cfg.hard_fraction + self.search_fraction
        spent = (state.evaluations >= evaluations) if evaluations is not None else self.fraction >= end
        if spent or len(state.sites) == 0:
            self.search_result, self.search_state = state.result(), None
            self._adopt(self.search_result)  # in site order, as the result lists it
        else:
            self.search_state = state

    def _adopt(self, state: SearchState | SearchResult) -> None:
        """Make the search's current layout the hard layout (what the run outputs and checkpoints)."""
        self.hard_sites = torch.as_tensor(state.sites, device=self.device)
        self.hard_channels = torch.as_tensor(state.channels, device=self.device)

    # ---- one step --------------------------------------------------------------------------------------------------
    def batch_loss(self, f: float) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Return (loss, mse) of one fresh batch at budget fraction ``f``.

        Both are differentiable in the network and (before hardening) the site weights.
        """
        cfg, prof = self.config, self.config.profile
        index = torch.randint(self.pool.size, (prof.batch_size,), generator=self.generator, device=self.device)
        reg = torch.zeros((), device=self.device)
        gate = None  # gated joint training: the presence of each site's reading, (rows, L) draws or (L,) hard
        if not self.joint:
            truth, terms = self.pool.batch(index)
            assignment = self.fixed.assignment
        elif self.hardened:
            truth, terms = self.pool.batch(index, None if self.gated else self.hard_sites)
            assignment = one_hot(self.hard_channels, self.channels)
            gate = self._site_mask(self.hard_sites) if self.gated else None
        else:
            truth, terms = self.pool.batch(index)
            alpha = cfg.temperature.at(f)
            soft = self.site_weights.soft(alpha)
            assignment = soft[:, 1:]
            if self.gated:
                gate, log_prob = self.site_weights.sample_presence(alpha, len(index), self.generator)
            lam = cfg.reg.at(f)
            if lam > 0:
                present = 1.0 - soft[:, 0]
                reg = lam * (present.mean() if cfg.reg.reduction == "mean" else present.sum())
        self.network.train()
        if cfg.robust and self.hardened and self.model.kind == "interference":
            terms = terms * beacon_dropout(terms.shape[0], terms.shape[1], cfg.robust, ROBUST_ROWS, self.generator)
        rss = self.model.sample_from_terms(terms, assignment, self.generator)
        mask = None
        if self.network.spec.masked:
            mask = random_presence(rss.shape[0], rss.shape[1], cfg.input_dropout, self.generator)
        if gate is not None:
            mask = gate * (1.0 if mask is None else mask)
            if cfg.robust and self.hardened:  # dead beacons of the layout: their entries absent
                dead = beacon_dropout(rss.shape[0], len(self.hard_sites), cfg.robust, ROBUST_ROWS, self.generator)
                alive = torch.ones_like(mask)
                alive[:, self.hard_sites] = dead
                mask = mask * alive
        with torch.autocast(device_type=self.device.type, dtype=self.autocast or torch.bfloat16,
                            enabled=self.autocast is not None):
            predicted = self.network(rss, mask)
        error = ((predicted - truth) ** 2).sum(1)
        mse = error.mean()
        loss = mse / self.loss_scale ** 2 + reg
        if self.gated and not self.hardened:  # the sites' worth, by the score function (zero-valued surrogate)
            e = error.detach() / self.loss_scale ** 2
            surrogate = ((e - e.mean()) * log_prob).mean()
            loss = loss + surrogate - surrogate.detach()
        return loss, mse

    def step(self) -> tuple[float, float]:
        """One optimiser step; returns (loss, mse)."""
        prof = self.config.profile
        f = self.fraction
        if self.joint and not self.hardened and f >= self.config.hard_fraction:
            self.harden()
        if self.final_start is None and self.hardened and self.searched:
            self.final_start = f
        if (self.network.spec.full_body and self.final_start is not None and f >= self.full_body_fork
                and not bool(self.network.full_body_ready)):
            fork_optimizer_state(self.optimizer, self.network.fork_full_body())
        loss, mse = self.batch_loss(f)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if prof.grad_clip is not None:
            for group in self.optimizer.param_groups:
                torch.nn.utils.clip_grad_value_([p for p in group["params"] if p.grad is not None], prof.grad_clip)
        factor = prof.lr_factor(f)
        for group in self.optimizer.param_groups:
            group["lr"] = group["base_lr"] * factor
        if self.joint and not self.hardened:
            self.optimizer.param_groups[-1]["lr"] *= self.site_lr_factor()
        self.optimizer.step()
        self.iteration += 1
        return float(loss.detach()), float(mse.detach())

    def site_lr_factor(self) -> float:
        """
        Return the site learning rate's multiplier: max(1, SITE_SOFT_STEPS / expected soft-phase steps), capped.

        The soft phase is the budget's first ``hard_fraction``; its steps are exact with an iteration budget and
        estimated from the rate so far (n / f after n steps at fraction f) with a wall-clock one, once
        SITE_RATE_PROBE_STEPS steps are timed (1 before).
        """
        f = self.fraction
        budget = self.config.budget
        if budget.minutes is None:
            total = float(budget.iterations)
        elif self.iteration >= SITE_RATE_PROBE_STEPS and f > 0:
            total = self.iteration / f
        else:
            return 1.0
        soft = max(1.0, self.config.hard_fraction * total)
        return float(min(SITE_LR_MAX_FACTOR, max(1.0, SITE_SOFT_STEPS / soft)))

    # ---- evaluation -------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(self) -> tuple[float, int]:
        """Held-out RMSE of the current hard layout on the fixed evaluation set (same phases/noise every time)."""
        sites, channels = self.current_hard_layout()
        if self.joint:
            if len(sites) == 0:
                return float("nan"), 0
            beacons = self._beacons(sites, one_hot(channels, self.channels))
        else:
            beacons = self.fixed
        gen = torch.Generator(device=self.device)
        gen.manual_seed(self.config.seed + 1)
        rss = self.model.sample(self.eval_features.columns(sites), beacons, gen)
        self.network.eval()
        mask = None
        if self.gated:  # the layout's readings in their sites' entries, every other entry absent
            full = torch.zeros((len(rss), len(self.sites)), dtype=rss.dtype, device=self.device)
            full[:, sites] = rss
            rss, mask = full, self._site_mask(sites).expand(len(rss), -1)
        err = ((self.network(rss, mask) - self.eval_points) ** 2).sum(1).mean()
        return float(torch.sqrt(err)), int(len(sites))

    def layout_network(self) -> Localizer:
        """
        Return the network for the layout the run outputs.

        That is the network itself, or for gated training its restriction to the layout's sites (exact: an absent
        entry's value and presence inputs are both 0, so its weights never act).
        """
        if not self.gated:
            return self.network
        sites, _ = self.current_hard_layout()
        if len(sites) == 0:
            raise ConfigError("--reg", None, "the beacon penalty removed every beacon of this log-distance plan: "
                                             "lower it (e.g. --reg fixed:0.005, or anneal:0.05)")
        return restrict_inputs(self.network, sites.cpu())

    def log_row(self) -> TrainingRow:
        f = self.fraction
        rmse, hard = self.evaluate()
        losses = np.array(self._recent) if self._recent else np.full((1, 2), np.nan)
        self._recent = []
        if self.joint and not self.hardened:
            with torch.no_grad():
                expected = float(self.site_weights.presence(self.config.temperature.at(f)).sum())
        else:
            expected = float(hard)
        row = TrainingRow(self.iteration, round(self.seconds, 3), f, self.config.temperature.at(f),
                          self.config.reg.at(f) if self.joint and not self.hardened else 0.0,
                          float(losses[:, 0].mean()), float(losses[:, 1].mean()), expected, hard, rmse,
                          "hard" if self.hardened else "joint")
        self.history.append(row)
        return row

    # ---- the loop ---------------------------------------------------------------------------------------------------
    def run(self, progress: Progress | None = None, checkpoint: Path | None = None) -> bool:
        """
        Train until the budget is spent, ``progress.cancelled()`` or Ctrl-C. Returns True when the budget was spent.

        A checkpoint (if a path is given) is written atomically every ``checkpoint_seconds`` and when stopping.
        """
        progress = progress or NullProgress()
        cfg = self.config
        every_it = max(1, cfg.budget.iterations // cfg.evaluations) if cfg.budget.iterations else None
        every_s = 60.0 * cfg.budget.minutes / cfg.evaluations if cfg.budget.minutes else None
        # Everything inside the loop (steps, evaluations, checkpoints) counts against a wall-clock budget.
        base_seconds, start = self.seconds, time.monotonic()
        last_eval_s, last_ckpt = self.seconds, start
        if not self.history:
            self._report(progress, self.log_row())
        with _DeferredInterrupt() as interrupt:
            while self.fraction < 1.0 and not progress.cancelled() and not interrupt.requested:
                if (self.hardened and not self.split_settled
                        and self.iteration - self.hard_start[0] >= RATE_PROBE_STEPS):
                    self.settle_split()
                # Before a step, so that a resumed search continues exactly.
                if self.hardened and self.split_settled and not self.searched:
                    end = cfg.hard_fraction + self.search_fraction

                    def stop_search() -> bool:
                        self.seconds = base_seconds + (time.monotonic() - start)
                        return self.fraction >= end or progress.cancelled() or interrupt.requested

                    def save() -> None:
                        self.seconds = base_seconds + (time.monotonic() - start)
                        self.save_checkpoint(checkpoint)

                    self.run_search(progress, stop_search, save if checkpoint is not None else None)
                    self.seconds = base_seconds + (time.monotonic() - start)
                    last_ckpt = time.monotonic()
                    if self.searched:
                        self._report(progress, self.log_row())  # a row for the searched layout
                        if checkpoint is not None:
                            self.save_checkpoint(checkpoint)
                    continue
                was_hard = self.hardened
                self._recent.append(self.step())
                now = time.monotonic()
                self.seconds = base_seconds + (now - start)
                if ((every_it and self.iteration % every_it == 0) or (every_s and self.seconds - last_eval_s >= every_s)
                        or was_hard != self.hardened or self.fraction >= 1.0):
                    last_eval_s = self.seconds
                    self._report(progress, self.log_row())
                if checkpoint is not None and self.checkpoint_due(last_ckpt, now):
                    self.save_checkpoint(checkpoint)
                    last_ckpt = time.monotonic()
            if self.joint and self.fraction >= 1.0:
                self.harden()
            if self._recent:
                self._report(progress, self.log_row())
            if checkpoint is not None:
                self.save_checkpoint(checkpoint)
            return self.fraction >= 1.0

    def _report(self, progress: Progress, row: TrainingRow) -> None:
        progress(row.fraction, f"{row.phase} it {row.iteration}: rmse {row.heldout_rmse:.4f}, "
                               f"{row.hard_beacons} beacons", loss=row.loss, beacons=row.hard_beacons,
                 rmse=row.heldout_rmse)

    # ---- checkpoints ----------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "fingerprint": self.fingerprint(),
            "iteration": self.iteration,
            "seconds": self.seconds,
            "network": {k: v.detach().cpu().clone() for k, v in self.network.state_dict().items()},
            "site_weights": None if not self.joint else self.site_weights.weight.detach().cpu().clone(),
            "hard_sites": None if self.hard_channels is None else self.hard_sites.cpu(),
            "hard_channels": None if self.hard_channels is None else self.hard_channels.cpu(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "search": None if self.search_result is None else self.search_result.summary(),
            "search_state": None if self.search_state is None else self.search_state.to_dict(),
            "search_fraction": self.search_fraction,
            "split_settled": self.split_settled,
            "hard_start": None if self.hard_start is None else [int(self.hard_start[0]), float(self.hard_start[1])],
            "final_start": self.final_start,
            "history": [asdict(r) for r in self.history],
        }

    def fingerprint(self) -> dict:
        return {"config": plain_data(self.config.fingerprint()), "autocast": str(self.autocast),
                "floorplan_hash": self.plan.content_hash,
                "model": plain_data(_model_fields(self.model)), "channels": self.channels, "joint": self.joint,
                "sites": round(float(self.sites.double().sum()), 6), "site_count": int(len(self.sites))}

    def save_checkpoint(self, path: Path) -> None:
        started = time.monotonic()
        buffer = io.BytesIO()
        torch.save(self.state_dict(), buffer)
        atomic_write_bytes(path, buffer.getvalue())
        self._checkpoint_cost = time.monotonic() - started

    def checkpoint_due(self, since: float, now: float) -> bool:
        """Return whether a checkpoint is due ``now`` when the last was written at ``since`` (monotonic seconds)."""
        every = max(self.config.checkpoint_seconds, CHECKPOINT_COST_FACTOR * self._checkpoint_cost)
        return now - since >= every

    def load_checkpoint(self, path: Path) -> None:
        src = str(path)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise ConfigError(src, None, "no checkpoint to resume from") from None
        except Exception as exc:  # noqa: BLE001 - a damaged or foreign file
            raise ConfigError(src, None, f"not a loadable checkpoint ({exc.__class__.__name__})") from None
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise ConfigError(src, "format", f"expected a {CHECKPOINT_FORMAT} file")
        mine = self.fingerprint()
        for key, value in mine.items():
            theirs = state["fingerprint"].get(key)
            if theirs != value:
                detail = key
                if isinstance(value, dict) and isinstance(theirs, dict):
                    detail = next((f"{key}.{k}" for k in value if value[k] != theirs.get(k)), key)
                raise ConfigError(src, detail, "the checkpoint was made with other settings; rerun without --resume "
                                               "or with the same settings")
        self.network.load_state_dict(state["network"])
        if self.joint:
            self.site_weights.weight.data.copy_(state["site_weights"].to(self.device))
            if state["hard_channels"] is not None:
                self.hard_sites = state["hard_sites"].to(self.device)
                self.hard_channels = state["hard_channels"].to(self.device)
                self.site_weights.weight.requires_grad_(False)
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.seconds = float(state["seconds"])
        self.search_fraction = float(state.get("search_fraction", self.config.search_fraction))
        self.split_settled = bool(state.get("split_settled", True))
        if state.get("hard_start") is not None:
            self.hard_start = (int(state["hard_start"][0]), float(state["hard_start"][1]))
        if self.joint and state.get("final_start") is not None:
            self.final_start = float(state["final_start"])
        if state.get("search") is not None:
            summary = state["search"]
            self.search_result = SearchResult(self.hard_sites.cpu().numpy(), self.hard_channels.cpu().numpy(),
                                              summary["initial_score"], summary["score"], summary["evaluations"],
                                              summary["accepted"])
        if state.get("search_state") is not None:
            self.search_state = SearchState.from_dict(state["search_state"])
        self.history = [TrainingRow(**r) for r in state["history"]]


def _model_fields(model: PropagationModel) -> dict:
    """Return the model's parameters, a radio map by its summary and a digest of its arrays (not the arrays)."""
    out = {f.name: getattr(model, f.name) for f in fields(model)}
    radio_map = out.get("radio_map")
    if radio_map is not None:
        digest = hashlib.sha256(radio_map.residual_db.tobytes() + radio_map.offset_db.tobytes()
                                + radio_map.eta.tobytes()).hexdigest()[:16]
        out["radio_map"] = {**radio_map.summary(), "digest": digest}
    return out
