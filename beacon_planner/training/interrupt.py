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
Ctrl-C during training.

``_DeferredInterrupt`` turns the first SIGINT in the main thread into a flag the trainer checks between steps (so it
stops cleanly and checkpoints), and lets a second one interrupt at once.
"""
from __future__ import annotations

import signal
import threading


class _DeferredInterrupt:
    """
    Turns the first Ctrl-C into a flag checked between steps (a second one interrupts at once).

    Only in the main thread; elsewhere (a ROS executor thread) it does nothing and the caller's cancel flag is the way
    to stop.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False
