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
Propagation models, one implementation each, shared by the simulator, the planners and the localizers.

Every model is a frozen config object with pure, batched torch methods. Inputs are :class:`PathFeatures` (P, L) for P
receiver positions and L beacon sites, and a :class:`BeaconTensors` describing what transmits at each site (a hard
layout: one-hot channel rows; a soft layout: assignment probabilities, rows summing to <= 1, the rest being "no
beacon"). Noise comes from an explicit ``torch.Generator`` so a seed reproduces every sample.

* :class:`InterferenceModel` -- Schaff et al., eq. 3-4. Beacons sharing a channel add as random-phase phasors.
* :class:`LogDistanceModel` -- log-distance path loss in dB with Gaussian shadowing; each beacon is its own channel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Union

import numpy as np
import torch

from .fileio import read_yaml
from .geometry import PathFeatures
from .radio_map import RadioMap, load_radio_map
from .validate import Fields


READING_MARGIN_DB = 10.0  # the least margin around a model's noise-free range that a real reading may reach


@dataclass(frozen=True)
class BeaconTensors:
    """What transmits at each of L sites."""

    positions: torch.Tensor  # (L, 2)
    assignment: torch.Tensor  # (L, C): I_lc, one-hot (hard) or probabilities (soft)
    tx_power_db: torch.Tensor  # (L,) transmit power offset in dB
    heights: torch.Tensor | None = None  # (L,) height above the floor; NaN (or no tensor): at the receiver's height
    ids: tuple[str, ...] | None = None  # (L,) beacon ids of a real layout (a radio map's corrections are per id)

    @property
    def count(self) -> int:
        return int(self.positions.shape[0])

    def to(self, device=None, dtype=None) -> "BeaconTensors":
        """Return the same beacons on ``device`` / in ``dtype``, detached."""
        return BeaconTensors(*(None if t is None else t.detach().to(device=device, dtype=dtype)
                               for t in (self.positions, self.assignment, self.tx_power_db, self.heights)),
                             ids=self.ids)

    def select(self, index) -> "BeaconTensors":
        """Beacons ``index`` (a subset: the layout without its dead beacons)."""
        ids = None
        if self.ids is not None:
            picked = np.arange(self.count)[index.cpu().numpy() if isinstance(index, torch.Tensor) else index]
            ids = tuple(self.ids[i] for i in np.atleast_1d(picked))
        return BeaconTensors(self.positions[index], self.assignment[index], self.tx_power_db[index],
                             None if self.heights is None else self.heights[index], ids)


def slant_distance(features: PathFeatures, beacons: BeaconTensors, receiver_z: float) -> torch.Tensor:
    """
    Return the distance from each receiver to each beacon, (P, L).

    It is the plan distance r, or sqrt(r^2 + (z_l - z_rx)^2) for beacons with a height z_l (a beacon without one is
    taken at the receiver's height: the plan geometry).
    """
    d = features.distance
    if beacons.heights is None:
        return d
    dz = torch.nan_to_num(beacons.heights.to(device=d.device, dtype=d.dtype) - receiver_z, nan=0.0)
    return torch.sqrt(d * d + dz * dz)


def vertical_offsets(beacons: BeaconTensors, receiver_z: float) -> torch.Tensor:
    """|z_l - z_rx| per beacon (L,), zero for beacons without a height."""
    if beacons.heights is None:
        return torch.zeros(beacons.count, dtype=beacons.tx_power_db.dtype, device=beacons.tx_power_db.device)
    return torch.nan_to_num(beacons.heights - receiver_z, nan=0.0).abs()


def default_tx_power_db(model) -> float:
    """
    Return the transmit power offset a newly placed beacon gets.

    That is the profile's ``tx_power_db`` (log-distance), 0 dB (interference, whose powers are relative).
    """
    return float(model.tx_power_db) if model.kind == "log_distance" else 0.0


def one_hot(channels: torch.Tensor, count: int, dtype=torch.float32) -> torch.Tensor:
    """Return the hard assignment I (len(channels), count) of 0-based ``channels``: one 1 per row."""
    out = torch.zeros((len(channels), count), dtype=dtype, device=channels.device)
    if len(channels):
        out[torch.arange(len(channels), device=channels.device), channels] = 1.0
    return out


def _power_ratio(db: torch.Tensor) -> torch.Tensor:
    return torch.pow(10.0, db / 10.0)


@dataclass(frozen=True)
class InterferenceModel:
    """
    Schaff et al.'s channel-interference model.

    Received power of beacon l at v (eq. 3), with r in model units (floor units / ``length_scale``; the plan
    distance, or the slant distance to a beacon with a height, see :func:`slant_distance`)::

        P_l(v) = P0 * 10^(tx_l / 10) * max(r_lv, r_min)^-zeta * beta^walls(l, v)

    Per channel c (eq. 4), phases phi_l ~ U[0, 2 pi) drawn per sample and e1, e2 ~ N(0, sigma_z^2)::

        s_c = (e1 + sum_l I_lc sqrt(P_l) cos phi_l)^2 + (e2 + sum_l I_lc sqrt(P_l) sin phi_l)^2,   clipped at tau.
    """

    kind: str = field(default="interference", init=False)
    channels: int = 8
    p0: float = 6.25e-4
    zeta: float = 2.0
    beta: float = math.exp(-1.0)
    noise_var: float = 1e-4  # sigma_z^2
    clip: float = 1.0  # tau
    r_min: float = 1e-3
    length_scale: float = 1.0  # floor-plan units per model unit
    receiver_z: float = 0.0  # receiver height above the floor, floor units (matters only for beacons with heights)

    unit = "power (linear, clipped)"

    def num_channels(self, beacons: BeaconTensors) -> int:
        return int(beacons.assignment.shape[1])

    def reading_bounds(self, beacons: BeaconTensors) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Return the physically possible range of each entry, (K,) low and high.

        A channel reading is a power, clipped by the receiver at tau, so anything outside [0, tau] cannot come from this
        model's receiver.
        """
        k = self.num_channels(beacons)
        tol = 1e-6 * self.clip
        return torch.full((k,), -tol, dtype=torch.float64), torch.full((k,), self.clip + tol, dtype=torch.float64)

    def received_power(self, features: PathFeatures, beacons: BeaconTensors) -> torch.Tensor:
        """P_l(v), shape (P, L)."""
        r = torch.clamp(slant_distance(features, beacons, self.receiver_z) / self.length_scale, min=self.r_min)
        walls = features.wall_loss
        return (self.p0 * _power_ratio(beacons.tx_power_db.to(r.dtype)) * r.pow(-self.zeta)
                * torch.pow(torch.as_tensor(self.beta, dtype=r.dtype, device=r.device), walls))

    def amplitudes(self, features: PathFeatures, beacons: BeaconTensors) -> torch.Tensor:
        """a_l = sqrt(P_l), (P, L)."""
        return self.received_power(features, beacons).sqrt()

    def sample(self, features: PathFeatures, beacons: BeaconTensors, generator: torch.Generator | None = None,
               *, clip: bool = True) -> torch.Tensor:
        """One noisy measurement per point, (P, C). Differentiable in ``beacons.assignment`` (soft layouts)."""
        return self.sample_from_terms(self.path_terms(features, beacons), beacons.assignment, generator, clip=clip)

    def path_terms(self, features: PathFeatures, beacons: BeaconTensors) -> torch.Tensor:
        """
        Return the noise-free part of a reading per (point, site): the amplitudes a_l, (P, L).

        A trainer caches these for a pool of locations and draws only the random phases and noise per step
        (:meth:`sample_from_terms`).
        """
        return self.amplitudes(features, beacons)

    def sample_from_terms(self, amp: torch.Tensor, assignment: torch.Tensor, generator: torch.Generator | None = None,
                          *, clip: bool = True) -> torch.Tensor:
        """Eq. 4 from the amplitudes ``amp`` (P, L) and the assignment I (L, C): one noisy reading per point, (P, C)."""
        return self.readings_from_draw(self.draw_from_terms(amp, assignment.shape[1], generator), assignment,
                                       clip=clip)

    def draw_from_terms(self, amp: torch.Tensor, channels: int, generator: torch.Generator | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """
        Draw the random part of eq. 4 for readings on ``channels`` channels: the phasors and the receiver noise.

        Returns (a_l cos phi_l, a_l sin phi_l), each (P, L), and (e1, e2), (2, P, C). Any layout of the L sites reads
        from one draw (:meth:`readings_from_draw`): the draw a layout search keeps fixed to compare layouts by
        placement alone. Draws for the same ``generator`` state are those of :meth:`sample_from_terms`.
        """
        n_p, n_l = amp.shape
        phase = torch.rand((n_p, n_l), generator=generator, dtype=amp.dtype, device=amp.device) * (2 * math.pi)
        noise = torch.randn((2, n_p, channels), generator=generator, dtype=amp.dtype,
                            device=amp.device) * math.sqrt(self.noise_var)
        return amp * torch.cos(phase), amp * torch.sin(phase), noise

    def readings_from_draw(self, draw: tuple[torch.Tensor, torch.Tensor, torch.Tensor], assignment: torch.Tensor,
                           sites: torch.Tensor | None = None, *, scale: torch.Tensor | None = None,
                           clip: bool = True) -> torch.Tensor:
        """
        Return eq. 4's readings (P, C) from a draw of :meth:`draw_from_terms` and the assignment I.

        With ``sites`` (indices into the draw's L sites), ``assignment`` (len(sites), C) places beacons at those sites
        only: the readings of a layout of a few of the sites, at the cost of its own beacons. ``scale`` (P, beacons)
        multiplies each beacon's amplitude per reading (0: a dead beacon); a phasor is linear in its amplitude, so
        the draw's random numbers stay the same.
        """
        re_part, im_part, noise = draw
        if sites is not None:
            re_part, im_part = re_part[:, sites], im_part[:, sites]
        if scale is not None:
            re_part, im_part = re_part * scale, im_part * scale
        assign = assignment.to(re_part.dtype)
        re = noise[0] + re_part @ assign
        im = noise[1] + im_part @ assign
        s = re * re + im * im
        return torch.clamp(s, max=self.clip) if clip else s

    def mean(self, features: PathFeatures, beacons: BeaconTensors) -> torch.Tensor:
        """E[s_c] before clipping: sum_l I_lc^2 P_l + 2 sigma_z^2, (P, C) (phases independent: cross terms vanish)."""
        power = self.received_power(features, beacons)
        return power @ beacons.assignment.to(power.dtype).pow(2) + 2 * self.noise_var

    def moments(self, features: PathFeatures, beacons: BeaconTensors) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Mean and variance of s_c before clipping, each (P, C).

        With a_l = I_lc sqrt(P_l) and independent uniform phases, |sum a_l e^{i phi_l} + e|^2 has
        mean m = sum a_l^2 + 2 sigma_z^2 and variance m^2 - sum a_l^4 (fourth moment of the phasor sum).
        """
        power = self.received_power(features, beacons)
        assign2 = beacons.assignment.to(power.dtype).pow(2)
        m = power @ assign2 + 2 * self.noise_var
        fourth = power.pow(2) @ assign2.pow(2)
        return m, torch.clamp(m * m - fourth, min=0.0)


@dataclass(frozen=True)
class LogDistanceModel:
    """
    Log-distance path loss with per-wall loss and Gaussian shadowing (Deora & Krishnamachari; Jin et al.).

    The reading of beacon l at location v::

        RSS_l(v) [dBm] = P_T,l - P_d0 - 10 eta log10(max(d, d_min) / d0) - wall_loss_db * walls(l, v) + N(0, sigma^2)

    ``P_T,l`` is the beacon's ``tx_power_db``; d is the 3-D distance sqrt(r^2 + (z_l - receiver_z)^2) to a beacon at
    height z_l (the plan distance r for a beacon without a height, :func:`slant_distance`). Readings below
    ``sensitivity_db`` (if set) are reported as that floor. The RSS vector has one entry per beacon.

    With a :class:`~beacon_sim.radio_map.RadioMap` (a calibrated profile), a beacon the map knows by id gets its
    own reference power offset and path-loss exponent and its residual map R_b(v) is added to the mean.
    """

    kind: str = field(default="log_distance", init=False)
    p_d0_db: float = 37.0
    d0: float = 1.0
    eta: float = 2.2
    sigma_db: float = 6.0
    wall_loss_db: float = 5.0
    tx_power_db: float = 0.0  # default transmit power of a new beacon
    sensitivity_db: float | None = None
    d_min: float = 0.01
    tx_power_bounds_db: tuple[float, float] = (-10.0, 10.0)  # range the NU-SBL planner may choose from
    receiver_z: float = 0.0  # receiver height above the floor (matters only for beacons with heights)
    radio_map: RadioMap | None = None  # per-beacon corrections measured by a survey (``beacon calibrate``)

    unit = "dBm"

    def num_channels(self, beacons: BeaconTensors) -> int:
        return beacons.count

    def reading_margin_db(self) -> float:
        """How far outside the noise-free range a real reading may still fall: max(10 dB, 4 sigma)."""
        return max(READING_MARGIN_DB, 4.0 * self.sigma_db)

    def reading_bounds(self, beacons: BeaconTensors) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Return the physically possible range of each beacon's reading, (L,) low and high, in dBm.

        High: the strongest mean this beacon can give anywhere (at the closest distance the geometry allows,
        max(d_min, |z_l - z_rx|), no wall) plus :meth:`reading_margin_db`. Low: the sensitivity floor minus that
        margin (-inf without a floor: an ideal receiver hears any power).
        """
        closest = torch.clamp(vertical_offsets(beacons, self.receiver_z).to(torch.float64), min=self.d_min)
        offset, eta = self.beacon_terms(beacons, None, closest)[:2]
        strongest = (beacons.tx_power_db.to(torch.float64) - self.p_d0_db
                     - 10.0 * eta * torch.log10(closest / self.d0))
        if self.radio_map is not None:
            strongest = strongest + torch.as_tensor(self.radio_map.peak_db(beacons.ids), dtype=torch.float64)
        margin = self.reading_margin_db()
        low = -math.inf if self.sensitivity_db is None else self.sensitivity_db - margin
        return torch.full_like(strongest, low), strongest + margin

    def mean_db(self, features: PathFeatures, beacons: BeaconTensors) -> torch.Tensor:
        """Noise-free RSS in dB, (P, L), before the sensitivity floor."""
        d = torch.clamp(slant_distance(features, beacons, self.receiver_z), min=self.d_min)
        offset, eta, residual = self.beacon_terms(beacons, features.points, d)
        mu = (beacons.tx_power_db.to(d.dtype) + offset - self.p_d0_db - 10.0 * eta * torch.log10(d / self.d0)
              - self.wall_loss_db * features.wall_loss)
        return mu if residual is None else mu + residual

    def beacon_terms(self, beacons: BeaconTensors, points: torch.Tensor | None, like: torch.Tensor):
        """
        Return (offset_db, eta, residual or None) per beacon.

        They are the radio map's where it knows the beacon, else 0, the profile's eta and no residual. eta is the scalar
        when nothing overrides it (the plain model's exact ops).
        """
        if self.radio_map is None or beacons.ids is None:
            return 0.0, self.eta, None
        offset, eta, residual = self.radio_map.terms(beacons.ids, points, like)
        if eta is not None:
            eta = torch.nan_to_num(eta, nan=self.eta)
        return offset, self.eta if eta is None else eta, residual

    def mean(self, features: PathFeatures, beacons: BeaconTensors) -> torch.Tensor:
        """Return the noise-free reading (mean in dB, with the sensitivity floor applied)."""
        return self.apply_floor(self.mean_db(features, beacons))

    def sample(self, features: PathFeatures, beacons: BeaconTensors, generator: torch.Generator | None = None
               ) -> torch.Tensor:
        return self.sample_from_terms(self.path_terms(features, beacons), beacons.assignment, generator)

    def path_terms(self, features: PathFeatures, beacons: BeaconTensors) -> torch.Tensor:
        """Return the noise-free part of a reading per (point, beacon): the mean RSS in dB before the floor, (P, L)."""
        return self.mean_db(features, beacons)

    def sample_from_terms(self, mu: torch.Tensor, assignment: torch.Tensor | None = None,
                          generator: torch.Generator | None = None) -> torch.Tensor:
        """
        Sample a reading from the mean ``mu`` (P, L) dB: mu + N(0, sigma^2), then the sensitivity floor.

        Each beacon is its own channel, so ``assignment`` is not used (it is taken for the same call shape as the
        interference model).
        """
        return self.readings_from_draw(self.draw_from_terms(mu, 1, generator))

    def draw_from_terms(self, mu: torch.Tensor, channels: int = 1, generator: torch.Generator | None = None
                        ) -> tuple[torch.Tensor]:
        """
        Draw the random part of readings at every one of the L sites of ``mu`` (P, L): (mu + N(0, sigma^2),).

        The interference model's call shape (``channels`` is not used); :meth:`readings_from_draw` reads a layout of
        some of the sites from it.
        """
        noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device) * self.sigma_db
        return (mu + noise,)

    def readings_from_draw(self, draw: tuple[torch.Tensor], assignment: torch.Tensor | None = None,
                           sites: torch.Tensor | None = None) -> torch.Tensor:
        """Return the readings (P, L) of a draw, or (P, len(sites)) of beacons at ``sites`` only, floor applied."""
        (rss,) = draw
        return self.apply_floor(rss if sites is None else rss[:, sites])

    def apply_floor(self, rss: torch.Tensor) -> torch.Tensor:
        return rss if self.sensitivity_db is None else torch.clamp(rss, min=self.sensitivity_db)

    def distance_from_rss(self, rss_db: torch.Tensor, tx_power_db: torch.Tensor, eta=None) -> torch.Tensor:
        """
        Invert the wall-free mean: d = d0 * 10^((P_T - P_d0 - RSS) / (10 eta)), the (slant) distance.

        ``eta`` is per beacon where a radio map gives one, else the profile's.
        """
        eta = self.eta if eta is None else eta
        return self.d0 * torch.pow(10.0, (tx_power_db - self.p_d0_db - rss_db) / (10.0 * eta))


PropagationModel = Union[InterferenceModel, LogDistanceModel]
MODELS = {"interference": InterferenceModel, "log_distance": LogDistanceModel}


@dataclass(frozen=True)
class Profile:
    """A named propagation profile as read from ``config/propagation/*.yaml``."""

    name: str
    model: PropagationModel
    source: str = ""
    description: str = ""

    @property
    def kind(self) -> str:
        return self.model.kind

    def summary(self) -> dict:
        params = {f.name: getattr(self.model, f.name) for f in fields(self.model) if f.name != "kind"}
        if params.get("radio_map") is not None:
            params["radio_map"] = params["radio_map"].summary()
        elif "radio_map" in params:
            del params["radio_map"]
        return {"name": self.name, "model": self.kind, **params}


def profile_from_dict(data: object, source: str, name: str | None = None) -> Profile:
    f = Fields(data, source)
    kind = f.string("model", choices=list(MODELS))
    cls = MODELS[kind]
    allowed = [x.name for x in fields(cls) if x.init]
    f.unknown_keys(["model", "name", "description"] + allowed)
    kwargs = {}
    for key in allowed:
        if not f.has(key):
            continue
        if key == "channels":
            kwargs[key] = f.integer(key, minimum=1, maximum=256)
        elif key == "tx_power_bounds_db":
            lo_hi = f.sequence(key)
            if len(lo_hi) != 2:
                raise f.error(key, "expected [low, high]")
            lo = Fields({"low": lo_hi[0], "high": lo_hi[1]}, source, key)
            low, high = lo.number("low"), lo.number("high")
            if low > high:
                raise f.error(key, f"low {low:g} is above high {high:g}")
            kwargs[key] = (low, high)
        elif key in ("beta",):
            kwargs[key] = f.number(key, minimum=0.0, maximum=1.0, exclusive_minimum=True)
        elif key in ("p0", "noise_var", "clip", "r_min", "length_scale", "d0", "eta", "d_min"):
            kwargs[key] = f.number(key, minimum=0.0, exclusive_minimum=(key != "noise_var"))
        elif key in ("sigma_db", "wall_loss_db", "zeta", "receiver_z"):
            kwargs[key] = f.number(key, minimum=0.0)
        elif key == "radio_map":
            name = f.string(key)
            path = Path(name) if Path(name).is_absolute() else Path(source).parent / name
            kwargs[key] = load_radio_map(path)
        else:
            kwargs[key] = f.number(key)
    return Profile(name=f.string("name", name or Path(source).stem), model=cls(**kwargs), source=source,
                   description=f.string("description", ""))


def load_profile(path: str | Path) -> Profile:
    return profile_from_dict(read_yaml(path), str(path), Path(path).stem)
