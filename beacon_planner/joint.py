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
``joint``: Schaff et al.'s joint optimisation of beacon placement and a neural localizer.

The module also does localizer training for any fixed layout (``--train-net``).

The method (objective and schedules in :mod:`beacon_planner.training`): every candidate site holds a softmax over
"no beacon" and the C channels; the soft interference model turns training locations into RSS vectors, a network
regresses the location, and the squared error plus a beacon-count penalty is minimised over the network and the site
weights together. On a log-distance profile (plain or calibrated) every candidate site is a potential beacon and its
own RSS entry of a masked network: each training reading has the site present with its learnt probability (a
Bernoulli draw whose worth reaches the placement by the score function, :mod:`beacon_planner.training`); at the end
the network is restricted to the layout's sites, exactly. The temperature rises until the softmax is nearly
one-hot; for the last 10 % of the budget the layout is frozen to its argmax and only the network trains.

Artifacts in the output directory: ``layout.yaml`` (written by :func:`beacon_planner.base.run_planner`, its ``model``
field pointing at ``model.pt``), ``model.pt`` (see :mod:`beacon_localizer.netfile`), ``training.csv``, ``training.png``
and ``checkpoint.pt`` (what ``--resume`` continues from). Every file is written atomically.
"""
from __future__ import annotations

import math
import os
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from beacon_localizer.netfile import TrainedModel
from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import write_floorplan
from beacon_sim.layout import Layout, load_layout
from beacon_sim.machine import describe_machine, machine_facts
from beacon_sim.propagation import default_tx_power_db
from beacon_sim.scene import Scene

from .base import NullProgress, PlanRequest, PlanResult, Progress, register
from .layout_search import SearchConfig
from .nbp_text import floorplan_hash
from .options import option, options_from
from .zones import merge_zone_layouts, run_in_processes, zone_grid
from .training import (CHECKPOINT_SECONDS, PROFILES, Budget, RegSchedule, TrainConfig, Trainer, TrainingRow,
                       finish_model, plot_training, precision_name, training_record, write_history_csv)

DEFAULT_MINUTES = 15.0


@dataclass(frozen=True)
class JointOptions:
    """The joint planner's options (also ``--train-net``'s); None: the profile's default, as each help says."""

    reg: str = option("anneal", "beacon penalty lambda * (expected beacon count / candidate sites), as in the "
                      "authors' code: fixed:L, anneal[:L0] (from L0 = 0.2 by x0.25 per tenth of the budget, the "
                      "paper's schedule) or none", metavar="fixed:L|anneal[:L0]|none")
    minutes: float | None = option(None, f"wall-clock training budget (default {DEFAULT_MINUTES:g} unless "
                                   "--iterations is given); the one-off wall-crossing precompute of the training "
                                   "locations comes on top", metavar="M", minimum=0.0)
    iterations: int | None = option(None, "iteration budget (reproducible: same seed, same result)", metavar="N",
                                    minimum=1)
    train_net: bool = option(False, "train the neural localizer (model.pt) for the layout; implied by --method joint")
    profile: str = option("fast", "localizer/optimiser settings: fast (2-core CPU) or paper (Schaff et al.)",
                          metavar="{fast,paper}")  # checked against PROFILES when used: tests register more
    device: str = option("cpu", "torch device for training, e.g. cpu or cuda", metavar="DEV")
    precision: str = option("auto", "training arithmetic: bfloat16 autocast is ~3x faster where the hardware has it "
                            "(in float32 on a CPU the fast profile's network is 256 wide, not 512: ~4x the steps)",
                            choices=("auto", "float32", "bfloat16"))
    hard_fraction: float | None = option(None, "budget fraction at which the layout is frozen to its argmax "
                                         "(default 0.3, or 0.1 for an interference plan with --beacons trained in "
                                         "float32 on a CPU; profile paper: 0.9)", metavar="F", minimum=0.0,
                                         maximum=1.0)
    search: float | None = option(None, "budget fraction of the Bayes-scored layout search right after freezing, at "
                                  "most (where steps are slow it hands up to half to the final training; default "
                                  "0.4, or 0.8 with --hard-fraction's 0.1; profile paper: 0, the paper's recipe)",
                                  metavar="F", minimum=0.0, maximum=1.0)
    input_dropout: float | None = option(None, "share of training readings with random entries absent, so that the "
                                         "network localizes partial readings (missed scans, dead beacons) too "
                                         "(default 0.5; profile paper: 0, full readings only)", metavar="F",
                                         minimum=0.0, maximum=1.0)
    full_body_from: float = option(0.5, "share of the training on the final layout (after the search) after which "
                                   "the readings with every entry present train a body of the network of their own "
                                   "(its copy at that point), the partial ones the masked body (1: one body for "
                                   "every reading)", metavar="F", minimum=0.0, maximum=1.0)
    robust: int = option(0, "place for beacons that die: the layout search scores the mean of the intact RMSE and "
                         "the RMSE with K beacons dead (every single one for K = 1), and the network trains with K "
                         "beacons dead in a quarter of its readings after the layout is frozen (0: intact only)",
                         metavar="K", minimum=0, maximum=8)
    resume: bool = option(False, "continue from OUT/checkpoint.pt (same settings)")
    zones: float = option(0.0, "plan a large floor in zones of at most Z a side (floor units), each on its own part "
                          "of the floor with its share of the budget and --reg's lambda per 100 candidate sites, "
                          "merged into one layout without a net (no model.pt: localize it with bayes); 0: the whole "
                          "floor at once", metavar="Z", minimum=0.0)
    zone_overlap: float | None = option(None, "how far each zone sees beyond its own tile, floor units (default: a "
                                        "quarter of --zones)", metavar="D", minimum=0.0)
    zone_jobs: int = option(1, "zones planned at once, each in its own process with its share of the cores and of "
                            "the wall-clock budget (1: one after another)", metavar="J", minimum=1, maximum=64)
    checkpoint_seconds: float = option(CHECKPOINT_SECONDS, "write OUT/checkpoint.pt every S seconds of training and "
                                       "search, from the start: what a kill can lose", metavar="S", minimum=0.1,
                                       maximum=86400.0)


