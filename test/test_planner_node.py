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
Tests of planner_node.

planner_node: options and requests from parameters, the worker run in-process, and the node as a real subprocess
over DDS (with field_node picking its layout up live).
"""
from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from beacon_planner.base import PlanRequest, PlanResult
from beacon_planner.plan_run import (PlanRun, build_job, default_output_dir, method_options, node_error_text,
                                     published_layout)
from beacon_planner.planner_node import PARAMS, diagnostic_status
from beacon_sim.errors import ConfigError
from beacon_sim.scene import default_layout
from beacon_sim.layout import Layout, layout_from_yaml, load_layout
from beacon_sim.scene import find_floorplan, find_profile

from ros_helpers import WAIT_S, NodeProcess, ros_graph, run_to_exit  # noqa: F401 - ros_graph is a fixture

from beacon_sim.ros_interface import latched_qos, rss_from_msg, stream_qos
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

DEFAULTS = {s.name: s.default for s in PARAMS}
TINY_PLAN = """name: tiny
units: map
extent: {width: 1.0, height: 0.7}
walls:
  - [0.5, 0, 0.5, 0.4]
candidates: {grid: [6, 5]}
"""


# ---- options and requests ---------------------------------------------------------------------------------------
def test_method_options_are_the_method_flags_typed_and_defaulted():
    from beacon_planner.apec import ApecOptions
    from beacon_planner.apec_model import ApecConfig
    from beacon_planner.options import options_from
    assert method_options("grid") == {}  # the method fills in its defaults
    assert method_options("grid", "{snap: free}") == {"snap": "free"}
    assert method_options("grid", '{"snap": "free"}') == {"snap": "free"}  # JSON is YAML
    apec = method_options("apec", "{max-router-sets: 50, exhaustive: true, rho: 0.25, batch: null}")
    assert apec == {"max_router_sets": 50, "exhaustive": True, "rho": 0.25}  # null: the method's default
    full = options_from(ApecOptions, apec)
    assert full.batch == ApecConfig.batch and full.routers is None and full.max_router_sets == 50
    assert method_options("apec", "{exhaustive: false}") == {"exhaustive": False}
    joint = method_options("joint", "{reg: 'fixed:0.1'}", {"minutes": 0.0, "iterations": 30})
    assert joint == {"iterations": 30, "reg": "fixed:0.1"}  # a budget parameter 0: unset
    zoom = method_options("nu-sbl", "{zoom: [[0, 0, 10, 10], [1, 1, 5, 5]], power_min: -10}")["zoom"]
    assert zoom == [[0, 0, 10, 10], [1, 1, 5, 5]]  # as `--zoom` twice (parse_zones reads numbers and strings)


@pytest.mark.parametrize("method, text, budget, expected", [
    ("grid", "{snapp: free}", None, "parameter options: snapp: not an option of method grid (its options: snap)"),
    ("grid", "{snap: nowhere}", None, "parameter options: snap: expected one of candidates, free, got 'nowhere'"),
    ("apec", "{rho: abc}", None, "parameter options: rho: expected a finite number, got 'abc'"),
    ("apec", "{routers: 2.5}", None, "parameter options: routers: expected an integer, got 2.5"),
    ("joint", "{robust: 9}", None, "parameter options: robust: must be in [0, 8], got 9"),
    ("nu-sbl", "{target-moves: 1.5}", None, "parameter options: target-moves: must be in [0, 1], got 1.5"),
    ("apec", "{exhaustive: 1}", None, "parameter options: exhaustive: expected true or false, got 1"),
    ("grid", "[snap, free]", None, "parameter options: expected a mapping of option: value"),
    ("grid", "{snap: [free]}", None, "parameter options: snap: expected a string, got ['free']"),
    ("grid", "{snap: [", None, "parameter options: line 1: invalid YAML"),
    ("apec", "{max_router_sets: 5, max-router-sets: 6}", None, "max-router-sets: given twice"),
    ("grid", "", {"iterations": 5}, "parameter iterations: method grid has no iterations budget"),
    ("joint", "{iterations: 5}", {"iterations": 9}, "parameter options: iterations: iterations is also set by "
     "parameter iterations"),
    ("nope", "", None, "parameter method: unknown planner 'nope'"),
])
def test_bad_options_are_one_line_config_errors(method, text, budget, expected):
    with pytest.raises(ConfigError) as err:
        method_options(method, text, budget)
    assert expected in str(err.value) and "\n" not in str(err.value)


def test_job_refers_to_shipped_inputs_by_name_files_absolutely_and_picks_the_method_profile(tmp_path, nbp_maps,
                                                                                            monkeypatch):
    job = build_job({**DEFAULTS, "output_dir": str(tmp_path / "a")}, tmp_path / "unused")
    r = job.request
    assert (job.method, r.floorplan_ref, r.propagation_ref, r.beacons, r.channels) == (
        "grid", "office", "nbp_metric", 16, None)  # nbp_paper on a plan in metres becomes nbp_metric
    assert r.out_dir == tmp_path / "a" and r.out_dir.is_dir()
    (tmp_path / "tiny.yaml").write_text(TINY_PLAN)
    monkeypatch.chdir(tmp_path)
    job = build_job({**DEFAULTS, "floorplan": "tiny.yaml", "beacons": 0, "method": "apec",
                     "options": "{routers: 2}"}, Path("out"))
    assert job.request.floorplan_ref == str(tmp_path / "tiny.yaml")  # relative path -> absolute
    assert job.request.propagation_ref == "log_distance" and job.request.beacons is None
    assert job.request.out_dir == tmp_path / "out" and job.request.options["routers"] == 2
    nbp = build_job({**DEFAULTS, "floorplan": str(nbp_maps / "map1.txt"), "floorplan_scale": 0.002}, tmp_path)
    assert nbp.request.propagation_ref == "nbp_paper" and nbp.scale == 0.002
    assert nbp.request.plan.width == pytest.approx(2.0)
    monkeypatch.setenv("ROS_HOME", str(tmp_path / "ros"))
    assert default_output_dir("/robot/planner") == tmp_path / "ros" / "beacon_planner" / "robot_planner"

    (tmp_path / "a_file").write_text("")
    for params, expected in [({"output_dir": str(tmp_path / "a_file")}, "parameter output_dir: "),
                             ({"propagation": "nope"}, "parameter propagation: propagation 'nope' not found"),
                             ({"channels": 4}, "parameter channels: 4 channels, but profile nbp_metric has 8")]:
        with pytest.raises(ConfigError, match=expected):
            build_job({**DEFAULTS, **params}, tmp_path)


def test_planner_errors_name_node_parameters():
    assert node_error_text(ConfigError("--beacons", None, "needs a count")) == "parameter beacons: needs a count"
    assert node_error_text(ConfigError("--max-router-sets", None, "too big")) == (
        "parameter options: max_router_sets: too big")
    assert node_error_text(ConfigError("plan.yaml", "walls[1]", "bad")) == "plan.yaml: walls[1]: bad"
    assert node_error_text(ZeroDivisionError("division by zero")) == "ZeroDivisionError: division by zero"


# ---- the worker, in-process ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SteppedJob:
    """
    A planner that reports ``steps`` progress points, each after ``gate`` lets it, stopping when cancelled.

    Its layout has as many beacons as steps completed (so an early stop is visible).
    """

    request: PlanRequest
    gate: threading.Semaphore
    steps: int = 4
    fail: bool = False
    method: str = "stepped"

    def execute(self, progress) -> PlanResult:
        done = 0
        for k in range(self.steps):
            self.gate.acquire()
            if progress.cancelled():
                break
            if self.fail:
                raise ConfigError("--beacons", None, "cannot place that many")
            done = k + 1
            progress(done / self.steps, f"step {done}", objective=10.0 - done)
        pos = np.column_stack([np.linspace(1, 5, max(done, 1)), np.full(max(done, 1), 2.0)])
        layout = Layout(pos, np.zeros(len(pos), int), np.zeros(len(pos)), channels=8, model="model.pt")
        return PlanResult(layout, {"layout": self.request.out_dir / "layout.yaml"})


def _wait(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def _request(tmp_path) -> PlanRequest:
    return build_job({**DEFAULTS, "output_dir": str(tmp_path)}, tmp_path).request


def test_run_reports_progress_then_keeps_its_best_result_when_cancelled(tmp_path):
    gate = threading.Semaphore(0)
    finished = []
    now = [100.0]
    run = PlanRun(1, SteppedJob(_request(tmp_path), gate), on_finished=finished.append, clock=lambda: now[0])
    assert run.status().state == "waiting"
    run.start()
    _wait(lambda: run.status().state == "running")
    now[0] += 2.0
    gate.release()
    _wait(lambda: run.status().fraction == 0.25)
    s = run.status()
    assert (s.message, s.values, s.elapsed_s) == ("step 1", {"objective": 9.0}, 2.0)
    assert s.eta_s == pytest.approx(6.0)  # linear: 2 s for a quarter, 6 s to go
    values = {v.key: v.value for v in diagnostic_status("planner: plan", s, "/out").values}
    assert values["state"] == "running" and values["eta_s"] == "6.0" and values["objective"] == "9"
    run.cancel()
    gate.release()
    assert run.join(10.0) and finished == [run]
    s = run.status()
    assert s.state == "cancelled" and s.beacons == 1 and run.result.layout.count == 1
    assert diagnostic_status("x", s).level == DiagnosticStatus.WARN
    # The message's layout points at the model by absolute path.
    assert published_layout(run.result.layout, tmp_path).model == str((tmp_path / "model.pt").resolve())


def test_superseded_run_is_aborted_and_the_next_starts_after_it(tmp_path):
    gate = threading.Semaphore(0)
    first = PlanRun(1, SteppedJob(_request(tmp_path), gate)).start()
    gate.release()
    _wait(lambda: first.status().fraction == 0.25)
    second_gate = threading.Semaphore(0)
    second = PlanRun(2, SteppedJob(_request(tmp_path), second_gate), after=first)
    first.abort()
    second.start()
    assert second.status().state == "waiting"  # the first is blocked at its gate: the second waits
    gate.release()  # the first reports once more, which raises RunAborted inside it
    assert first.join(10.0)
    assert first.status().state == "superseded" and first.result is None
    third = PlanRun(3, SteppedJob(_request(tmp_path), threading.Semaphore(4)), after=second).start()
    third.cancel()  # cancelled while waiting: it never starts, and has nothing to keep
    for _ in range(4):
        second_gate.release()
    assert second.join(10.0) and second.status().state == "done" and second.result.layout.count == 4
    assert second.status().fraction == 1.0 and second.status().eta_s == 0.0
    assert third.join(10.0) and third.status().state == "cancelled" and third.result is None
    assert third.status().message == "stopped before it started"


def test_failed_run_reports_an_error_level_status(tmp_path):
    gate = threading.Semaphore(5)
    run = PlanRun(3, SteppedJob(_request(tmp_path), gate, fail=True)).start()
    assert run.join(10.0)
    s = run.status()
    assert s.state == "failed" and s.error == "parameter beacons: cannot place that many" and run.result is None
    status = diagnostic_status("x", s)
    assert status.level == DiagnosticStatus.ERROR and "cannot place" in status.message
    assert {v.key: v.value for v in status.values}["error"] == s.error


def test_real_grid_run_saves_the_layout_it_reports(tmp_path):
    job = build_job({**DEFAULTS, "beacons": 6, "seed": 3, "output_dir": str(tmp_path)}, tmp_path)
    run = PlanRun(1, job).start()
    assert run.join(30.0) and run.status().state == "done", run.error
    saved = load_layout(tmp_path / "layout.yaml")
    assert saved.count == 6 and saved.metadata["planner"] == "grid" and saved.metadata["seed"] == 3
    np.testing.assert_allclose(saved.positions, run.result.layout.positions, atol=1e-6)


# ---- the node as a subprocess --------------------------------------------------------------------------------------
def _diag(msgs: list, name: str = "planner_node: plan") -> list[tuple[DiagnosticStatus, dict]]:
    return [(s, {v.key: v.value for v in s.values}) for m in msgs for s in m.status if s.name == name]


def _call(g, client, request, timeout=WAIT_S):
    assert client.wait_for_service(timeout_sec=timeout), f"{client.srv_name} not available"
    future = client.call_async(request)
    assert g.spin_until(future.done, timeout), f"{client.srv_name} did not answer"
    return future.result()


def _set(g, params: dict, node: str = "planner_node"):
    client = g.node.create_client(SetParameters, f"/{node}/set_parameters")
    reply = _call(g, client, SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                               for k, v in params.items()]))
    assert all(r.successful for r in reply.results), [r.reason for r in reply.results]


def _trigger(g, name: str) -> Trigger.Response:
    return _call(g, g.node.create_client(Trigger, name), Trigger.Request())


def _state(diags: list, state: str, run: int):
    return lambda: any(v.get("state") == state and v.get("run") == str(run) for _, v in _diag(diags))


@pytest.mark.timeout(120)
def test_layout_latched_diagnostics_replan_and_a_failed_run(ros_graph, tmp_path):
    g = ros_graph
    diags = g.collect(DiagnosticArray, "/diagnostics", 50)
    out = tmp_path / "out"
    params = {"beacons": 5, "seed": 1, "output_dir": str(out)}
    plan, profile = find_floorplan("office"), find_profile("nbp_metric")
    with NodeProcess("planner_node", tmp_path, params=params) as node:
        assert g.spin_until(_state(diags, "done", 1)), node.output()
        # A subscriber that joins after the run still gets the layout (transient local): the file's YAML, valid.
        layouts = g.collect(String, "layout", latched_qos())
        markers = g.collect(MarkerArray, "markers", latched_qos())
        assert g.wait_for_messages(layouts) and g.wait_for_messages(markers), node.output()
        first = layout_from_yaml(layouts[-1].data).validate(plan, profile)
        assert first.to_dict() == load_layout(out / "layout.yaml").to_dict()
        assert first.count == 5 and first.floorplan == "office" and first.metadata["seed"] == 1
        assert sum(m.ns == "beacons" for m in markers[-1].markers) == 5
        status, values = _diag(diags)[-1]
        assert status.level == DiagnosticStatus.OK and values["beacons"] == "5" and values["fraction"] == "1.0000"
        assert values["layout"] == str(out / "layout.yaml") and values["method"] == "grid"

        # Changed parameters apply at the next replan: a new layout, published and saved.
        _set(g, {"beacons": 7, "seed": 2})
        reply = _trigger(g, "replan")
        assert reply.success and "run 2" in reply.message, reply.message
        assert g.spin_until(lambda: layout_from_yaml(layouts[-1].data).count == 7), node.output()
        assert load_layout(out / "layout.yaml").count == 7
        assert g.spin_until(_state(diags, "done", 2))

        # A planner failure (more beacons than the 160 candidate sites) is an ERROR on /diagnostics; the node keeps
        # serving.
        _set(g, {"beacons": len(plan.candidates) + 1})
        assert _trigger(g, "replan").success
        assert g.spin_until(_state(diags, "failed", 3)), node.output()
        status, values = [d for d in _diag(diags) if d[1].get("run") == "3"][-1]
        assert status.level == DiagnosticStatus.ERROR and values["error"].startswith("parameter beacons: ")
        # Bad options: the replan is refused with the reason; nothing runs.
        _set(g, {"beacons": 4, "options": "{snapp: free}"})
        reply = _trigger(g, "replan")
        assert not reply.success and "snapp: not an option of method grid" in reply.message
        assert not _trigger(g, "cancel").success  # nothing running
        _set(g, {"options": "{snap: free}"})
        assert _trigger(g, "replan").success
        assert g.spin_until(lambda: layout_from_yaml(layouts[-1].data).count == 4), node.output()
        assert layout_from_yaml(layouts[-1].data).metadata["snap"] == "free"
        assert node.alive
        assert node.stop(signal.SIGTERM) == 0
    err = node.stderr()
    assert "run 3 (grid) failed: parameter beacons:" in err and "Traceback" not in err


@pytest.mark.timeout(120)
def test_field_node_switches_to_the_planner_layout(ros_graph, tmp_path):
    g = ros_graph
    rss = g.collect(JointState, "rss", stream_qos(50))
    field_params = {"propagation": "log_distance", "rate": 20.0}
    with NodeProcess("field_node", tmp_path, params=field_params) as field:
        assert g.wait_for_messages(rss, 3), field.output()
        own = default_layout(find_floorplan("office"), find_profile("log_distance")).count
        assert len(rss[-1].position) == own != 5  # the field node's own default layout, one entry per beacon
        planner_params = {"propagation": "log_distance", "beacons": 5, "output_dir": str(tmp_path / "out")}
        with NodeProcess("planner_node", tmp_path, params=planner_params) as planner:
            assert g.spin_until(lambda: len(rss[-1].position) == 5), planner.output() + field.output()
            start = len(rss)
            assert g.wait_for_messages(rss, start + 3)
            assert all(len(m.position) == 5 and np.all(np.isfinite(rss_from_msg(m))) for m in rss[start:])
            assert [*rss[-1].name] == [f"b{i}" for i in range(5)]
            assert planner.stop() == 0
        assert field.stop() == 0
    assert "new layout: 5 beacons" in field.stderr()


@pytest.mark.timeout(150)
def test_joint_replan_supersedes_cancel_keeps_the_best_layout_and_sigint_stops_a_run(ros_graph, tmp_path):
    (tmp_path / "tiny.yaml").write_text(TINY_PLAN)
    g = ros_graph
    diags = g.collect(DiagnosticArray, "/diagnostics", 100)
    layouts = g.collect(String, "layout", latched_qos())
    params = {"floorplan": str(tmp_path / "tiny.yaml"), "propagation": "nbp_paper", "method": "joint", "beacons": 0,
              "iterations": 1000, "output_dir": str(tmp_path / "out")}

    def training(run):  # the trainer's reports (it logs at iteration 0 once set up, then every 20 iterations)
        return lambda: any(v.get("run") == str(run) and v.get("state") == "running" and "rmse" in v
                           for _, v in _diag(diags))

    with NodeProcess("planner_node", tmp_path, params=params) as node:
        assert g.spin_until(training(1), 60.0), node.output()
        values = [v for _, v in _diag(diags) if "rmse" in v][-1]
        assert {"loss", "beacons", "eta_s", "elapsed_s"} <= set(values)
        assert float(values["elapsed_s"]) > 0 and values["progress_message"].startswith("joint it ")

        reply = _trigger(g, "replan")  # run 1 is superseded: aborted at its next report, never published
        assert reply.success and "once superseded run 1 has stopped" in reply.message, reply.message
        assert g.spin_until(lambda: "run 1 superseded" in node.stderr(), 60.0), node.output()
        assert g.spin_until(_state(diags, "running", 2), 10.0), node.output()

        reply = _trigger(g, "cancel")  # run 2 stops early and keeps its best layout so far
        assert reply.success, reply.message
        assert g.spin_until(_state(diags, "cancelled", 2), 60.0), node.output()
        assert g.wait_for_messages(layouts), node.output()
        assert len(layouts) == 1 and _diag(diags)[-1][0].level == DiagnosticStatus.WARN
        layout = layout_from_yaml(layouts[-1].data).validate(find_floorplan(tmp_path / "tiny.yaml"),
                                                             find_profile("nbp_paper"))
        assert layout.metadata["complete"] is False and layout.metadata["iterations"] < 1000
        assert Path(layout.model).is_absolute() and Path(layout.model) == tmp_path / "out" / "model.pt"
        assert Path(layout.model).is_file() and load_layout(tmp_path / "out" / "layout.yaml").model == "model.pt"

        assert _trigger(g, "replan").success
        assert g.spin_until(_state(diags, "running", 3), 10.0), node.output()
        t0 = time.monotonic()
        assert node.stop(signal.SIGINT) == 0
        assert time.monotonic() - t0 < 10.0  # the run was aborted, not waited for
    assert "Traceback" not in node.stderr()


@pytest.mark.timeout(90)
@pytest.mark.parametrize("params, expected", [
    ({"options": "{snapp: free}"}, "parameter options: snapp: not an option of method grid"),
    ({"method": "annealing"}, "parameter method: must be one of"),
    ({"floorplan": "atlantis"}, "parameter floorplan: floorplan 'atlantis' not found"),
])
def test_bad_parameters_exit_2_with_one_line(tmp_path, ros_domain, params, expected):
    proc = run_to_exit("planner_node", tmp_path, params={**params, "output_dir": str(tmp_path / "out")})
    lines = [ln for ln in proc.stderr().splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.output()
    assert len(lines) == 1 and expected in lines[0], lines
