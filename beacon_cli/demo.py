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
``beacon demo``: plan a layout, run the whole node graph, record it, evaluate the bag, write a report.

Steps (each printed as it runs):

1. plan — the joint planner (Schaff et al.) on the floor plan with a short wall-clock budget, cached under
   ``runs/.cache/`` by its inputs (floor plan content, profile, budget, seed), so a second demo reuses it. With
   ``--skip-plan`` the newest cached joint plan for the floor plan is reused, else the shipped demo layout gets a
   quickly trained network (also cached). A log-distance layout for the SBL/LSE localizers comes from the grid
   planner.
2. run — ``config/graphs/demo.yaml`` through :mod:`beacon_cli.launcher` on a ROS domain of its own: two field nodes,
   four localizers, the recorder; ``--duration`` seconds are counted from the moment every localizer has published
   its first pose (start-up on a loaded machine takes a while), and the running error of every localizer is printed
   every few seconds.
3. stop — every node is stopped (recorder last) and the bag is closed.
4. report — ``beacon bag-eval`` on the bag, then ``runs/<timestamp>/`` with report.json, report.md and pictures.

Ctrl-C at any point stops every process and keeps what was finished (the plan cache, the bag so far, the report
of what was recorded).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from beacon_sim.errors import ConfigError
from beacon_sim.resources import config_dir, interference_profile_for

DEMO_GRAPH = "graphs/demo.yaml"
DEMO_LAYOUT = "layouts/office_demo.yaml"
POSE_TOPICS = {"/ground_truth": ["/pose_net", "/pose_net_tracked", "/pose_bayes"],
               "/ld/ground_truth": ["/ld/pose_sbl", "/ld/pose_lse"]}
RSS_TOPICS = {"/ground_truth": "/rss", "/ld/ground_truth": "/ld/rss"}


@dataclass
class DemoOptions:
    floorplan: str = "office"
    duration: float = 60.0
    skip_plan: bool = False
    out: Path | None = None
    plan_minutes: float = 3.0
    seed: int = 0
    domain: int | None = None
    cache: Path = Path("runs/.cache")
    ld_beacons: int = 10
    quiet: bool = False
    startup_timeout: float = 180.0


def say(message: str) -> None:
    print(message, flush=True)


