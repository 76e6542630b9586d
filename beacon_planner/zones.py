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
Zones: a large floor cut into overlapping tiles, each planned on its own, merged into one layout.

A planner whose cost grows faster than the floor (the joint planner: a network with an input per candidate site,
trained on readings from the whole floor) runs on each zone instead: zone k's *core* is one cell of a regular
tiling of the floor (cells of at most ``size`` a side), its *outer* box the core grown by ``overlap`` on every side
(clipped to the floor). The zone is planned on :meth:`beacon_sim.floorplan.FloorPlan.crop` of its outer box, so the
beacons it places near its core's edge are placed knowing the floor beyond it; the merged layout keeps, from each
zone, the beacons inside its core (the cores tile the floor, so every position belongs to exactly one).

Within a zone nothing changes: the same method, options, penalty and seed (offset by the zone index), the budget
shared by outer area. Every zone's own plan is kept under ``OUT/zones/zoneNNN/`` (``zone_layout.yaml``, and what the
method writes there), so an interrupted run resumes at the first zone without a layout.

Zones are independent, so :func:`run_in_processes` can plan several at once, each in its own process with its share
of the cores: their progress comes back over a queue, and a cancel (Ctrl-C reaches the parent, which the workers
ignore) asks every running zone to stop at its next check, writing its checkpoint as a sequential run would.
"""
from __future__ import annotations

import math
import multiprocessing
import queue
import signal
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from beacon_sim.errors import ConfigError
from beacon_sim.floorplan import FloorPlan
from beacon_sim.layout import Layout
from beacon_sim.progress import Progress

Box = tuple[float, float, float, float]  # x0, y0, x1, y1 in the plan frame
MAX_ZONES = 10_000  # zones a tiling may have: each is a whole plan


@dataclass(frozen=True)
class Zone:
    index: int
    core: Box
    outer: Box

    @property
    def outer_area(self) -> float:
        x0, y0, x1, y1 = self.outer
        return (x1 - x0) * (y1 - y0)

    def holds(self, points: np.ndarray, plan: FloorPlan) -> np.ndarray:
        """Return which plan-frame points (N, 2) lie in the core: [x0, x1) x [y0, y1), closed at the floor's edge."""
        x0, y0, x1, y1 = self.core
        x, y = points[:, 0], points[:, 1]
        in_x = (x >= x0) & ((x < x1) | ((x1 >= plan.width) & (x <= x1)))
        in_y = (y >= y0) & ((y < y1) | ((y1 >= plan.height) & (y <= y1)))
        return in_x & in_y


def zone_grid(plan: FloorPlan, size: float, overlap: float) -> list[Zone]:
    """
    Tile the floor into ceil(W / size) x ceil(H / size) equal cores, each grown by ``overlap`` into its outer box.

    Zones are numbered row by row from the plan's (0, 0) corner. ``size`` and ``overlap`` are floor units.
    """
    if not (math.isfinite(size) and size > 0):
        raise ConfigError("--zones", None, f"must be a positive zone size, got {size!r}")
    if not (math.isfinite(overlap) and 0.0 <= overlap):
        raise ConfigError("--zone-overlap", None, f"must be >= 0, got {overlap!r}")
    nx, ny = max(1, math.ceil(plan.width / size - 1e-9)), max(1, math.ceil(plan.height / size - 1e-9))
    if nx * ny > MAX_ZONES:
        raise ConfigError("--zones", None, f"{size:g} cuts the {plan.width:g} x {plan.height:g} floor into "
                                           f"{nx * ny:,} zones, more than the {MAX_ZONES:,} allowed (a larger size)")
    dx, dy = plan.width / nx, plan.height / ny
    zones = []
    for j in range(ny):
        for i in range(nx):
            core = (i * dx, j * dy, plan.width if i == nx - 1 else (i + 1) * dx,
                    plan.height if j == ny - 1 else (j + 1) * dy)
            outer = (max(0.0, core[0] - overlap), max(0.0, core[1] - overlap), min(plan.width, core[2] + overlap),
                     min(plan.height, core[3] + overlap))
            zones.append(Zone(len(zones), core, outer))
    return zones


