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
Check the license of the package: package.xml's, the LICENSE file's and every source file's header agree.

The ament_python template's test_copyright.py runs ament_copyright, which has no pip wheel; this is its check for
the Apache-2.0 header (the copyright line, then the license notice as ament_copyright's apache2 template writes it),
after an optional shebang.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = ("beacon_sim", "beacon_localizer", "beacon_planner", "beacon_cli", "test", "benchmarks", "launch", "setup.py")
NOTICE = [
    "#",
    '# Licensed under the Apache License, Version 2.0 (the "License");',
    "# you may not use this file except in compliance with the License.",
    "# You may obtain a copy of the License at",
    "#",
    "#     http://www.apache.org/licenses/LICENSE-2.0",
    "#",
    "# Unless required by applicable law or agreed to in writing, software",
    '# distributed under the License is distributed on an "AS IS" BASIS,',
    "# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.",
    "# See the License for the specific language governing permissions and",
    "# limitations under the License.",
]


def sources() -> list[Path]:
    out = []
    for name in PATHS:
        path = ROOT / name
        out += sorted(path.rglob("*.py")) if path.is_dir() else [path]
    return [p for p in out if "__pycache__" not in p.parts]


def header_problem(path: Path) -> str | None:
    """Return what is wrong with the license header of ``path``, or None."""
    lines = path.read_text().split("\n")
    if lines and lines[0].startswith("#!"):
        lines = lines[1:]
    if not lines or not re.fullmatch(r"# Copyright \d{4}(-\d{4})? \S.*", lines[0]):
        return "no '# Copyright YEAR HOLDER' first line"
    if lines[1:1 + len(NOTICE)] != NOTICE:
        return "no Apache-2.0 notice after the copyright line"
    return None


@pytest.mark.linter
@pytest.mark.copyright
def test_every_source_file_has_the_license_header():
    files = sources()
    assert len(files) > 100
    problems = {str(p.relative_to(ROOT)): why for p in files if (why := header_problem(p)) is not None}
    assert not problems, problems


@pytest.mark.linter
@pytest.mark.copyright
def test_package_xml_setup_py_and_license_file_name_the_same_license():
    declared = [e.text for e in ET.parse(ROOT / "package.xml").getroot().findall("license")]
    assert declared == ["Apache-2.0"]
    assert 'license="Apache-2.0"' in (ROOT / "setup.py").read_text()
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text


def test_the_header_check_finds_a_missing_or_altered_header(tmp_path):
    good = tmp_path / "good.py"
    good.write_text("#!/usr/bin/env python3\n# Copyright 2026 Someone\n" + "\n".join(NOTICE) + "\n\nx = 1\n")
    assert header_problem(good) is None
    bare = tmp_path / "bare.py"
    bare.write_text('"""A module."""\n')
    assert "Copyright" in header_problem(bare)
    altered = tmp_path / "altered.py"
    altered.write_text("# Copyright 2026 Someone\n" + "\n".join(NOTICE).replace("AS IS", "AS-IS") + "\n")
    assert "notice" in header_problem(altered)
