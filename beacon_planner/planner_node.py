"""``planner_node``: run a beacon planner in the background and publish the layout it finds.

Topics and services
  out ``layout`` (std_msgs/String)                 the finished layout's YAML (RELIABLE + TRANSIENT_LOCAL, depth 1):
                                                   the text of OUTPUT_DIR/layout.yaml with ``model`` made absolute
  out ``markers`` (MarkerArray)                    walls, obstacles and the new beacons (transient local)
  out ``/diagnostics`` (DiagnosticArray)           the run's state, progress fraction, message, ETA and the
                                                   planner's values (loss, beacons, rmse, ...), ``diagnostics_rate``
                                                   Hz and at every state change; a failed run is level ERROR
  srv ``replan`` (std_srvs/Trigger)                start a run with the parameters as they are now. A run in
                                                   progress is superseded: it is aborted at its next progress report
                                                   and its result discarded, and the new run starts when it has
                                                   stopped (reply: success=true). Bad parameters: success=false, the
                                                   reason in ``message``, the current run untouched
  srv ``cancel`` (std_srvs/Trigger)                stop the run in progress early; like Ctrl-C on ``beacon plan`` the
                                                   planner keeps its best layout so far, which is saved and published
                                                   (success=false when nothing runs)

Parameters (all may change at run time and apply from the next ``replan``): ``floorplan``, ``floorplan_scale``,
``propagation`` (empty: the method's default profile; ``nbp_paper`` becomes ``nbp_metric`` on plans in metres, as in
``field_node``), ``method``, ``beacons``, ``channels``, ``seed``, ``minutes``, ``iterations`` (0: unset), ``options``
(YAML/JSON mapping of the method's own options, named like its ``beacon plan`` flags: ``{snap: free}``,
``{max-router-sets: 50}``), ``output_dir``, ``run_on_start``, ``frame_id``, ``diagnostics_rate``,
``shutdown_timeout``. The start-up parameters are checked before anything runs: a bad one is one line on stderr and
exit status 2. A planner that fails at run time is logged and reported (ERROR) and the node keeps serving.

The run happens on a worker thread (:class:`PlanRun`, free of ROS); the executor thread keeps answering services and
publishing diagnostics, and it alone touches ROS entities (the worker wakes it through a guard condition).
Shutdown (Ctrl-C, SIGTERM) aborts the worker at its next progress report and exits 0.
"""
from __future__ import annotations

import argparse
import math
import os
import tempfile
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import check_output_dir, parse_yaml
from beacon_sim.floorplan import load_floorplan
from beacon_sim.layout import Layout
from beacon_sim.propagation import load_profile
from beacon_sim.resources import locate
from beacon_sim.ros_env import ensure_ros_environment, run_entry_point
from beacon_sim.ros_interface import (ParamSpec, declare_parameters, latched_qos, layout_to_msg,
                                      run_node, scene_markers)

from .base import PlanRequest, PlanResult, check_channel_count, load_planners, run_planner

from rclpy.node import Node  # noqa: E402 - after ros_interface, which prepares the ROS environment
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

PLANNERS = load_planners()

PARAMS = (
    ParamSpec("floorplan", "office", "Floor plan: shipped name or file (YAML or NBP text map)"),
    ParamSpec("floorplan_scale", 0.0, "Scale for NBP text maps (0: the format default 1/1000)", minimum=0.0),
    ParamSpec("propagation", "", "Propagation profile: shipped name or file. Empty: the method's default "
                                 "(nbp_paper -> nbp_metric on plans in metres)"),
    ParamSpec("method", "grid", "Planning method", choices=tuple(sorted(PLANNERS))),
    ParamSpec("beacons", 16, "Beacon budget (0: the method's default; grid needs one, joint takes it as a cap, "
                             "apec as the router count, grid-a/grid-b need 0)", minimum=0, maximum=1_000_000),
    ParamSpec("channels", 0, "Channel count (0: the profile's)", minimum=0, maximum=10_000),
    ParamSpec("seed", 0, "Random seed of the planner", minimum=0, maximum=2 ** 31 - 1),
    ParamSpec("minutes", 0.0, "Wall-clock budget of methods that have one (joint); 0: unset", minimum=0.0),
    ParamSpec("iterations", 0, "Iteration budget of methods that have one (joint, nu-sbl); 0: unset", minimum=0,
              maximum=2 ** 31 - 1),
    ParamSpec("options", "", "Method options as a YAML/JSON mapping, keys named like the method's beacon-plan "
                             "flags, e.g. '{snap: free}'"),
    ParamSpec("output_dir", "", "Folder for layout.yaml and the method's artifacts (model.pt, ...). Empty: "
                                "$ROS_HOME/beacon_planner/<node>, else <tmp>/beacon_planner/<node>"),
    ParamSpec("run_on_start", True, "Plan once at start (else wait for the replan service)", read_only=True),
    ParamSpec("frame_id", "map", "Frame of the markers"),
    ParamSpec("diagnostics_rate", 1.0, "Diagnostics messages per second", minimum=0.01, maximum=100.0,
              read_only=True),
    ParamSpec("shutdown_timeout", 10.0, "Seconds shutdown waits for a running planner to stop", minimum=0.0,
              read_only=True),
)
BUDGET_PARAMS = ("minutes", "iterations")  # node parameters that feed a method option of the same name
REQUEST_PARAMS = ("floorplan", "floorplan_scale", "propagation", "method", "beacons", "channels", "seed", "minutes",
                  "iterations", "options", "output_dir")