# The fast profile's budget split: (freeze the layout at, search share at most), where an interference plan's steps
# run in float32 on a CPU, and everywhere else. Measured on Map 1 (25 beacons of 625 sites, AVX2 emulation, 7.7
# minutes, 2 threads, seeds 0 / 1 / 2): freezing at 0.1 and searching up to 0.8 (0.4 after the step-rate rule) gave
# RMSE 0.0307 / 0.0330 / 0.0299 with 18-21 beacons, where (0.3, 0.4) gave 0.0350 / 0.0338 (seed 2: 0.0329 the
# session before). At that rate 0.1 of the budget is ~1,400 soft steps, after which the argmax holds 4-5 beacons:
# the search builds the layout by its add moves, better than two more minutes of the relaxation would. With fast
# bfloat16 (15 minutes) the relaxation makes 3x the steps and its argmax holds 20 beacons at 0.1; there the early
# freeze gave 0.0329 (seed 0) and 0.0280 (seed 1), where (0.3, 0.4) gave 0.0292-0.0362 and 0.0292-0.0331 over
# three runs each: no clear gain, so it keeps (0.3, 0.4). The search adds beacons only up to a cap (--beacons): without
# one the relaxation alone sets the count, and the early freeze left the office 4 beacons (3 minutes, seed 0: net
# RMSE 2.92 m), so an uncapped plan keeps (0.3, 0.4) too. Log-distance plans (gated entries, the office's figures,
# zones) were measured with (0.3, 0.4) only.
DEFAULT_SPLIT = (0.3, 0.4)
FLOAT32_CPU_SPLIT = (0.1, 0.8)


def default_split(kind: str, float32_cpu: bool, capped: bool) -> tuple[float, float]:
    """
    Return the fast profile's (hard_fraction, search) for a ``kind`` profile (see :data:`FLOAT32_CPU_SPLIT`).

    ``capped``: the plan has a beacon cap, up to which the search's add moves can build the layout.
    """
    return FLOAT32_CPU_SPLIT if kind == "interference" and float32_cpu and capped else DEFAULT_SPLIT


