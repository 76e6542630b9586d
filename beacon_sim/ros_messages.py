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
ROS message classes by type name, imported on demand.

Light on purpose (nothing of ours, no torch): the recorder and ``beacon play`` look up the classes of the topics they
meet, and the recorder must start (and stop) fast.
"""
from __future__ import annotations

import importlib

from .errors import ConfigError


def message_class(msgtype: str):
    """``pkg/msg/Type`` -> the generated Python class (raises ConfigError when its package is not installed)."""
    parts = msgtype.split("/")
    try:
        if len(parts) != 3:
            raise ImportError(msgtype)
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        raise ConfigError(msgtype, None, "message type is not installed") from None
