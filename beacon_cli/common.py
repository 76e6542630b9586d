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

"""Helpers shared by the ``beacon`` subcommands: input arguments, file references, JSON output, progress, Ctrl-C."""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import IO, Callable, Iterator

import numpy as np

from beacon_sim.fileio import plain_data
from beacon_sim.floorplan import FloorPlan, load_floorplan
from beacon_sim.layout import Layout, load_layout
from beacon_sim.propagation import Profile, load_profile
from beacon_sim.resources import DEFAULTS, Located, locate


# ---- argument types ---------------------------------------------------------------------------------------------
def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def probability(text: str) -> float:
    value = non_negative_float(text)
    if value > 1:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text!r}")
    return value


def add_floorplan_arguments(parser: argparse.ArgumentParser, *, required: bool = True) -> None:
    """``--floorplan F`` (shipped name, YAML or NBP text map) and ``--scale`` (NBP coordinates -> plan units)."""
    parser.add_argument("--floorplan", required=required, metavar="F",
                        help="floor plan: a shipped name (e.g. office), a YAML file or an NBP text map")
    parser.add_argument("--scale", type=positive_float, default=None,
                        help="multiplier for NBP text map coordinates (default 0.001, as in the paper)")


def add_propagation_argument(parser: argparse.ArgumentParser, default: str | None = DEFAULTS["propagation"],
                             default_text: str | None = None) -> None:
    parser.add_argument("--propagation", default=default, metavar="P",
                        help=f"propagation profile: shipped name or YAML file (default {default_text or default})")


def add_receiver_z_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--receiver-z", type=non_negative_float, default=None, metavar="Z",
                        help="receiver height above the floor, floor units (default: the profile's receiver_z); "
                             "matters for beacons with a height")


# ---- inputs and how output files refer to them -----------------------------------------------------------------
def load_plan_arg(value: str, scale: float | None = None) -> tuple[FloorPlan, Located]:
    where = locate(value, "floorplan")
    return load_floorplan(where.path, scale=scale), where


def load_profile_arg(value: str) -> tuple[Profile, Located]:
    where = locate(value, "propagation")
    return load_profile(where.path), where


def load_layout_arg(value: str) -> tuple[Layout, Located]:
    where = locate(value, "layout")
    return load_layout(where.path), where


# ---- output -----------------------------------------------------------------------------------------------------
def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (set, tuple)):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def print_json(data, stream: IO[str] | None = None) -> None:
    """One JSON object on one line (numpy values and paths become plain JSON; NaN/inf become null)."""
    text = json.dumps(plain_data(data, finite=True), default=_plain, allow_nan=False)
    print(text, file=stream or sys.stdout)


def format_value(value) -> str:
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.4g}"
    return str(value)


def format_fields(values: dict) -> str:
    return " ".join(f"{k}={format_value(v)}" for k, v in values.items())


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


# ---- progress ----------------------------------------------------------------------------------------------------
class ProgressBar:
    """
    A :class:`beacon_planner.base.Progress` for the terminal.

    ``bar(fraction, message, **values)`` shows ``label [#####-----]  42% 0:12 eta 0:17 message k=v ...`` on stderr: one
    line redrawn in place on a terminal (at most every ``min_interval`` s), else a plain line every ``line_interval``
    s (and at the end) so logs stay short. ``cancel()`` (Ctrl-C, see :func:`interrupts`) makes ``cancelled()`` true;
    planners poll it and stop with the best layout so far.
    """

    def __init__(self, label: str, *, stream: IO[str] | None = None, enabled: bool = True, width: int = 24,
                 min_interval: float = 0.1, line_interval: float = 5.0, clock: Callable[[], float] = time.monotonic,
                 tty: bool | None = None):
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.width = width
        self.min_interval = min_interval
        self.line_interval = line_interval
        self.clock = clock
        self.tty = self.stream.isatty() if tty is None else tty
        self.start = clock()
        self.fraction = 0.0
        self.message = ""
        self.values: dict = {}
        self._cancel = threading.Event()
        self._queued: list[str] = []  # notes from a signal handler, written by the next update (note_soon)
        self._last_draw = -math.inf
        self._drawn = False  # a partial (\r) line is on screen

    # Progress protocol
    def __call__(self, fraction: float, message: str = "", **values) -> None:
        self.fraction = min(max(float(fraction), 0.0), 1.0) if math.isfinite(fraction) else self.fraction
        self.message = message
        self.values = values
        self.flush_notes()
        now = self.clock()
        interval = self.min_interval if self.tty else self.line_interval
        if self.enabled and (now - self._last_draw >= interval or (self.fraction >= 1.0 and not self.tty)):
            self._draw(now)

    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def cancel(self) -> None:
        self._cancel.set()

    def eta(self, now: float | None = None) -> float:
        """Seconds left by linear extrapolation of the elapsed time (inf before any progress)."""
        elapsed = (self.clock() if now is None else now) - self.start
        return elapsed * (1.0 - self.fraction) / self.fraction if self.fraction > 0 else math.inf

    def render(self, now: float | None = None) -> str:
        now = self.clock() if now is None else now
        filled = int(round(self.fraction * self.width))
        parts = [self.label, f"[{'#' * filled}{'-' * (self.width - filled)}]", f"{100 * self.fraction:3.0f}%",
                 format_duration(now - self.start)]
        if self.fraction < 1.0:
            parts.append(f"eta {format_duration(self.eta(now))}")
        if self.message:
            parts.append(self.message)
        if self.values:
            parts.append(format_fields(self.values))
        return " ".join(parts)

    def _draw(self, now: float) -> None:
        self._last_draw = now
        if self.tty:
            self.stream.write("\r\x1b[K" + self.render(now))
            self._drawn = True
        else:
            self.stream.write(self.render(now) + "\n")
        self.stream.flush()

    def note_soon(self, text: str) -> None:
        """
        Queue a message line for the next update (:meth:`flush_notes`): what a signal handler may do.

        A handler runs between any two bytecodes of the main thread, perhaps inside this stream's own write, where a
        second write raises "reentrant call".
        """
        self._queued.append(text)

    def flush_notes(self) -> None:
        """Write the queued message lines."""
        while self._queued:
            self.note(self._queued.pop(0))

    def note(self, text: str) -> None:
        """Write a message line that does not garble the bar."""
        if self._drawn:
            self.stream.write("\n")
            self._drawn = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        self.flush_notes()
        if self.enabled and self._drawn:
            self._draw(self.clock())
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False

    def __enter__(self) -> "ProgressBar":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextlib.contextmanager
