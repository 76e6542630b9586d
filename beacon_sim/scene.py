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
A floor plan, a propagation profile and (optionally) a layout, resolved and checked together.

This is what every node and CLI command builds first: names resolve to shipped configs, paths inside a layout
resolve relative to the layout file, and the three are validated against each other.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from .errors import ConfigError
from .floorplan import FloorPlan, interior_grid, load_floorplan
from .geometry import PathFeatures, path_features
from .layout import MAX_HEIGHT, Layout, load_layout
from .propagation import Profile, default_tx_power_db, load_profile
from .resources import DEFAULTS, interference_profile_for, resolve


def find_floorplan(value: str | Path, *, base: Path | None = None, source: str | None = None,
                   scale: float | None = None) -> FloorPlan:
    return load_floorplan(resolve(value, "floorplan", base=base, source=source), scale=scale)


def find_profile(value: str | Path, *, base: Path | None = None, source: str | None = None) -> Profile:
    return load_profile(resolve(value, "propagation", base=base, source=source))


def find_layout(value: str | Path, *, source: str | None = None) -> Layout:
    return load_layout(resolve(value, "layout", source=source))


@dataclass(frozen=True, eq=False)
class Scene:
    plan: FloorPlan
    profile: Profile
    layout: Layout | None = None

    def __post_init__(self):
        if self.layout is not None:  # a scene works in its plan's frame, whatever frame its layout came in
            object.__setattr__(self, "layout", self.layout.in_plan_frame(self.plan))

    @property
    def model(self):
        return self.profile.model

    @cached_property
    def beacons(self):
        return self.layout.tensors(dtype=torch.float64) if self.layout is not None else None

    @property
    def rss_length(self) -> int:
        """Entries of one RSS vector: channels (interference) or beacons (log-distance)."""
        return self.model.num_channels(self.beacons)

    def features(self, points: np.ndarray) -> PathFeatures:
        """Path features of ``points`` to the layout's beacons (large sweeps kept in the on-disk cache)."""
        return path_features(self.plan, points, self.layout.positions, dtype=torch.float64, cache=True)

    def mean_rss(self, points: np.ndarray) -> np.ndarray:
        return self.model.mean(self.features(points), self.beacons).numpy()

    def sample_rss(self, points: np.ndarray, generator: torch.Generator) -> np.ndarray:
        return self.model.sample(self.features(points), self.beacons, generator).numpy()

    def with_layout(self, layout: Layout) -> "Scene":
        return Scene(self.plan, self.profile, layout.validate(self.plan, self.profile))


def load_scene(floorplan: str | Path | None = None, propagation: str | Path | None = None,
               layout: str | Path | Layout | None = None, *, scale: float | None = None,
               receiver_z: float | None = None, sources: tuple[str, str, str] | None = None) -> Scene:
    """
    Resolve and cross-check a scene: the one scene resolver of every node and command.

    Unset floor plan / profile come from the layout's own references (relative to the layout file), then the
    defaults: the ``office`` floor and the paper's interference settings in the floor's units
    (:func:`~beacon_sim.resources.interference_profile_for`). An NBP text map is read at ``scale``, else at the
    ``floorplan_scale`` the layout was made for. ``receiver_z`` overrides the profile's receiver height.
    ``sources`` names where the three values came from, for error messages (e.g. ``"parameter floorplan"``).
    """
    src_plan, src_profile, src_layout = sources or (None, None, None)
    lay = find_layout(layout, source=src_layout) if isinstance(layout, (str, Path)) and str(layout) else layout
    lay = lay or None
    base = Path(lay.source).parent if lay is not None and lay.source else None
    if scale is None and lay is not None and not floorplan:
        scale = lay.metadata.get("floorplan_scale")  # an NBP map is read back at the scale the layout was made for
    if floorplan:
        plan = find_floorplan(floorplan, source=src_plan, scale=scale)
    elif lay is not None and lay.floorplan:
        plan = find_floorplan(lay.floorplan, base=base, source=f"{lay.source}: floorplan", scale=scale)
    else:
        plan = find_floorplan(DEFAULTS["floorplan"], scale=scale)
    if propagation:
        prof = find_profile(propagation, source=src_profile)
    elif lay is not None and lay.propagation:
        prof = find_profile(lay.propagation, base=base, source=f"{lay.source}: propagation")
    else:
        prof = find_profile(interference_profile_for(plan.units))
    if receiver_z is not None:
        prof = with_receiver_z(prof, receiver_z)
    if lay is not None:
        lay = lay.validate(plan, prof)
    return Scene(plan, prof, lay)


def with_receiver_z(profile: Profile, receiver_z: float) -> Profile:
    """Return the profile with its receiver at height ``receiver_z`` (floor units above the floor)."""
    if not (math.isfinite(receiver_z) and 0.0 <= receiver_z <= MAX_HEIGHT):
        raise ConfigError("receiver_z", None, f"must be a height in [0, {MAX_HEIGHT:g}], got {receiver_z!r}")
    return replace(profile, model=replace(profile.model, receiver_z=float(receiver_z)))


def default_layout(plan: FloorPlan, profile: Profile, target: int | None = None) -> Layout:
    """
    Build a planner-free layout: a regular gx x gy grid of beacons snapped to the nearest free candidate sites.

    ``gx * gy`` is close to ``target`` (default: 2 C for an interference profile with C channels, 8 for log-distance)
    with ``gx / gy`` close to the plan's aspect ratio. Channels are spread greedily: each beacon in turn takes the
    channel whose nearest beacon is farthest away (an unused channel first), so co-channel beacons sit far apart.
    Log-distance layouts use one channel (every beacon is its own RSS entry anyway) at the profile's tx power.
    """
    interference = profile.kind == "interference"
    channels = profile.model.channels if interference else 1
    target = (2 * channels if interference else 8) if target is None else target
    gx = max(1, int(round(math.sqrt(target * plan.width / plan.height))))
    gy = max(1, int(round(target / gx)))
    wanted, _ = interior_grid(plan.width, plan.height, gx, gy)
    free = np.ones(len(plan.candidates), dtype=bool)
    sites = []
    for p in wanted[: len(plan.candidates)]:
        d = np.where(free, np.linalg.norm(plan.candidates - p, axis=1), np.inf)
        k = int(np.argmin(d))
        free[k] = False
        sites.append(plan.candidates[k])
    sites = np.array(sites)
    channel = np.zeros(len(sites), dtype=int)
    for i in range(1, len(sites)):
        nearest = np.full(channels, np.inf)
        for c in range(channels):
            members = sites[:i][channel[:i] == c]
            if len(members):
                nearest[c] = np.min(np.linalg.norm(members - sites[i], axis=1))
        channel[i] = int(np.argmax(nearest))
    power = default_tx_power_db(profile.model)
    return Layout(positions=sites, channel=channel, tx_power_db=np.full(len(sites), power), channels=channels,
                  floorplan=plan.source or plan.name, propagation=profile.source or profile.name,
                  floorplan_hash=plan.content_hash[:16], metadata={"planner": "default_grid", "grid": [gx, gy]},
                  origin=plan.origin)
