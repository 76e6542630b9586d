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