# ---- parameters -> a plan request (ROS-free) ----------------------------------------------------------------------
class _OptionParser(argparse.ArgumentParser):
    """The method's own ``beacon plan`` flags; argparse's complaints become ConfigErrors."""

    def __init__(self, method: str):
        super().__init__(prog=f"{method} options", add_help=False, allow_abbrev=False)
        self.source = "parameter options"

    def error(self, message: str):
        raise ConfigError(self.source, None, message)


def _option_tokens(action: argparse.Action, key: str, value: Any) -> list[str]:
    """Command-line tokens that give ``action`` the YAML ``value``."""
    flag = action.option_strings[-1]
    if action.nargs == 0:  # store_true / store_false / store_const: the flag stands for one value
        if not isinstance(value, bool):
            raise ConfigError("parameter options", key, f"expected true or false, got {value!r}")
        flag_means = action.const if isinstance(action.const, bool) else True
        return [flag] if value == flag_means else []
    if isinstance(value, dict):
        raise ConfigError("parameter options", key, f"expected a value or a list, got a mapping {value!r}")
    many = action.nargs not in (None, "?")
    if isinstance(value, list):
        if not many:
            raise ConfigError("parameter options", key, f"expected a single value, got the list {value!r}")
        repeats = value if value and all(isinstance(v, list) for v in value) else [value]
        if len(repeats) > 1 and not isinstance(action, argparse._AppendAction):
            raise ConfigError("parameter options", key, f"takes one list, got {value!r}")
        return [t for group in repeats for t in [flag, *(str(v) for v in group)]]
    return [flag, str(value)] if many else [f"{flag}={value}"]  # --flag=VALUE: a value may start with '-'


