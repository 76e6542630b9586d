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
The ``nu-sbl`` planner.

:func:`optimise` anneals a layout from its start (:func:`start_state`, the ``--topology``) and random restarts
(:func:`random_state`) on the objective of :func:`build_objective`, refines and polishes each restart's best, and
:func:`plan_nusbl`, registered as ``nu-sbl``, runs it for the layout and then for each ZOOM zone's power vector and
writes the layout with its metadata.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from beacon_localizer.grids import Box
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout
from beacon_sim.propagation import LogDistanceModel
from beacon_sim.scene import find_layout

from ..annealing import AnnealResult, anneal
from ..base import PlanRequest, PlanResult, Progress, register
from ..handcrafted import regular_grid
from ..nbp_text import floorplan_hash
from .config import NusblConfig, NusblOptions, config_from_request
from .moves import BeaconState, MoveSet
from .objectives import FaceAreaObjective, MeanErrorObjective, NusblProblem
from .polish import polish
from .ranks import torch_threads


def start_state(request: PlanRequest, config: NusblConfig) -> BeaconState:
    """
    Return the search's first state, built from the ``--topology``.

    The state is the ``--topology`` (a regular grid, or a layout file's beacons) at equal power (the profile's
    default power folded into the bounds), or at the layout file's powers for power/joint optimisation.
    """
    plan, model = request.plan, request.profile.model
    low, high = config.power_bounds
    equal = float(np.clip(model.tx_power_db, low, high))
    if config.topology == "grid":
        if request.beacons is None:
            raise ConfigError("--beacons", None, "nu-sbl needs a beacon count (or --topology LAYOUT.yaml)")
        n = int(request.beacons)
        if n < 2:
            raise ConfigError("--beacons", None, f"sequence-based localization needs at least 2 beacons, got {n}")
        # Cells up to 2:1 so that N = 8 gives the 2 x 4 lattice rather than 3 x 3 less one.
        return BeaconState(regular_grid(plan, n, max_cell_aspect=2.0), np.full(n, equal))
    layout = find_layout(config.topology, source="--topology")
    layout = layout.validate(plan)
    n = layout.count
    if request.beacons is not None and request.beacons != n:
        raise ConfigError("--beacons", None, f"--topology {config.topology} has {n} beacons, not {request.beacons}")
    if n < 2:
        raise ConfigError("--topology", None, f"sequence-based localization needs at least 2 beacons, got {n}")
    power = np.clip(np.asarray(layout.tx_power_db, float), low, high)
    return BeaconState(np.asarray(layout.positions, float), power if config.optimize != "position"
                       else np.full(n, equal))


def random_state(plan: FloorPlan, start: BeaconState, optimize: str, bounds: tuple[float, float],
                 rng: np.random.Generator) -> BeaconState:
    """
    Return a restart's start.

    What is optimised is drawn uniformly (free space / power bounds), the rest is as in ``start``.
    """
    n = start.count
    positions = start.positions if optimize == "power" else plan.sample_free(n, rng)
    power = start.power_db if optimize == "position" else rng.uniform(*bounds, size=n)
    return BeaconState(positions, power)


def build_objective(plan: FloorPlan, model: LogDistanceModel, config: NusblConfig, box: Box | None = None):
    if config.objective == "mean-error":
        # The Monte Carlo matcher needs the whole face map per evaluation: a grid twice as coarse keeps it affordable.
        return MeanErrorObjective(plan, model, 2 * config.grid_resolution(plan), box, points=config.error_points,
                                  draws=config.error_draws, seed=config.seed)
    return FaceAreaObjective(plan, model, config.grid_resolution(plan), box, smoothing=config.smoothing)


