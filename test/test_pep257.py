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
Run ament_pep257 over the package, its tests, benchmarks and launch file.

The ament_python template's test_pep257.py, with the ament convention (pydocstyle with D100-D107, D203, D212 and
D404 ignored): a one-line imperative summary ending in a period, on the line after the opening quotes, then a blank
line and the detail.
"""
from __future__ import annotations

from pathlib import Path

import pytest
from ament_pep257.main import main

ROOT = Path(__file__).resolve().parents[1]
PATHS = ("beacon_sim", "beacon_localizer", "beacon_planner", "beacon_cli", "test", "benchmarks", "launch", "setup.py")


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=[str(ROOT / p) for p in PATHS])
    assert rc == 0, "Found code style errors / warnings (the lines above name them)"
