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
What a live localizer is built from (ROS-free).

An estimator configuration, and the estimator (optionally inside the particle filter) built for one scene. The
localizer node and bag replay build theirs the same way.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

from beacon_sim.errors import ConfigError
from beacon_sim.readings import ReadingSchema
from beacon_sim.scene import Scene

from .base import Estimator, build_estimator, estimator_names
from .evaluation import estimator_options
from .grid_filter import GridFilter
from .tracking import ParticleFilter

METHODS = ("net", "sbl", "lse", "knn", "bayes")
ESTIMATOR_FIELDS = ("method", "tracking", "tracker", "k", "grid_step", "particles", "max_speed", "model_path", "device",
                    "seed", "locality", "detect_failures")
TRACKERS = ("particles", "grid")  # tracking: the particle filter (follows odometry) or the grid HMM (exact, no heading)
LOCALITY = ("auto", "true", "false")  # bayes, lse, sbl, knn: local tables on large floors (see their docstrings)


@dataclass(frozen=True)
class EstimatorConfig:
    """What the estimator is built from, besides the scene (the node's parameters of the same names)."""

    method: str = "bayes"
    tracking: bool = False
    tracker: str = "particles"
    k: int = 4
    grid_step: float = 0.0  # 0: the method's default
    particles: int = 2000
    max_speed: float = 0.0  # 0: see default_max_speed
    model_path: str = ""
    device: str = "cpu"
    seed: int = 0
    locality: str = "auto"
    detect_failures: bool = False  # interference: find dead beacons from the readings, serve the layout without them

    @classmethod
    def from_params(cls, params: dict) -> "EstimatorConfig":
        return cls(**{name: params[name] for name in ESTIMATOR_FIELDS})

    def options(self) -> dict:
        return estimator_options(self.method, k=self.k, grid_step=self.grid_step or None,
                                 model_path=self.model_path or None, device=self.device, seed=self.seed,
                                 locality=self.locality)

    def describe(self) -> str:
        method = self.method
        if self.detect_failures:
            method += " (detecting dead beacons" + ("; bayes on the survivors)" if self.method == "net" else ")")
        if not self.tracking:
            return method
        return f"{method} + {'grid filter' if self.tracker == 'grid' else 'particle filter'}"


def check_config(scene: Scene, config: EstimatorConfig) -> None:
    """Cheap compatibility checks, so a parameter change that cannot work is refused at once (ConfigError)."""
    if config.method not in estimator_names():
        raise ConfigError("parameter method", None, f"{config.method!r} is not available "
                                                    f"(have: {', '.join(estimator_names())})")
    if config.method == "lse" and scene.profile.kind != "log_distance":
        raise ConfigError("parameter method", None, f"lse needs a log_distance profile, {scene.profile.name} is "
                                                    f"{scene.profile.kind} (use bayes, knn or sbl)")
    if config.tracker not in TRACKERS:
        raise ConfigError("parameter tracker", None, f"{config.tracker!r} is not one of {', '.join(TRACKERS)}")
    if config.detect_failures:
        if scene.profile.kind != "interference":
            raise ConfigError("parameter detect_failures", None, "log-distance readings name their beacons: a dead "
                                                                 "one is absent from them, nothing to detect")


def default_max_speed(scene: Scene) -> float:
    """Twice field_node's default trajectory speed: 2 m/s on metre plans, 1/15 of the larger extent per second."""
    plan = scene.plan
    return 2.0 if plan.units == "m" else max(plan.width, plan.height) / 15.0


@dataclass(frozen=True)
class Pipeline:
    """One built estimator (optionally inside a particle filter) for one scene: swapped as a whole."""

    scene: Scene
    config: EstimatorConfig
    estimator: Estimator
    tracker: ParticleFilter | GridFilter | None
    schema: ReadingSchema
    build_seconds: float

    @property
    def input_length(self) -> int:
        return self.estimator.input_length


def build_pipeline(scene: Scene, config: EstimatorConfig, *, background: bool = False) -> Pipeline:
    """
    Build the estimator (the slow part: grids, face maps, surveys, model loading). ConfigError when it cannot.

    ``background`` (the live node): what a verdict of ``detect_failures`` needs rebuilt is built on a thread of its
    own while the readings go on (offline runs build it in line, so that a seeded run repeats its numbers).
    """
    check_config(scene, config)
    start = time.perf_counter()
    estimator = build_estimator(config.method, scene, **config.options())
    if config.detect_failures:
        from .failure_detection import FailureAware  # imports bayes: only where it is asked for (start-up time)

        # A net is trained for its layout and cannot be rebuilt without a beacon: bayes serves the survivors.
        survivors_config = replace(config, method="bayes") if config.method == "net" else config

        def rebuild(survivors: Scene) -> Estimator:
            return build_estimator(survivors_config.method, survivors, **survivors_config.options())

        estimator = FailureAware(estimator, rebuild, background=background)
    tracker = None
    if config.tracking and config.tracker == "grid":
        tracker = GridFilter(estimator, max_speed=config.max_speed or default_max_speed(scene),
                             grid_step=config.grid_step or None)
    elif config.tracking:
        tracker = ParticleFilter(estimator, particles=config.particles, seed=config.seed,
                                 max_speed=config.max_speed or default_max_speed(scene))
    return Pipeline(scene, config, estimator, tracker, ReadingSchema.for_scene(scene), time.perf_counter() - start)
