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
