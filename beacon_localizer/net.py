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
``net``: the neural localizer trained by the ``joint`` planner (or by ``--train-net`` for any layout).

Loads ``model.pt`` with ``torch.load(..., weights_only=True)`` from the option ``model_path`` or the layout's ``model``
field (relative to the layout file). A network trained for another floor plan, propagation model, channel count or
beacon layout is refused with a :class:`~beacon_sim.errors.ConfigError`.

Position: the network's output. Covariance: not a network output but a calibrated per-region residual table made at
the end of training (:mod:`beacon_localizer.covariance_table`): held-out residuals are grouped by the cell of a
coarse grid over the floor that the *predicted* position falls in, each cell stores its residual second moment
(shrunk towards the floor-wide one), and one global factor makes the 95 % ellipses hold 95 % of the calibration
residuals. An estimate's covariance is its cell's entry, scaled for a partial reading by the factor calibrated for
its share of entries. For tracking, the model file also holds the net's sensor model
(:mod:`beacon_localizer.sensor_model`).

Partial readings: a network trained with random presence masks (``masked`` in its architecture, the default of the
planners) takes any subset of entries; one trained on full readings only takes full readings
(:attr:`accepts_partial` is False and the node drops partial ones, counted).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from beacon_sim.errors import ConfigError
from beacon_sim.scene import Scene

from .base import Estimate, Estimator, presence_mask, register
from .netfile import check_compatible, load_model
from .networks import predict


@register("net")
class NetEstimator(Estimator):
    def __init__(self, scene: Scene, model_path: str | Path | None = None, device: str = "cpu"):
        super().__init__(scene)
        path = Path(model_path) if model_path else scene.layout.model_path()
        if path is None:
            raise ConfigError(scene.layout.source or "layout", "model",
                              "the net localizer needs a trained model (set model_path, or the layout's model field)")
        self.model_path = path
        self.trained = load_model(path, device=device)
        check_compatible(self.trained.scene, scene, str(path))

    @property
    def heldout_rmse(self) -> float | None:
        value = self.trained.heldout.get("rmse")
        return None if value is None else float(value)

    @property
    def sensor_model(self):
        """Return the distribution of this net's estimates given the true position (None for older model files)."""
        return self.trained.sensor

    @property
    def accepts_partial(self) -> bool:
        return bool(self.trained.network.spec.masked)

    def estimate(self, rss: np.ndarray, mask: np.ndarray | None = None) -> Estimate:
        rss = np.asarray(rss, dtype=np.float64).reshape(-1, self.input_length)
        mask = presence_mask(rss, mask)
        if mask is not None and not self.accepts_partial:
            raise ValueError(f"{self.model_path} was trained on full readings only; retrain it (the planners "
                             "train for partial readings by default) to localize partial ones")
        position = predict(self.trained.network, rss, mask)
        fraction = None if mask is None else mask.mean(1)
        return Estimate(position, self.trained.covariance.covariance(position, fraction))
