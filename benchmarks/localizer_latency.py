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
Per-estimate latency of every localizer and end-to-end throughput of ``localizer_node`` across processes.

Scenes
  * ``square40 n=16``: the NU-SBL paper's 40 m x 40 m open square, profile ``sbl_paper``, 16 beacons on a 4 x 4
    lattice snapped to the 2 m candidate grid.
  * ``map1 grid-b n=180``: Schaff et al.'s Map 1 (``../shared/reference/nbp_maps/map1.txt``), profile
    ``nbp_paper`` (interference, 8 channels), handcrafted layout B (180 beacons). ``lse`` needs a log-distance
    profile, so it is not run there.

Per method (sbl, lse, knn, bayes, bayes + particle filter, net): build time; single-message latency (one reading
per ``estimate`` call; p50 / p99 over ``--single`` calls after a warm-up); batched latency (``--batch`` readings per
call, time / readings; p50 / p99 over ``--repeats`` calls); the RMSE of the batched estimates as a sanity check.
The particle filter steps one reading at a time (its batched figure is its single figure). ``net`` is a network of
the ``fast`` training profile (the planner's default architecture) trained for a few hundred iterations here: its
accuracy means nothing, its latency is that of the real network.

Goals (NU-SBL reports 2-3 ms SBL and 16-18 ms LSE for n = 16): single-estimate p50 <= 1 ms for sbl, lse and net,
<= 5 ms for bayes. A miss is reported with the factor by which the goal is missed.

Partial readings: every method again on readings that each keep a random half of their entries (each reading its
own subset, the hardest case for anything cached per subset); goal: p50 within 2x of the full-reading figure.

Throughput: ``localizer_node`` runs as a subprocess (square40 n=16, sbl and bayes), a publisher subprocess (this
script with ``--blast``) sends RSS at each rate of ``--rates`` for ``--seconds``, and this process receives the
poses: poses/s, poses missing, the node's queue (peak over the run, from /diagnostics) and drops, and the RSS-stamp
to pose-receipt latency. "keeps up" = every reading answered, nothing dropped, and the queue peak (the largest batch
waiting) below half its capacity: the queue drains instead of growing into the overflow. Then the same for a
stream of one-beacon messages (``bayes per_beacon``: each reading its own message and stamp, as a BLE scanner
sends them, the node estimating from its 1 s window) at ``--beacon-rate`` readings/s, with a pose per message and
with ``publish_rate`` 20 Hz (then "keeps up" = nothing dropped, the queue drains, the last pose has the last
reading's stamp).

Start-up (goal: first pose <= 3 s after process start for bayes / sbl / lse on the office floor, <= 5 s for net):
a field node publishes already (office floor: ``office_demo``, interference profile, for bayes / sbl / knn / net; a
log-distance twin of it for lse, which needs one); each localizer is started ``--starts`` times as its console
script, and the time from ``Popen`` to the first pose received here is recorded (imports, parameters, scene, the
first build, discovery, the first reading), with the time to its first log line (everything but discovery and the
first reading). ``net`` uses the tiny net of the latency part (its latency, not its accuracy, matters).

    python benchmarks/localizer_latency.py [--quick] [--no-node] [--starts N] [--startup-only] [--reference DIR]
                                           [--out FILE]

Prints tables and writes JSON (default ``benchmarks/results/localizer_latency.json``). Timings are wall-clock on
whatever else the machine runs: the JSON records the load average.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from beacon_localizer.base import build_estimator  # noqa: E402
from beacon_localizer.tracking import ParticleFilter  # noqa: E402
from beacon_planner.base import PlanRequest, run_planner  # noqa: E402
from beacon_planner.handcrafted import regular_grid, snap_to_candidates  # noqa: E402
from beacon_planner.training import PROFILES, Budget, TrainConfig  # noqa: E402
from beacon_sim.errors import ConfigError  # noqa: E402
from beacon_sim.fileio import atomic_write_text  # noqa: E402
from beacon_sim.layout import Layout, load_layout  # noqa: E402
from beacon_sim.scene import Scene, default_layout, find_floorplan, find_profile, load_scene  # noqa: E402

DEFAULT_REFERENCE = ROOT.parent / "shared" / "reference"
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "localizer_latency.json"
GOALS_MS = {"sbl": 1.0, "lse": 1.0, "net": 1.0, "bayes": 5.0}
PARTIAL_FACTOR = 2.0  # goal: a half-subset reading's p50 within this factor of a full reading's
DOMAIN_ID = 101  # outside the 1..100 the test fixtures hand out, so a test run alongside cannot cross-talk
QUEUE_SIZE = 1000
STARTUP_GOAL_S = {"bayes": 3.0, "sbl": 3.0, "lse": 3.0, "net": 5.0}  # first pose after process start


# ---- scenes --------------------------------------------------------------------------------------------------------
def square_scene() -> Scene:
    plan, profile = find_floorplan("square40"), find_profile("sbl_paper")
    sites = plan.candidates[snap_to_candidates(regular_grid(plan, 16), plan.candidates)]
    layout = Layout(sites, np.zeros(16, int), np.full(16, profile.model.tx_power_db), 1, floorplan="square40",
                    propagation="sbl_paper", floorplan_hash=plan.content_hash[:16])
    return Scene(plan, profile, layout.validate(plan, profile))


def map1_scene(reference: Path, folder: Path) -> Scene | None:
    path = reference / "nbp_maps" / "map1.txt"
    if not path.is_file():
        return None
    plan, profile = find_floorplan(path), find_profile("nbp_paper")
    request = PlanRequest(plan, profile, str(path), "nbp_paper", folder / "map1_grid_b")
    layout = run_planner("grid-b", request).layout
    return Scene(plan, profile, layout)


def train_tiny_net(scene: Scene, folder: Path, iterations: int) -> Path:
    """model.pt of the ``fast`` profile's network for ``scene``'s layout after a short run (latency, not accuracy)."""
    from beacon_planner.joint import train_localizer
    profile = dataclasses.replace(PROFILES["fast"], batch_size=256, pool_size=4000)
    config = TrainConfig(profile=profile, budget=Budget(iterations=iterations), eval_points=500,
                         calibration_points=2000, test_points=1000, evaluations=4, precision="float32")
    train_localizer(scene, config, out_dir=folder)
    return folder / "model.pt"


# ---- estimator latency -----------------------------------------------------------------------------------------------
def readings(scene: Scene, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    points = scene.plan.sample_free(count, np.random.default_rng(seed))
    return points, scene.sample_rss(points, torch.Generator().manual_seed(seed))


def percentiles_ms(seconds: list[float]) -> dict:
    ms = 1e3 * np.asarray(seconds)
    return {"p50": round(float(np.median(ms)), 4), "p99": round(float(np.percentile(ms, 99)), 4)}


def half_masks(rss: np.ndarray, seed: int) -> np.ndarray:
    """Each reading keeps a random half of its entries (its own subset)."""
    keys = np.random.default_rng([seed, 99]).random(rss.shape)
    return np.argsort(keys, axis=1) < max(1, rss.shape[1] // 2)


def time_method(name: str, scene: Scene, estimator, single: int, batch: int, repeats: int, seed: int, *,
                partial: bool = False) -> dict:
    points, rss = readings(scene, max(single, batch) + 1, seed)
    masks = half_masks(rss, seed) if partial else None

    def m(rows):
        return None if masks is None else masks[rows]

    tracker = estimator if isinstance(estimator, ParticleFilter) else None
    if tracker is not None:
        tracker.step(rss[0], 0.0, mask=m(0))  # warm-up, and the filter's initialisation (not a steady-state step)
        singles = []
        for i in range(1, single + 1):
            t = time.perf_counter()
            tracker.step(rss[i], 0.1, mask=m(i))
            singles.append(time.perf_counter() - t)
        batched = singles
        rmse = None  # a random walk between unrelated points: no meaningful error
    else:
        estimator.estimate(rss[:1], m(slice(0, 1)))
        estimator.estimate(rss[:batch], m(slice(0, batch)))  # warm-up
        singles = []
        for i in range(single):
            t = time.perf_counter()
            estimator.estimate(rss[i:i + 1], m(slice(i, i + 1)))
            singles.append(time.perf_counter() - t)
        batched = []
        for _ in range(repeats):
            t = time.perf_counter()
            out = estimator.estimate(rss[:batch], m(slice(0, batch)))
            batched.append((time.perf_counter() - t) / batch)
        rmse = round(float(np.sqrt(np.mean(np.sum((out.position - points[:batch]) ** 2, axis=1)))), 4)
    row = {"method": name + (" (half)" if partial else ""), "single_ms": percentiles_ms(singles),
           "batched_ms": percentiles_ms(batched), "batch": 1 if tracker is not None else batch, "rmse": rmse,
           "partial": partial}
    goal = GOALS_MS.get(name)
    if goal is not None and not partial:
        p50 = row["single_ms"]["p50"]
        row["goal_ms"] = goal
        row["meets_goal"] = p50 <= goal
        row["goal_factor"] = round(p50 / goal, 2)  # > 1: missed by this factor
    return row


def method_makers(scene: Scene, model_path: Path | None):
    makers = {"sbl": lambda: build_estimator("sbl", scene)}
    if scene.profile.kind == "log_distance":
        makers["lse"] = lambda: build_estimator("lse", scene)
    makers["knn"] = lambda: build_estimator("knn", scene)
    makers["bayes"] = lambda: build_estimator("bayes", scene)
    makers["bayes+tracking"] = lambda: ParticleFilter(build_estimator("bayes", scene), particles=2000)
    if model_path is not None:
        makers["net"] = lambda: build_estimator("net", scene, model_path=model_path)
    return makers


# ---- node throughput -------------------------------------------------------------------------------------------------
def ros_env(domain: int) -> dict:
    from beacon_sim.ros_env import ensure_ros_environment
    ensure_ros_environment()
    return {**os.environ, "ROS_DOMAIN_ID": str(domain), "PYTHONUNBUFFERED": "1"}


def blast(layout_path: Path, rate: float, seconds: float, seed: int, per_beacon: bool = False) -> int:
    """
    Publish mode: publish readings on ``rss`` at ``rate`` msg/s and print a JSON summary.

    Publish mode: wait for a subscriber on ``rss``, publish at ``rate`` msg/s for ``seconds`` (with
    ``per_beacon``, each message one beacon's reading), print a JSON summary (sent, seconds, first/last stamp)
    and exit.
    """
    from beacon_sim.readings import entry_labels
    from beacon_sim.ros_interface import rss_to_msg, stream_qos
    import rclpy
    from sensor_msgs.msg import JointState
    layout = load_layout(layout_path)
    scene = Scene(find_floorplan(layout.floorplan), find_profile(layout.propagation), layout)
    _, values = readings(scene, 500, seed)
    labels = list(entry_labels(scene))
    rclpy.init()
    node = rclpy.create_node("rss_blaster")
    try:
        pub = node.create_publisher(JointState, "rss", stream_qos(QUEUE_SIZE))
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # let the match settle on both sides
        stamp0 = node.get_clock().now().to_msg()
        if per_beacon:
            msgs = [rss_to_msg(v[[e]], [labels[e]], stamp0, "base_link") for v in values for e in range(len(v))]
        else:
            msgs = [rss_to_msg(v, labels, stamp0, "base_link") for v in values]
        start = time.monotonic()
        sent, first, last = 0, None, None
        while True:
            now = time.monotonic()
            if now - start >= seconds:
                break
            due = int((now - start) * rate) + 1
            while sent < due:
                msg = msgs[sent % len(msgs)]
                msg.header.stamp = node.get_clock().now().to_msg()
                pub.publish(msg)
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                first = stamp if first is None else first
                last = stamp
                sent += 1
            time.sleep(max(0.0, start + sent / rate - time.monotonic()))
        elapsed = time.monotonic() - start
        time.sleep(0.5)  # reliable: keep the writer alive while the last samples are acknowledged
        print(json.dumps({"sent": sent, "seconds": elapsed, "first": first, "last": last}), flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def node_throughput(scene: Scene, method: str, rates: list[float], seconds: float, folder: Path,
                    domain: int, per_beacon: bool = False, publish_rate: float = 0.0) -> list[dict]:
    """
    Measure whether ``localizer_node`` keeps up with readings published at each of ``rates``.

    With ``publish_rate`` > 0 the node publishes at most that many poses per second of stamp time, so "keeps up"
    means: nothing dropped, the queue drains, and the last pose carries the last reading's stamp (every reading
    was taken in); otherwise every reading must get its pose.
    """
    env = ros_env(domain)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from beacon_sim.ros_interface import stream_qos
    layout_path = folder / "square40_n16.yaml"
    scene.layout.save(layout_path)
    params = folder / f"localizer_{method}.yaml"
    params.write_text(json.dumps({"/**": {"ros__parameters": {"layout": str(layout_path), "method": method,
                                                              "queue_size": QUEUE_SIZE, "publish_rate": publish_rate,
                                                              "diagnostics_period": 0.25}}}))
    log = open(folder / f"localizer_{method}.log", "wb")
    node_proc = subprocess.Popen([sys.executable, "-m", "beacon_localizer.localizer_node", "--ros-args",
                                  "--params-file", str(params)], env=env, stdout=log, stderr=log, cwd=ROOT)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("throughput_probe", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    poses: list[tuple[int, int]] = []  # (stamp ns, receipt ns)
    diags: list[dict] = []
    node.create_subscription(PoseWithCovarianceStamped, "pose", lambda m: poses.append(
        (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, time.time_ns())), stream_qos(QUEUE_SIZE))
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.append(
        {kv.key: kv.value for kv in m.status[0].values}), stream_qos(10))
    results = []
    try:
        deadline = time.monotonic() + 60
        while not diags and time.monotonic() < deadline:  # the node is up and its estimator built
            executor.spin_once(timeout_sec=0.05)
        if not diags:
            raise RuntimeError(f"localizer_node did not come up: see {log.name}")
        time.sleep(1.0)  # the window: readings of the previous rate are out of it before the next one
        for rate in rates:
            poses.clear()
            start_diag = len(diags)
            before = dict(diags[-1])
            blaster = subprocess.Popen([sys.executable, __file__, "--blast", str(rate), "--seconds", str(seconds),
                                        "--layout", str(layout_path)] + (["--per-beacon"] if per_beacon else []),
                                       env=env, stdout=subprocess.PIPE, cwd=ROOT)
            while blaster.poll() is None:
                executor.spin_once(timeout_sec=0.01)
            summary = json.loads(blaster.stdout.read().decode().strip().splitlines()[-1])
            drain = time.monotonic() + 3.0
            while time.monotonic() < drain:
                executor.spin_once(timeout_sec=0.01)
                if poses and poses[-1][0] >= summary["last"] and len(diags) > start_diag + 1:
                    break
            window = [p for p in poses if summary["first"] <= p[0] <= summary["last"]]
            after = diags[-1]
            queue_peak = max([int(d["queue"]) for d in diags[start_diag:]] or [0])
            latency = np.array([(r - s) * 1e-6 for s, r in window])
            dropped = int(after["dropped"]) - int(before["dropped"])
            label = method + (" per_beacon" if per_beacon else "") + (f" @{publish_rate:g}Hz" if publish_rate else "")
            row = {"method": label, "rate": rate, "sent": summary["sent"],
                   "sent_per_s": round(summary["sent"] / summary["seconds"], 1), "poses": len(window),
                   "poses_per_s": round(len(window) / summary["seconds"], 1),
                   "missing": summary["sent"] - len(window), "node_dropped": dropped,
                   "queue_peak": queue_peak, "queue_capacity": QUEUE_SIZE,
                   "latency_ms": {"p50": round(float(np.median(latency)), 2),
                                  "p99": round(float(np.percentile(latency, 99)), 2)} if len(latency) else None,
                   "node_batch_mean": after.get("batch_mean"), "publish_rate": publish_rate}
            if publish_rate > 0:  # poses at the publish rate: "missing" counts readings with no pose of their own
                caught_up = bool(window) and window[-1][0] >= summary["last"] - 1e9 / publish_rate
                row["keeps_up"] = caught_up and dropped == 0 and queue_peak < 0.5 * QUEUE_SIZE
            else:
                row["keeps_up"] = row["missing"] == 0 and dropped == 0 and queue_peak < 0.5 * QUEUE_SIZE
            results.append(row)
            print(f"  {row['method']:<24}{rate:>7.0f}{row['sent_per_s']:>10.1f}{row['poses_per_s']:>10.1f}"
                  f"{row['missing']:>9}{dropped:>9}{queue_peak:>8}"
                  f"{(row['latency_ms'] or {}).get('p50', float('nan')):>9.2f}"
                  f"{(row['latency_ms'] or {}).get('p99', float('nan')):>9.2f}  {'yes' if row['keeps_up'] else 'NO'}",
                  flush=True)
    finally:
        node_proc.send_signal(2)
        try:
            node_proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            node_proc.kill()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        context.try_shutdown()
        log.close()
    return results


# ---- main ------------------------------------------------------------------------------------------------------------
# ---- start-up --------------------------------------------------------------------------------------------------------
def write_ld_layout(folder: Path) -> None:
    """office_ld.yaml: a 16-beacon grid on the office floor under the log-distance profile (for lse)."""
    default_layout(find_floorplan("office"), find_profile("log_distance"), 16).save(folder / "office_ld.yaml")


def ready_after(log: Path, wall0: float) -> float:
    """
    Return the seconds from ``wall0`` to the localizer's first INFO line.

    The line (``[INFO] [<wall s>] [name]: <method> on ...``) is logged when its imports, scene and first build are done;
    nan if absent.
    """
    for line in log.read_text(errors="replace").splitlines():
        if line.startswith("[INFO] ["):
            try:
                return float(line.split("] [", 1)[1].split("]", 1)[0]) - wall0
            except (IndexError, ValueError):
                break
    return float("nan")


def first_poses(env: dict, folder: Path, listener, starts: int, model: Path | None, log) -> list[dict]:
    """
    Start each localizer ``starts`` times beside a publishing field node: the seconds from ``Popen`` to its first pose.

    Also the seconds to its first INFO line (imports, scene and first build done). Rows per method with p50 / p90 /
    max and the goal.
    """
    from node_lifecycle import start, stop, summary  # the node-process helpers, shared with the shutdown figures

    layouts = {"bayes": "office_demo", "sbl": "office_demo", "knn": "office_demo",
               "lse": str(folder / "office_ld.yaml"), "net": "office_demo"}
    fields = {"office_demo": start("field_node", env, folder, "field_if", {"layout": "office_demo", "rate": 10.0},
                                   {"rss": "rss_if", "ground_truth": "truth_if"}),
              "ld": start("field_node", env, folder, "field_ld", {"layout": layouts["lse"], "rate": 10.0},
                          {"rss": "rss_ld", "ground_truth": "truth_ld"})}
    rows = []
    try:
        time.sleep(3.0)  # the fields are up and publishing before any localizer starts
        for method in ("bayes", "sbl", "lse", "knn", "net"):
            if method == "net" and model is None:
                continue
            times, ready = [], []
            for i in range(starts):
                tag = f"loc_{method}_{i}"
                params = {"layout": layouts[method], "method": method}
                if method == "net":
                    params["model_path"] = str(model)
                poses = listener.poses(f"pose_{tag}")
                rss = "rss_ld" if method == "lse" else "rss_if"
                t0, wall0 = time.monotonic(), time.time()
                proc = start("localizer_node", env, folder, tag, params, {"pose": f"pose_{tag}", "rss": rss})
                ok = listener.spin_until(lambda: poses or proc.poll() is not None, 60.0) and poses
                times.append(time.monotonic() - t0 if ok else float("inf"))
                stop(proc)
                ready.append(ready_after(folder / f"{tag}.log", wall0))
                if not ok:
                    log(f"  {method}: no pose; log: {(folder / f'{tag}.log').read_text()[-500:]}")
            row = {"method": method, **summary(times), "ready_p50": round(float(np.median(ready)), 3),
                   "goal_s": STARTUP_GOAL_S.get(method)}
            row["meets_goal"] = None if row["goal_s"] is None else row["p50"] <= row["goal_s"]
            rows.append(row)
            goal = "" if row["goal_s"] is None else f"{row['goal_s']:>8g}"
            meets = "" if row["meets_goal"] is None else ("  yes" if row["meets_goal"] else "  NO")
            log(f"  {method:<8}{row['ready_p50']:>8.2f}{row['p50']:>8.2f}{row['p90']:>8.2f}{row['max']:>8.2f}"
                f"{goal}{meets}")
    finally:
        for proc in fields.values():
            stop(proc)
    return rows


def compile_bytecode() -> None:
    """
    Write the packages' bytecode, as an install does, so that a start times the node and not the compiler.

    Under ``PYTHONDONTWRITEBYTECODE`` (set in some shells and containers) an editable checkout never keeps its
    ``.pyc`` files, and every start then compiles the node's modules again (0.1-0.2 s here).
    """
    import compileall

    for package in ("beacon_sim", "beacon_localizer"):
        compileall.compile_dir(str(ROOT / package), quiet=1)


def startup(folder: Path, domain: int, starts: int, iterations: int) -> list[dict]:
    """Run the start-up part: a net trained briefly for ``net`` (none when ``iterations`` is 0), then first_poses."""
    from node_lifecycle import Listener

    write_ld_layout(folder)
    compile_bytecode()
    model = train_tiny_net(load_scene(layout="office_demo"), folder / "startup_net", iterations) if iterations else None
    env = ros_env(domain)
    print(f"\nfirst pose after process start, s (office floor, {starts} starts each, a field node already publishing)")
    print(f"  {'method':<8}{'ready':>8}{'p50':>8}{'p90':>8}{'max':>8}{'goal':>8}   (ready: p50 of the node's "
          f"'<method> on <floor>' log line: imports, scene and first build done)")
    listener = Listener(domain)
    try:
        return first_poses(env, folder, listener, starts, model, lambda line: print(line, flush=True))
    finally:
        listener.close()


def print_latency_table(scene_name: str, rows: list[dict]) -> None:
    print(f"\n{scene_name}")
    header = (f"  {'method':<22}{'build s':>9}{'single p50':>12}{'p99':>9}{'batched p50':>13}{'p99':>9}"
              f"{'batch':>7}{'rmse':>9}  goal")
    print(header)
    for r in rows:
        goal = ""
        if "goal_ms" in r:
            goal = (f"<= {r['goal_ms']:g} ms: " + ("met" if r["meets_goal"] else f"MISSED x{r['goal_factor']}"))
        elif "partial_factor" in r:
            goal = (f"<= {PARTIAL_FACTOR:g}x full: " + ("met" if r["meets_partial_goal"] else "MISSED") +
                    f" ({r['partial_factor']:.2f}x)")
        rmse = "-" if r["rmse"] is None else f"{r['rmse']:.3f}"
        build = "-" if r["build_s"] is None else f"{r['build_s']:.2f}"
        print(f"  {r['method']:<22}{build:>9}{r['single_ms']['p50']:>12.3f}{r['single_ms']['p99']:>9.3f}"
              f"{r['batched_ms']['p50']:>13.4f}{r['batched_ms']['p99']:>9.4f}{r['batch']:>7}{rmse:>9}  {goal}",
              flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls, a shorter net training, sbl-only node run")
    ap.add_argument("--no-node", action="store_true", help="skip the node throughput runs")
    ap.add_argument("--single", type=int, default=None, help="single-reading calls per method (300, quick 100)")
    ap.add_argument("--batch", type=int, default=None, help="readings per batched call (1000, quick 200)")
    ap.add_argument("--repeats", type=int, default=None, help="batched calls per method (20, quick 5)")
    ap.add_argument("--rates", type=float, nargs="+", default=None, help="node input rates, msg/s "
                    "(200 500 1000 2000; quick 200 1000)")
    ap.add_argument("--seconds", type=float, default=None, help="seconds per node rate (5, quick 3)")
    ap.add_argument("--net-iterations", type=int, default=None, help="training steps of the tiny net (300, quick "
                                                                     "100; 0: skip net)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as the node uses)")
    ap.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE, help="folder holding nbp_maps/")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    ap.add_argument("--domain", type=int, default=DOMAIN_ID, help="ROS_DOMAIN_ID of the node runs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--beacon-rate", type=float, default=2000.0, help="one-beacon messages per second into the node "
                    "(default 2000)")
    ap.add_argument("--starts", type=int, default=None,
                    help="start-up: starts per localizer method (5, quick 3; 0 skips the start-up part)")
    ap.add_argument("--startup-only", action="store_true", help="run only the start-up part")
    ap.add_argument("--blast", type=float, default=None, help=argparse.SUPPRESS)  # publisher mode (internal)
    ap.add_argument("--per-beacon", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--layout", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.blast is not None:
        return blast(args.layout, args.blast, args.seconds or 5.0, args.seed, args.per_beacon)
    q = args.quick
    single = args.single or (100 if q else 300)
    batch = args.batch or (200 if q else 1000)
    repeats = args.repeats or (5 if q else 20)
    iterations = args.net_iterations if args.net_iterations is not None else (100 if q else 300)
    starts = args.starts if args.starts is not None else (3 if q else 5)
    result = {"benchmark": "localizer_latency", "quick": q, "goals_ms": GOALS_MS, "startup_goals_s": STARTUP_GOAL_S,
              "scenes": {}, "node": [], "first_pose": [],
              "machine": {"cpus": os.cpu_count(), "loadavg_1m_start": round(os.getloadavg()[0], 2),
                          "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
                          "numpy": np.__version__, "torch": torch.__version__}}
    with tempfile.TemporaryDirectory(prefix="localizer_latency_") as tmp:
        folder = Path(tmp)
        try:
            scenes = [("square40 n=16", square_scene())]
            map1 = map1_scene(args.reference, folder)
            if map1 is None:
                print(f"map1 grid-b n=180: skipped, {args.reference / 'nbp_maps' / 'map1.txt'} not found")
            else:
                scenes.append((f"map1 grid-b n={map1.layout.count}", map1))
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        for name, scene in ([] if args.startup_only else scenes):
            model = None
            if iterations > 0:
                t0 = time.perf_counter()
                model = train_tiny_net(scene, folder / name.split()[0], iterations)
                print(f"{name}: trained the net for {iterations} iterations in {time.perf_counter() - t0:.1f} s",
                      flush=True)
            rows = []
            for method, make in method_makers(scene, model).items():
                t0 = time.perf_counter()
                estimator = make()
                build_s = round(time.perf_counter() - t0, 3)
                full = {**time_method(method, scene, estimator, single, batch, repeats, args.seed), "build_s": build_s}
                half = time_method(method, scene, estimator, single, batch, repeats, args.seed, partial=True)
                half["build_s"] = None
                half["partial_factor"] = round(half["single_ms"]["p50"] / full["single_ms"]["p50"], 2)
                half["meets_partial_goal"] = half["partial_factor"] <= PARTIAL_FACTOR
                rows += [full, half]
            print_latency_table(f"{name} ({scene.profile.name}, {scene.layout.count} beacons, "
                                f"{scene.rss_length} RSS entries)", rows)
            result["scenes"][name] = {"floorplan": scene.plan.name, "profile": scene.profile.name,
                                      "beacons": scene.layout.count, "rss_length": scene.rss_length,
                                      "methods": rows}
        if not args.no_node and not args.startup_only:
            rates = args.rates or ([200.0, 1000.0] if q else [200.0, 500.0, 1000.0, 2000.0])
            seconds = args.seconds or (3.0 if q else 5.0)
            print(f"\nlocalizer_node throughput, square40 n=16, {seconds:g} s per rate (3 processes)")
            print(f"  {'method':<24}{'rate':>7}{'sent/s':>10}{'poses/s':>10}{'missing':>9}{'dropped':>9}{'queue':>8}"
                  f"{'lat p50':>9}{'lat p99':>9}  keeps up")
            for method in (["sbl"] if q else ["sbl", "bayes"]):
                result["node"] += node_throughput(square_scene(), method, rates, seconds, folder, args.domain)
            for rate in (0.0, 20.0):  # a pose per message, and at 20 Hz as a navigation stack takes it
                result["node"] += node_throughput(square_scene(), "bayes", [args.beacon_rate], seconds, folder,
                                                  args.domain, per_beacon=True, publish_rate=rate)
        if starts > 0:
            result["first_pose"] = startup(folder, args.domain, starts, iterations)
    result["machine"]["loadavg_1m_end"] = round(os.getloadavg()[0], 2)
    misses = [f"{scene} {r['method']}: p50 {r['single_ms']['p50']:.3f} ms vs {r['goal_ms']:g} ms (x{r['goal_factor']})"
              for scene, s in result["scenes"].items() for r in s["methods"] if r.get("meets_goal") is False]
    misses += [f"{scene} {r['method']}: {r['partial_factor']}x the full reading's p50 (goal {PARTIAL_FACTOR:g}x)"
               for scene, s in result["scenes"].items() for r in s["methods"] if r.get("meets_partial_goal") is False]
    misses += [f"start-up {r['method']}: first pose p50 {r['p50']:g} s vs {r['goal_s']:g} s"
               for r in result["first_pose"] if r["meets_goal"] is False]
    slow = [f"{r['method']} at {r['rate']:g} msg/s" for r in result["node"] if not r["keeps_up"]]
    result["summary"] = {"missed_goals": misses, "node_falls_behind": slow}
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out} (load average {result['machine']['loadavg_1m_start']} -> "
          f"{result['machine']['loadavg_1m_end']} on {os.cpu_count()} cpus)")
    for line in misses + [f"node falls behind: {s}" for s in slow]:
        print(f"  {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