def optimise(plan: FloorPlan, model: LogDistanceModel, start: BeaconState, config: NusblConfig, *,
             optimize: str | None = None, box: Box | None = None, objective=None, rng: np.random.Generator,
             report=None, polish_report=None) -> AnnealResult:
    """
    Anneal from ``start`` (restart 0) and random restarts; powers only, positions only or both.

    Each restart runs the whole pipeline and the best final layout wins (by its last stage's score, so every
    restart is judged on the same grid): the anneal; with ``refine_iterations`` (max-area) an anneal of its best
    layout on a grid twice as fine, with small moves (:meth:`NusblConfig.refine_schedule`: the coarse grid's
    Max-Area of a layout tuned to it understates the continuum's, the finer grid's much less so); with
    ``polish_steps`` (max-area) the minimax polish (:func:`polish`, on :meth:`NusblConfig.polish_config`'s grid;
    ``polish_report(restart, step, max_area) -> True`` stops it). The polish's optimum depends on the basin more
    than on the annealed score (N = 16 joint, five seeds: 1.85-2.27 m^2 polished from 2.2-2.6 annealed), hence per
    restart.
    The result's state is the winning layout, its score and cost its final score; ``evaluations`` counts each
    polish step once and ``restart_costs`` holds each stage's best score, restart by restart.
    """
    optimize = optimize or config.optimize
    low, high = config.power_bounds
    moves = MoveSet(plan, optimize, (low, high), position_step=0.25 * max(plan.width, plan.height),
                    power_step=max(0.5 * (high - low), 1e-9), eta=model.eta)
    objective = objective or build_objective(plan, model, config, box)
    problem = NusblProblem(objective, moves, target=config.target_moves)
    max_area = isinstance(objective, FaceAreaObjective)
    schedule = replace(config.schedule(), restarts=1)
    finer = FaceAreaObjective(plan, model, objective.resolution / 2, objective.box, smoothing=objective.smoothing) \
        if config.refine_iterations and max_area else None
    best: AnnealResult | None = None
    totals = AnnealResult(start, math.nan, math.nan)  # counts over every stage of every restart

    def absorb(stage: AnnealResult) -> AnnealResult:
        totals.evaluations += stage.evaluations
        totals.restart_costs += stage.restart_costs
        totals.temperatures += stage.temperatures
        return stage

    with torch_threads(1):
        for r in range(config.restarts):
            first = start if r == 0 else random_state(plan, start, optimize, (low, high), rng)
            forward = None if report is None else (lambda _r, k, b, c, r=r: report(r, k, b, c))
            result = absorb(anneal(problem, lambda _r, g: first, schedule, rng, forward))
            if r == 0:
                totals.start_cost, totals.start_score = result.start_cost, result.start_score
            if finer is not None and not result.cancelled:
                result = absorb(anneal(NusblProblem(finer, moves, target=config.target_moves),
                                       lambda _r, g, s=result.state: s, config.refine_schedule(), rng))
            if config.polish_steps and max_area and not result.cancelled:
                forward_polish = None if polish_report is None else (lambda k, a, r=r: polish_report(r, k, a))
                polished = polish(plan, model, result.state, optimize, (low, high), config.polish_config(plan),
                                  objective.box, forward_polish)
                result.state, result.score, result.cost = polished.state, polished.max_area, polished.max_area
                result.cancelled = polished.cancelled
                totals.evaluations += polished.steps
                totals.restart_costs.append(polished.max_area)
            if best is None or (result.score, result.cost) < (best.score, best.cost):
                best = result
            if result.cancelled:
                best.cancelled = True
                break
    best.start_cost, best.start_score = totals.start_cost, totals.start_score
    best.evaluations, best.restart_costs, best.temperatures = totals.evaluations, totals.restart_costs, \
        totals.temperatures
    return best


def _round(x: float) -> float:
    return float(round(float(x), 4))


@register("nu-sbl", "NU-SBL (Deora & Krishnamachari): anneal beacon positions and/or transmit powers to shrink the "
                    "largest SBL face; ZOOM power vectors per zone (log_distance profiles)",
          NusblOptions, default_propagation="sbl_paper")
