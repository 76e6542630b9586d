"""
``joint``: Schaff et al.'s joint optimisation of beacon placement and a neural localizer, and localizer training
for any fixed layout (``--train-net``).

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

import argparse
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from beacon_localizer.netfile import TrainedModel
from beacon_sim.errors import ConfigError
from beacon_sim.layout import Layout
from beacon_sim.machine import describe_machine, machine_facts
from beacon_sim.propagation import default_tx_power_db
from beacon_sim.scene import Scene

from .base import NullProgress, PlanRequest, PlanResult, Progress, register
from .layout_search import SearchConfig
from .nbp_text import floorplan_hash
from .training import (CHECKPOINT_SECONDS, PROFILES, Budget, RegSchedule, TrainConfig, Trainer, TrainingRow,
                       finish_model, plot_training, precision_name, training_record, write_history_csv)

DEFAULT_MINUTES = 15.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The joint planner's flags. Flags another method already added (shared names) are left as they are."""
    def add(*flags, **kwargs):
        try:
            parser.add_argument(*flags, **kwargs)
        except argparse.ArgumentError:
            pass

    add("--reg", default=None, metavar="fixed:L|anneal[:L0]|none",
        help="beacon penalty lambda * (expected beacon count / candidate sites), as in the authors' code: a fixed "
             "lambda, annealed from L0 (default 0.2) by x0.25 per tenth of the budget (the paper's schedule, "
             "default), or none")
    add("--minutes", type=float, default=None, metavar="M",
        help=f"wall-clock training budget (default {DEFAULT_MINUTES:g} unless --iterations is given); the one-off "
             "wall-crossing precompute of the training locations comes on top")
    add("--iterations", type=int, default=None, metavar="N",
        help="iteration budget (reproducible: same seed, same result)")
    add("--train-net", action="store_true",
        help="train the neural localizer (model.pt) for the layout; implied by --method joint")
    add("--profile", default=None, choices=sorted(PROFILES),
        help="localizer/optimiser settings: fast (2-core CPU, default) or paper (Schaff et al.)")
    add("--device", default=None, metavar="DEV", help="torch device for training, e.g. cpu (default) or cuda")
    add("--precision", default=None, choices=["auto", "float32", "bfloat16"],
        help="training arithmetic: bfloat16 autocast is ~3x faster where the hardware has it (auto, default)")
    add("--hard-fraction", type=float, default=None, metavar="F",
        help="budget fraction at which the layout is frozen to its argmax (default 0.3; profile paper: 0.9)")
    add("--search", type=float, default=None, metavar="F",
        help="budget fraction of the Bayes-scored layout search right after freezing (default 0.4; profile "
             "paper: 0, the paper's recipe)")
    add("--input-dropout", type=float, default=None, metavar="F",
        help="share of training readings with random entries absent, so that the network localizes partial "
             "readings (missed scans, dead beacons) too (default 0.5; profile paper: 0, full readings only)")
    add("--robust", type=int, default=None, metavar="K",
        help="place for beacons that die: the layout search scores the mean of the intact RMSE and the RMSE with "
             "K beacons dead (every single one for K = 1), and the network trains with K beacons dead in a quarter "
             "of its readings after the layout is frozen (default 0: intact only)")
    add("--resume", action="store_true", help="continue from OUT/checkpoint.pt (same settings)")
    add("--checkpoint-seconds", type=float, default=None, metavar="S",
        help=f"write OUT/checkpoint.pt every S seconds of training and search, from the start (default "
             f"{CHECKPOINT_SECONDS:g}): what a kill can lose")


