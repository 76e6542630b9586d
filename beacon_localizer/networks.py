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
Neural localizers f_theta: an RSS vector s (K entries) -> a position v_hat (2,).

Every localizer is one :class:`Localizer` module: input transform, running standardisation, a body, and an output
affine map to floor coordinates. All of it (standardisation statistics and output map included) lives in the module's
state_dict, so a checkpoint reloaded with ``torch.load(..., weights_only=True)`` reproduces the trained function.

Bodies (chosen by :class:`NetworkSpec`):

* ``mlp`` -- ``depth`` fully connected layers of ``width`` units with SiLU, then a linear 2-unit output.
* ``paper`` -- Schaff et al.: ``blocks`` blocks of ``layers_per_block`` fully connected ``width``-unit layers with batch
  norm and ReLU, max pooling over groups of ``pool`` units after each block, a linear 2-unit output.

A ``masked`` localizer takes partial readings: its input is (x_k m_k, m_k) per entry k, the standardised value
zeroed where absent and the presence m_k in {0, 1}, so one network serves any subset of entries (trained with
random presence masks: ``beacon_planner.training.random_presence``). The input statistics are then the mean and
variance over present values only.

A masked localizer with ``full_body`` holds a second body for complete readings: once it is forked
(:meth:`Localizer.fork_full_body`, as a copy of the same function; by default halfway through the training on the
final layout), rows with every entry present go through it and the others through the masked body. Training on
partial readings costs a network accuracy on complete ones. Measured on Map 1, a fixed 22-beacon layout, 7 minutes
of training from scratch, two seeds each, 2000 x 20 test readings: RMSE 0.0334 / 0.0333 with half the training
readings partial, 0.0313 / 0.0316 with none; with the complete-readings body forked at 0.85 of the budget 0.0327 /
0.0324, i.e. 40 % of the cost won back, while on readings with 30 % of their entries missing the masked body stays
where it was (0.1241 / 0.1242 against 0.1237 / 0.1238; bayes 0.1208).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
from torch import nn

from beacon_sim.errors import ConfigError

TRANSFORMS = ("log", "identity")


@dataclass(frozen=True)
class NetworkSpec:
    """Architecture of a localizer; stored in model.pt so the estimator can rebuild it."""

    inputs: int  # K: channels (interference) or beacons (log_distance)
    kind: str = "mlp"  # "mlp" | "paper"
    width: int = 512
    depth: int = 4  # mlp: hidden layers
    blocks: int = 6  # paper: blocks of layers_per_block layers, each block followed by max pooling
    layers_per_block: int = 2
    pool: int = 4
    transform: str = "log"  # "log": x = log(s + log_offset) (linear power); "identity": x = s (dBm, or raw power)
    log_offset: float = 1e-5
    standardize_momentum: float = 0.01  # EMA rate of the input mean/variance while training
    masked: bool = False  # input (value, presence) per entry: partial readings
    full_body: bool = False  # masked only: a second body for complete readings (see Localizer.fork_full_body)

    def __post_init__(self):
        if self.kind not in ("mlp", "paper"):
            raise ConfigError("network", "kind", f"must be mlp or paper, got {self.kind!r}")
        if self.transform not in TRANSFORMS:
            raise ConfigError("network", "transform", f"must be one of {', '.join(TRANSFORMS)}, got {self.transform!r}")
        if self.inputs < 1 or self.width < 1 or self.depth < 1 or self.blocks < 1 or self.pool < 1:
            raise ConfigError("network", None, "inputs, width, depth, blocks and pool must be positive")
        if self.full_body and not self.masked:
            raise ConfigError("network", "full_body", "a complete-readings body needs a masked network")
        if self.kind == "paper" and self.width % self.pool:
            raise ConfigError("network", "width", f"{self.width} is not a multiple of the pool size {self.pool}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "NetworkSpec":
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigError("model", "network", f"unknown architecture fields {sorted(unknown)}")
        return cls(**data)


class Standardize(nn.Module):
    """
    x -> (x - mean) / std with mean/std tracked as an exponential moving average while training.

    Training mode updates the statistics from the (detached) batch *before* normalising, and both modes normalise with
    the stored statistics, so the function the optimiser saw at its last step is exactly the one that is evaluated.
    The first batch initialises the statistics.
    """

    def __init__(self, size: int, momentum: float = 0.01, eps: float = 1e-6):
        super().__init__()
        self.momentum = momentum
        self.eps = eps
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.ones(size))
        self.register_buffer("initialized", torch.zeros((), dtype=torch.bool))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``mask`` (B, n) in {0, 1}: the statistics are taken over the present values only."""
        if self.training:
            with torch.no_grad():
                if mask is None:
                    m = x.mean(0)
                    v = x.var(0, unbiased=False)
                else:
                    count = mask.sum(0).clamp(min=1.0)
                    m = (x * mask).sum(0) / count
                    v = ((x - m) ** 2 * mask).sum(0) / count
                if not bool(self.initialized):
                    self.mean.copy_(m)
                    self.var.copy_(v)
                    self.initialized.fill_(True)
                else:
                    self.mean.lerp_(m, self.momentum)
                    self.var.lerp_(v, self.momentum)
        return (x - self.mean) / torch.sqrt(self.var + self.eps)

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.eps)


class GroupMaxPool(nn.Module):
    """Max over consecutive groups of ``size`` units: (B, n) -> (B, n / size)."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.view(x.shape[0], -1, self.size).amax(-1)


