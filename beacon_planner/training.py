"""Training a neural localizer, jointly with a soft beacon placement (Schaff et al.) or for a fixed layout.

Joint objective (Schaff et al.), over training locations v sampled uniformly in free space::

    I_l = softmax(alpha_t * w_l)                        w_l in R^(C+1): option 0 = no beacon, option c = channel c
    s   ~ InterferenceModel.sample(v; assignment I[:, 1:])     fresh phases and noise for every sample
    L   = mean ||v - f_theta(s)||^2 / D^2 + lambda_t * R,   R = mean_l (1 - I_l0)  (or the sum: the expected count)

D is the floor's larger side: the paper's maps are 1 unit wide, so its lambda values keep their meaning on a floor
in metres (without D, a 30 m floor's squared errors outweigh any beacon penalty by ~900x and nothing is pruned).

Schedules are functions of the budget fraction f in [0, 1] (iterations done / iteration budget, or seconds spent /
time budget), so a short run follows the same course as a long one:

* temperature alpha(f) = alpha0 * (1 + growth * f^2). The paper writes alpha_t = alpha0 (1 + gamma t^2); with T
  iterations gamma = growth / T^2 (the authors' code: growth 125 over T = 1e6, i.e. gamma = 1.25e-10).
* regularizer weight lambda(f) = lambda0 * decay^(periods * f) (paper: 0.2, decay 0.25 every 100k of 1e6 iterations,
  so periods = 10), or a fixed lambda.
* for f >= hard_fraction (paper: 0.9; ours 0.3) the layout is frozen to its argmax and the localizer alone is trained
  on it.
* layout search (beyond the paper, ``search_fraction`` of the budget right after hardening; ours 0.4, the paper's
  recipe 0): the argmax layout is improved by a greedy local search scored by the grid-Bayes estimator
  (:mod:`beacon_planner.layout_search`) before the localizer trains on it. Measured on Map 1 (15 minutes on one
  core, at most 25 beacons, three seeds): the search takes the layout's bayes score from 0.053-0.060 to 0.029-0.033
  and the final network's RMSE is 0.029-0.030, against 0.041-0.045 with the paper's recipe in the same time. The
  search is checkpointed like the training (:class:`~beacon_planner.layout_search.SearchState`): ``--resume``
  after Ctrl-C or a crash continues it where it stood (with an iteration budget: the same moves and scores as a run
  that never stopped).
* learning rate: constant, then (``fast`` profile) a cosine decay to 5 % over the hard phase.

Training matmuls run under a bfloat16 autocast where the hardware makes that fast (``TrainConfig.precision``);
evaluation, calibration and the ``net`` estimator run in float32.

The expensive geometry (distances and wall crossings from every training location to every candidate site, turned into
the model's noise-free path terms) is computed once for a pool of locations (:class:`SamplePool`); each step draws a
batch from the pool and fresh phases and noise. Every random draw comes from one ``torch.Generator`` seeded by the
run's seed: with an iteration budget the same seed gives the same numbers; a wall-clock budget stops at a
machine-dependent iteration.
"""
from __future__ import annotations

import csv
import hashlib
import io
import math
import signal
import threading
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from beacon_localizer.base import Estimate
from beacon_localizer.covariance_table import fit_covariance_table
from beacon_localizer.grids import default_step
from beacon_localizer.netfile import TrainedModel, scene_fingerprint
from beacon_localizer.networks import Localizer, NetworkSpec, build_localizer, predict
from beacon_localizer.sensor_model import fit_sensor_model
from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_bytes, atomic_write_text, plain_data
from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import path_features
from beacon_sim.layout import Layout
from beacon_sim.propagation import BeaconTensors, PropagationModel, one_hot
from beacon_sim.scene import Scene

from .base import NullProgress, Progress
from .layout_search import LayoutScorer, SearchConfig, SearchResult, SearchState, search_layout

CHECKPOINT_FORMAT = "beacon_localization/training-checkpoint"
# Seconds between checkpoints, from the start of training and again of the search: a SIGKILL loses at most this
# much. Writing one takes 0.04 s for the fast network with its optimizer state (12 MB), 0.6 s for the paper's
# (144 MB): the interval stretches to CHECKPOINT_COST_FACTOR times the last write, keeping writes under 5 % of a run.
CHECKPOINT_SECONDS = 10.0
CHECKPOINT_COST_FACTOR = 20.0