def config_from_options(options: dict, seed: int = 0, *, max_beacons: int | None = None,
                        kind: str = "interference") -> TrainConfig:
    """
    Build a :class:`TrainConfig` from ``request.options`` for a profile of ``kind``.

    The options are checked as :class:`JointOptions`; errors name the flag.
    """
    return train_config(options_from(JointOptions, options), seed, max_beacons=max_beacons, kind=kind)


def train_config(opts: JointOptions, seed: int = 0, *, max_beacons: int | None = None,
                 kind: str = "interference") -> TrainConfig:
    """
    Build a :class:`TrainConfig` from checked :class:`JointOptions` (the profile-dependent defaults filled in).

    ``kind`` (the propagation model's) and the steps' arithmetic pick the default budget split
    (:func:`default_split`).
    """
    if opts.profile not in PROFILES:
        raise ConfigError("--profile", None, f"must be one of {', '.join(sorted(PROFILES))}, got {opts.profile!r}")
    budget = Budget(iterations=opts.iterations,
                    minutes=opts.minutes if (opts.minutes or opts.iterations) else DEFAULT_MINUTES)
    try:
        dev = torch.device(opts.device)
    except (RuntimeError, ValueError):
        raise ConfigError("--device", None, f"not a torch device: {opts.device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device", None, f"{opts.device}: CUDA is not available on this machine")
    if max_beacons is not None and max_beacons < 1:
        raise ConfigError("--beacons", None, f"must be >= 1, got {max_beacons}")
    paper = opts.profile == "paper"

    def profile_default(value, fast: float, paper_value: float) -> float:
        return (paper_value if paper else fast) if value is None else value

    steps = TrainConfig(device=opts.device, precision=opts.precision)  # how the steps will run
    split = default_split(kind, steps.float32_cpu, max_beacons is not None)
    hard = profile_default(opts.hard_fraction, split[0], 0.9)
    search = profile_default(opts.search, min(split[1], 1.0 - hard), 0.0)  # the default fits a later freeze
    if hard + search > 1.0:
        raise ConfigError("--search", None, f"--hard-fraction {hard:g} + --search {search:g} exceed the budget (1)")
    return TrainConfig(profile=PROFILES[opts.profile], budget=budget, reg=RegSchedule.parse(opts.reg),
                       hard_fraction=hard, search_fraction=search, max_beacons=max_beacons, seed=int(seed),
                       device=opts.device, precision=opts.precision,
                       input_dropout=profile_default(opts.input_dropout, 0.5, 0.0), robust=opts.robust,
                       full_body_from=opts.full_body_from,
                       search=replace(SearchConfig(), robust=opts.robust),
                       checkpoint_seconds=float(opts.checkpoint_seconds))


@dataclass
class TrainResult:
    model: TrainedModel
    history: list[TrainingRow]
    complete: bool  # False when stopped early (cancel, Ctrl-C)
    artifacts: dict[str, Path] = field(default_factory=dict)

    @property
    def rmse(self) -> float:
        return float(self.model.heldout["rmse"])


def _write_artifacts(out_dir: Path | None, trainer: Trainer, trained: TrainedModel | None,
                     scene: Scene) -> dict[str, Path]:
    """Write model.pt (unless ``trained`` is None: a zone), training.csv and training.png; return every path."""
    if out_dir is None:
        return {}
    paths = {"training_csv": out_dir / "training.csv", "training_png": out_dir / "training.png"}
    if trained is not None:
        paths = {"model": out_dir / "model.pt", **paths}
        trained.save(paths["model"])
    write_history_csv(paths["training_csv"], trainer.history)
    plot_training(paths["training_png"], trainer.history, scene.plan, scene.layout)
    return {**paths, "checkpoint": out_dir / "checkpoint.pt"}


def _progress_reporter(progress: Progress):
    return lambda fraction, message: progress(0.0, f"{message} ({100 * fraction:.0f} %)")


