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
``planner_node``: run a beacon planner in the background and publish the layout it finds.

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

The run happens on a worker thread (:class:`~beacon_planner.plan_run.PlanRun`, free of ROS, like the request
building); the executor thread keeps answering services and publishing diagnostics, and it alone touches ROS
entities (the worker wakes it through a guard condition). Shutdown (Ctrl-C, SIGTERM) aborts the worker at its next
progress report, publishes the final diagnostics and exits 0.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

from beacon_sim.errors import ConfigError
from beacon_sim.ros_env import ensure_ros_environment, run_entry_point
from beacon_sim.ros_interface import (ParamSpec, declare_parameters, latched_qos, layout_to_msg,
                                      run_node, scene_markers)

from .plan_run import PLANNERS, PlanJob, PlanRun, RunStatus, build_job, default_output_dir, published_layout

from rclpy.node import Node  # noqa: E402 - after ros_interface, which prepares the ROS environment
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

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

# ---- diagnostics ----------------------------------------------------------------------------------------------------
LEVELS = {"waiting": DiagnosticStatus.OK, "running": DiagnosticStatus.OK, "done": DiagnosticStatus.OK,
          "cancelled": DiagnosticStatus.WARN, "superseded": DiagnosticStatus.OK, "failed": DiagnosticStatus.ERROR}


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def diagnostic_status(name: str, status: RunStatus | None, output_dir: str = "") -> DiagnosticStatus:
    """
    Build the node's one DiagnosticStatus.

    Level by state (failed: ERROR, stopped early: WARN), the message, and key/values state, run, method, fraction,
    elapsed_s, eta_s ('' while unknown), the planner's own values, and beacons / layout when done or error when
    failed.
    """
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
        """
        Stop the run, then publish the last /diagnostics.

        Called by run_node after the stop signal, before destroy: stop the run, then the last /diagnostics
        (the run aborted, with its checkpoint, or finished).
        """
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