def interrupts(progress: ProgressBar) -> Iterator[ProgressBar]:
    """
    Cancel ``progress`` on the first Ctrl-C and raise KeyboardInterrupt on the second.

    First Ctrl-C cancels ``progress`` (the job stops at its next check and keeps its best result so far); a
    second one raises KeyboardInterrupt (``beacon`` exits 130). Outside the main thread this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield progress
        return

    def on_sigint(signum, frame):
        if progress.cancelled():
            raise KeyboardInterrupt
        progress.cancel()  # an Event the main thread never waits on: setting it here cannot meet its own lock
        progress.note_soon(f"{progress.label}: stopping at the next check, keeping the best result "
                           "(Ctrl-C again to abort)")

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield progress
    finally:
        signal.signal(signal.SIGINT, previous)
        progress.flush_notes()


# ---- localizer evaluation arguments (evaluate, compare, show, replay) ---------------------------------------------
def add_localizer_options(parser: argparse.ArgumentParser, *, model_path: bool = True) -> None:
    """
    Add the shared estimator options to ``parser``.

    ``--k``, ``--grid-step``, ``--model-path``, ``--device``: the shared estimator options, each applying only to
    the methods that take it (``beacon_localizer.evaluation.estimator_options`` maps them); read back with
    :func:`localizer_options`.
    """
    group = parser.add_argument_group("localizer options (each applies only to the methods that take it)")
    group.add_argument("--k", type=positive_int, default=None, help="knn: neighbours")
    group.add_argument("--grid-step", type=positive_float, default=None, metavar="G",
                       help="sbl face-map cell, lse/bayes grid, knn survey spacing (default: the method's)")
    if model_path:
        group.add_argument("--model-path", default=None, metavar="PT", help="net: model.pt (default: the layout's)")
    group.add_argument("--device", default=None, metavar="D", help="bayes, net: torch device (default cpu)")
    group.add_argument("--locality", default=None, choices=["auto", "true", "false"],
                       help="bayes, lse, sbl, knn: local tables on large floors (default auto: past 1M cell x beacon "
                            "pairs for bayes, 4M for lse and knn, 16.7M pairs of ranks for sbl)")


def localizer_options(args: argparse.Namespace) -> dict:
    """Return the options of :func:`add_localizer_options` as keyword arguments (None = the method's default)."""
    return {"k": args.k, "grid_step": args.grid_step, "model_path": getattr(args, "model_path", None),
            "device": args.device, "locality": args.locality}


def add_monte_carlo_arguments(parser: argparse.ArgumentParser, locations: int, samples: int,
                              thresholds: list[float]) -> None:
    """``--locations N --samples S --seed X --thresholds D ...`` of a Monte Carlo evaluation."""
    parser.add_argument("--locations", type=positive_int, default=locations, metavar="N",
                        help="test locations (default %(default)s)")
    parser.add_argument("--samples", type=positive_int, default=samples, metavar="S",
                        help="noisy readings per location (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, metavar="X", help="seed of locations and noise (default 0)")
    parser.add_argument("--thresholds", type=positive_float, nargs="+", default=list(thresholds), metavar="D",
                        help="failure-rate thresholds in floor units (default: %(default)s)")
