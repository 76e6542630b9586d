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
Run flake8 over the package, its tests, benchmarks and launch file.

flake8 over the package, its tests, benchmarks and launch file with the project's configuration (setup.cfg
[flake8]), through ament_flake8 as the ament_python template's test_flake8.py runs it.
"""
from __future__ import annotations

from pathlib import Path

import pytest
from ament_flake8.main import main_with_errors

ROOT = Path(__file__).resolve().parents[1]
PATHS = ("beacon_sim", "beacon_localizer", "beacon_planner", "beacon_cli", "test", "benchmarks", "launch", "setup.py")


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    rc, errors = main_with_errors(argv=["--config", str(ROOT / "setup.cfg"), *(str(ROOT / p) for p in PATHS)])
    assert rc == 0, f"{len(errors)} code style errors / warnings:\n" + "\n".join(errors)