def train_localizer(scene: Scene, config: TrainConfig | None = None, *, options: dict | None = None,
                    progress: Progress | None = None, out_dir: str | Path | None = None,
                    resume: bool = False) -> TrainResult:
    """
    Train the ``net`` localizer for the fixed layout of ``scene`` (any propagation model).

    ``config`` or ``options`` (the planner flags as a dict: iterations, minutes, profile, device) set the run. With
    ``out_dir``, model.pt, training.csv, training.png and checkpoint.pt are written there (``resume`` continues the
    checkpoint). The caller points its layout's ``model`` field at model.pt.
    """
    if scene.layout is None or scene.layout.count == 0:
        raise ConfigError("layout", None, "training a localizer needs a layout with at least one beacon")
    config = config or config_from_options(options or {})
    progress = progress or NullProgress()
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    lay = scene.layout
    trainer = Trainer(scene.plan, scene.model, lay.positions, lay.channels, config,
                      fixed=lay.tensors(dtype=torch.float32), report=_progress_reporter(progress))
    checkpoint = out / "checkpoint.pt" if out is not None else None
    if resume:
        if checkpoint is None:
            raise ConfigError("--resume", None, "needs an output directory holding checkpoint.pt")
        trainer.load_checkpoint(checkpoint)
    complete = trainer.run(progress, checkpoint)
    trained = finish_model(trainer.network, scene, config, training_record(config, trainer))
    return TrainResult(trained, trainer.history, complete, _write_artifacts(out, trainer, trained, scene))


def train_for_layout(request: PlanRequest, layout: Layout, progress: Progress | None = None) -> PlanResult:
    """
    Train a localizer for ``layout`` (``--train-net``).

    ``--train-net`` after any planner (or for ``--layout FILE``): train model.pt for ``layout`` in
    ``request.out_dir`` and rewrite ``layout.yaml`` there with its ``model`` field set.
    """
    layout = layout.validate(request.plan, request.profile)
    scene = Scene(request.plan, request.profile, layout)
    opts = options_from(JointOptions, request.options)
    config = train_config(opts, request.seed)
    result = train_localizer(scene, config, progress=progress, out_dir=request.out_dir, resume=opts.resume)
    final = replace(layout, model="model.pt").with_metadata(net_rmse=round(result.rmse, 6),
                                                            net_complete=result.complete)
    final.save(request.out_dir / "layout.yaml")
    return PlanResult(final, {"layout": request.out_dir / "layout.yaml", **result.artifacts},
                      {"net_rmse": result.rmse, "net_complete": result.complete})


@register("joint", "Schaff et al.: joint softmax placement + neural localizer (writes model.pt)", JointOptions)
def plan_joint(request: PlanRequest, progress: Progress) -> PlanResult:
    plan, profile = request.plan, request.profile
    if profile.kind == "interference":
        channels = request.channel_count
        if channels != profile.model.channels:
            raise ConfigError("--channels", None, f"{channels} differs from the {profile.model.channels} channels "
                                                  f"of profile {profile.name}")
    else:  # log-distance (plain or calibrated): each beacon is its own entry, on one nominal channel
        if request.channels not in (None, 1):
            raise ConfigError("--channels", None, f"a log_distance profile ({profile.name}) has one entry per beacon, "
                                                  f"not channels: leave --channels out")
        channels = 1
    opts = options_from(JointOptions, request.options)
    if opts.zones and (plan.width > opts.zones or plan.height > opts.zones):
        return _plan_zones(request, progress, opts, channels)
    return _plan_whole(request, progress, opts, channels)