# ---- configuration -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainingProfile:
    """Network, optimiser and sampling settings. ``fast``: for a 2-core CPU; ``paper``: Schaff et al.'s settings."""

    name: str
    network: dict  # NetworkSpec fields except ``inputs``
    optimizer: str  # "adam" | "sgd"
    lr: float
    site_lr: float  # learning rate of the site weights w
    momentum: float = 0.9  # sgd only
    batch_size: int = 1024
    pool_size: int = 120_000
    grad_clip: float | None = None  # element-wise gradient clipping (authors' code: 1.0)
    site_init_std: float = 1e-3  # w ~ N(0, site_init_std^2)
    lr_final: float = 1.0  # learning-rate multiplier reached at f = 1 (cosine from lr_decay_start); 1 = constant
    lr_decay_start: float = 0.9

    def network_spec(self, inputs: int, transform: str | None = None, *, masked: bool = False) -> NetworkSpec:
        net = dict(self.network)
        if transform is not None:
            net["transform"] = transform
        return NetworkSpec(inputs=inputs, masked=masked, **net)

    def lr_factor(self, f: float) -> float:
        if self.lr_final == 1.0 or f <= self.lr_decay_start:
            return 1.0
        u = min(1.0, (f - self.lr_decay_start) / max(1e-9, 1.0 - self.lr_decay_start))
        return self.lr_final + (1.0 - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * u))


PROFILES = {
    # Cosine decay of the learning rate over the hard phase: 7 % lower RMSE for the same steps (fixed 25-beacon layout
    # on Map 1, 1500 steps: 0.108 vs 0.116).
    "fast": TrainingProfile(name="fast", network={"kind": "mlp", "width": 512, "depth": 4, "transform": "log"},
                            optimizer="adam", lr=2e-3, site_lr=2e-3, batch_size=1024, pool_size=120_000,
                            lr_final=0.05, lr_decay_start=0.9),
    "paper": TrainingProfile(name="paper", network={"kind": "paper", "width": 1024, "blocks": 6, "layers_per_block": 2,
                                                    "pool": 4, "transform": "identity"},
                             optimizer="sgd", lr=0.01, site_lr=0.01, momentum=0.9, batch_size=1000,
                             pool_size=100_000, grad_clip=1.0),
}


@dataclass(frozen=True)
class TemperatureSchedule:
    """alpha(f) = alpha0 * (1 + growth * f^2)."""

    alpha0: float = 1.0
    growth: float = 125.0

    def at(self, f: float) -> float:
        return self.alpha0 * (1.0 + self.growth * f * f)


@dataclass(frozen=True)
class RegSchedule:
    """lambda(f): ``fixed`` (weight), ``anneal`` (weight * decay^(periods * f)) or ``none``; R is the mean beacon
    probability (``reduction="mean"``, the authors' code) or the expected beacon count (``"sum"``)."""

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