def config_from_options(options: dict, seed: int = 0, *, max_beacons: int | None = None) -> TrainConfig:
    """A :class:`TrainConfig` from parsed flags (``request.options``); bad values raise ConfigError naming the flag."""
    profile_name = options.get("profile") or "fast"
    if profile_name not in PROFILES:
        raise ConfigError("--profile", None, f"must be one of {', '.join(sorted(PROFILES))}, got {profile_name!r}")
    iterations, minutes = options.get("iterations"), options.get("minutes")
    budget = Budget(iterations=iterations, minutes=minutes if (minutes or iterations) else DEFAULT_MINUTES)
    device = str(options.get("device") or "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ConfigError("--device", None, f"not a torch device: {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device", None, f"{device}: CUDA is not available on this machine")
    if max_beacons is not None and max_beacons < 1:
        raise ConfigError("--beacons", None, f"must be >= 1, got {max_beacons}")
    paper = profile_name == "paper"
    hard = _fraction(options.get("hard_fraction"), 0.9 if paper else 0.3, "--hard-fraction")
    search = _fraction(options.get("search"), 0.0 if paper else 0.4, "--search")
    if hard + search > 1.0:
        raise ConfigError("--search", None, f"--hard-fraction {hard:g} + --search {search:g} exceed the budget (1)")
    dropout = _fraction(options.get("input_dropout"), 0.0 if paper else 0.5, "--input-dropout")
    every = options.get("checkpoint_seconds")
    every = CHECKPOINT_SECONDS if every is None else every
    if isinstance(every, bool) or not isinstance(every, (int, float)) or not 0.1 <= every <= 86400:
        raise ConfigError("--checkpoint-seconds", None, f"must be a number of seconds from 0.1 to 86400, got "
                                                        f"{every!r}")
    robust = options.get("robust") or 0
    if isinstance(robust, bool) or not isinstance(robust, int) or not 0 <= robust <= 8:
        raise ConfigError("--robust", None, f"must be an integer from 0 to 8 (dead beacons), got {robust!r}")
    return TrainConfig(profile=PROFILES[profile_name], budget=budget, reg=RegSchedule.parse(options.get("reg") or
                                                                                            "anneal"),
                       hard_fraction=hard, search_fraction=search, max_beacons=max_beacons, seed=int(seed),
                       device=device, precision=options.get("precision") or "auto", input_dropout=dropout,
                       robust=robust, search=replace(SearchConfig(), robust=robust),
                       checkpoint_seconds=float(every))


def _fraction(value, default: float, flag: str) -> float:
    value = default if value is None else value
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ConfigError(flag, None, f"must be a number in [0, 1], got {value!r}") from None
    if not 0.0 <= value <= 1.0:
        raise ConfigError(flag, None, f"must be in [0, 1], got {value:g}")
    return value


@dataclass
class TrainResult:
    model: TrainedModel
    history: list[TrainingRow]
    complete: bool  # False when stopped early (cancel, Ctrl-C)
    artifacts: dict[str, Path] = field(default_factory=dict)

    @property
    def rmse(self) -> float:
        return float(self.model.heldout["rmse"])


def _write_artifacts(out_dir: Path | None, trainer: Trainer, trained: TrainedModel, scene: Scene) -> dict[str, Path]:
    if out_dir is None:
        return {}
    paths = {"model": out_dir / "model.pt", "training_csv": out_dir / "training.csv",
             "training_png": out_dir / "training.png"}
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
    ``--train-net`` after any planner (or for ``--layout FILE``): train model.pt for ``layout`` in
    ``request.out_dir`` and rewrite ``layout.yaml`` there with its ``model`` field set.
    """
    layout = layout.validate(request.plan, request.profile)
    scene = Scene(request.plan, request.profile, layout)
    config = config_from_options(request.options, request.seed)
    result = train_localizer(scene, config, progress=progress, out_dir=request.out_dir,
                             resume=bool(request.options.get("resume")))
    final = replace(layout, model="model.pt").with_metadata(net_rmse=round(result.rmse, 6),
                                                            net_complete=result.complete)
    final.save(request.out_dir / "layout.yaml")
    return PlanResult(final, {"layout": request.out_dir / "layout.yaml", **result.artifacts},
                      {"net_rmse": result.rmse, "net_complete": result.complete})


@register("joint", "Schaff et al.: joint softmax placement + neural localizer (writes model.pt)", add_arguments)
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
    config = config_from_options(request.options, request.seed, max_beacons=request.beacons)
    out = Path(request.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(plan, profile.model, plan.candidates, channels, config, report=_progress_reporter(progress))
    checkpoint = out / "checkpoint.pt"
    if request.options.get("resume"):
        trainer.load_checkpoint(checkpoint)
    complete = trainer.run(progress, checkpoint)
    sites, chans = (t.cpu().numpy() for t in trainer.current_hard_layout())
    power = default_tx_power_db(profile.model)
    layout = Layout(positions=plan.candidates[sites].reshape(-1, 2), channel=chans.astype(int),
                    tx_power_db=np.full(len(sites), power), channels=channels, floorplan=request.floorplan_ref,
                    propagation=request.propagation_ref, floorplan_hash=floorplan_hash(plan), model="model.pt",
                    origin=plan.origin)
    scene = Scene(plan, profile, layout)
    trained = finish_model(trainer.layout_network(), scene, config, training_record(config, trainer))
    artifacts = _write_artifacts(out, trainer, trained, scene)
    summary = {"beacons": layout.count, "heldout_rmse": trained.heldout["rmse"], "iterations": trainer.iteration,
               "training_seconds": round(trainer.seconds, 1), "complete": complete,
               "search": trainer.search_summary, "precision": precision_name(trainer.autocast),
               "machine": describe_machine(machine_facts(config.device))}
    layout = layout.with_metadata(heldout_rmse=round(trained.heldout["rmse"], 6), iterations=trainer.iteration,
                                  training_seconds=round(trainer.seconds, 1), complete=complete,
                                  profile=config.profile.name, reg=request.options.get("reg") or "anneal")
    progress(1.0, f"{layout.count} beacons, held-out RMSE {trained.heldout['rmse']:.4f}", beacons=layout.count,
             rmse=trained.heldout["rmse"])
    return PlanResult(layout, artifacts, summary)
