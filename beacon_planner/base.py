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
The planner interface shared by every method: floor plan + profile + budget -> layout file (+ artifacts).

A planner is a function ``plan(request: PlanRequest, progress: Progress) -> PlanResult`` registered under a method
name with :func:`register`. ``beacon plan`` and ``planner_node`` both go through :func:`run_planner`, so every method
writes the same ``layout.yaml`` (atomically) into ``request.out_dir``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout
from beacon_sim.progress import NullProgress, Progress  # noqa: F401 - re-exported for the planners
from beacon_sim.propagation import Profile
from beacon_sim.resources import interference_profile_for


def check_channel_count(profile: Profile, channels: int | None, flag: str = "--channels") -> None:
    """
    Check ``channels`` against the profile early.

    An interference profile fixes the channel count; a different ``--channels`` is a user error, said early.
    """
    fixed = getattr(profile.model, "channels", None) if profile.kind == "interference" else None
    if channels is not None and fixed is not None and channels != fixed:
        raise ConfigError(flag, None, f"{channels} channels, but profile {profile.name} has {fixed} (pick a profile "
                                      f"with {channels} channels, e.g. nbp_4ch / nbp_16ch, or leave {flag} out)")


MAX_BEACONS = 10_000  # beacons a plan may ask for: the largest real installations hold hundreds


@dataclass
class PlanRequest:
    plan: FloorPlan
    profile: Profile
    floorplan_ref: str  # how the layout file should refer to the floor plan (shipped name or path)
    propagation_ref: str
    out_dir: Path
    channels: int | None = None  # None: the profile's channel count
    beacons: int | None = None
    seed: int = 0
    options: dict = field(default_factory=dict)  # method-specific (parsed CLI flags / node parameters)

    @property
    def channel_count(self) -> int:
        if self.channels is not None:
            return self.channels
        return getattr(self.profile.model, "channels", 1)


@dataclass
class PlanResult:
    layout: Layout
    artifacts: dict[str, Path] = field(default_factory=dict)  # name -> file written next to layout.yaml
    summary: dict = field(default_factory=dict)  # numbers worth printing (objective, beacons, time)


@dataclass(frozen=True)
class PlannerSpec:
    name: str
    function: Callable[[PlanRequest, Progress], PlanResult]
    help: str
    options: type | None = None  # the method's options dataclass (beacon_planner.options): flags, node keys, checks
    default_propagation: str = "nbp_paper"  # profile used when the user names none

    def propagation_for(self, units: str) -> str:
        """
        Return the default profile on a floor in ``units``.

        The paper's interference settings follow the floor's units.
        """
        if self.default_propagation == "nbp_paper":
            return interference_profile_for(units)
        return self.default_propagation


PLANNERS: dict[str, PlannerSpec] = {}


def register(name: str, help: str, options: type | None = None, default_propagation: str = "nbp_paper"):
    def deco(fn):
        PLANNERS[name] = PlannerSpec(name, fn, help, options, default_propagation)
        return fn
    return deco


def load_planners() -> dict[str, PlannerSpec]:
    """Import every planner module so that it registers itself."""
    import importlib
    for module in ("handcrafted", "joint", "nusbl", "apec"):
        importlib.import_module(f"beacon_planner.{module}")
    return PLANNERS


FAILURE_ESTIMATORS = {"nu-sbl": "sbl", "apec": "knn"}  # each method's own localizer (a trained net: net; else bayes)


def failure_report(method: str, result: PlanResult, request: PlanRequest, dead: int, *, locations: int = 500,
                   samples: int = 4, max_sets: int = 64) -> dict:
    """
    Report how the plan's layout localizes when ``dead`` beacons die.

    Uses the method's own localizer: intact RMSE and the mean and worst RMSE over the sets of dead beacons
    (:func:`beacon_localizer.evaluation.evaluate_failures`).
    """
    from beacon_localizer.base import build_estimator
    from beacon_localizer.evaluation import evaluate, evaluate_failures
    from beacon_sim.scene import Scene

    layout = replace(result.layout, source=str(request.out_dir / "layout.yaml"))  # model.pt resolves next to it
    if dead >= layout.count:
        raise ConfigError("--failures", None, f"must leave a beacon: the layout has {layout.count}")
    scene = Scene(request.plan, request.profile, layout)
    estimator_name = "net" if layout.model else FAILURE_ESTIMATORS.get(method, "bayes")
    options = {"survey": str(result.artifacts["survey"])} if estimator_name == "knn" and "survey" in \
        result.artifacts else {}
    estimator = build_estimator(estimator_name, scene, **options)
    intact = evaluate(scene, estimator, locations, samples, request.seed)
    failures = evaluate_failures(scene, estimator, dead, intact.locations, samples, request.seed, max_sets=max_sets)
    return {"estimator": estimator_name, "dead": dead, "sets": len(failures.sets),
            "exhaustive": failures.exhaustive, "intact_rmse": round(intact.rmse, 6),
            "mean_rmse": round(failures.mean_rmse, 6), "worst_rmse": round(failures.worst_rmse, 6),
            "worst_set": list(failures.worst_set), "locations": locations, "samples": samples}


def run_planner(method: str, request: PlanRequest, progress: Progress | None = None) -> PlanResult:
    planners = load_planners()
    if method not in planners:
        raise ConfigError("--method", None, f"unknown planner {method!r} (available: {', '.join(sorted(planners))})")
    if request.beacons is not None and request.beacons > MAX_BEACONS:
        raise ConfigError("--beacons", None, f"{request.beacons} beacons exceed the budget of {MAX_BEACONS:,} (every "
                          "planner's tables grow with the beacon count)")
    result = planners[method].function(request, progress or NullProgress())
    request.out_dir.mkdir(parents=True, exist_ok=True)
    layout = result.layout.with_metadata(planner=method, seed=request.seed).validate(request.plan, request.profile)
    layout.save(request.out_dir / "layout.yaml")  # in the map frame: the plan's origin is added
    result.layout = layout
    result.artifacts = {"layout": request.out_dir / "layout.yaml", **result.artifacts}
    return result