def merge_zone_layouts(plan: FloorPlan, zones: list[Zone], layouts: list[Layout | None], channels: int) -> Layout:
    """
    Merge per-zone layouts (any frame that records its origin; None: a zone with nothing placed) into one.

    Each zone contributes the beacons inside its core, in zone order; ids are renumbered ``b<i>`` and heights kept.
    The result is in ``plan``'s frame, with no model (a zone's network knows only its zone).
    """
    positions, channel, power, heights = [], [], [], []
    for zone, layout in zip(zones, layouts):
        if layout is None or layout.count == 0:
            continue
        local = layout.in_plan_frame(plan)
        keep = zone.holds(np.asarray(local.positions, float), plan)
        positions.append(np.asarray(local.positions, float)[keep])
        channel.append(np.asarray(local.channel)[keep])
        power.append(np.asarray(local.tx_power_db, float)[keep])
        heights.append(local.heights[keep] if local.heights is not None else np.full(int(keep.sum()), np.nan))
    if not positions or sum(len(p) for p in positions) == 0:
        raise ConfigError("--zones", None, "no zone placed a beacon in its core: nothing to merge")
    z = np.concatenate(heights)
    return Layout(positions=np.concatenate(positions), channel=np.concatenate(channel).astype(int),
                  tx_power_db=np.concatenate(power), channels=channels,
                  heights=z if np.isfinite(z).any() else None, origin=plan.origin)


PROGRESS_SECONDS = 0.5  # a worker reports its progress at most this often


class _QueueProgress:
    """A worker's progress: (job, fraction, message) onto the parent's queue; cancelled once the parent says so."""

    def __init__(self, job: int):
        self.job, self._last = job, 0.0

    def __call__(self, fraction: float, message: str = "", **values) -> None:
        now = time.monotonic()
        if now - self._last >= PROGRESS_SECONDS or fraction >= 1.0:
            self._last = now
            try:
                _WORKER["queue"].put_nowait((self.job, float(fraction), message))
            except queue.Full:  # progress is advisory: never block the work on it
                pass

    def cancelled(self) -> bool:
        return _WORKER["cancel"].is_set()


_WORKER: dict = {}  # the worker process's queue and cancel event (set by _init_worker)


def _init_worker(threads: int, messages, cancel, setup) -> None:
    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it sets ``cancel``
    torch.set_num_threads(threads)
    _WORKER.update(queue=messages, cancel=cancel)
    if setup is not None:
        setup[0](*setup[1:])


def _run_job(fn, job: int, arg):
    return fn(arg, _QueueProgress(job))


def run_in_processes(fn: Callable, args: list, *, workers: int, progress: Progress, shares: list[float],
                     labels: list[str], start: float = 0.0, setup: tuple | None = None
                     ) -> Iterator[tuple[int, object]]:
    """
    Run ``fn(args[i], progress)`` for every i in ``workers`` spawned processes; yield (i, result) as each ends.

    ``fn`` and ``setup`` (a tuple: a function and its arguments, run first in every worker, e.g. to register what
    the parent registered at run time) must be importable module-level functions, ``args`` picklable. The cores are
    shared: each worker gets ``torch.get_num_threads() // workers`` threads (at least one). ``progress`` sees the
    whole run: ``start`` (work done before) plus each job's share times its own fraction, with the latest job's
    message (``labels[i]``: ...). When ``progress.cancelled()``, jobs not started are dropped and running ones asked
    to stop.
    """
    import torch

    ctx = multiprocessing.get_context("spawn")
    messages, cancel = ctx.Queue(maxsize=1000), ctx.Event()
    threads = max(1, torch.get_num_threads() // workers)
    fractions = [0.0] * len(args)
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(threads, messages, cancel, setup)) as pool:
        pending = {pool.submit(_run_job, fn, i, a): i for i, a in enumerate(args)}
        while pending:
            finished, _ = wait(pending, timeout=PROGRESS_SECONDS, return_when=FIRST_COMPLETED)
            latest = None
            while True:
                try:
                    job, fraction, message = messages.get_nowait()
                except queue.Empty:
                    break
                fractions[job], latest = max(fractions[job], fraction), (job, message)
            if latest is not None:
                done = start + sum(share * f for share, f in zip(shares, fractions))
                progress(min(done, 1.0), f"{labels[latest[0]]}: {latest[1]}")
            if progress.cancelled() and not cancel.is_set():
                cancel.set()
                for future in pending:
                    future.cancel()
            for future in finished:
                job = pending.pop(future)
                if future.cancelled():
                    continue
                fractions[job] = 1.0
                yield job, future.result()
            for future in [f for f in pending if f.cancelled()]:
                pending.pop(future)
