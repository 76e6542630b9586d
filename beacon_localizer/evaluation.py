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
Monte Carlo evaluation of a localizer on its scene's own propagation model (ROS-free): Schaff et al.'s metrics.

For N test locations p_n drawn uniformly over the free space and S independent noisy readings s_ns at each, with
errors e_ns = ||x_hat(s_ns) - p_n||_2:

* RMSE = sqrt(mean_{n,s} e_ns^2)
* worst-case RMSE = sqrt(mean_n max_s e_ns^2)   (the mean over locations of the worst of its samples; >= RMSE)
* failure rate(t) = mean_{n,s} [e_ns > t]       (thresholds in floor units: metres, or NBP map units)
* 95 % ellipse coverage = mean_{n,s} [d_ns^2 <= chi2_2(0.95)] with the estimator's reported covariance
* latency = wall time of ``estimator.estimate`` over all batches / (N S): per estimate, batched

Readings as real receivers deliver them: with ``missing`` = P each entry of each reading is lost with probability P
(a reading keeps at least one entry), and ``dead`` beacons do not transmit at all (log-distance: their entries are
absent; interference: their signal is missing from their channel's sum). :func:`evaluate_failures` runs every set
of K dead beacons (or a seeded sample of them) and reports the mean and worst RMSE over the sets.

Same seed, same locations and readings: locations come from ``np.random.default_rng(seed)``, readings from a
``torch.Generator`` seeded with ``seed``, drawn for the locations in a fixed order and fixed chunks; the lost
entries from ``np.random.default_rng([seed, 17])``.

:func:`estimator_options` maps the shared option names of the node and the CLI (``k``, ``grid_step``,
``model_path``, ``device``, ``seed``) onto each method's own constructor arguments.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.progress import NullProgress, Progress
from beacon_sim.scene import Scene

from .base import Estimator
from .metrics import DEFAULT_THRESHOLDS, chi2_2_ppf, failure_rates, mahalanobis_squared, summarize_errors

DEFAULT_LOCATIONS = 2000
DEFAULT_SAMPLES = 20
CHUNK_ESTIMATES = 2000  # readings per estimate() call: big enough to amortise, small enough for progress and memory

# Shared option name -> constructor argument, per method (an option a method lacks does not apply to it).
METHOD_OPTIONS: dict[str, dict[str, str]] = {
    "sbl": {"grid_step": "resolution", "seed": "seed", "locality": "locality"},
    "lse": {"grid_step": "grid_step", "locality": "locality"},
    "knn": {"k": "k", "grid_step": "survey_step", "seed": "seed", "locality": "locality"},
    "bayes": {"grid_step": "grid_step", "device": "device", "locality": "locality"},
    "net": {"model_path": "model_path", "device": "device"},
}


def estimator_options(method: str, *, strict: bool = False, **given) -> dict:
    """
    Return the constructor keyword arguments of ``method`` from the shared options in ``given``.

    Options given as None are left to the estimator's default. With ``strict``, an option the method does not take
    raises ConfigError naming it (the CLI: a flag that would silently do nothing); otherwise it is ignored (the node,
    whose parameters all exist whatever the method).
    """
    table = METHOD_OPTIONS.get(method, {})
    out = {}
    for name, value in given.items():
        if value is None:
            continue
        if name not in table:
            if strict:
                users = sorted(m for m, t in METHOD_OPTIONS.items() if name in t)
                raise ConfigError(f"--{name.replace('_', '-')}", None,
                                  f"applies to method {', '.join(users)}, not {method}")
            continue
        out[table[name]] = value
    return out


def check_method_options(methods: Sequence[str], given: dict) -> None:
    """Reject an option that no chosen method takes: it is a flag that would silently do nothing."""
    for name, value in given.items():
        if value is not None and not any(name in METHOD_OPTIONS.get(m, {}) for m in methods):
            users = sorted(m for m, t in METHOD_OPTIONS.items() if name in t)
            raise ConfigError(f"--{name.replace('_', '-')}", None,
                              f"applies to method {', '.join(users)}, none of which was chosen")


@dataclass(frozen=True)
class Evaluation:
    """Per-location errors and the summary metrics (see the module docstring)."""

    method: str
    locations: np.ndarray  # (N, 2) the locations evaluated (fewer than asked when stopped early)
    errors: np.ndarray  # (N, S) e_ns
    inside95: np.ndarray  # (N, S) bool: truth inside the estimate's 95 % ellipse
    beacons: int
    estimate_seconds: float  # summed wall time of the estimate() calls
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS
    complete: bool = True
    requested_locations: int = field(default=0)

    @property
    def samples(self) -> int:
        return int(self.errors.shape[1]) if self.errors.ndim == 2 else 0

    @property
    def count(self) -> int:
        return int(self.errors.size)

    @property
    def rmse(self) -> float:
        return float(np.sqrt(np.mean(self.errors ** 2))) if self.count else float("nan")

    @property
    def location_rmse(self) -> np.ndarray:
        """(N,) sqrt(mean_s e_ns^2): a heat map of accuracy over the floor."""
        return np.sqrt(np.mean(self.errors ** 2, axis=1))

    @property
    def location_worst(self) -> np.ndarray:
        """(N,) max_s e_ns."""
        return np.max(self.errors, axis=1) if self.count else np.zeros(0)

    @property
    def worst_rmse(self) -> float:
        return float(np.sqrt(np.mean(self.location_worst ** 2))) if self.count else float("nan")

    @property
    def failure_rate(self) -> dict[float, float]:
        return failure_rates(self.errors.reshape(-1), self.thresholds)

    @property
    def latency_ms(self) -> float:
        return 1e3 * self.estimate_seconds / self.count if self.count else float("nan")

    def to_dict(self) -> dict:
        """Return the ``beacon evaluate --json`` object (threshold keys written with ``%g``)."""
        summary = summarize_errors(self.errors.reshape(-1), self.thresholds)
        return {"method": self.method, "rmse": self.rmse, "worst_rmse": self.worst_rmse,
                "failure_rate": {f"{t:g}": v for t, v in summary.failure_rate.items()},
                "beacons": self.beacons, "latency_ms": self.latency_ms, "median": summary.median,
                "p95": summary.p95, "max": summary.max,
                "coverage95": float(np.mean(self.inside95)) if self.count else float("nan"),
                "locations": int(len(self.locations)), "samples": self.samples, "complete": self.complete}


def test_locations(scene: Scene, count: int, seed: int) -> np.ndarray:
    """``count`` locations uniform over the free space, (count, 2), from ``np.random.default_rng(seed)``."""
    if int(count) < 1:
        raise ConfigError("locations", None, f"expected a positive count, got {count!r}")
    return scene.plan.sample_free(int(count), np.random.default_rng(seed))


test_locations.__test__ = False  # a library function, not a pytest test


def evaluate(scene: Scene, estimator: Estimator, locations: int | np.ndarray = DEFAULT_LOCATIONS,
             samples: int = DEFAULT_SAMPLES, seed: int = 0, thresholds: Sequence[float] = DEFAULT_THRESHOLDS, *,
             progress: Progress | None = None, missing: float = 0.0, dead: Sequence[int] = ()) -> Evaluation:
    """
    Run ``estimator`` on ``samples`` seeded noisy readings of ``scene`` at each of ``locations``.

    ``locations`` is a count (drawn with :func:`test_locations`) or an (N, 2) array; each entry is lost with
    probability ``missing``, the beacons ``dead`` (layout indices) are silent. ``progress(fraction, message)`` is
    called per chunk; when ``progress.cancelled()`` turns true the run stops and returns what it has
    (``complete=False``).
    """
    progress = progress or NullProgress()
    if scene.layout is None:
        raise ConfigError("layout", None, "evaluation needs a beacon layout")
    if not (0.0 <= float(missing) < 1.0):
        raise ConfigError("missing", None, f"expected a probability in [0, 1), got {missing!r}")
    dead = sorted(set(int(i) for i in dead))
    if any(not 0 <= i < scene.layout.count for i in dead) or len(dead) >= scene.layout.count:
        raise ConfigError("dead", None, f"dead beacons {dead} must be some, not all, of 0..{scene.layout.count - 1}")
    partial = missing > 0 or (dead and scene.profile.kind == "log_distance")
    if partial and not estimator.accepts_partial:
        raise ConfigError("estimator", None, f"the {estimator.name} estimator cannot take partial readings "
                                             "(a net trained on full readings only: retrain it)")
    alive = np.setdiff1d(np.arange(scene.layout.count), dead)
    source = scene if not dead else scene_without(scene, dead)
    loss_rng = np.random.default_rng([seed, 17])
    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise ConfigError("samples", None, f"expected a positive integer, got {samples!r}")
    samples = int(samples)
    thresholds = tuple(float(t) for t in thresholds)
    if not thresholds or not all(np.isfinite(t) and t > 0 for t in thresholds):
        raise ConfigError("thresholds", None, f"expected positive numbers, got {list(thresholds)}")
    if np.ndim(locations) == 0:
        points = test_locations(scene, int(locations), seed)
    else:
        points = np.asarray(locations, dtype=np.float64).reshape(-1, 2)
        if not len(points):
            raise ConfigError("locations", None, "no test locations")
    generator = torch.Generator().manual_seed(int(seed))
    chunk = max(1, CHUNK_ESTIMATES // samples)
    if estimator.input_length != scene.rss_length:
        raise ConfigError("estimator", None, f"built for RSS vectors of {estimator.input_length} entries, the scene "
                                             f"gives {scene.rss_length}")
    errors, inside, seconds, done, squared = [], [], 0.0, 0, 0.0
    chi2 = chi2_2_ppf(0.95)
    for start in range(0, len(points), chunk):
        if progress.cancelled():
            break
        block = points[start:start + chunk]
        features = source.features(block)
        rows = torch.arange(len(block)).repeat_interleave(samples)  # location-major: S readings per location
        rss, mask = delivered(scene, source.model.sample(features.select(rows), source.beacons, generator).numpy(),
                              alive, missing, loss_rng)
        t0 = time.perf_counter()
        result = estimator.estimate(rss, mask)
        seconds += time.perf_counter() - t0
        truth = np.repeat(block, samples, axis=0)
        err = np.linalg.norm(result.position - truth, axis=1)
        errors.append(err.reshape(len(block), samples))
        inside.append((mahalanobis_squared(result.position, result.covariance, truth) <= chi2)
                      .reshape(len(block), samples))
        done += len(block)
        squared += float(np.sum(err ** 2))
        progress(done / len(points), f"{done}/{len(points)} locations", rmse=np.sqrt(squared / (done * samples)))
    errs = np.concatenate(errors) if errors else np.zeros((0, samples))
    ins = np.concatenate(inside) if inside else np.zeros((0, samples), dtype=bool)
    return Evaluation(method=estimator.name, locations=points[:done], errors=errs, inside95=ins,
                      beacons=int(scene.layout.count), estimate_seconds=seconds, thresholds=thresholds,
                      complete=done == len(points), requested_locations=len(points))


def delivered(scene: Scene, rss: np.ndarray, alive: np.ndarray, missing: float, rng: np.random.Generator
              ) -> tuple[np.ndarray, np.ndarray | None]:
    """
    Read of the live beacons ``alive`` as the estimator of ``scene`` gets them: (rss (B, K), mask or None).

    Log-distance entries are beacons: the dead ones' entries are absent. Interference entries are channels, all
    measured. Then each entry is lost with probability ``missing`` (at least one stays: the one drawn last).
    """
    k = scene.rss_length
    if scene.profile.kind == "log_distance" and len(alive) < k:
        full = np.full((len(rss), k), np.nan)
        full[:, alive] = rss
        mask = np.zeros((len(rss), k), dtype=bool)
        mask[:, alive] = True
        rss = full
    else:
        mask = np.ones((len(rss), k), dtype=bool)
    if missing > 0:
        draw = rng.random(rss.shape)
        keep = draw >= missing
        draw = np.where(mask, draw, -1.0)
        keep[np.arange(len(rss)), draw.argmax(1)] = True
        mask &= keep
    return rss, (None if mask.all() else mask)


@dataclass(frozen=True)
class FailureEvaluation:
    """Accuracy with K dead beacons, over every set of K (or a seeded sample of the sets)."""

    dead: int  # K
    sets: list[tuple[str, ...]]  # the beacon ids of each set
    evaluations: list[Evaluation]
    exhaustive: bool  # every set of K was run
    told: bool = False  # each set scored by a localizer rebuilt on the layout without its dead beacons

    @property
    def rmses(self) -> np.ndarray:
        return np.array([e.rmse for e in self.evaluations])

    @property
    def mean_rmse(self) -> float:
        return float(np.mean(self.rmses)) if self.evaluations else float("nan")

    @property
    def worst_rmse(self) -> float:
        return float(np.max(self.rmses)) if self.evaluations else float("nan")

    @property
    def worst_set(self) -> tuple[str, ...]:
        return self.sets[int(np.argmax(self.rmses))] if self.evaluations else ()

    def to_dict(self) -> dict:
        return {"dead": self.dead, "sets": len(self.sets), "exhaustive": self.exhaustive, "told": self.told,
                "mean_rmse": self.mean_rmse, "worst_rmse": self.worst_rmse, "worst_set": list(self.worst_set),
                "per_set": [{"dead": list(ids), "rmse": e.rmse, "worst_rmse": e.worst_rmse}
                            for ids, e in zip(self.sets, self.evaluations)]}


def failure_sets(count: int, k: int, max_sets: int, seed: int) -> tuple[list[tuple[int, ...]], bool]:
    """
    Return the sets of k failed beacons to evaluate: (sets, exhaustive).

    The sets are every k-subset of ``count`` beacons when there are at most ``max_sets``, else ``max_sets`` distinct
    ones drawn with a seeded generator.
    """
    if not 1 <= k < count:
        raise ConfigError("--dead", None, f"must be between 1 and {count - 1} for {count} beacons, got {k}")
    total = math.comb(count, k)
    if total <= max_sets:
        return list(itertools.combinations(range(count), k)), True
    rng = np.random.default_rng([seed, 23])
    seen: set[tuple[int, ...]] = set()
    while len(seen) < max_sets:
        seen.add(tuple(sorted(rng.choice(count, size=k, replace=False).tolist())))
    return sorted(seen), False


def scene_without(scene: Scene, dead: Sequence[int]) -> Scene:
    """Return ``scene`` with the beacons ``dead`` (layout indices) taken out of its layout."""
    alive = np.setdiff1d(np.arange(scene.layout.count), np.asarray(dead, dtype=np.int64))
    return Scene(scene.plan, scene.profile, scene.layout.subset(alive))


def evaluate_failures(scene: Scene, estimator: Estimator | None, k: int,
                      locations: int | np.ndarray = DEFAULT_LOCATIONS, samples: int = DEFAULT_SAMPLES, seed: int = 0,
                      thresholds: Sequence[float] = DEFAULT_THRESHOLDS, *, max_sets: int = 64, missing: float = 0.0,
                      progress: Progress | None = None,
                      rebuild: Callable[[Scene], Estimator] | None = None) -> FailureEvaluation:
    """
    :func:`evaluate` with each set of ``k`` dead beacons (:func:`failure_sets`), the same locations for all.

    ``estimator`` is not told which beacons died: it reads their silence (on an interference profile, a channel sum
    without them). With ``rebuild``, each set is scored instead by ``rebuild(scene without them)``, the localizer
    told of the failure, as ``localizer_node`` is when a layout without the dead beacons is published; the readings
    are the same draws (with ``missing``, the lost entries are drawn over the survivors' entries), and ``estimator``
    may be None.
    """
    if estimator is None and rebuild is None:
        raise ValueError("evaluate_failures needs an estimator or a rebuild")
    progress = progress or NullProgress()
    sets, exhaustive = failure_sets(scene.layout.count, int(k), int(max_sets), seed)
    points = test_locations(scene, int(locations), seed) if np.ndim(locations) == 0 else locations
    ids = scene.layout.beacon_ids
    results = []
    for i, dead in enumerate(sets):
        if progress.cancelled():
            break
        if rebuild is None:
            result = evaluate(scene, estimator, points, samples, seed, thresholds, missing=missing, dead=dead)
        else:
            survivors = scene_without(scene, dead)
            result = evaluate(survivors, rebuild(survivors), points, samples, seed, thresholds, missing=missing)
        results.append(result)
        progress((i + 1) / len(sets), f"{i + 1}/{len(sets)} sets of {k} dead", rmse=result.rmse)
    return FailureEvaluation(int(k), [tuple(ids[j] for j in d) for d in sets[:len(results)]], results, exhaustive,
                             told=rebuild is not None)


@dataclass(frozen=True)
class DetectionEvaluation:
    """How a :class:`~beacon_localizer.failure_detection.FailureDetector` does on streams of readings."""

    readings: int  # per stream
    sets: list[tuple[int, ...]]  # the dead beacons (layout indices) of each stream
    delays: list[int | None]  # per stream: readings until the verdict was first the whole set (None: never)
    final: list[tuple[int, ...]]  # per stream: the verdict after the whole stream
    wrong: list[int]  # per stream: readings during which a beacon outside the set was reported dead
    intact_readings: int
    false_alarms: int  # readings of the intact stream during which some beacon was reported dead

    @property
    def detected(self) -> float:
        """Share of the streams whose verdict is their dead set at the end."""
        return float(np.mean([f == d for d, f in zip(self.sets, self.final)])) if self.final else float("nan")

    def to_dict(self) -> dict:
        found = [d for d in self.delays if d is not None]
        return {"readings": self.readings, "dead": len(self.sets[0]) if self.sets else 0, "failures": len(self.sets),
                "detected": self.detected,
                "delay_median": float(np.median(found)) if found else None,
                "delay_max": max(found) if found else None, "never": sum(d is None for d in self.delays),
                "wrong_readings": int(sum(self.wrong)), "intact_readings": self.intact_readings,
                "false_alarms": self.false_alarms}


def evaluate_detection(scene: Scene, readings: int = 200, seed: int = 0, *, dead: int = 1, max_sets: int = 64,
                       intact_readings: int | None = None, config=None) -> DetectionEvaluation:
    """
    Run a failure detector over a stream of ``readings`` readings at random places for each set of ``dead`` beacons.

    The sets are those of :func:`failure_sets` (every single failure for ``dead`` = 1 up to ``max_sets`` beacons).
    Each stream is read one reading at a time from the layout without that set, from a fresh detector; then one
    stream of ``intact_readings`` (default: as many as all the failure streams together) from the intact layout
    counts the false alarms.
    """
    from .failure_detection import DetectorConfig, FailureDetector

    detector = FailureDetector(scene, config or DetectorConfig())
    generator = torch.Generator().manual_seed(int(seed))
    sets, _ = failure_sets(scene.layout.count, int(dead), int(max_sets), seed)
    delays, final, wrong = [], [], []
    for n, failed in enumerate(sets):
        rss = scene_without(scene, failed).sample_rss(test_locations(scene, readings, seed + 1 + n), generator)
        detector.reset()
        first, other = None, 0
        for i in range(len(rss)):
            verdict = detector.update(rss[i:i + 1])
            if verdict == failed and first is None:
                first = i + 1
            other += not set(verdict) <= set(failed)
        delays.append(first)
        final.append(detector.dead)
        wrong.append(other)
    total = readings * len(sets) if intact_readings is None else int(intact_readings)
    detector.reset()
    alarms = 0
    rss = scene.sample_rss(test_locations(scene, total, seed), generator) if total else ()
    for i in range(len(rss)):
        alarms += detector.update(rss[i:i + 1]) != ()
    return DetectionEvaluation(int(readings), sets, delays, final, wrong, total, alarms)
