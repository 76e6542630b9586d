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
What a training run is configured with.

What a run is configured with: the network, optimiser and sampling settings of a :class:`TrainingProfile` (the
shipped ones in :data:`PROFILES`: ``fast`` and ``paper``), the whole :class:`TrainConfig` (its fingerprint is what a
``--resume`` must match) and the checkpoint constants (file format, interval and its stretch with the cost of a write).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from beacon_localizer.networks import NetworkSpec
from beacon_sim.errors import ConfigError
from beacon_sim.machine import fast_bfloat16_cpu

from ..layout_search import SearchConfig
from .schedules import Budget, RegSchedule, TemperatureSchedule

CHECKPOINT_FORMAT = "beacon_localization/training-checkpoint"
# Seconds between checkpoints, from the start of training and again of the search: a SIGKILL loses at most this
# much. Writing one takes 0.04 s for the fast network with its optimizer state (12 MB), 0.6 s for the paper's
# (144 MB): the interval stretches to CHECKPOINT_COST_FACTOR times the last write, keeping writes under 5 % of a run.
CHECKPOINT_SECONDS = 10.0
CHECKPOINT_COST_FACTOR = 20.0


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
    # The network's width where its steps run in float32 on a CPU (no fast bfloat16): about 4x the steps of the
    # profile's width there (None: the profile's network everywhere). See PROFILES.
    float32_cpu_width: int | None = None

    def network_spec(self, inputs: int, transform: str | None = None, *, masked: bool = False,
                     full_body: bool = False, float32_cpu: bool = False) -> NetworkSpec:
        net = dict(self.network)
        if float32_cpu and self.float32_cpu_width is not None:
            net["width"] = self.float32_cpu_width
        if transform is not None:
            net["transform"] = transform
        return NetworkSpec(inputs=inputs, masked=masked, full_body=full_body, **net)

    def lr_factor(self, f: float) -> float:
        if self.lr_final == 1.0 or f <= self.lr_decay_start:
            return 1.0
        u = min(1.0, (f - self.lr_decay_start) / max(1e-9, 1.0 - self.lr_decay_start))
        return self.lr_final + (1.0 - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * u))


PROFILES = {
    # Cosine decay of the learning rate over the hard phase: 7 % lower RMSE for the same steps (fixed 25-beacon layout
    # on Map 1, 1500 steps: 0.108 vs 0.116).
    # Where steps run in float32 on a CPU the MLP is 256 wide: Map 1, a fixed 23-beacon layout (its bayes RMSE
    # 0.0309), 3.85 minutes from scratch under the AVX2 emulation, 2 threads: 512 wide 4,919 steps, RMSE 0.0346;
    # 256 wide 19,934 steps, 0.0327.
    "fast": TrainingProfile(name="fast", network={"kind": "mlp", "width": 512, "depth": 4, "transform": "log"},
                            optimizer="adam", lr=2e-3, site_lr=2e-3, batch_size=1024, pool_size=120_000,
                            lr_final=0.05, lr_decay_start=0.9, float32_cpu_width=256),
    "paper": TrainingProfile(name="paper", network={"kind": "paper", "width": 1024, "blocks": 6, "layers_per_block": 2,
                                                    "pool": 4, "transform": "identity"},
                             optimizer="sgd", lr=0.01, site_lr=0.01, momentum=0.9, batch_size=1000,
                             pool_size=100_000, grad_clip=1.0),
}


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
    # Share of the training on the final layout (a joint plan's: after its search) after which a masked network's
    # complete readings train a body of their own (its copy at that point; networks.Localizer.fork_full_body); 1:
    # never (one body for every reading). Map 1 under the AVX2 emulation, fixed layouts of 21 and 19 beacons, 12k
    # float32 steps from scratch (the final training's steps in a 7.7-minute plan), 2000 x 20 test readings: forked at
    # 0.85 RMSE 0.0343 / 0.0292, at 0.5 0.0334 / 0.0284 (21 beacons: at 0.25 0.0334, at 0 0.0333); with 30 % of
    # entries missing the masked body 0.1261 at 0.85 and 0.1265 at 0.5.
    full_body_from: float = 0.5
    robust: int = 0  # K > 0: after hardening, a share ROBUST_ROWS of training readings have K beacons dead
    pool_size: int | None = None  # None: the profile's
    eval_points: int = 2000  # fixed held-out set logged during training
    evaluations: int = 50  # log rows over the budget
    calibration_points: int = 20_000
    test_points: int = 5000
    checkpoint_seconds: float = CHECKPOINT_SECONDS
    sensor_samples: int = 96  # readings per cell of the net's sensor model (tracking); 0: none

    def autocast_dtype(self) -> torch.dtype | None:
        """
        Return the autocast dtype of training steps: bfloat16 or None (float32).

        bfloat16 when asked, or with ``auto`` on hardware with fast bf16 matmuls (CPU AMX / AVX512-BF16, CUDA
        with bf16): about 3x faster steps for the 512-wide MLP on such a CPU. Evaluation always runs in float32.
        """
        if self.precision == "float32":
            return None
        if self.precision == "bfloat16":
            return torch.bfloat16
        if self.precision != "auto":
            raise ConfigError("--precision", None, f"must be auto, float32 or bfloat16, got {self.precision!r}")
        dev = torch.device(self.device)
        if dev.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
        return torch.bfloat16 if dev.type == "cpu" and fast_bfloat16_cpu() else None

    @property
    def float32_cpu(self) -> bool:
        """Whether training steps run in float32 on a CPU (the narrower network, the joint planner's early freeze)."""
        return self.autocast_dtype() is None and torch.device(self.device).type == "cpu"

    @property
    def pool(self) -> int:
        return self.pool_size if self.pool_size is not None else self.profile.pool_size

    def fingerprint(self) -> dict:
        """Return what must match for --resume to continue a checkpoint (everything that shapes the numbers)."""
        out = asdict(self)
        for key in ("device", "checkpoint_seconds", "evaluations", "calibration_points", "test_points"):
            out.pop(key)
        return out
