"""Beacon layouts: where the beacons are, on which channel, at what transmit power.

YAML format::

    format: beacon_localization/layout
    floorplan: office            # shipped name or path (relative to this file)
    floorplan_hash: 3f2a...      # optional: content hash of the plan it was made for (checked when present)
    propagation: nbp_paper       # shipped name or path
    channels: 8
    beacons:
      - {x: 1.5, y: 2.0, channel: 0, tx_power_db: 0.0}
    model: model.pt              # optional trained inference network (relative to this file)
    metadata: {planner: grid}    # optional: who made it, objective value, ...

The same YAML text travels on the ``layout`` topic (``std_msgs/String``, transient local).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .errors import ConfigError
from .fileio import atomic_write_text, dump_yaml, parse_yaml, plain_data, read_yaml
from .floorplan import FloorPlan
from .propagation import BeaconTensors, Profile, one_hot
from .validate import Fields

FORMAT = "beacon_localization/layout"


@dataclass(frozen=True)
class Layout:
    positions: np.ndarray  # (N, 2)
    channel: np.ndarray  # (N,) int, 0-based
    tx_power_db: np.ndarray  # (N,)
    channels: int
    floorplan: str = ""
    propagation: str = ""
    floorplan_hash: str | None = None
    model: str | None = None
    metadata: dict = field(default_factory=dict)
    source: str = ""

    @property
    def count(self) -> int:
        return int(len(self.positions))

    def beacons_per_channel(self) -> list[int]:
        return np.bincount(self.channel, minlength=self.channels).astype(int).tolist()

    def tensors(self, *, dtype: torch.dtype = torch.float32, device=None) -> BeaconTensors:
        """Hard assignment (one-hot rows)."""
        assign = one_hot(torch.as_tensor(self.channel, dtype=torch.long, device=device), self.channels, dtype)
        return BeaconTensors(torch.as_tensor(self.positions, dtype=dtype, device=device), assign,
                             torch.as_tensor(self.tx_power_db, dtype=dtype, device=device))

    def model_path(self) -> Path | None:
        if not self.model:
            return None
        p = Path(self.model)
        return p if p.is_absolute() or not self.source else Path(self.source).parent / p

    def validate(self, plan: FloorPlan, profile: Profile | None = None) -> "Layout":
        src = self.source or "layout"
        if self.floorplan_hash and self.floorplan_hash != plan.content_hash[:len(self.floorplan_hash)]:
            raise ConfigError(src, "floorplan_hash",
                              f"layout was made for another floor plan (hash {self.floorplan_hash[:12]}, "
                              f"{plan.name} has {plan.content_hash[:12]})")
        for i, ((x, y), c, p) in enumerate(zip(self.positions, self.channel, self.tx_power_db)):
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(p)):
                raise ConfigError(src, f"beacons[{i}]", f"position ({x:g}, {y:g}) and tx_power_db {p:g} must be finite")
            if not 0 <= c < self.channels:
                raise ConfigError(src, f"beacons[{i}].channel", f"channel {c} is outside 0..{self.channels - 1}")
            if not (-1e-9 <= x <= plan.width + 1e-9 and -1e-9 <= y <= plan.height + 1e-9):
                raise ConfigError(src, f"beacons[{i}]",
                                  f"position ({x:g}, {y:g}) is outside the {plan.width:g} x {plan.height:g} extent of "
                                  f"{plan.name}")
        if profile is not None and profile.kind == "interference" and self.channels != profile.model.channels:
            raise ConfigError(src, "channels",
                              f"layout has {self.channels} channels, profile {profile.name} has {profile.model.channels}")
        return self

    def with_metadata(self, **extra) -> "Layout":
        return replace(self, metadata={**self.metadata, **extra})

    # ---- serialisation ---------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        out: dict = {"format": FORMAT, "floorplan": self.floorplan, "propagation": self.propagation}
        if self.floorplan_hash:
            out["floorplan_hash"] = self.floorplan_hash
        out["channels"] = int(self.channels)
        out["beacons"] = [{"x": round(float(x), 6), "y": round(float(y), 6), "channel": int(c),
                           "tx_power_db": round(float(p), 4)}
                          for (x, y), c, p in zip(self.positions, self.channel, self.tx_power_db)]
        if self.model:
            out["model"] = self.model
        if self.metadata:
            out["metadata"] = plain_data(self.metadata)
        return out

    def to_yaml(self) -> str:
        return dump_yaml(self.to_dict())

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, self.to_yaml())


def layout_from_dict(data: object, source: str) -> Layout:
    f = Fields(data, source)
    f.unknown_keys(["format", "floorplan", "floorplan_hash", "propagation", "channels", "beacons", "model",
                    "metadata"])
    if f.has("format") and f.string("format") != FORMAT:
        raise f.error("format", f"expected {FORMAT!r}")
    channels = f.integer("channels", minimum=1, maximum=256)
    items = f.sequence("beacons")
    pos, chan, power = [], [], []
    for i, item in enumerate(items):
        bf = Fields(item, source, f"beacons[{i}]")
        bf.unknown_keys(["x", "y", "channel", "tx_power_db", "id"])
        pos.append((bf.number("x"), bf.number("y")))
        chan.append(bf.integer("channel", 0, minimum=0, maximum=channels - 1))
        power.append(bf.number("tx_power_db", 0.0, minimum=-100.0, maximum=100.0))
    meta = f.raw("metadata", {})
    if not isinstance(meta, dict):
        raise f.error("metadata", "expected a mapping")
    return Layout(positions=np.array(pos, float).reshape(-1, 2), channel=np.array(chan, int),
                  tx_power_db=np.array(power, float), channels=channels, floorplan=f.string("floorplan", ""),
                  propagation=f.string("propagation", ""), floorplan_hash=f.string("floorplan_hash", None),
                  model=f.string("model", None), metadata=meta, source=source)


def load_layout(path: str | Path) -> Layout:
    return layout_from_dict(read_yaml(path), str(path))


def layout_from_yaml(text: str, source: str = "layout message") -> Layout:
    return layout_from_dict(parse_yaml(text, source), source)

