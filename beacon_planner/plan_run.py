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
Plan runs, ROS-free: what ``planner_node`` runs on its worker thread, usable (and tested) without ROS.

* Parameters -> a plan request: :func:`method_options` checks the node's ``options`` YAML (keys: the method's
  declared options, :mod:`beacon_planner.options`) and budget parameters, :func:`build_job` the node's parameters into a
  :class:`PlanJob` (floor plan, profile, request, output folder).
* The worker: :class:`PlanRun` runs one job on a daemon thread and is its :class:`~beacon_planner.base.Progress`;
  ``cancel`` keeps the best result, ``abort`` discards it (:class:`RunAborted` at the next progress report);
  :class:`RunStatus` is a consistent snapshot for diagnostics.
"""
from __future__ import annotations

import math
import os
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import check_output_dir, parse_yaml
from beacon_sim.floorplan import load_floorplan
from beacon_sim.layout import Layout
from beacon_sim.propagation import load_profile
from beacon_sim.resources import locate

from .base import PlanRequest, PlanResult, check_channel_count, load_planners, run_planner
from .options import option_names, options_from

PLANNERS = load_planners()
BUDGET_PARAMS = ("minutes", "iterations")  # node parameters that feed a method option of the same name
REQUEST_PARAMS = ("floorplan", "floorplan_scale", "propagation", "method", "beacons", "channels", "seed", "minutes",
                  "iterations", "options", "output_dir")


# ---- parameters -> a plan request (ROS-free) ----------------------------------------------------------------------
def method_options(method: str, text: str = "", budget: Mapping[str, Any] | None = None) -> dict:
    """
    Return ``request.options`` for ``method`` from the ``options`` parameter and the budget parameters.

    ``text`` is a YAML/JSON mapping whose keys are the method's options (:mod:`beacon_planner.options`), spelled like
    the flags (``max-router-sets``) or like the option (``max_router_sets``); ``budget`` maps node parameter names
    to values (None / 0 = unset). Every value is checked against the method's declaration now, so a bad parameter is
    refused when it is set, not when the run starts. Unknown keys, bad values and a budget parameter for a method
    without that budget raise ConfigError naming the parameter.
    """
    spec = PLANNERS.get(method)
    if spec is None:
        raise ConfigError("parameter method", None, f"unknown planner {method!r} (available: "
                                                    f"{', '.join(sorted(PLANNERS))})")
    given = parse_yaml(text, "parameter options") if text.strip() else None
    if given is None:
        given = {}
    if not isinstance(given, dict):
        raise ConfigError("parameter options", None, f"expected a mapping of option: value, got {given!r}")
    names = option_names(spec.options)
    values: dict[str, Any] = {}
    seen: dict[str, str] = {}
    for key, value in given.items():
        dest = str(key).lstrip("-").replace("-", "_")
        if dest not in names:
            raise ConfigError("parameter options", str(key), f"not an option of method {method} (its options: "
                              f"{', '.join(names) or 'none'})")
        if dest in seen:
            raise ConfigError("parameter options", str(key), f"given twice (also as {seen[dest]!r})")
        seen[dest] = str(key)
        if value is not None:  # null: the method's default
            values[dest] = value
    for name, value in (budget or {}).items():
        if not value:
            continue
        if name not in names:
            raise ConfigError(f"parameter {name}", None, f"method {method} has no {name} budget (set it to 0)")
        if name in seen:
            raise ConfigError("parameter options", seen[name], f"{name} is also set by parameter {name}: give it "
                                                               "once")
        values[name] = value
    try:
        if spec.options is not None:
            options_from(spec.options, values)
    except ConfigError as exc:  # it names the flag: name the parameter (or options key) the value came from
        name = exc.source[2:].replace("-", "_") if exc.source.startswith("--") else None
        if name in seen:
            raise ConfigError(f"parameter options: {seen[name]}", exc.field, exc.message) from None
        if name in (budget or {}):
            raise ConfigError(f"parameter {name}", exc.field, exc.message) from None
        raise
    return values


def default_output_dir(node_name: str) -> Path:
    """``$ROS_HOME/beacon_planner/<node>``, else ``<tmp>/beacon_planner/<node>`` (namespaces joined with ``_``)."""
    base = os.environ.get("ROS_HOME") or tempfile.gettempdir()
    return Path(base) / "beacon_planner" / (node_name.strip("/").replace("/", "_") or "planner_node")


def _reference(value: str, kind: str, param: str):
    """
    Return (path, how a layout names it) for ``value``.

    A shipped name stays a name, anything else becomes an absolute path, so the layout message resolves on any node
    of this host.
    """
    try:
        where = locate(value, kind)
    except ConfigError as exc:
        raise ConfigError(f"parameter {param}", None, exc.message) from None
    return where.path, where.shipped or str(where.path.resolve())


@dataclass(frozen=True)
class PlanJob:
    """What one run does: ``run_planner(method, request)``; NBP maps read at ``scale`` record it in the layout."""

    method: str
    request: PlanRequest
    scale: float | None = None

    def execute(self, progress) -> PlanResult:
        result = run_planner(self.method, self.request, progress)
        if self.scale is not None:  # read back at the same scale (as `beacon plan --scale` does)
            result.layout = result.layout.with_metadata(floorplan_scale=self.scale)
            result.layout.save(self.request.out_dir / "layout.yaml")
        return result


def build_job(params: Mapping[str, Any], output_dir: Path) -> PlanJob:
    """Build the run the node parameters describe (``output_dir`` when the parameter is empty); ConfigError when bad."""
    method = params["method"]
    if method not in PLANNERS:
        raise ConfigError("parameter method", None, f"unknown planner {method!r}")
    scale = params["floorplan_scale"] or None
    plan_path, plan_ref = _reference(params["floorplan"], "floorplan", "floorplan")
    plan = load_floorplan(plan_path, scale=scale)
    profile_path, profile_ref = _reference(params["propagation"] or PLANNERS[method].propagation_for(plan.units),
                                           "propagation", "propagation")
    profile = load_profile(profile_path)
    channels = params["channels"] or None
    check_channel_count(profile, channels, "parameter channels")
    options = method_options(method, params["options"], {k: params[k] for k in BUDGET_PARAMS})
    out = check_output_dir(Path(params["output_dir"]).expanduser() if params["output_dir"] else output_dir,
                           "parameter output_dir").absolute()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("parameter output_dir", None, f"cannot create {out}: {exc.strerror or exc}") from None
    request = PlanRequest(plan=plan, profile=profile, floorplan_ref=plan_ref, propagation_ref=profile_ref,
                          out_dir=out, channels=channels, beacons=params["beacons"] or None, seed=params["seed"],
                          options=options)
    return PlanJob(method, request, scale)


def published_layout(layout: Layout, out_dir: Path) -> Layout:
    """Return the saved layout with its ``model`` path absolute (a relative one is relative to the layout file)."""
    if layout.model and not Path(layout.model).is_absolute():
        return replace(layout, model=str((Path(out_dir) / layout.model).resolve()))
    return layout


def node_error_text(exc: BaseException) -> str:
    """
    Return one line for a failed run.

    Planners name their inputs as ``beacon plan`` flags (``--beacons``); here those are
    parameters (or keys of ``options``).
    """
    if isinstance(exc, ConfigError):
        if exc.source.startswith("--"):
            name = exc.source[2:].replace("-", "_")
            source = f"parameter {name}" if name in REQUEST_PARAMS else f"parameter options: {name}"
            return str(ConfigError(source, exc.field, exc.message))
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


# ---- the worker (ROS-free) ------------------------------------------------------------------------------------------
class RunAborted(BaseException):
    """
    Raised inside the planner (from its progress report) when a run is superseded or the node shuts down.

    A BaseException, so a planner's ``except Exception`` does not swallow it.
    """


@dataclass(frozen=True)
class RunStatus:
    """A consistent snapshot of a run, for diagnostics."""

    number: int
    method: str
    state: str  # waiting | running | done | cancelled (stopped early, result kept) | superseded | failed
    fraction: float
    message: str
    values: dict
    elapsed_s: float
    eta_s: float  # inf while unknown
    error: str = ""
    beacons: int | None = None
    layout_path: str = ""

    @property
    def finished(self) -> bool:
        return self.state in ("done", "cancelled", "superseded", "failed")


class PlanRun:
    """
    One planner run on a daemon worker thread. It is also the run's :class:`~beacon_planner.base.Progress`.

    ``cancel()`` asks the planner to stop early and keep its best result (``cancelled()`` turns true);
    ``abort()`` also makes the next progress report raise :class:`RunAborted`, and the result is discarded.
    A run started with ``after`` waits for that run's thread to end first (runs never share the output folder).
    ``on_finished(run)`` is called on the worker thread at the end, whatever happened.
    """

    def __init__(self, number: int, job: PlanJob, *, after: "PlanRun | None" = None,
                 on_finished: Callable[["PlanRun"], None] | None = None, clock: Callable[[], float] = time.monotonic):
        self.number = number
        self.job = job
        self.after = after
        self.on_finished = on_finished
        self.clock = clock
        self.result: PlanResult | None = None
        self.error = ""
        self.error_traceback = ""
        self._lock = threading.Lock()
        self._cancel = threading.Event()
        self._abort = threading.Event()
        self._state = "waiting"
        self._fraction = 0.0
        self._message = "waiting for the previous run to stop" if after is not None else "starting"
        self._values: dict = {}
        self._start: float | None = None
        self._end: float | None = None
        self._thread = threading.Thread(target=self._work, name=f"planner-run-{number}", daemon=True)

    # ---- control ----
    def start(self) -> "PlanRun":
        self._thread.start()
        return self

    def cancel(self) -> None:
        self._cancel.set()

    def abort(self) -> None:
        self._abort.set()
        self._cancel.set()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the worker; True when it has ended."""
        if self._thread.ident is not None:
            self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def aborted(self) -> bool:
        return self._abort.is_set()

    # ---- Progress protocol (called by the planner on the worker thread) ----
    def __call__(self, fraction: float, message: str = "", **values) -> None:
        if self._abort.is_set():
            raise RunAborted
        with self._lock:
            if math.isfinite(fraction):
                self._fraction = min(max(float(fraction), 0.0), 1.0)
            self._message = str(message)
            self._values = dict(values)

    def cancelled(self) -> bool:
        return self._cancel.is_set()

    # ---- state ----
    def status(self) -> RunStatus:
        with self._lock:
            now = self.clock()
            elapsed = 0.0 if self._start is None else (self._end if self._end is not None else now) - self._start
            f = self._fraction
            eta = elapsed * (1.0 - f) / f if self._state == "running" and 0.0 < f else math.inf
            if self._state in ("done", "cancelled"):
                eta = 0.0
            layout = self.result.layout if self.result is not None else None
            return RunStatus(self.number, self.job.method, self._state, f, self._message, dict(self._values),
                             elapsed, eta, self.error, layout.count if layout is not None else None,
                             str(self.result.artifacts.get("layout", "")) if self.result is not None else "")

    def _set(self, state: str, message: str | None = None) -> None:
        with self._lock:
            self._state = state
            if message is not None:
                self._message = message
            if state == "running":
                self._start = self.clock()
            elif state in ("done", "cancelled", "superseded", "failed"):
                self._start = self.clock() if self._start is None else self._start
                self._end = self.clock()

    def _work(self) -> None:
        try:
            if self.after is not None:
                self.after.join()
                self.after = None  # let the old run (and its result) be collected
            if self._cancel.is_set():  # nothing to keep yet: do not start at all
                self._set("superseded" if self._abort.is_set() else "cancelled", "stopped before it started")
                return
            self._set("running", "starting")
            try:
                result = self.job.execute(self)
            except RunAborted:
                self._set("superseded", "aborted")
                return
            except Exception as exc:  # noqa: BLE001 - any planner failure is reported, the node keeps serving
                self.error = node_error_text(exc)
                if not isinstance(exc, ConfigError):
                    self.error_traceback = traceback.format_exc()
                self._set("failed", self.error)
                return
            if self._abort.is_set():
                self._set("superseded", "superseded (result discarded)")
                return
            self.result = result
            with self._lock:
                self._fraction = 1.0 if not self._cancel.is_set() else self._fraction
            self._set("cancelled" if self._cancel.is_set() else "done",
                      f"{result.layout.count} beacons" + (" (stopped early)" if self._cancel.is_set() else ""))
        finally:
            if self.on_finished is not None:
                self.on_finished(self)
