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
The ``model.pt`` file of a trained localizer: tensors and plain types only (loads with ``weights_only=True``).

Layout::

    {"format": "beacon_localization/net", "version": 1,
     "state_dict": {name: tensor},               # Localizer.state_dict(): weights, input statistics, output map
     "metadata": {
        "scene": {floorplan, floorplan_hash, profile, profile_params, kind, channels, rss_length,
                  beacon_count, beacons_hash},   # what the network was trained for (checked on load)
        "network": NetworkSpec fields,
        "input": {transform, log_offset, mean [K], std [K]},   # copies of the standardisation, for readers
        "covariance": CovarianceTable.to_dict(),
        "sensor": SensorModel.to_dict(),           # optional: the net as a sensor, for tracking
        "heldout": {rmse, samples, seed},
        "training": {...}}}                       # profile parameters, schedule, iterations, seconds
"""
from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_bytes
from beacon_sim.scene import Scene

from .covariance_table import CovarianceTable
from .sensor_model import SensorModel
from .networks import Localizer, NetworkSpec

FORMAT = "beacon_localization/net"
VERSION = 1


def beacons_hash(positions: np.ndarray, channel: np.ndarray, tx_power_db: np.ndarray,
                 heights: np.ndarray | None = None) -> str:
    """
    Return the SHA-256 over the beacons as a layout file stores them, in order.

    Positions are rounded to 1e-6, powers to 1e-4, heights to 1e-6 where set.
    """
    content = {
        "positions": np.round(np.asarray(positions, float).reshape(-1, 2), 6).tolist(),
        "channel": np.asarray(channel, int).reshape(-1).tolist(),
        "tx_power_db": np.round(np.asarray(tx_power_db, float).reshape(-1), 4).tolist(),
    }
    if heights is not None and np.isfinite(heights).any():  # planar layouts keep the hash they always had
        content["heights"] = [None if not np.isfinite(z) else round(float(z), 6) for z in np.asarray(heights, float)]
    return hashlib.sha256(json.dumps(content).encode()).hexdigest()


def profile_params(scene: Scene) -> dict:
    """Return the propagation physics (every model parameter, not the profile's name)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in scene.profile.summary().items() if k != "name"}


def scene_fingerprint(scene: Scene) -> dict:
    lay = scene.layout
    return {
        "floorplan": scene.plan.name,
        "floorplan_hash": scene.plan.content_hash,
        "profile": scene.profile.name,
        "profile_params": profile_params(scene),
        "kind": scene.profile.kind,
        "channels": int(lay.channels),
        "rss_length": int(scene.rss_length),
        "beacon_count": int(lay.count),
        "beacons_hash": beacons_hash(lay.positions, lay.channel, lay.tx_power_db, lay.heights),
    }


def _same_value(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_value(x, y) for x, y in zip(a, b))
    return a == b


def check_compatible(trained: dict, scene: Scene, source: str) -> None:
    """Refuse a network trained for another floor plan, propagation model, channel count or beacon layout."""
    now = scene_fingerprint(scene)
    if trained.get("floorplan_hash") != now["floorplan_hash"]:
        raise ConfigError(source, "floorplan_hash",
                          f"network was trained for floor plan {trained.get('floorplan')!r} "
                          f"({str(trained.get('floorplan_hash'))[:12]}), the scene's {now['floorplan']!r} is "
                          f"{now['floorplan_hash'][:12]}")
    old_params, new_params = trained.get("profile_params", {}), now["profile_params"]
    # A parameter added to the model after the network was trained had its default then.
    defaults = {f.name: f.default for f in fields(type(scene.model)) if f.init}
    old_params = {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in defaults.items() if k in new_params},
                  **old_params}
    differing = sorted(k for k in set(old_params) | set(new_params)
                       if not _same_value(old_params.get(k), new_params.get(k)))
    if differing:
        k = differing[0]
        raise ConfigError(source, "profile",
                          f"network was trained with propagation {trained.get('profile')!r}, the scene uses "
                          f"{now['profile']!r} ({k}: {old_params.get(k)!r} vs {new_params.get(k)!r})")
    for key, what in (("channels", "channels"), ("rss_length", "RSS entries"), ("beacon_count", "beacons")):
        if trained.get(key) != now[key]:
            raise ConfigError(source, key, f"network was trained for {trained.get(key)} {what}, the layout has "
                                           f"{now[key]}")
    if trained.get("beacons_hash") != now["beacons_hash"]:
        raise ConfigError(source, "beacons_hash",
                          "network was trained for other beacon positions/channels/powers than the layout's "
                          "(retrain it for this layout)")


@dataclass
class TrainedModel:
    """A trained localizer with what it was trained for and its calibrated covariance table."""

    network: Localizer
    scene: dict  # scene_fingerprint() of the scene it was trained on
    covariance: CovarianceTable
    heldout: dict  # {rmse, samples, seed}
    training: dict
    sensor: SensorModel | None = None  # the distribution of its estimates given the true position (tracking)

    def to_payload(self) -> dict:
        net = self.network
        std = net.standardize.std.detach().cpu()
        meta = {
            "scene": self.scene,
            "network": net.spec.to_dict(),
            "input": {"transform": net.spec.transform, "log_offset": net.spec.log_offset,
                      "mean": net.standardize.mean.detach().cpu().tolist(), "std": std.tolist()},
            "covariance": self.covariance.to_dict(),
            "heldout": dict(self.heldout),
            "training": dict(self.training),
        }
        if self.sensor is not None:
            meta["sensor"] = self.sensor.to_dict()
        state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        return {"format": FORMAT, "version": VERSION, "state_dict": state, "metadata": meta}

    def save(self, path: str | Path) -> None:
        """Atomic: the file is either the previous one or the complete new one."""
        buffer = io.BytesIO()
        torch.save(self.to_payload(), buffer)
        atomic_write_bytes(path, buffer.getvalue())


def load_model(path: str | Path, *, device: torch.device | str = "cpu") -> TrainedModel:
    """Read model.pt (``weights_only=True``); malformed files raise :class:`ConfigError`."""
    src = str(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ConfigError(src, None, "model file not found") from None
    except Exception as exc:  # noqa: BLE001 - pickle/zip errors of a foreign or damaged file
        raise ConfigError(src, None, f"not a loadable model file ({exc.__class__.__name__}: "
                                     f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ConfigError(src, "format", f"expected a {FORMAT} file")
    if payload.get("version") != VERSION:
        raise ConfigError(src, "version", f"unsupported version {payload.get('version')!r} (expected {VERSION})")
    meta = payload["metadata"]
    spec = NetworkSpec.from_dict(meta["network"])
    center = payload["state_dict"]["center"]
    net = Localizer(spec, center, payload["state_dict"]["half_extent"])
    try:
        net.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise ConfigError(src, "state_dict", f"does not fit the stored architecture ({str(exc).splitlines()[0]})") \
            from None
    net.to(device).eval()
    sensor = SensorModel.from_dict(meta["sensor"]) if meta.get("sensor") is not None else None
    return TrainedModel(net, meta["scene"], CovarianceTable.from_dict(meta["covariance"]), meta.get("heldout", {}),
                        meta.get("training", {}), sensor)
