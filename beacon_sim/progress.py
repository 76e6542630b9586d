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
Progress reporting of long work (planning, training, evaluation), shared by every layer.

A callable ``progress(fraction, message, **values)`` that long work calls as it goes, and ``cancelled()``, which
it polls to stop early (Ctrl-C in the CLI, the cancel service of the planner node).
"""
from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    def __call__(self, fraction: float, message: str = "", **values) -> None: ...

    def cancelled(self) -> bool: ...


class NullProgress:
    def __call__(self, fraction: float, message: str = "", **values) -> None:
        pass

    def cancelled(self) -> bool:
        return False