def method_options(method: str, text: str = "", budget: Mapping[str, Any] | None = None) -> dict:
    """``request.options`` for ``method`` from the ``options`` parameter (a YAML/JSON mapping) and the budget
    parameters (name -> value; None / 0 = unset), the way ``beacon plan`` builds it from flags: every option the
    method declares, given values checked by the method's own argparse types and choices, the others at their
    defaults. Keys may be spelled like the flags (``max-router-sets``) or like the option (``max_router_sets``).

    Unknown keys, bad values and a budget parameter for a method without that budget raise ConfigError.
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
    parser = _OptionParser(method)
    if spec.add_arguments is not None:
        spec.add_arguments(parser)
    # parser._actions holds the actions of every group too (the list is shared).
    actions = {a.dest: a for a in parser._actions if a.option_strings}
    required = [dest for dest, a in actions.items() if a.required]
    for a in actions.values():
        a.required = False  # checked below, against the keys given, with a clearer message
    values = vars(parser.parse_args([]))
    seen: dict[str, str] = {}
    for key, value in given.items():
        dest = str(key).lstrip("-").replace("-", "_")
        if dest not in actions:
            known = ", ".join(sorted(actions)) or "none"
            raise ConfigError("parameter options", str(key), f"not an option of method {method} (its options: "
                                                              f"{known})")
        if dest in seen:
            raise ConfigError("parameter options", str(key), f"given twice (also as {seen[dest]!r})")
        seen[dest] = str(key)
        if value is None:
            continue  # null: the method's default
        parser.source = f"parameter options: {key}"
        values[dest] = getattr(parser.parse_args(_option_tokens(actions[dest], str(key), value)), dest)
    for name, value in (budget or {}).items():
        if not value:
            continue
        if name not in actions:
            raise ConfigError(f"parameter {name}", None, f"method {method} has no {name} budget (set it to 0)")
        if name in seen:
            raise ConfigError("parameter options", seen[name], f"{name} is also set by parameter {name}: give it "
                                                               "once")
        values[name] = value
    for dest in required:
        if dest not in seen and not (budget or {}).get(dest):
            raise ConfigError("parameter options", dest, f"required for method {method}")
    return values


def default_output_dir(node_name: str) -> Path:
    """``$ROS_HOME/beacon_planner/<node>``, else ``<tmp>/beacon_planner/<node>`` (namespaces joined with ``_``)."""
    base = os.environ.get("ROS_HOME") or tempfile.gettempdir()
    return Path(base) / "beacon_planner" / (node_name.strip("/").replace("/", "_") or "planner_node")


def _reference(value: str, kind: str, param: str):
    """(path, how a layout names it): a shipped name stays a name, anything else becomes an absolute path, so the
    layout message resolves on any node of this host."""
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
    """The run the node parameters describe (``output_dir`` when the parameter is empty); ConfigError when bad."""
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
    """The saved layout with its ``model`` path absolute (a relative one is relative to the layout file)."""
    if layout.model and not Path(layout.model).is_absolute():
        return replace(layout, model=str((Path(out_dir) / layout.model).resolve()))
    return layout


def node_error_text(exc: BaseException) -> str:
    """One line for a failed run. Planners name their inputs as ``beacon plan`` flags (``--beacons``); here those are
    parameters (or keys of ``options``)."""
    if isinstance(exc, ConfigError):
        if exc.source.startswith("--"):
            name = exc.source[2:].replace("-", "_")
            source = f"parameter {name}" if name in REQUEST_PARAMS else f"parameter options: {name}"
            return str(ConfigError(source, exc.field, exc.message))
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


# ---- the worker (ROS-free) ------------------------------------------------------------------------------------------
class RunAborted(BaseException):
    """Raised inside the planner (from its progress report) when a run is superseded or the node shuts down.
    A BaseException, so a planner's ``except Exception`` does not swallow it."""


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
    """One planner run on a daemon worker thread. It is also the run's :class:`~beacon_planner.base.Progress`.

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


# ---- diagnostics ----------------------------------------------------------------------------------------------------
LEVELS = {"waiting": DiagnosticStatus.OK, "running": DiagnosticStatus.OK, "done": DiagnosticStatus.OK,
          "cancelled": DiagnosticStatus.WARN, "superseded": DiagnosticStatus.OK, "failed": DiagnosticStatus.ERROR}


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def diagnostic_status(name: str, status: RunStatus | None, output_dir: str = "") -> DiagnosticStatus:
    """The node's one DiagnosticStatus: level by state (failed: ERROR, stopped early: WARN), the message, and
    key/values state, run, method, fraction, elapsed_s, eta_s ('' while unknown), the planner's own values, and
    beacons / layout when done or error when failed."""
    if status is None:
        return DiagnosticStatus(level=DiagnosticStatus.OK, name=name, message="idle: call replan to plan",
                                values=[KeyValue(key="state", value="idle"),
                                        KeyValue(key="output_dir", value=output_dir)])
    pairs = [("state", status.state), ("run", status.number), ("method", status.method),
             ("fraction", f"{status.fraction:.4f}"), ("elapsed_s", f"{status.elapsed_s:.2f}"),
             ("eta_s", f"{status.eta_s:.1f}" if math.isfinite(status.eta_s) else ""),
             ("progress_message", status.message), ("output_dir", output_dir)]
    pairs += [(str(k), _text(v)) for k, v in status.values.items()]
    if status.beacons is not None:
        pairs += [("beacons", status.beacons), ("layout", status.layout_path)]
    if status.error:
        pairs.append(("error", status.error))
    keys = set()
    values = []
    for k, v in pairs:  # first wins: a planner value named like ours does not hide the run's state
        if k not in keys:
            keys.add(k)
            values.append(KeyValue(key=k, value=_text(v)))
    message = f"run {status.number} {status.method} {status.state}: {status.message}"
    return DiagnosticStatus(level=LEVELS[status.state], name=name, message=message, hardware_id="", values=values)


# ---- the node -------------------------------------------------------------------------------------------------------
class PlannerNode(Node):
    def __init__(self):
        super().__init__("planner_node")
        self.current: PlanRun | None = None
        self._runs = 0
        self._finished: deque[PlanRun] = deque()
        self._closing = False
        try:
            self._setup()
        except BaseException:
            self.destroy_node()
            raise

    def _setup(self) -> None:
        self.params = declare_parameters(self, PARAMS)
        self.specs = {s.name: s for s in PARAMS}
        self.default_output = default_output_dir(self.get_fully_qualified_name())
        job = build_job(self.params, self.default_output)  # bad start-up parameters: ConfigError -> exit 2
        self.output_dir = str(job.request.out_dir)
        self.layout_pub = self.create_publisher(String, "layout", latched_qos())
        self.markers_pub = self.create_publisher(MarkerArray, "markers", latched_qos())
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(Trigger, "replan", self.on_replan)
        self.create_service(Trigger, "cancel", self.on_cancel)
        self.wake = self.create_guard_condition(self.on_run_finished)
        self.diag_name = f"{self.get_fully_qualified_name().lstrip('/')}: plan"
        self.create_timer(1.0 / self.params["diagnostics_rate"], self.publish_diagnostics)
        self.get_logger().info(f"{job.request.plan.name} ({job.request.floorplan_ref}), profile "
                               f"{job.request.profile.name}, method {job.method}, output {self.output_dir}")
        if self.params["run_on_start"]:
            self.start_run(job)
        self.publish_diagnostics()

    # ---- runs ----
    def current_params(self) -> dict[str, Any]:
        return {name: self.specs[name].check(self.get_parameter(name).value) for name in self.specs}

    def start_run(self, job: PlanJob) -> tuple[PlanRun, PlanRun | None]:
        previous = self.current if self.current is not None and not self.current.status().finished else None
        if previous is not None:
            previous.abort()
        self._runs += 1
        self.output_dir = str(job.request.out_dir)
        run = PlanRun(self._runs, job, after=previous, on_finished=self._worker_finished)
        self.current = run.start()
        r = job.request
        self.get_logger().info(f"run {run.number}: {job.method} on {r.plan.name}, profile {r.profile.name}, "
                               f"beacons {r.beacons or 'default'}, seed {r.seed}"
                               + (f" (after run {previous.number} stops)" if previous is not None else ""))
        return run, previous

    def _worker_finished(self, run: PlanRun) -> None:
        """Worker thread: hand the run to the executor thread."""
        self._finished.append(run)
        if not self._closing:
            try:
                self.wake.trigger()
            except Exception:  # noqa: BLE001 - the node is being destroyed; nothing left to tell
                pass

    def on_run_finished(self) -> None:
        while self._finished:
            run = self._finished.popleft()
            status = run.status()
            log = self.get_logger()
            if status.state == "failed":
                log.error(f"run {run.number} ({run.job.method}) failed: {run.error}")
                if run.error_traceback:
                    log.error(run.error_traceback.rstrip())
            elif run.result is None:  # superseded, or cancelled before it started: nothing to publish
                log.info(f"run {run.number} {status.state}: {status.message}")
            else:
                self.publish_result(run)
        self.publish_diagnostics()

    def publish_result(self, run: PlanRun) -> None:
        result, request = run.result, run.job.request
        layout = published_layout(result.layout, request.out_dir)
        self.layout_pub.publish(layout_to_msg(layout))
        self.markers_pub.publish(scene_markers(request.plan, layout, self.get_clock().now().to_msg(),
                                               self.get_parameter("frame_id").value))
        early = " (stopped early, best so far)" if run.cancelled() else ""
        summary = " ".join(f"{k}={_text(v)}" for k, v in result.summary.items())
        self.get_logger().info(f"run {run.number}: published {layout.count} beacons on {layout.channels} channels "
                               f"from {result.artifacts['layout']}{early}" + (f"; {summary}" if summary else ""))

    # ---- services ----
    def on_replan(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            job = build_job(self.current_params(), self.default_output)
        except ConfigError as exc:
            self.get_logger().warning(f"replan refused: {exc}")
            response.success, response.message = False, str(exc)
            return response
        run, previous = self.start_run(job)
        response.success = True
        response.message = f"run {run.number} started" + (
            f" once superseded run {previous.number} has stopped" if previous is not None else "")
        self.publish_diagnostics()
        return response

    def on_cancel(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        run = self.current
        if run is None or run.status().finished:
            response.success, response.message = False, "no run in progress"
            return response
        run.cancel()
        response.success = True
        response.message = f"run {run.number} stops at its next check, keeping its best layout so far"
        self.get_logger().info(response.message)
        return response

    # ---- diagnostics ----
    def publish_diagnostics(self) -> None:
        status = self.current.status() if self.current is not None else None
        msg = DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()))
        msg.status = [diagnostic_status(self.diag_name, status, self.output_dir)]
        self.diag_pub.publish(msg)

    # ---- shutdown ----
    def on_stop(self) -> None:
        """Called by run_node after the stop signal, before destroy: stop the run, then the last /diagnostics
        (the run aborted, with its checkpoint, or finished)."""
        self._abort_current()
        self.publish_diagnostics()

    def destroy_node(self) -> None:
        self._abort_current()
        super().destroy_node()

    def _abort_current(self) -> None:
        """Abort the running planner (at its next progress report) and wait up to ``shutdown_timeout`` s; once."""
        if self._closing:
            return
        self._closing = True
        run = self.current
        if run is not None:
            run.abort()
            timeout = float(self.params["shutdown_timeout"]) if hasattr(self, "params") else 0.0
            if not run.join(timeout):
                self.get_logger().warning(f"run {run.number} did not stop within {timeout:g} s; leaving it")


def main(args: list[str] | None = None) -> int:
    ensure_ros_environment()
    return run_node(PlannerNode, args, program="planner_node")


if __name__ == "__main__":
    run_entry_point(__name__)