def _cache_key(**inputs) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ---- step 1: plan ---------------------------------------------------------------------------------------------------
def plan_layouts(opts: DemoOptions, run_dir: Path, progress_factory) -> dict:
    """Return {'layout', 'model', 'ld_layout'} (paths) for the graph."""
    from beacon_planner.base import PlanRequest, run_planner
    from beacon_planner.joint import train_for_layout
    from beacon_sim.layout import load_layout
    from beacon_sim.scene import find_floorplan, find_profile

    plan = find_floorplan(opts.floorplan)
    profile_name = interference_profile_for(plan.units)
    profile = find_profile(profile_name)
    cache = opts.cache
    joint_key = _cache_key(kind="joint", plan=plan.content_hash, profile=profile.summary(),
                           minutes=opts.plan_minutes, seed=opts.seed)
    joint_dir = cache / f"joint-{plan.name}-{joint_key}"
    out: dict = {}

    def done(d: Path) -> bool:
        return (d / "layout.yaml").is_file() and (d / "model.pt").is_file()

    if opts.skip_plan:
        cached = sorted((d for d in cache.glob(f"joint-{plan.name}-*") if done(d)),
                        key=lambda d: (d / "model.pt").stat().st_mtime)
        if cached:
            joint_dir = cached[-1]
            say(f"[plan] --skip-plan: reusing the cached joint plan {joint_dir}")
        else:
            shipped = config_dir() / DEMO_LAYOUT
            if plan.name != "office" or not shipped.is_file():
                raise ConfigError("--skip-plan", None, f"no cached joint plan for {plan.name} under {cache}; run "
                                                       f"the demo once without --skip-plan")
            layout = load_layout(shipped)
            key = _cache_key(kind="shipped", layout=layout.to_dict(), seed=opts.seed)
            joint_dir = cache / f"shipped-{plan.name}-{key}"
            if done(joint_dir):
                say(f"[plan] --skip-plan: shipped layout with its cached network ({joint_dir})")
            else:
                say(f"[plan] --skip-plan: training a network for the shipped layout ({layout.count} beacons)")
                request = PlanRequest(plan=plan, profile=profile, floorplan_ref=opts.floorplan,
                                      propagation_ref=profile_name, out_dir=_fresh(joint_dir), seed=opts.seed,
                                      options={"minutes": 0.75})
                with progress_factory("train net") as bar:
                    train_for_layout(request, layout, bar)
    elif done(joint_dir):
        say(f"[plan] reusing the cached joint plan for these inputs ({joint_dir})")
    else:
        say(f"[plan] joint placement + network training on {plan.name}, {opts.plan_minutes:g} min budget")
        request = PlanRequest(plan=plan, profile=profile, floorplan_ref=opts.floorplan, propagation_ref=profile_name,
                              out_dir=_fresh(joint_dir), seed=opts.seed, options={"minutes": opts.plan_minutes})
        with progress_factory("plan joint") as bar:
            run_planner("joint", request, bar)
    if not done(joint_dir):
        raise ConfigError(str(joint_dir), None, "planning stopped before the layout and network were written")
    out["layout"] = joint_dir / "layout.yaml"
    out["model"] = joint_dir / "model.pt"
    lay = load_layout(out["layout"])
    say(f"[plan] layout: {lay.count} beacons on {lay.channels} channels"
        + (f", held-out RMSE {lay.metadata['heldout_rmse']:.3g}" if "heldout_rmse" in lay.metadata else ""))

    if plan.units == "m":
        ld_profile = find_profile("log_distance")
        request = PlanRequest(plan=plan, profile=ld_profile, floorplan_ref=opts.floorplan,
                              propagation_ref="log_distance", out_dir=run_dir / "plan_ld", beacons=opts.ld_beacons,
                              channels=opts.ld_beacons, seed=opts.seed)
        run_planner("grid", request)
        out["ld_layout"] = run_dir / "plan_ld" / "layout.yaml"
        say(f"[plan] log-distance layout: {opts.ld_beacons} beacons on a grid (for sbl and lse)")
    shutil.copytree(joint_dir, run_dir / "plan_joint", ignore=shutil.ignore_patterns("checkpoint.pt"),
                    dirs_exist_ok=True)
    return out


def _fresh(path: Path) -> Path:
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


# ---- step 2: live error monitor -------------------------------------------------------------------------------------
@dataclass
class RunningError:
    count: int = 0
    sum_sq: float = 0.0
    last: float = float("nan")

    def add(self, err: float) -> None:
        self.count += 1
        self.sum_sq += err * err
        self.last = err

    @property
    def rmse(self) -> float:
        return math.sqrt(self.sum_sq / self.count) if self.count else float("nan")


class LiveMonitor:
    """Subscribes to the ground truths and pose topics in this process; pairs them by stamp."""

    def __init__(self, truth_topics: dict[str, list[str]]):
        from beacon_sim.ros_interface import stream_qos  # imports rclpy with the environment set
        import rclpy
        from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("demo_monitor", context=self.context)
        self.truth: dict[str, dict[int, tuple[float, float]]] = {t: {} for t in truth_topics}
        self.errors: dict[str, RunningError] = {}
        self.lock = threading.Lock()
        for truth_topic, poses in truth_topics.items():
            self.node.create_subscription(PoseStamped, truth_topic,
                                          lambda m, t=truth_topic: self._on_truth(t, m), stream_qos(50))
            for pose_topic in poses:
                self.errors[pose_topic] = RunningError()
                self.node.create_subscription(PoseWithCovarianceStamped, pose_topic,
                                              lambda m, t=truth_topic, p=pose_topic: self._on_pose(t, p, m),
                                              stream_qos(50))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - shutdown races end the spin
            pass

    @staticmethod
    def _key(stamp) -> int:
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    def _on_truth(self, topic: str, msg) -> None:
        with self.lock:
            table = self.truth[topic]
            table[self._key(msg.header.stamp)] = (msg.pose.position.x, msg.pose.position.y)
            if len(table) > 2000:
                for k in sorted(table)[:1000]:
                    del table[k]

    def _on_pose(self, truth_topic: str, pose_topic: str, msg) -> None:
        with self.lock:
            truth = self.truth[truth_topic].get(self._key(msg.header.stamp))
            if truth is not None:
                p = msg.pose.pose.position
                self.errors[pose_topic].add(math.hypot(p.x - truth[0], p.y - truth[1]))

    def waiting_for(self) -> list[str]:
        """Pose topics that have not yet delivered a pose paired with its ground truth."""
        with self.lock:
            return [topic for topic, e in self.errors.items() if e.count == 0]

    def line(self, elapsed: float) -> str:
        with self.lock:
            parts = [f"{topic.rsplit('/', 1)[-1].replace('pose_', '')} "
                     + (f"{e.rmse:6.2f} m ({e.count})" if e.count else "   --   ")
                     for topic, e in self.errors.items()]
        return f"[run] t={elapsed:5.1f}s  running RMSE: " + " | ".join(parts)

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            import rclpy
            rclpy.try_shutdown(context=self.context)


