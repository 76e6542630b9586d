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
Incremental mean RSS and rank hashing.

:class:`SiteColumns` keeps the power-free mean dB of recently used beacon sites at fixed points, :func:`rank_hash`
hashes each point's rank vector as the XOR of the random keys (:func:`pair_keys`) of the beacon pairs i < j with
RSS_i >= RSS_j, and :func:`hash_change` gives what a move of one beacon XORs in; :func:`torch_threads` runs the
annealer's many small tensor calls on one thread.
"""
from __future__ import annotations

from collections import OrderedDict
from contextlib import contextmanager

import numpy as np
import torch

from beacon_sim.floorplan import FloorPlan
from beacon_sim.geometry import path_features
from beacon_sim.propagation import BeaconTensors, LogDistanceModel

from .moves import BeaconState

_PAIR_KEY_SEED = 0x5B1  # fixed: the hash keys are an implementation detail, not part of the user's seed


class SiteColumns:
    """
    Mean dB at fixed ``points`` from one beacon at a given site and power.

    The power-free part of the mean (path loss and walls, the model's ``mean_db`` at 0 dBm) of recently used sites is
    kept, so a power change or a rejected move costs no geometry: RSS_l = P_l + mean_db(site, 0 dBm).
    """

    def __init__(self, plan: FloorPlan, model: LogDistanceModel, points: np.ndarray, *, cache_mb: float = 64.0):
        self.plan = plan
        self.model = model
        self.points = np.asarray(points, dtype=np.float64)
        self.keep = max(64, int(cache_mb * 2 ** 20 / (8 * max(1, len(self.points)))))  # >= 2 n: current + trial
        self._base: OrderedDict[tuple[float, float], np.ndarray] = OrderedDict()

    def base(self, position: np.ndarray) -> np.ndarray:
        key = (float(position[0]), float(position[1]))
        found = self._base.get(key)
        if found is None:
            site = np.array([key])
            features = path_features(self.plan, self.points, site, dtype=torch.float64)
            beacon = BeaconTensors(torch.from_numpy(site), torch.ones((1, 1), dtype=torch.float64),
                                   torch.zeros(1, dtype=torch.float64))
            found = self.model.mean_db(features, beacon)[:, 0].numpy()
            self._base[key] = found
            while len(self._base) > self.keep:
                self._base.popitem(last=False)
        else:
            self._base.move_to_end(key)
        return found

    def column(self, position: np.ndarray, power_db: float) -> np.ndarray:
        return self.base(position) + float(power_db)

    def matrix(self, state: BeaconState) -> np.ndarray:
        """(n, P): row l = mean dB of beacon l at every point."""
        return np.stack([self.column(p, w) for p, w in zip(state.positions, state.power_db)])


@contextmanager
def torch_threads(count: int):
    """
    Run with ``count`` torch intra-op threads.

    The annealer makes thousands of calls on small tensors, where the OpenMP fork/join of a second thread costs more
    than it saves (47x per log10 of 10^4 values, measured).
    """
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def pair_keys(n: int) -> np.ndarray:
    """(n, n) symmetric random uint64 keys, one per beacon pair (fixed seed)."""
    rng = np.random.default_rng(_PAIR_KEY_SEED)
    keys = rng.integers(1, np.iinfo(np.uint64).max, size=(n, n), dtype=np.uint64, endpoint=True)
    return np.triu(keys, 1) + np.triu(keys, 1).T


def rank_hash(values: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """
    Hash of each point's rank vector from ``values`` (n, P): XOR of keys[i, j] over pairs i < j with v_i >= v_j.

    ">=" ranks an exact tie with the lower index first, like the face map's stable argsort.
    """
    n, count = values.shape
    h = np.zeros(count, dtype=np.uint64)
    for i in range(n - 1):
        for j in range(i + 1, n):
            h ^= np.where(values[i] >= values[j], keys[i, j], np.uint64(0))
    return h


def hash_change(values: np.ndarray, k: int, new_row: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """
    Return what to XOR into :func:`rank_hash` when row ``k`` of ``values`` becomes ``new_row``.

    That is the keys of the pairs (k, j) whose order flips, (P,).

    With lo, hi the smaller and larger of the old and new value at a point, the bit v_k >= v_j (j > k) flips iff
    lo < v_j <= hi, and the bit v_j >= v_k (j < k) iff lo <= v_j < hi.
    """
    old_row = values[k]
    lo, hi = np.minimum(old_row, new_row), np.maximum(old_row, new_row)
    flipped = np.empty((len(values) - 1, values.shape[1]), dtype=bool)
    below, above = values[:k], values[k + 1:]
    np.logical_and(below >= lo, below < hi, out=flipped[:k])
    np.logical_and(above > lo, above <= hi, out=flipped[k:])
    delta = np.zeros(values.shape[1], dtype=np.uint64)
    cells = np.flatnonzero(flipped.any(0))  # a small move flips few cells: XOR only there
    if len(cells):
        other_keys = np.delete(keys[k], k)[:, None]
        delta[cells] = np.bitwise_xor.reduce(np.where(flipped[:, cells], other_keys, np.uint64(0)), axis=0)
    return delta
