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

"""One error type for every bad input a user can hand us (files, fields, parameters)."""
from __future__ import annotations


class ConfigError(ValueError):
    """
    A malformed input file or parameter.

    ``str(err)`` is a single line naming the source (file or parameter) and the field, e.g.
    ``office.yaml: walls[3]: endpoint (31, 2) lies outside the extent 30 x 20``.
    """

    def __init__(self, source: str, field: str | None, message: str):
        self.source = str(source)
        self.field = field
        self.message = message
        where = f"{self.source}: {field}" if field else self.source
        super().__init__(f"{where}: {message}")