@dataclass(frozen=True)
class TrainConfig:
    profile: TrainingProfile = PROFILES["fast"]
    budget: Budget = Budget(minutes=15.0)
    temperature: TemperatureSchedule = TemperatureSchedule()
    reg: RegSchedule = RegSchedule()
    hard_fraction: float = 0.3
    search_fraction: float = 0.4  # joint: budget share of the layout search after hardening (0: none, the paper's)
    search: SearchConfig = SearchConfig()
    max_beacons: int | None = None  # joint: keep at most this many sites (highest beacon probability) when hardening
    seed: int = 0
    device: str = "cpu"
    precision: str = "auto"  # training matmuls: "float32", "bfloat16" (autocast) or "auto" (bf16 where it is fast)
    input_dropout: float = 0.5  # share of training readings with entries absent (0: a full-readings-only network)
    robust: int = 0  # K > 0: after hardening, a share ROBUST_ROWS of training readings have K beacons dead
    pool_size: int | None = None  # None: the profile's
    eval_points: int = 2000  # fixed held-out set logged during training
    evaluations: int = 50  # log rows over the budget
    calibration_points: int = 20_000
    test_points: int = 5000
    checkpoint_seconds: float = CHECKPOINT_SECONDS
    sensor_samples: int = 96  # readings per cell of the net's sensor model (tracking); 0: none

    def autocast_dtype(self) -> torch.dtype | None:
        """bfloat16 when asked, or with ``auto`` on hardware with fast bf16 matmuls (CPU AMX / AVX512-BF16, CUDA
        with bf16): about 3x faster steps for the 512-wide MLP on such a CPU. Evaluation always runs in float32."""
        if self.precision == "float32":
            return None
        if self.precision == "bfloat16":
            return torch.bfloat16
        if self.precision != "auto":
            raise ConfigError("--precision", None, f"must be auto, float32 or bfloat16, got {self.precision!r}")
        dev = torch.device(self.device)
        if dev.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
        fast = any(getattr(torch.cpu, name, lambda: False)() for name in ("_is_amx_tile_supported",
                                                                          "_is_avx512_bf16_supported"))
        return torch.bfloat16 if dev.type == "cpu" and fast else None

    @property
    def pool(self) -> int:
        return self.pool_size if self.pool_size is not None else self.profile.pool_size

    def fingerprint(self) -> dict:
        """What must match for --resume to continue a checkpoint (everything that shapes the numbers)."""
        out = asdict(self)
        for key in ("device", "checkpoint_seconds", "evaluations", "calibration_points", "test_points"):
            out.pop(key)
        return out


