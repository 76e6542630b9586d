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
The ``apec`` planner: router layout + fingerprint survey plan (Jin, Jia & Spanos).

The math is in :mod:`beacon_planner.apec_model`; this module is the glue: options, output files, the survey-plan
format.

``beacon plan --method apec --propagation log_distance --routers 3 --fingerprints 15`` writes into the output folder:

* ``layout.yaml`` -- the K routers (channel = router index, ``tx_power_db`` = the profile's default).
* ``survey.yaml`` -- the fingerprint survey plan (format below).
* ``survey.png`` -- the floor plan with the routers, the survey spots and a circle per region sized by its count.

Survey-plan format (``format: beacon_localization/survey_plan``), read by
:func:`beacon_localizer.survey_plan.load_survey_plan` and used by the ``knn`` localizer as its survey database (take
fingerprints at ``points``, label them with the region)::

    format: beacon_localization/survey_plan
    floorplan: apec_toy              # as in layout.yaml: shipped name or path
    floorplan_hash: 3f2a...          # optional, first characters of FloorPlan.content_hash
    propagation: log_distance
    layout: layout.yaml              # the router layout the survey was planned for (relative to this file)
    fingerprints: 15                 # N_tot = sum of the counts
    expected_loss: 0.47              # eq. 11 for this plan (optional)
    regions:                         # every region, in floor-plan order
      - name: A
        count: 3                     # fingerprints to take in this region (>= 1)
        priority: HIGH               # optional, copied from the floor plan
        frequency: SOME              # optional
        neighbors: [B, D]            # optional, R(i) used by the planner
        confusion: 0.12              # optional, sum_{j in R(i)} P_i(h(x) = j) under the model
        points: [[1.4, 1.1], [4.1, 1.2], [2.7, 3.4]]   # exactly `count` survey spots [x, y] in the region

The points are grouped by region in the listed order, so ``np.repeat(regions, counts)`` labels them.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from beacon_sim.fileio import atomic_write_bytes, atomic_write_text, dump_yaml
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout

from beacon_localizer.survey_plan import SURVEY_FORMAT

from .apec_model import ApecConfig, ApecProblem, ApecSolution, build_problem, pair_probabilities, solve, survey_points
from .base import PlanRequest, PlanResult, Progress, register
from .options import option, options_from


def survey_plan_dict(problem: ApecProblem, solution: ApecSolution, points: list[np.ndarray], *, floorplan: str,
                     propagation: str, layout: str = "layout.yaml") -> dict:
    confusion = pair_probabilities(problem, solution.routers, solution.counts).sum(1)
    regions = []
    for i, region in enumerate(problem.plan.regions):
        regions.append({"name": region.name, "count": int(solution.counts[i]), "priority": region.priority,
                        "frequency": region.frequency,
                        "neighbors": [problem.region_names[j] for j in problem.neighbors[i]],
                        "confusion": round(float(confusion[i]), 6),
                        "points": np.round(problem.plan.to_map(points[i]), 4).tolist()})  # map frame
    return {"format": SURVEY_FORMAT, "floorplan": floorplan, "floorplan_hash": problem.plan.content_hash[:16],
            "propagation": propagation, "layout": layout, "fingerprints": int(solution.counts.sum()),
            "expected_loss": round(solution.loss, 6), "regions": regions}


def render_survey_png(plan: FloorPlan, routers: np.ndarray, counts: np.ndarray, points: list[np.ndarray], *,
                      title: str = "") -> bytes:
    """Render the survey plan as a PNG: walls, regions (shaded by priority), routers, survey spots, count circles."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.figure import Figure

    aspect = plan.height / plan.width
    fig = Figure(figsize=(8, max(3.0, 8 * aspect) + 0.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    shade = {"HIGH": "#f4b6b6", "MED": "#f7e3a1", "LOW": "#cfe6c8"}
    # Collections, not an artist per region and wall: 648 regions of a 240 x 120 m office took 13 s one by one.
    fills = [shade[r.priority] for r in plan.regions]
    ax.add_collection(PolyCollection([r.polygon for r in plan.regions], facecolors=fills, alpha=0.6, lw=0))
    if plan.obstacles:
        ax.add_collection(PolyCollection([o.polygon for o in plan.obstacles], facecolors="0.6", lw=0))
    ax.add_collection(LineCollection(np.asarray(plan.walls, float).reshape(-1, 2, 2), colors="k", lw=1.5))
    scale = 600.0 / max(int(counts.max()), 1)
    centres = np.array([[c.x, c.y] for c in (r.shape.representative_point() for r in plan.regions)]).reshape(-1, 2)
    ax.scatter(centres[:, 0], centres[:, 1], s=scale * np.asarray(counts), facecolors="none", edgecolors="tab:blue",
               lw=1.5)
    for region, count, (x, y) in zip(plan.regions, counts, centres):
        ax.annotate(f"{region.name}\n{int(count)}", (x, y), ha="center", va="center", fontsize=8)
    spots = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in points]) if points else np.zeros((0, 2))
    ax.scatter(spots[:, 0], spots[:, 1], s=8, color="tab:blue")
    ax.scatter(plan.candidates[:, 0], plan.candidates[:, 1], s=6, color="0.7", marker=".")
    ax.scatter(routers[:, 0], routers[:, 1], s=90, color="tab:red", marker="^", zorder=5, label="router")
    for k, (x, y) in enumerate(routers):
        ax.annotate(f"r{k}", (x, y), xytext=(4, 4), textcoords="offset points", color="tab:red", fontsize=8)
    ax.set_xlim(0, plan.width)
    ax.set_ylim(0, plan.height)
    ax.set_aspect("equal")
    ax.set_title(title or f"APEC survey plan: {plan.name}", fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return buf.getvalue()


# ---- the planner ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ApecOptions:
    """The APEC options users give; defaults are :class:`ApecConfig`'s (which also checks the ranges)."""

    routers: int | None = option(None, f"routers to place (default: --beacons, else {ApecConfig.routers})",
                                 metavar="K")
    fingerprints: int | None = option(None, "survey fingerprints in total, >= one per region (default: 4 per region)",
                                      metavar="N_TOT")
    exhaustive: bool = option(False, "APEC Exhaustive: every router set x every allocation (small problems only)")
    rho: float = option(ApecConfig.rho, "neighbourhood GP correlation in [0, 1)")
    batch: int = option(ApecConfig.batch, "greedy: fingerprints added per step", metavar="b")
    candidates: int = option(ApecConfig.candidates, "greedy: random candidates per step", metavar="B")
    decouple: int | None = option(None, "optimise fingerprints only for the TOP router sets ranked with a uniform "
                                  "allocation; 0 = all (default 10 for greedy, 0 with --exhaustive)", metavar="TOP")
    max_router_sets: int = option(ApecConfig.max_router_sets, "sample this many router sets when C(M, K) is larger",
                                  metavar="S")


def config_from_request(request: PlanRequest) -> ApecConfig:
    """Apecconfig from ``request.options`` (parsed flags or node parameters; missing/None = default)."""
    opts = options_from(ApecOptions, request.options)
    routers = opts.routers if opts.routers is not None else request.beacons or ApecConfig.routers
    return ApecConfig(routers=routers, fingerprints=opts.fingerprints,
                      rho=opts.rho, batch=opts.batch, candidates=opts.candidates, decouple=opts.decouple,
                      exhaustive=opts.exhaustive, max_router_sets=opts.max_router_sets, seed=int(request.seed))


@register("apec", "APEC: routers + fingerprint survey plan minimising neighbour confusion (log_distance profiles)",
          ApecOptions, default_propagation="log_distance")
def plan_apec(request: PlanRequest, progress: Progress) -> PlanResult:
    config = config_from_request(request)
    problem = build_problem(request.plan, request.profile, rho=config.rho, region_samples=config.region_samples)
    solution = solve(problem, config, progress)
    rng = np.random.default_rng([config.seed, 1])
    points = [survey_points(problem.region_shapes[i], int(c), rng) for i, c in enumerate(solution.counts)]
    k = config.routers
    layout = Layout(positions=problem.sites[solution.routers], channel=np.arange(k),
                    tx_power_db=np.full(k, float(problem.model.tx_power_db)), channels=k,
                    floorplan=request.floorplan_ref, propagation=request.propagation_ref,
                    floorplan_hash=request.plan.content_hash[:16], origin=request.plan.origin,
                    metadata={"expected_loss": round(solution.loss, 6), "search": solution.method,
                              "router_sites": solution.routers.tolist(), "fingerprints": solution.counts.tolist(),
                              "survey": "survey.yaml", "cancelled": solution.cancelled})
    out = Path(request.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    survey = survey_plan_dict(problem, solution, points, floorplan=request.floorplan_ref,
                              propagation=request.propagation_ref)
    atomic_write_text(out / "survey.yaml", dump_yaml(survey))
    title = (f"APEC {solution.method}: {k} routers, {int(solution.counts.sum())} fingerprints, "
             f"expected loss {solution.loss:.4f}")
    atomic_write_bytes(out / "survey.png", render_survey_png(request.plan, layout.positions, solution.counts, points,
                                                             title=title))
    summary = {"expected_loss": solution.loss, "routers": k, "fingerprints": int(solution.counts.sum()),
               "search": solution.method, "router_sets": solution.router_sets,
               "router_sets_exhaustive": solution.exhaustive_router_sets,
               "optimised_sets": solution.optimised_sets, "evaluations": solution.evaluations,
               "seconds": round(solution.seconds, 3), "cancelled": solution.cancelled}
    return PlanResult(layout, {"survey": out / "survey.yaml", "survey_png": out / "survey.png"}, summary)
