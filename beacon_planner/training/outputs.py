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
Finishing a run: held-out readings, the calibrated model and the artifacts next to the layout.

The held-out readings come from :func:`heldout_set` and are scored with :func:`rmse`; the calibrated model comes from
:func:`finish_model` (covariance table, its factors for partial readings, held-out RMSE, sensor model); the artifacts
next to the layout are the training record in the model's metadata (:func:`training_record`), training.csv
(:func:`write_history_csv`) and training.png (:func:`plot_training`).
"""
from __future__ import annotations

import csv
import io
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from beacon_localizer.base import Estimate
from beacon_localizer.covariance_table import fit_covariance_table
from beacon_localizer.grids import default_step
from beacon_localizer.netfile import TrainedModel, scene_fingerprint
from beacon_localizer.networks import Localizer, predict
from beacon_localizer.sensor_model import fit_sensor_model
from beacon_sim.fileio import atomic_write_bytes, atomic_write_text, plain_data
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout
from beacon_sim.machine import machine_facts
from beacon_sim.scene import Scene

from .config import TrainConfig
from .trainer import Trainer, TrainingRow

PRESENCE_FRACTIONS = (0.25, 0.5, 0.75)  # shares of entries present at which a masked net's covariance is calibrated
SENSOR_STEP = 2.0  # cells of the net's sensor model, in estimator grid steps (office: 0.6 m)


def heldout_set(scene: Scene, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Draw ``count`` fresh locations and one RSS sample each.

    They are drawn from ``seed`` through the scene's own float64 model (the path live data takes). Returns
    (points (count, 2), rss (count, K)).
    """
    points = scene.plan.sample_free(count, np.random.default_rng([seed, 7]))
    gen = torch.Generator()
    gen.manual_seed(seed + 7)
    return points, scene.sample_rss(points, gen)


def rmse(truth: np.ndarray, predicted: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(truth) - np.asarray(predicted)) ** 2, axis=1))))


def presence_masks(rows: int, entries: int, present: int, seed: int) -> np.ndarray:
    """(rows, entries) masks with exactly ``present`` entries each, seeded."""
    rng = np.random.default_rng(seed)
    return np.argsort(rng.random((rows, entries)), axis=1) < present


def finish_model(network: Localizer, scene: Scene, config: TrainConfig, training: dict) -> TrainedModel:
    """
    Calibrate the covariance table and measure the held-out RMSE for the final layout (``scene.layout``).

    A masked network's table also gets its factors for partial readings (:class:`CovarianceTable`), fitted on the
    same calibration readings with a share of PRESENCE_FRACTIONS of their entries present.
    """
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


def training_record(config: TrainConfig, trainer: Trainer) -> dict:
    return plain_data({"profile": asdict(config.profile), "budget": asdict(config.budget),
                       "temperature": asdict(config.temperature), "reg": asdict(config.reg),
                       "hard_fraction": config.hard_fraction, "search_fraction": trainer.search_fraction,
                       "configured_search_fraction": config.search_fraction,
                       "search": trainer.search_summary,
                       "seed": config.seed, "pool_size": config.pool,
                       "autocast": str(trainer.autocast), "precision": precision_name(trainer.autocast),
                       "machine": machine_facts(config.device),
                       "iterations": trainer.iteration, "seconds": round(trainer.seconds, 3),
                       "complete": trainer.fraction >= 1.0})


def precision_name(autocast) -> str:
    """``bfloat16`` (autocast) or ``float32``: the arithmetic the training steps ran in."""
    return "bfloat16" if autocast is not None else "float32"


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
    from matplotlib.collections import LineCollection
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
    # One collection, not an artist per wall: a 45 m zone's 99 walls took 0.2-0.7 s to lay out and draw one by one.
    ax_map.add_collection(LineCollection(np.asarray(plan.segments, float).reshape(-1, 2, 2), colors="black",
                                         linewidths=0.8))
    if layout is not None and layout.count:
        sc = ax_map.scatter(layout.positions[:, 0], layout.positions[:, 1], c=layout.channel, cmap="tab10",
                            vmin=0, vmax=max(9, layout.channels - 1), s=30, zorder=3)
        fig.colorbar(sc, ax=ax_map, label="channel")
    final = history[-1] if history else None
    ax_map.set_title(f"{layout.count if layout else 0} beacons, RMSE {final.heldout_rmse:.4f}" if final else "layout")
    ax_map.set_aspect("equal")
    ax_map.set_xlim(0, plan.width)
    ax_map.set_ylim(0, plan.height)
    # Fixed margins: tight_layout draws the figure once more only to measure it (half of a plot's 0.5 s).
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.12, top=0.93, wspace=0.22)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    atomic_write_bytes(path, buffer.getvalue())