def plan_nusbl(request: PlanRequest, progress: Progress) -> PlanResult:
    config = config_from_request(request)
    plan, model = request.plan, request.profile.model
    start = start_state(request, config)
    seeds = np.random.SeedSequence(config.seed).spawn(1 + len(config.zones))
    runs = 1 + len(config.zones)

    # Progress: each run (the layout, then each zone) an equal share, split equally over its restarts; within a
    # restart the annealing takes the first 90 % and the polish (if any) the rest.
    anneal_share = 0.9 if config.objective == "max-area" and config.polish_steps else 1.0

    def fraction(run: int, restart: int, part: float) -> float:
        return (run + (restart + part) / config.restarts) / runs

    def reporter(run: int, label: str):
        def report(restart: int, k: int, best: float, current: float) -> bool:
            progress(fraction(run, restart, anneal_share * k / config.iterations), label, restart=restart + 1,
                     best=round(best, 3), current=round(current, 3))
            return progress.cancelled()
        return report

    def polish_reporter(run: int, label: str):
        def report(restart: int, step: int, max_area: float) -> bool:
            progress(fraction(run, restart, anneal_share + (1 - anneal_share) * step / config.polish_steps),
                     f"{label}: polish", restart=restart + 1, step=f"{step}/{config.polish_steps}",
                     max_area=round(max_area, 3))
            return progress.cancelled()
        return report

    progress(0.0, "annealing")
    result = optimise(plan, model, start, config, rng=np.random.default_rng(seeds[0]),
                      report=reporter(0, config.objective), polish_report=polish_reporter(0, config.objective))
    best: BeaconState = result.state
    resolution = config.grid_resolution(plan)
    faces = FaceAreaObjective(plan, model, resolution).face_map(best)
    finer = FaceAreaObjective(plan, model, resolution / 2).face_map(best)
    metadata = {"objective": config.objective, "optimize": config.optimize, "topology": config.topology,
                "max_area": _round(faces.max_area), "face_count": faces.face_count,
                "mean_area": _round(faces.mean_area),
                "start_max_area": _round(FaceAreaObjective(plan, model, resolution).face_map(start).max_area),
                "resolution": _round(faces.grid.cell[0]),
                # the same layout on a grid twice as fine: how far the grid's Max-Area is from the continuum's
                "max_area_check": _round(finer.max_area), "check_resolution": _round(finer.grid.cell[0]),
                "power_bounds_db": list(config.power_bounds), "iterations": config.iterations,
                "restarts": config.restarts, "evaluations": result.evaluations}
    if config.objective == "max-area" and config.polish_steps:
        # the polish judged the layout on its own, finer grid: its Max-Area there
        metadata.update(polish_max_area=_round(result.score),
                        polish_resolution=_round(config.polish_config(plan).resolution),
                        polish_steps=config.polish_steps)
    if config.objective == "mean-error":
        metadata.update(mean_error=_round(result.score), start_mean_error=_round(result.start_score))
    zones = []
    for z, zone in enumerate(config.zones):
        if progress.cancelled():
            break
        zone_config = replace(config, objective="max-area")
        objective = FaceAreaObjective(plan, model, config.grid_resolution(plan), zone.box,
                                      smoothing=config.smoothing)
        zres = optimise(plan, model, best, zone_config, optimize="power", objective=objective,
                        rng=np.random.default_rng(seeds[1 + z]), report=reporter(1 + z, f"zone {zone.name}"),
                        polish_report=polish_reporter(1 + z, f"zone {zone.name}"))
        (x0, y0), (x1, y1) = plan.to_map(zone.box[:2]), plan.to_map(zone.box[2:])
        zones.append({"name": zone.name, "box": [float(v) for v in (x0, y0, x1, y1)],  # map frame, as given
                      "tx_power_db": [_round(p) for p in zres.state.power_db],
                      "max_area": _round(objective.face_map(zres.state).max_area),
                      "start_max_area": _round(objective.face_map(best).max_area)})
        result.cancelled |= zres.cancelled
    if zones:
        metadata["zones"] = zones
    metadata["cancelled"] = result.cancelled
    n = best.count
    layout = Layout(positions=best.positions.copy(), channel=np.arange(n), tx_power_db=best.power_db.copy(),
                    channels=n, floorplan=request.floorplan_ref, propagation=request.propagation_ref,
                    floorplan_hash=floorplan_hash(plan), metadata=metadata, origin=plan.origin)
    progress(1.0, "done", max_area=metadata["max_area"], faces=faces.face_count)
    summary = {k: metadata[k] for k in ("max_area", "max_area_check", "polish_max_area", "start_max_area",
                                        "face_count", "mean_area", "evaluations") if k in metadata}
    if zones:
        summary["zone_max_area"] = [z["max_area"] for z in zones]
    if config.objective == "mean-error":
        summary["mean_error"] = metadata["mean_error"]
    return PlanResult(layout, summary=summary)