# ---- training locations --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SamplePool:
    """Training locations (P, 2) and the noise-free part of their readings from the L sites, ``model.path_terms``
    (P, L): amplitudes for the interference model, stored in float16 (0.05 % relative; a reading's noise is far
    larger), or mean dB for log-distance, in float32. Per step only the random phases and noise are drawn."""

    points: torch.Tensor  # (P, 2) float32
    terms: torch.Tensor  # (P, L)

    @property
    def size(self) -> int:
        return int(self.points.shape[0])

    def batch(self, index: torch.Tensor, columns: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(points, float32 terms) of rows ``index``, restricted to sites ``columns`` (one gather)."""
        terms = self.terms[index] if columns is None else self.terms[index[:, None], columns[None, :]]
        return self.points[index], terms.to(dtype=torch.float32)


def build_pool(plan: FloorPlan, model: PropagationModel, sites: BeaconTensors, count: int, seed: int, *,
               device="cpu", chunk: int = 4096, report: Callable[[float], None] | None = None) -> SamplePool:
    """``count`` locations uniform over the free space (numpy generator seeded by ``seed``) with their path terms to
    ``sites`` (positions and transmit powers; the assignment plays no part)."""
    points = plan.sample_free(count, np.random.default_rng(seed))
    positions = sites.positions.detach().cpu().numpy()
    storage = torch.float16 if model.kind == "interference" else torch.float32
    parts: list[torch.Tensor] = []
    for start in range(0, count, chunk):
        feats = path_features(plan, points[start:start + chunk], positions, dtype=torch.float32, device=device)
        terms = model.path_terms(feats, sites)
        if storage == torch.float16 and float(terms.abs().max()) > 6e4:  # out of float16's range: keep float32
            storage = torch.float32
            parts = [p.float() for p in parts]
        parts.append(terms.to(storage))
        if report is not None:
            report(min(1.0, (start + chunk) / count))
    return SamplePool(torch.as_tensor(points, dtype=torch.float32, device=device), torch.cat(parts))


# ---- the placement ---------------------------------------------------------------------------------------------------
class SiteWeights(torch.nn.Module):
    """w (L, C+1), the soft assignment softmax(alpha * w) and its argmax layout."""

    def __init__(self, sites: int, channels: int, init_std: float, generator: torch.Generator):
        super().__init__()
        w = torch.randn((sites, channels + 1), generator=generator, device=generator.device) * init_std
        self.weight = torch.nn.Parameter(w)

    def soft(self, alpha: float) -> torch.Tensor:
        """I (L, C+1) = softmax(alpha * w_l) per site."""
        return torch.softmax(alpha * self.weight, dim=1)

    def hard(self, max_beacons: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(site indices, 0-based channels) of the argmax layout; with ``max_beacons`` only the sites where a channel
        beats "no beacon" by the largest margin are kept."""
        w = self.weight.detach()
        best = torch.argmax(w, dim=1)
        sites = torch.nonzero(best > 0).reshape(-1)
        if max_beacons is not None and len(sites) > max_beacons:
            margin = w[sites, 1:].amax(1) - w[sites, 0]
            sites = sites[torch.argsort(margin, descending=True, stable=True)[:max_beacons]].sort().values
        return sites, best[sites] - 1


# ---- the trainer -----------------------------------------------------------------------------------------------------
class _DeferredInterrupt:
    """Turns the first Ctrl-C into a flag checked between steps (a second one interrupts at once). Only in the main
    thread; elsewhere (a ROS executor thread) it does nothing and the caller's cancel flag is the way to stop."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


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
    """Joint placement + localizer training (``site_positions`` = candidate sites, ``fixed=None``), or localizer
    training for a fixed layout (``fixed`` = its hard BeaconTensors, ``site_positions`` = its beacon positions)."""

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
        if self.joint:
            self.site_weights = SiteWeights(len(self.sites), channels, prof.site_init_std, self.generator)
            self.fixed = None
            inputs = channels
        else:
            self.site_weights = None
            self.fixed = fixed.to(device=self.device, dtype=torch.float32)  # heights and ids (a radio map) kept
            inputs = model.num_channels(self.fixed)
        site_tensors = self.fixed if self.fixed is not None else self._beacons(
            None, torch.zeros((len(self.sites), channels), device=self.device))
        self.pool = build_pool(plan, model, site_tensors, config.pool, config.seed, device=self.device,
                               report=lambda f: report(f, "computing wall crossings of the training locations"))
        # dBm readings are already logarithmic: only linear interference power gets the profile's transform.
        spec = prof.network_spec(inputs, transform or (None if model.kind == "interference" else "identity"),
                                 masked=config.input_dropout > 0 and inputs > 1)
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
        self.search_state: SearchState | None = None  # a search under way (checkpointed, resumed exactly)
        self._checkpoint_cost = 0.0  # seconds the last checkpoint took to write

    # ---- state ---------------------------------------------------------------------------------------------------
    @property
    def fraction(self) -> float:
        return self.config.budget.fraction(self.iteration, self.seconds)

    @property
    def searched(self) -> bool:
        """No search is due: a fixed layout, the search switched off, or finished (a stopped one is under way)."""
        return not self.joint or self.config.search_fraction <= 0 or self.search_result is not None

    @property
    def search_summary(self) -> dict | None:
        """The search's evaluations, scores and beacon count for records; ``finished`` False while under way."""
        if self.search_result is not None:
            return {**self.search_result.summary(), "finished": True}
        if self.search_state is not None:
            return {**self.search_state.result().summary(), "finished": False}
        return None

    @property
    def hardened(self) -> bool:
        return not self.joint or self.hard_channels is not None

    def current_hard_layout(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(site indices, channels) of the layout the run would output now."""
        if not self.joint:
            return self.hard_sites, torch.argmax(self.fixed.assignment, 1)
        if self.hard_channels is not None:
            return self.hard_sites, self.hard_channels
        return self.site_weights.hard(self.config.max_beacons)

    def _beacons(self, sites: torch.Tensor | None, assignment: torch.Tensor) -> BeaconTensors:
        pos = self.sites if sites is None else self.sites[sites]
        return BeaconTensors(pos, assignment, torch.zeros(len(pos), device=self.device))

    def harden(self) -> None:
        """Freeze the placement to its argmax; from now on only the localizer trains."""
        if self.hardened:
            return
        self.hard_sites, self.hard_channels = self.site_weights.hard(self.config.max_beacons)
        self.site_weights.weight.requires_grad_(False)

    def search_evaluations(self) -> int | None:
        """With an iteration-only budget the search is counted in evaluations (one costs about ten steps on an NBP
        map), so a seed still fixes the result; with a time budget it runs until its share of the time is spent."""
        budget = self.config.budget
        if budget.minutes is not None:
            return None
        return max(1, round(self.config.search_fraction * budget.iterations / 10))

    def run_search(self, progress: Progress, should_stop: Callable[[], bool],
                   save: Callable[[], None] | None = None) -> None:
        """Improve the hard layout with the Bayes-scored local search, from where a checkpoint left it if it was
        under way. It is finished when its evaluations or its share of the budget are spent; stopped earlier
        (Ctrl-C, cancel) it stays under way, with its best layout as the hard layout, and ``--resume`` continues
        it. ``save`` (a checkpoint) runs every ``checkpoint_seconds`` while it searches."""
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
        end = cfg.hard_fraction + cfg.search_fraction
        spent = (state.evaluations >= evaluations) if evaluations is not None else self.fraction >= end
        if spent or len(state.sites) == 0:
            self.search_result, self.search_state = state.result(), None
            self._adopt(self.search_result)  # in site order, as the result lists it
        else:
            self.search_state = state

    def _adopt(self, state: SearchState | SearchResult) -> None:
        """The search's current layout becomes the hard layout (what the run outputs and checkpoints)."""
        self.hard_sites = torch.as_tensor(state.sites, device=self.device)
        self.hard_channels = torch.as_tensor(state.channels, device=self.device)

    # ---- one step --------------------------------------------------------------------------------------------------
    def batch_loss(self, f: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss, mse) of one fresh batch at budget fraction ``f``, differentiable in the network and (before
        hardening) the site weights."""
        cfg, prof = self.config, self.config.profile
        index = torch.randint(self.pool.size, (prof.batch_size,), generator=self.generator, device=self.device)
        reg = torch.zeros((), device=self.device)
        if not self.joint:
            truth, terms = self.pool.batch(index)
            assignment = self.fixed.assignment
        elif self.hardened:
            truth, terms = self.pool.batch(index, self.hard_sites)
            assignment = one_hot(self.hard_channels, self.channels)
        else:
            truth, terms = self.pool.batch(index)
            soft = self.site_weights.soft(cfg.temperature.at(f))
            assignment = soft[:, 1:]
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
        with torch.autocast(device_type=self.device.type, dtype=self.autocast or torch.bfloat16,
                            enabled=self.autocast is not None):
            predicted = self.network(rss, mask)
        mse = ((predicted - truth) ** 2).sum(1).mean()
        return mse / self.loss_scale ** 2 + reg, mse

    def step(self) -> tuple[float, float]:
        """One optimiser step; returns (loss, mse)."""
        prof = self.config.profile
        f = self.fraction
        if self.joint and not self.hardened and f >= self.config.hard_fraction:
            self.harden()
        loss, mse = self.batch_loss(f)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if prof.grad_clip is not None:
            for group in self.optimizer.param_groups:
                torch.nn.utils.clip_grad_value_([p for p in group["params"] if p.grad is not None], prof.grad_clip)
        factor = prof.lr_factor(f)
        for group in self.optimizer.param_groups:
            group["lr"] = group["base_lr"] * factor
        self.optimizer.step()
        self.iteration += 1
        return float(loss.detach()), float(mse.detach())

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
        err = ((self.network(rss) - self.eval_points) ** 2).sum(1).mean()
        return float(torch.sqrt(err)), int(len(sites))

    def log_row(self) -> TrainingRow:
        f = self.fraction
        rmse, hard = self.evaluate()
        losses = np.array(self._recent) if self._recent else np.full((1, 2), np.nan)
        self._recent = []
        if self.joint and not self.hardened:
            with torch.no_grad():
                expected = float((1.0 - self.site_weights.soft(self.config.temperature.at(f))[:, 0]).sum())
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
        """Train until the budget is spent, ``progress.cancelled()`` or Ctrl-C. Returns True when the budget was spent.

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
                if self.hardened and not self.searched:  # before a step, so a resumed search continues exactly
                    end = cfg.hard_fraction + cfg.search_fraction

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
        """A checkpoint is due ``now`` when the last was written at ``since`` (monotonic seconds)."""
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
        if state.get("search") is not None:
            summary = state["search"]
            self.search_result = SearchResult(self.hard_sites.cpu().numpy(), self.hard_channels.cpu().numpy(),
                                              summary["initial_score"], summary["score"], summary["evaluations"],
                                              summary["accepted"])
        if state.get("search_state") is not None:
            self.search_state = SearchState.from_dict(state["search_state"])
        self.history = [TrainingRow(**r) for r in state["history"]]


# ---- finishing: calibration, held-out test, artifacts --------------------------------------------------------------
def heldout_set(scene: Scene, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` fresh locations and one RSS sample each, drawn from ``seed`` through the scene's own float64 model
    (the path live data takes). Returns (points (count, 2), rss (count, K))."""
    points = scene.plan.sample_free(count, np.random.default_rng([seed, 7]))
    gen = torch.Generator()
    gen.manual_seed(seed + 7)
    return points, scene.sample_rss(points, gen)


def rmse(truth: np.ndarray, predicted: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(truth) - np.asarray(predicted)) ** 2, axis=1))))


def random_presence(rows: int, entries: int, fraction: float, generator: torch.Generator, *,
                    max_rate: float = 0.75) -> torch.Tensor:
    """Presence masks (rows, entries) bool for training a masked localizer: a share ``fraction`` of the rows lose
    each entry with a rate r ~ U(0, max_rate) drawn per row (the rest keep every entry); every row keeps at least
    one entry (the one with the largest draw)."""
    device = generator.device
    partial = torch.rand(rows, generator=generator, device=device) < fraction
    rate = torch.rand(rows, generator=generator, device=device) * max_rate * partial
    keys = torch.rand((rows, entries), generator=generator, device=device)
    mask = keys >= rate[:, None]
    mask[torch.arange(rows, device=device), keys.argmax(1)] = True
    return mask


def beacon_dropout(rows: int, beacons: int, k: int, fraction: float, generator: torch.Generator) -> torch.Tensor:
    """(rows, beacons) amplitude factors: a share ``fraction`` of the rows has ``k`` random beacons dead (0), the
    rest all alive (1), so the network learns readings of a layout that lost beacons (the interference model: a
    dead beacon's signal leaves its channel's sum)."""
    device = generator.device
    keys = torch.rand((rows, beacons), generator=generator, device=device)
    hit = torch.rand(rows, generator=generator, device=device) < fraction
    dead = torch.zeros((rows, beacons), dtype=torch.bool, device=device)
    if beacons > k:
        dead.scatter_(1, torch.topk(keys, k, dim=1).indices, True)
    return (~(dead & hit[:, None])).to(torch.float32)


# Share of training readings with beacons dead under --robust. Map 1, 15 minutes: 0.25 gave intact 0.0420 and mean
# single failure 0.0534; 0.5 gave 0.0456 / 0.0563 and 0.0412 / 0.0587 (two runs).
ROBUST_ROWS = 0.25
PRESENCE_FRACTIONS = (0.25, 0.5, 0.75)  # shares of entries present at which a masked net's covariance is calibrated
SENSOR_STEP = 2.0  # cells of the net's sensor model, in estimator grid steps (office: 0.6 m)


def presence_masks(rows: int, entries: int, present: int, seed: int) -> np.ndarray:
    """(rows, entries) masks with exactly ``present`` entries each, seeded."""
    rng = np.random.default_rng(seed)
    return np.argsort(rng.random((rows, entries)), axis=1) < present


def finish_model(network: Localizer, scene: Scene, config: TrainConfig, training: dict) -> TrainedModel:
    """Calibrate the covariance table and measure the held-out RMSE for the final layout (``scene.layout``).

    A masked network's table also gets its factors for partial readings (:class:`CovarianceTable`), fitted on the
    same calibration readings with a share of PRESENCE_FRACTIONS of their entries present."""
    cal_points, cal_rss = heldout_set(scene, config.calibration_points, config.seed + 1000)
    table = fit_covariance_table(cal_points, predict(network, cal_rss), scene.plan.width, scene.plan.height)
    entries = cal_rss.shape[1]
    if network.spec.masked and entries > 1:
        fractions, scales = [], []
        for q in PRESENCE_FRACTIONS:
            present = max(1, int(round(q * entries)))
            mask = presence_masks(len(cal_rss), entries, present, config.seed + 2000 + present)
            predicted = predict(network, cal_rss, mask)
            fractions.append(present / entries)
            scales.append(table.level_factor(cal_points, predicted))
        order = np.argsort(fractions)
        fractions = list(np.asarray(fractions)[order]) + [1.0]
        scales = list(np.maximum.accumulate(np.asarray(scales)[order][::-1])[::-1]) + [1.0]
        table = table.with_presence_scale(fractions, np.maximum(scales, 1.0))
    test_points, test_rss = heldout_set(scene, config.test_points, config.seed)
    heldout = {"rmse": rmse(test_points, predict(network, test_rss)), "samples": config.test_points,
               "seed": config.seed}
    sensor = None
    if config.sensor_samples:
        sensor = fit_sensor_model(lambda rss: Estimate(predict(network, rss), None), scene,
                                  SENSOR_STEP * default_step(scene.plan), config.sensor_samples, config.seed + 3000)
    return TrainedModel(network, scene_fingerprint(scene), table, heldout, training, sensor)


def _model_fields(model: PropagationModel) -> dict:
    """The model's parameters, a radio map by its summary and a digest of its arrays (not the arrays)."""
    out = {f.name: getattr(model, f.name) for f in fields(model)}
    radio_map = out.get("radio_map")
    if radio_map is not None:
        digest = hashlib.sha256(radio_map.residual_db.tobytes() + radio_map.offset_db.tobytes()
                                + radio_map.eta.tobytes()).hexdigest()[:16]
        out["radio_map"] = {**radio_map.summary(), "digest": digest}
    return out


def training_record(config: TrainConfig, trainer: Trainer) -> dict:
    return plain_data({"profile": asdict(config.profile), "budget": asdict(config.budget),
                   "temperature": asdict(config.temperature), "reg": asdict(config.reg),
                   "hard_fraction": config.hard_fraction, "search_fraction": config.search_fraction,
                   "search": trainer.search_summary,
                   "seed": config.seed, "pool_size": config.pool,
                   "autocast": str(trainer.autocast),
                   "iterations": trainer.iteration, "seconds": round(trainer.seconds, 3),
                   "complete": trainer.fraction >= 1.0})


def write_history_csv(path: Path, history: list[TrainingRow]) -> None:
    buffer = io.StringIO()
    names = list(TrainingRow.__dataclass_fields__)
    writer = csv.writer(buffer)
    writer.writerow(names)
    for row in history:
        writer.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in (getattr(row, n) for n in names)])
    atomic_write_text(path, buffer.getvalue())


def plot_training(path: Path, history: list[TrainingRow], plan: FloorPlan, layout: Layout | None) -> None:
    """Loss and held-out RMSE, beacon counts, and the final layout on the floor plan (matplotlib Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 4.5))
    ax_loss, ax_count, ax_map = fig.subplots(1, 3)
    it = [r.iteration for r in history]
    ax_loss.semilogy(it, [r.mse for r in history], label="training MSE (soft)")
    ax_loss.semilogy(it, [r.heldout_rmse ** 2 for r in history], label="held-out MSE (hard layout)")
    ax_loss.set_xlabel("iteration")
    ax_loss.legend()
    ax_count.plot(it, [r.expected_beacons for r in history], label="expected beacons")
    ax_count.plot(it, [r.hard_beacons for r in history], label="argmax beacons")
    ax_count.set_xlabel("iteration")
    ax_count.legend()
    for x1, y1, x2, y2 in plan.segments:
        ax_map.plot([x1, x2], [y1, y2], color="black", linewidth=0.8)
    if layout is not None and layout.count:
        sc = ax_map.scatter(layout.positions[:, 0], layout.positions[:, 1], c=layout.channel, cmap="tab10",
                            vmin=0, vmax=max(9, layout.channels - 1), s=30, zorder=3)
        fig.colorbar(sc, ax=ax_map, label="channel")
    final = history[-1] if history else None
    ax_map.set_title(f"{layout.count if layout else 0} beacons, RMSE {final.heldout_rmse:.4f}" if final else "layout")
    ax_map.set_aspect("equal")
    ax_map.set_xlim(0, plan.width)
    ax_map.set_ylim(0, plan.height)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    atomic_write_bytes(path, buffer.getvalue())