def _mlp_body(spec: NetworkSpec) -> nn.Sequential:
    layers: list[nn.Module] = []
    prev = spec.inputs * (2 if spec.masked else 1)
    for _ in range(spec.depth):
        layers += [nn.Linear(prev, spec.width), nn.SiLU()]
        prev = spec.width
    layers.append(nn.Linear(prev, 2))
    return nn.Sequential(*layers)


def _build_body(spec: NetworkSpec) -> nn.Sequential:
    return _mlp_body(spec) if spec.kind == "mlp" else _paper_body(spec)


def _paper_body(spec: NetworkSpec) -> nn.Sequential:
    # Batch-norm decay 0.99 and eps 1e-4 as in the authors' code (models/inf.py).
    layers: list[nn.Module] = []
    prev = spec.inputs * (2 if spec.masked else 1)
    for _ in range(spec.blocks):
        for _ in range(spec.layers_per_block):
            layers += [nn.Linear(prev, spec.width), nn.BatchNorm1d(spec.width, eps=1e-4, momentum=0.01), nn.ReLU()]
            prev = spec.width
        layers.append(GroupMaxPool(spec.pool))
        prev //= spec.pool
    layers.append(nn.Linear(prev, 2))
    return nn.Sequential(*layers)


class Localizer(nn.Module):
    """
    Network that maps RSS readings s to a position v_hat on the floor.

    v_hat = center + half_extent * body(standardize(transform(s))), or for a ``masked`` spec
    v_hat = center + half_extent * body([standardize(transform(s)) * m, m]).

    ``center`` and ``half_extent`` (buffers) map the body's roughly unit-scale output onto the floor, so the same
    optimiser settings work for a 1 x 0.7 map and a 30 m office.
    """

    def __init__(self, spec: NetworkSpec, center, half_extent):
        super().__init__()
        self.spec = spec
        self.standardize = Standardize(spec.inputs, spec.standardize_momentum)
        self.body = _build_body(spec)
        if spec.full_body:  # its input is the values alone: (B, K), not (B, 2K)
            self.full_body = _build_body(replace(spec, masked=False, full_body=False))
            self.register_buffer("full_body_ready", torch.zeros((), dtype=torch.bool))
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float32).reshape(2).clone())
        self.register_buffer("half_extent", torch.as_tensor(half_extent, dtype=torch.float32).reshape(2).clone())

    def features(self, rss: torch.Tensor) -> torch.Tensor:
        if self.spec.transform == "log":
            return torch.log(torch.clamp(rss, min=0.0) + self.spec.log_offset)
        return rss

    def forward(self, rss: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """
        Return the positions (B, 2) of readings ``rss`` (B, K).

        ``mask`` (B, K) bool / {0, 1}: the entries present (only a ``masked`` network takes one; None: all present).
        """
        rss = rss.to(self.center.dtype)
        if self.spec.masked:
            m = torch.ones_like(rss) if mask is None else mask.to(device=rss.device, dtype=rss.dtype)
            values = torch.where(m > 0, rss, torch.zeros((), dtype=rss.dtype, device=rss.device))
            x = self.standardize(self.features(values), m) * m
            if self.spec.full_body and bool(self.full_body_ready):
                return self._routed(x, m)
            x = torch.cat([x, m], dim=1)
        else:
            if mask is not None and not bool(mask.all()):
                raise ValueError("this network was trained on full readings only; it cannot take a partial one")
            x = self.standardize(self.features(rss))
        return self._through(self.body, x)

    def _through(self, body: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        hidden = body[:-1](x)
        # Under a bfloat16 autocast (training) the output layer still runs in float32: bf16 would round positions
        # to ~0.4 % of the floor's extent.
        with torch.autocast(device_type=hidden.device.type, enabled=False):
            return self.center + self.half_extent * body[-1](hidden.float())

    def _routed(self, x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """Rows with every entry present through the complete-readings body, the others through the masked one."""
        complete = (m > 0).all(1)
        if bool(complete.all()):
            return self._through(self.full_body, x)
        if not bool(complete.any()):
            return self._through(self.body, torch.cat([x, m], dim=1))
        out = torch.empty((len(x), 2), dtype=self.center.dtype, device=x.device)
        out[complete] = self._through(self.full_body, x[complete])
        partial = ~complete
        out[partial] = self._through(self.body, torch.cat([x[partial], m[partial]], dim=1))
        return out

    @torch.no_grad()
    def fork_full_body(self) -> list[tuple[nn.Parameter, nn.Parameter, int | None]]:
        """
        Make the complete-readings body a copy of the masked body's function on complete readings, and route to it.

        With every presence m_k = 1 the first layer computes W_x x + W_m 1 + b, so the copy takes W_x as its weight and
        b + W_m 1 as its bias; every other layer (and batch-norm statistics) is copied as it is. Returns, per
        parameter, (masked body's, complete body's, columns): ``columns`` is K where the copy is the first K columns,
        None where it is the whole tensor (so that an optimiser's state can follow, see ``fork_optimizer_state``).
        """
        if not self.spec.full_body:
            raise ValueError("this network has no complete-readings body")
        k = self.spec.inputs
        state = {name: value.clone() for name, value in self.body.state_dict().items()}
        state["0.bias"] = state["0.bias"] + state["0.weight"][:, k:].sum(1)
        state["0.weight"] = state["0.weight"][:, :k]
        self.full_body.load_state_dict(state)
        self.full_body_ready.fill_(True)
        mine = dict(self.full_body.named_parameters())
        return [(param, mine[name], k if name == "0.weight" else None) for name, param in self.body.named_parameters()]


def fork_optimizer_state(optimizer: torch.optim.Optimizer,
                         pairs: list[tuple[nn.Parameter, nn.Parameter, int | None]]) -> None:
    """
    Give each forked parameter the optimiser state of its origin (Adam moments, SGD momentum, step counts).

    ``pairs`` as :meth:`Localizer.fork_full_body` returns them; a state tensor shaped like the parameter is sliced as
    the parameter was (its first ``columns`` columns), anything else (a step count) is copied. The first layer's bias
    keeps its origin's state: its gradient on complete readings is the origin bias's.
    """
    def follow(value, origin: nn.Parameter, columns: int | None):
        if not torch.is_tensor(value):
            return value
        if columns is not None and value.shape == origin.shape:
            return value[:, :columns].clone()
        return value.clone()

    for origin, forked, columns in pairs:
        state = optimizer.state.get(origin)
        if state:
            optimizer.state[forked] = {key: follow(value, origin, columns) for key, value in state.items()}


def build_localizer(spec: NetworkSpec, width: float, height: float, *, seed: int = 0,
                    device: torch.device | str = "cpu") -> Localizer:
    """
    Return a freshly initialised localizer for a ``width`` x ``height`` floor.

    The initial weights depend only on ``seed`` (the global torch RNG is forked, not disturbed).
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = Localizer(spec, (width / 2, height / 2), (width / 2, height / 2))
    return net.to(device)


def restrict_inputs(network: Localizer, entries) -> Localizer:
    """
    Return a copy of ``network`` that takes only its input entries ``entries`` (in that order).

    For a masked network trained with every other entry absent: the first layer's columns of the other entries'
    values and presences (both 0 for an absent entry) are dropped, so the copy computes exactly what ``network``
    does on such readings.
    """
    if not network.spec.masked:
        raise ValueError("only a masked network can drop inputs")
    if network.spec.full_body:  # its complete readings would be of the kept entries, which it never saw alone
        raise ValueError("a network with a complete-readings body cannot drop inputs exactly")
    entries = torch.as_tensor(entries, dtype=torch.long).reshape(-1).cpu()
    n = network.spec.inputs
    spec = replace(network.spec, inputs=int(len(entries)))
    out = Localizer(spec, network.center.cpu(), network.half_extent.cpu())
    state = {k: v.detach().cpu().clone() for k, v in network.state_dict().items()}
    state["standardize.mean"] = state["standardize.mean"][entries]
    state["standardize.var"] = state["standardize.var"][entries]
    state["body.0.weight"] = state["body.0.weight"][:, torch.cat([entries, n + entries])]
    out.load_state_dict(state)
    return out.train(network.training).to(network.center.device)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@torch.no_grad()
def predict(network: Localizer, rss: np.ndarray, mask: np.ndarray | None = None, *, batch: int = 65536
            ) -> np.ndarray:
    """
    Return positions (B, 2) float64 for RSS vectors (B, K) with presence ``mask`` (B, K) (None: all present).

    The one code path shared by the planner and the estimator.
    """
    network.eval()
    device = network.center.device
    x = torch.as_tensor(np.nan_to_num(np.asarray(rss, dtype=np.float32)))
    m = None if mask is None else torch.as_tensor(np.asarray(mask, dtype=bool))
    out = [network(x[i:i + batch].to(device), None if m is None else m[i:i + batch].to(device)).double().cpu()
           for i in range(0, len(x), batch)]
    return torch.cat(out).numpy() if out else np.zeros((0, 2))
