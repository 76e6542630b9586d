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

"""Shared fixtures. ROS tests run on a DDS domain of their own (per pytest process and test) over loopback."""
from __future__ import annotations

import atexit
import itertools
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "reference"
sys.path.insert(0, str(Path(__file__).resolve().parent))

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join(
    p for p in [sys.prefix, os.environ.get("AMENT_PREFIX_PATH", "")] if p)
os.environ.setdefault("ROS_LOG_DIR", str(ROOT / "build" / "ros_log"))
# Every test session sweeps its own path geometry: a cache of its own, not the user's, removed at exit.
_CACHE = tempfile.mkdtemp(prefix="beacon-test-paths-")
os.environ["BEACON_CACHE_DIR"] = _CACHE
atexit.register(shutil.rmtree, _CACHE, True)

_domains = itertools.count(1 + (os.getpid() * 7) % 90)


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    """Return a fresh ROS_DOMAIN_ID (1..100) for this test, exported to child processes."""
    domain = 1 + (next(_domains) - 1) % 100
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    return domain


@pytest.fixture(scope="session")
def nbp_maps() -> Path:
    path = SHARED / "nbp_maps"
    if not path.is_dir():
        pytest.skip("../shared/reference/nbp_maps is not available")
    return path


@pytest.fixture(scope="session")
def nbp_layouts() -> Path:
    path = SHARED / "nbp_layouts"
    if not path.is_dir():
        pytest.skip("../shared/reference/nbp_layouts is not available")
    return path


@pytest.fixture
def one_thread_profile(monkeypatch):
    """Return a function that registers a training profile for this test only; torch runs on one thread meanwhile."""
    import torch

    from beacon_planner.training import PROFILES

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield lambda profile: monkeypatch.setitem(PROFILES, profile.name, profile)
    torch.set_num_threads(previous)