def _plan_whole(request: PlanRequest, progress: Progress, opts: JointOptions, channels: int, *,
                with_model: bool = True, max_pool: int | None = None) -> PlanResult:
    """
    Plan the whole floor of ``request`` at once.

    ``with_model=False`` (a zone) skips what only the net needs: its held-out figures, sensor model and model.pt
    (22 of a zone's 45 s measured on a 37 m zone); the held-out RMSE is then the trainer's last one. ``max_pool``
    caps the profile's training pool (a zone's: :data:`ZONE_POOL_PER_SITE`).
    """
    plan, profile = request.plan, request.profile
    config = train_config(opts, request.seed, max_beacons=request.beacons, kind=profile.kind)
    if max_pool is not None and config.pool > max_pool:
        config = replace(config, pool_size=max_pool)
    out = Path(request.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(plan, profile.model, plan.candidates, channels, config, report=_progress_reporter(progress))
    checkpoint = out / "checkpoint.pt"
    if opts.resume:
        trainer.load_checkpoint(checkpoint)
    complete = trainer.run(progress, checkpoint)
    sites, chans = (t.cpu().numpy() for t in trainer.current_hard_layout())
    power = default_tx_power_db(profile.model)
    layout = Layout(positions=plan.candidates[sites].reshape(-1, 2), channel=chans.astype(int),
                    tx_power_db=np.full(len(sites), power), channels=channels, floorplan=request.floorplan_ref,
                    propagation=request.propagation_ref, floorplan_hash=floorplan_hash(plan),
                    model="model.pt" if with_model else None, origin=plan.origin)
    scene = Scene(plan, profile, layout)
    trained = (finish_model(trainer.layout_network(), scene, config, training_record(config, trainer))
               if with_model else None)
    artifacts = _write_artifacts(out, trainer, trained, scene)
    if trained is not None:
        heldout = float(trained.heldout["rmse"])
    else:
        heldout = float(trainer.history[-1].heldout_rmse) if trainer.history else float("nan")
    summary = {"beacons": layout.count, "heldout_rmse": heldout, "iterations": trainer.iteration,
               "training_seconds": round(trainer.seconds, 1), "complete": complete, "pool": config.pool,
               "search": trainer.search_summary, "precision": precision_name(trainer.autocast),
               "machine": describe_machine(machine_facts(config.device))}
    layout = layout.with_metadata(heldout_rmse=round(heldout, 6), iterations=trainer.iteration,
                                  training_seconds=round(trainer.seconds, 1), complete=complete,
                                  profile=config.profile.name, reg=opts.reg)
    progress(1.0, f"{layout.count} beacons, held-out RMSE {heldout:.4f}", beacons=layout.count, rmse=heldout)
    return PlanResult(layout, artifacts, summary)


# A zone's penalty is the paper's (lambda * mean presence over the candidate sites) on a floor of this many sites:
# with the paper's mean over a zone's own ~300-700 sites the push per site is too weak to close gates within a
# zone's budget. Measured on 37.5 m crops of the synthetic offices (1 minute, 2-core CPU): anneal:0.2 kept 319 of 324
# sites, anneal:0.66 (= 0.2 * 324 / 100) 93, anneal:0.8 76; the 30 x 15 m floor (98 sites) keeps 32 at 0.2.
ZONE_REFERENCE_SITES = 100

# A zone's training pool: this many locations per candidate site (at least ZONE_MIN_POOL, at most the profile's).
# The wall crossings of the pool to the sites were three quarters of the 240 x 120 m precompute (32 zones of ~480
# sites x 120,000 locations, ~2.3 s a zone); a zone trains ~1,000 steps of 1,024 readings (fresh noise each time), so
# a location is drawn ~20 times from 48,000. One 45 m zone (484 sites, 32 s, 23 beacons, seeds 0 / 1): core bayes
# RMSE 1.88 / 1.81 m from 120,000 locations, 1.84 / 1.81 m from 72,000, 1.95 / 1.73 m from 48,000. (Map 1's paper
# pool is 160 locations a site.)
ZONE_POOL_PER_SITE = 100
ZONE_MIN_POOL = 20_000


def zone_reg(reg: str, sites: int) -> str:
    """Return the ``--reg`` of a zone of ``sites`` candidate sites: lambda scaled by sites / ZONE_REFERENCE_SITES."""
    schedule = RegSchedule.parse(reg)
    if schedule.kind == "none":
        return reg
    return f"{schedule.kind}:{schedule.weight * sites / ZONE_REFERENCE_SITES:.6g}"


class _ZoneProgress:
    """A zone's progress as a share of the whole run's: fraction = done + share * the zone's own fraction."""

    def __init__(self, progress: Progress, done: float, share: float, label: str):
        self.progress, self.done, self.share, self.label = progress, done, share, label

    def __call__(self, fraction: float, message: str = "", **values) -> None:
        self.progress(self.done + self.share * fraction, f"{self.label}: {message}")

    def cancelled(self) -> bool:
        return self.progress.cancelled()


def _ref_for(ref: str, out: Path, folder: Path) -> str:
    """Return ``ref`` (relative to ``out``) as seen from ``folder``; shipped names and absolute paths as they are."""
    if not ref or Path(ref).is_absolute() or not (out / ref).exists():
        return ref
    return os.path.relpath(out / ref, folder)


@dataclass(frozen=True)
class _ZoneJob:
    """One zone's whole joint plan: what a process needs to run it (picklable)."""

    index: int
    request: PlanRequest  # its options are the zone's
    channels: int
    max_pool: int


def _run_zone(job: _ZoneJob, progress: Progress) -> tuple[Layout, dict, bool]:
    """Plan one zone: (its layout, its summary, whether its budget ran out rather than a cancel)."""
    result = _plan_whole(job.request, progress, options_from(JointOptions, job.request.options), job.channels,
                         with_model=False, max_pool=job.max_pool)
    return result.layout, result.summary, bool(result.summary["complete"])


def _register_profiles(profiles: dict) -> None:
    """In a zone's process: the training profiles the parent had (tests register their own at run time)."""
    PROFILES.update(profiles)


def _zone_job(request: PlanRequest, opts: JointOptions, zone, sub, folder: Path, out: Path, channels: int,
              minutes: float | None) -> _ZoneJob:
    """Write a zone's floor plan into its folder and return its plan's request and options (``minutes``: its budget)."""
    folder.mkdir(parents=True, exist_ok=True)
    write_floorplan(sub, folder / "floorplan.yaml", header=f"zone {zone.index} of {request.plan.name}: outer box "
                                                           f"{zone.outer} of the plan frame")
    options = {**request.options, "zones": 0.0, "zone_overlap": None, "zone_jobs": 1,
               "reg": zone_reg(opts.reg, len(sub.candidates)),
               "resume": bool(opts.resume and (folder / "checkpoint.pt").is_file())}
    if minutes:
        options["minutes"] = minutes
    plan = request.plan
    core_share = (zone.core[2] - zone.core[0]) * (zone.core[3] - zone.core[1]) / (plan.width * plan.height)
    beacons = None if request.beacons is None else max(1, math.ceil(request.beacons * core_share))
    zone_request = replace(request, plan=sub, out_dir=folder, beacons=beacons, seed=request.seed + zone.index,
                           floorplan_ref="floorplan.yaml",
                           propagation_ref=_ref_for(request.propagation_ref, out, folder), options=options)
    return _ZoneJob(zone.index, zone_request, channels,
                    max(ZONE_MIN_POOL, ZONE_POOL_PER_SITE * len(sub.candidates)))


def _zone_results(jobs: list[_ZoneJob], at_once: int, progress: Progress, shares: list[float], labels: list[str],
                  start: float):
    """
    Yield (job number, _run_zone's result) for the zones planned: one after another, or ``at_once`` at a time.

    ``start`` is the share of the run already done (zones resumed or skipped).
    """
    if at_once == 1:
        done = start
        for k, job in enumerate(jobs):
            if progress.cancelled():
                return
            result = _run_zone(job, _ZoneProgress(progress, done, shares[k], labels[k]))
            yield k, result
            if not result[2]:  # cancelled inside: the zones after it wait for --resume
                return
            done += shares[k]
        return
    try:
        yield from run_in_processes(_run_zone, jobs, workers=at_once, progress=progress, shares=shares,
                                    labels=labels, start=start, setup=(_register_profiles, dict(PROFILES)))
    except BrokenProcessPool:
        raise ConfigError("--zone-jobs", None, "a zone's process died (out of memory? fewer --zone-jobs); --resume "
                                               "keeps the zones done") from None


def _plan_zones(request: PlanRequest, progress: Progress, opts: JointOptions, channels: int) -> PlanResult:
    """
    Plan the floor zone by zone (:mod:`beacon_planner.zones`) and merge the zones' layouts.

    Each zone is a whole joint plan of the cropped floor, with the budget shared by outer area (``--iterations``:
    that many per zone), ``--beacons`` by core area, seed + zone index. ``--resume`` keeps every zone that has its
    ``zone_layout.yaml`` and continues the others from their checkpoints. ``--zone-jobs J`` plans J zones at once,
    each in its own process with its share of the cores and J times its share of the wall-clock budget.
    """
    plan = request.plan
    overlap = opts.zone_overlap if opts.zone_overlap is not None else opts.zones / 4.0
    zones = zone_grid(plan, opts.zones, overlap)
    total = sum(z.outer_area for z in zones)
    out = Path(request.out_dir)
    minutes = opts.minutes or (None if opts.iterations else DEFAULT_MINUTES)
    layouts: list[Layout | None] = [None] * len(zones)
    rows: dict[int, dict] = {}
    todo = []
    for zone in zones:
        folder = out / "zones" / f"zone{zone.index:03d}"
        sub = plan.crop(zone.outer)
        if opts.resume and (folder / "zone_layout.yaml").is_file():
            layouts[zone.index] = load_layout(folder / "zone_layout.yaml")
            rows[zone.index] = {"zone": zone.index, "beacons": layouts[zone.index].count, "resumed": True}
        elif len(sub.candidates) == 0 or sub.free_area <= 0.0:  # nothing to place, or nowhere to train
            rows[zone.index] = {"zone": zone.index, "beacons": 0, "sites": int(len(sub.candidates)), "skipped": True}
        else:
            todo.append((zone, sub, folder))
    at_once = max(1, min(opts.zone_jobs, len(todo)))
    # J zones at once: each may take J times its share of the wall clock.
    jobs = [_zone_job(request, opts, zone, sub, folder, out, channels,
                      minutes * zone.outer_area / total * at_once if minutes else None) for zone, sub, folder in todo]
    shares = [zones[job.index].outer_area / total for job in jobs]
    labels = [f"zone {job.index + 1}/{len(zones)}" for job in jobs]
    start = 1.0 - sum(shares)  # the zones resumed or skipped
    complete = True
    for k, (layout, summary, finished) in _zone_results(jobs, at_once, progress, shares, labels, start):
        job = jobs[k]
        zone, sub = zones[job.index], job.request.plan
        complete &= finished
        if finished:
            layout.validate(sub, request.profile).save(job.request.out_dir / "zone_layout.yaml")
        layouts[job.index] = layout
        rows[job.index] = {"zone": zone.index, "sites": int(len(sub.candidates)), "reg": job.request.options["reg"],
                           "beacons": layout.count,
                           "kept": int(zone.holds(layout.in_plan_frame(plan).positions, plan).sum()),
                           "heldout_rmse": summary["heldout_rmse"], "iterations": summary["iterations"],
                           "training_seconds": summary["training_seconds"], "pool": summary["pool"]}
    complete &= len(rows) == len(zones)
    rows = [rows[i] for i in sorted(rows)]
    planned = sum(layout is not None for layout in layouts)
    if not planned:
        raise ConfigError("--zones", None, "stopped before the first zone was planned: no layout to write "
                                           "(--resume continues)")
    merged = merge_zone_layouts(plan, zones, layouts, channels)
    merged = replace(merged, floorplan=request.floorplan_ref, propagation=request.propagation_ref,
                     floorplan_hash=floorplan_hash(plan))
    merged = merged.with_metadata(zones=len(zones), zone_size=opts.zones, zone_overlap=overlap,
                                  zones_planned=planned, complete=complete, reg=opts.reg)
    summary = {"beacons": merged.count, "iterations": sum(r.get("iterations", 0) for r in rows),
               "training_seconds": round(sum(r.get("training_seconds", 0.0) for r in rows), 1), "zones": rows,
               "complete": complete,
               "machine": describe_machine(machine_facts(opts.device))}
    progress(1.0, f"{merged.count} beacons from {planned} of {len(zones)} zones"
                  + ("" if complete else " (interrupted: --resume continues)"), beacons=merged.count)
    return PlanResult(merged, {"zones": out / "zones"}, summary)