# ---- the whole demo -------------------------------------------------------------------------------------------------
def choose_domain() -> int:
    return 1 + (os.getpid() * 13 + int(time.time())) % 100


def wait_until_publishing(launcher, monitor: LiveMonitor, timeout: float) -> None:
    """
    Block until every localizer has published a pose, so ``--duration`` counts localization, not start-up.

    Nodes import torch and build their grids first; on a loaded machine that takes seconds. After ``timeout`` the run
    goes on with a warning naming the silent topics (their report rows will say how little they delivered).
    """
    t0 = time.monotonic()
    while (silent := monitor.waiting_for()):
        launcher.check()
        if time.monotonic() - t0 > timeout:
            say(f"[run] warning: no pose yet on {', '.join(silent)} after {timeout:.0f} s; running anyway")
            return
        time.sleep(0.1)
    say(f"[run] all localizers publishing after {time.monotonic() - t0:.1f} s")


def run_demo(opts: DemoOptions, progress_factory) -> Path:
    from beacon_cli.launcher import Launcher, NodeDied, load_graph, save_graph

    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = Path(opts.out) if opts.out else Path("runs") / stamp
    if run_dir.exists() and any(run_dir.iterdir()):
        raise ConfigError("--out", None, f"{run_dir} exists and is not empty")
    run_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    inputs = plan_layouts(opts, run_dir, progress_factory)
    truth_topics = {t: p for t, p in POSE_TOPICS.items() if t == "/ground_truth" or "ld_layout" in inputs}
    variables = {"floorplan": opts.floorplan, "layout": str(inputs["layout"].resolve()),
                 "model": str(inputs["model"].resolve()), "ld_layout": str(inputs.get("ld_layout", "")),
                 "bag": str((run_dir / "bag").resolve()), "seed": opts.seed}
    graph = load_graph(config_dir() / DEMO_GRAPH, variables)
    if "ld_layout" not in inputs:  # NBP maps: no log-distance system
        graph = type(graph)(tuple(n for n in graph.nodes if n.namespace != "ld"), graph.domain, graph.source)
    domain = opts.domain if opts.domain is not None else choose_domain()
    save_graph(graph, run_dir / "graph.yaml")
    say(f"[run] starting {len(graph.nodes)} nodes on ROS domain {domain} (logs in {run_dir / 'logs'})")
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    monitor = None
    interrupted = False
    launcher = Launcher(graph, run_dir / "logs", domain=domain)
    try:
        launcher.start()
        monitor = LiveMonitor(truth_topics)
        wait_until_publishing(launcher, monitor, opts.startup_timeout)
        t0 = time.monotonic()
        next_print = t0 + 5.0
        while time.monotonic() - t0 < opts.duration:
            launcher.check()
            time.sleep(0.2)
            if time.monotonic() >= next_print:
                say(monitor.line(time.monotonic() - t0))
                next_print += 5.0
    except KeyboardInterrupt:
        interrupted = True
        say("[run] interrupted: stopping every node")
    except NodeDied as exc:
        say(f"[run] {exc}")
        interrupted = True
    finally:
        if monitor is not None:
            monitor.close()
        codes = launcher.stop()
    bad = {k: v for k, v in codes.items() if v not in (0, None)}
    say("[stop] all nodes stopped" + (f" (non-zero exits: {bad})" if bad else " cleanly"))
    from .demo_report import write_demo_report
    summary = write_demo_report(run_dir, truth_topics, RSS_TOPICS, inputs, opts,
                                elapsed=time.monotonic() - t_start, interrupted=interrupted, exit_codes=codes)
    print(summary, flush=True)
    say(f"[report] {run_dir}")
    return run_dir
