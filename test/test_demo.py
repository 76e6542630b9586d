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

"""End to end: ``beacon demo --duration 15 --skip-plan`` as a user runs it (real processes, real DDS, a real bag)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# Sane bounds on the 30 m x 20 m office (a guess at the floor's centre scores ~10 m RMSE): the trained network gets
# under a minute of training here, SBL/LSE read 10 log-distance beacons with 6 dB shadowing.
RMSE_BOUNDS = {"/pose_net": 5.0, "/pose_net_tracked": 3.0, "/pose_bayes": 2.0, "/ld/pose_sbl": 7.0,
               "/ld/pose_lse": 8.0}


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_demo_runs_the_graph_and_writes_a_report(tmp_path, ros_domain):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "beacon_cli.main", "demo", "--duration", "15", "--skip-plan", "--out", str(out),
           "--cache", str(tmp_path / "cache"), "--domain", str(ros_domain)]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=540,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "running RMSE" in proc.stdout and f"[report] {out}" in proc.stdout
    for name in ("report.json", "report.md", "layout.png", "error_cdf.png", "graph.yaml", "bag/metadata.yaml"):
        assert (out / name).is_file(), name
    assert any(out.glob("trajectory*.png"))
    report = json.loads((out / "report.json").read_text())
    assert not report["interrupted"] and set(report["exit_codes"].values()) == {0}
    localizers = report["localizers"]
    assert set(localizers) == set(RMSE_BOUNDS)
    for topic, bound in RMSE_BOUNDS.items():
        r = localizers[topic]
        assert r["count"] >= 50, (topic, r)  # 10 Hz for 15 s once every localizer publishes
        assert r["rmse"] < bound, (topic, r)
    assert "all localizers publishing after" in proc.stdout
    for log in (out / "logs").glob("*.log"):  # stopping is quiet: no traceback, no publish on a dead context
        text = log.read_text()
        assert "Traceback" not in text and "estimation failed" not in text, (log.name, text[-2000:])
    md = (out / "report.md").read_text()
    assert all(t in md for t in RMSE_BOUNDS) and "![error_cdf](error_cdf.png)" in md
