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
What each training step draws its batch from.

That is the :class:`SamplePool` of training locations with their noise-free path terms to the sites (built once by
:func:`build_pool`), the soft placement :class:`SiteWeights` (softmax over "no beacon" and the channels per site, and
its argmax layout), and the random masks of a batch's readings: entries absent (:func:`random_presence`) and beacons
dead (:func:`beacon_dropout`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import path_features
from beacon_sim.propagation import BeaconTensors, PropagationModel


@dataclass(frozen=True)
class SamplePool:
    """
    Training locations (P, 2) and the noise-free part of their readings from the L sites.

    That part is ``model.path_terms`` (P, L): amplitudes for the interference model, stored in float16 (0.05 %
    relative; a reading's noise is far larger), or mean dB for log-distance, in float32. Per step only the random
    phases and noise are drawn.
    """

    points: torch.Tensor  # (P, 2) float32
    terms: torch.Tensor  # (P, L)

    @property
    def size(self) -> int:
        return int(self.points.shape[0])

    def batch(self, index: torch.Tensor, columns: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(points, float32 terms) of rows ``index``, restricted to sites ``columns`` (one gather)."""
        terms = self.terms[index] if columns is None else self.terms[index[:, None], columns[None, :]]
        return self.points[index], terms.to(dtype=torch.float32)


# Locations per path-geometry call: fewer, larger sweeps. 120,000 locations to a 37.5 m zone's 324 sites: 1.7 s at
# 16,384 against 2.1-2.7 s at 4,096; Map 1's 100,000 to 625 sites: 3.7-4.0 s against 4.5-5.0 s, the same peak memory.
POOL_CHUNK = 16_384


def build_pool(plan: FloorPlan, model: PropagationModel, sites: BeaconTensors, count: int, seed: int, *,
               device="cpu", chunk: int = POOL_CHUNK, report: Callable[[float], None] | None = None) -> SamplePool:
    """
    Build a pool of ``count`` locations uniform over the free space with their path terms to ``sites``.

    The locations come from a numpy generator seeded by ``seed``; of ``sites`` only the positions and transmit powers
    count (the assignment plays no part).
    """
    points = plan.sample_free(count, np.random.default_rng(seed))
    positions = sites.positions.detach().cpu().numpy()
    storage = torch.float16 if model.kind == "interference" else torch.float32
    # Written in place, chunk by chunk: a torch.cat of the chunks (a fresh 230 MB for a zone) cost ~0.3 s a zone.
    terms = torch.empty((count, len(positions)), dtype=storage, device=device)
    for start in range(0, count, chunk):
        feats = path_features(plan, points[start:start + chunk], positions, dtype=torch.float32, device=device)
        part = model.path_terms(feats, sites)
        if terms.dtype == torch.float16 and float(part.abs().max()) > 6e4:  # out of float16's range: keep float32
            terms = terms.float()
        terms[start:start + len(part)] = part
        if report is not None:
            report(min(1.0, (start + chunk) / count))
    return SamplePool(torch.as_tensor(points, dtype=torch.float32, device=device), terms)


class SiteWeights(torch.nn.Module):
    """w (L, C+1), the soft assignment softmax(alpha * w) and its argmax layout."""

    def __init__(self, sites: int, channels: int, init_std: float, generator: torch.Generator):
        super().__init__()
        w = torch.randn((sites, channels + 1), generator=generator, device=generator.device) * init_std
        self.weight = torch.nn.Parameter(w)
        self.presence_bias = 0.0  # a temperature-free prior logit of presence (gated one-channel training)

    def scores(self, alpha: float) -> torch.Tensor:
        """
        Return (L, C+1) alpha * w_l, with ``presence_bias`` added to every channel option.

        The bias is a prior that the temperature does not scale (an interference site with C channels has log C of it
        by counting, and no bias).
        """
        s = alpha * self.weight
        if self.presence_bias:
            s = s + torch.cat([s.new_zeros(1), s.new_full((s.shape[1] - 1,), self.presence_bias)])
        return s

    def soft(self, alpha: float) -> torch.Tensor:
        """I (L, C+1) = softmax(:meth:`scores`) per site: option 0 is "no beacon"."""
        return torch.softmax(self.scores(alpha), dim=1)

    def presence_logit(self, alpha: float) -> torch.Tensor:
        """(L,) logit of a site's presence for one channel: alpha (w_1 - w_0) + ``presence_bias``."""
        s = self.scores(alpha)
        return s[:, 1] - s[:, 0]

    def presence(self, alpha: float) -> torch.Tensor:
        """(L,) P(a beacon at the site) = 1 - I_l0."""
        return 1.0 - self.soft(alpha)[:, 0]

    def sample_presence(self, alpha: float, rows: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Return presence draws m (rows, L) and the sum over sites of log P(m) per row (rows,).

        m is in {0, 1}, m_l ~ Bernoulli(p_l) with p = :meth:`presence`; the sum is differentiable in w: the
        score-function (REINFORCE) estimator of how much a site is worth, since d E[e] / d logit_l =
        E[(e - b)(m_l - p_l)] for a reading's error e and any baseline b. (Gradients through the network's presence
        input instead, relaxed or straight through, measured on the office a site's worth at 1 % of the count
        penalty's pull, and every gate closed.)
        """
        logit = self.presence_logit(alpha)
        u = torch.rand((rows, len(logit)), generator=generator, device=logit.device)
        m = (u < torch.sigmoid(logit).detach()).to(logit.dtype)
        log_prob = (m * torch.nn.functional.logsigmoid(logit) + (1 - m) * torch.nn.functional.logsigmoid(-logit))
        return m, log_prob.sum(1)

    def hard(self, max_beacons: int | None = None, alpha: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Return (site indices, 0-based channels) of the argmax layout.

        With a presence prior, the layout holds the sites more likely present than not at temperature ``alpha``; with
        ``max_beacons`` only the sites where a channel beats "no beacon" by the largest margin are kept.
        """
        w = self.weight.detach()
        best = torch.argmax(self.scores(alpha).detach() if self.presence_bias else w, dim=1)
        sites = torch.nonzero(best > 0).reshape(-1)
        if max_beacons is not None and len(sites) > max_beacons:
            margin = w[sites, 1:].amax(1) - w[sites, 0]
            sites = sites[torch.argsort(margin, descending=True, stable=True)[:max_beacons]].sort().values
        return sites, best[sites] - 1


def random_presence(rows: int, entries: int, fraction: float, generator: torch.Generator, *,
                    max_rate: float = 0.75) -> torch.Tensor:
    """
    Draw presence masks (rows, entries) bool for training a masked localizer.

    A share ``fraction`` of the rows lose each entry with a rate r ~ U(0, max_rate) drawn per row (the rest keep every
    entry); every row keeps at least one entry (the one with the largest draw).
    """
    device = generator.device
    partial = torch.rand(rows, generator=generator, device=device) < fraction
    rate = torch.rand(rows, generator=generator, device=device) * max_rate * partial
    keys = torch.rand((rows, entries), generator=generator, device=device)
    mask = keys >= rate[:, None]
    mask[torch.arange(rows, device=device), keys.argmax(1)] = True
    return mask


def beacon_dropout(rows: int, beacons: int, k: int, fraction: float, generator: torch.Generator) -> torch.Tensor:
    """
    Draw (rows, beacons) amplitude factors that kill random beacons in some rows.

    A share ``fraction`` of the rows has ``k`` random beacons dead (0), the rest all alive (1), so the network learns
    readings of a layout that lost beacons (the interference model: a dead beacon's signal leaves its channel's sum).
    """
    device = generator.device
    keys = torch.rand((rows, beacons), generator=generator, device=device)
    hit = torch.rand(rows, generator=generator, device=device) < fraction
    dead = torch.zeros((rows, beacons), dtype=torch.bool, device=device)
    if beacons > k:
        dead.scatter_(1, torch.topk(keys, k, dim=1).indices, True)
    return (~(dead & hit[:, None])).to(torch.float32)
