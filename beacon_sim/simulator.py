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

r"""
The simulated beacon field without ROS: what a robot's receiver measures, and how a real scanner delivers it.

:class:`FieldSimulator` turns tick times (and the built-in trajectory, or poses from elsewhere) into measurements,
odometry and ground truth; ``field_node`` publishes them. Noise comes from ``torch.Generator``\ s seeded from
``seed``: the same seed and the same sequence of tick times give the same numbers.

A real scanner (:class:`ReceptionConfig`) does not deliver one complete vector per tick:

* **Detection.** Each reading is delivered with probability ``detection``; for a log-distance profile with a
  sensitivity floor f and ``detection_width_db`` w > 0, with probability ``detection * Phi((mu - f) / w)`` for a
  beacon whose mean RSS here is mu (packet reception falls towards the receiver's sensitivity; at the floor half
  the packets get through). Undelivered readings are absent, not reported at the floor.
* **Packaging** (``publish_mode``): ``vector`` -- one message per tick with the delivered readings; ``burst`` -- one
  message per delivered reading, all stamped with the tick; ``per_beacon`` -- one message per delivered reading,
  each taken at its own time within ``scan_jitter`` seconds before the tick (the robot moves in between), as a BLE
  scanner reports advertisements.
* **Dead beacons.** Beacons listed in ``dead`` never transmit; with ``failure_rate`` lambda > 0 every other beacon
  dies at an exponentially distributed time (rate lambda per second, seeded) and stays dead. A dead beacon's
  reading is absent (log-distance), or its signal is missing from its channel's sum (interference: the channel is
  still measured, the beacon no longer adds to it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import ConfigError
from .layout import Layout
from .scene import Scene
from .trajectory import Trajectory

PUBLISH_MODES = ("vector", "burst", "per_beacon")


def seeded_generator(seed: int, stream: int) -> torch.Generator:
    """Independent generator ``stream`` of ``seed`` (SeedSequence keeps the streams uncorrelated)."""
    state = np.random.SeedSequence([seed, stream]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(state))


@dataclass(frozen=True)
class ReceptionConfig:
    """
    How the scanner delivers readings (see the module docstring).

    The defaults are an ideal receiver: every reading of every beacon, one vector per tick.
    """

    detection: float = 1.0
    detection_width_db: float = 0.0
    publish_mode: str = "vector"
    scan_jitter: float = 0.01
    dead: tuple[str, ...] = ()
    failure_rate: float = 0.0

    def __post_init__(self):
        for name, lo, hi in (("detection", 0.0, 1.0), ("detection_width_db", 0.0, 100.0), ("scan_jitter", 0.0, 60.0),
                             ("failure_rate", 0.0, 1e3)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
                raise ConfigError(name, None, f"must be in [{lo:g}, {hi:g}], got {value!r}")
        if self.publish_mode not in PUBLISH_MODES:
            raise ConfigError("publish_mode", None, f"must be one of {', '.join(PUBLISH_MODES)}, got "
                                                    f"{self.publish_mode!r}")

    @property
    def ideal(self) -> bool:
        return self.detection == 1.0 and self.detection_width_db == 0.0 and not self.dead and not self.failure_rate


@dataclass(frozen=True)
class Scan:
    """
    Readings taken together, with the true pose then.

    Readings taken together: ``values`` of RSS entries ``entries`` at ``offset`` seconds from the tick, with the
    true pose then.
    """

    offset: float
    position: np.ndarray  # (2,)
    yaw: float
    entries: np.ndarray  # (n,) int, layout order
    values: np.ndarray  # (n,)


@dataclass(frozen=True)
class Tick:
    position: np.ndarray  # (2,) true position at the tick
    yaw: float
    rss: np.ndarray  # (K,) the full reading at the tick position (every entry, ideal reception)
    odom_pose: tuple[float, float, float] | None  # (x, y, yaw) in the odometry frame
    twist: tuple[float, float, float] | None  # (vx, vy, wz) in the body frame
    odom_variance: tuple[float, float, float] | None  # accumulated (x, y, yaw) variance of odom_pose
    scans: tuple[Scan, ...] = field(default=())  # what the scanner delivers, in stamp order (one message each)


class FieldSimulator:
    """
    Measurements (and odometry on the built-in trajectory) for a sequence of tick times.

    Odometry: between ticks the true pose changes by ``d = R(-yaw_prev) (p - p_prev)`` (body frame) and
    ``dyaw = wrap(yaw - yaw_prev)``; the twist is ``(d, dyaw) / dt`` plus N(0, odom_noise^2) per component, and the
    odometry pose integrates the noisy twist from the true start pose (noise 0: odometry = truth).
    """

    def __init__(self, scene: Scene, trajectory: Trajectory | None, *, seed: int = 0, odom_noise: float = 0.0,
                 reception: ReceptionConfig = ReceptionConfig()):
        self.scene = scene
        self.trajectory = trajectory
        self.odom_noise = float(odom_noise)
        self.reception = reception
        self._rss_gen = seeded_generator(seed, 0)
        self._odom_gen = seeded_generator(seed, 1)
        self._reception_rng = np.random.default_rng([seed, 2])
        self._last: tuple[float, np.ndarray, float] | None = None  # (t, true position, true yaw)
        self._odom = None  # (x, y, yaw)
        self._odom_var = np.zeros(3)
        self._alive_scenes: dict[bytes, Scene] = {}
        self._set_lifetimes()

    def _set_lifetimes(self) -> None:
        """
        Set the death time of every beacon (seconds; inf: never).

        It is 0 for the dead ones, exponential with the failure rate for the others.
        """
        layout = self.scene.layout
        ids = layout.beacon_ids
        unknown = sorted(set(self.reception.dead) - set(ids))
        if unknown:
            raise ConfigError("dead_beacons", None, f"no beacon with id {', '.join(unknown)} in the layout "
                                                    f"(ids: {', '.join(ids[:8])}{'...' if len(ids) > 8 else ''})")
        rate = self.reception.failure_rate
        life = (self._reception_rng.exponential(1.0 / rate, layout.count) if rate > 0
                else np.full(layout.count, np.inf))
        life[[ids.index(d) for d in self.reception.dead]] = 0.0
        self.death_time = life

    @property
    def entry_labels(self) -> tuple[str, ...]:
        from .readings import entry_labels
        return entry_labels(self.scene)

    def set_layout(self, layout: Layout) -> None:
        """Validate against the plan and profile (ConfigError) and swap; the beacons' lifetimes start afresh."""
        scene = self.scene.with_layout(layout)
        before = self.scene
        self.scene, self._alive_scenes = scene, {}
        try:
            self._set_lifetimes()
        except ConfigError:
            self.scene = before
            raise

    def alive(self, t: float) -> np.ndarray:
        """(L,) bool: the beacons still transmitting at time ``t``."""
        return self.death_time > t

    def dead_at(self, t: float) -> list[str]:
        ids = self.scene.layout.beacon_ids
        return [ids[i] for i in np.flatnonzero(~self.alive(t))]

    def measure(self, position: np.ndarray) -> np.ndarray:
        return self.scene.sample_rss(np.asarray(position, dtype=float).reshape(1, 2), self._rss_gen)[0]

    def tick(self, t: float, pose: tuple[float, float, float] | None = None) -> Tick:
        """
        Return the measurement at time ``t`` (s) at ``pose`` (x, y, yaw).

        When ``pose`` is None, the measurement is taken on the trajectory.
        """
        position, yaw = self._pose(t, pose)
        rss = self.measure(position)
        if self.reception.ideal and self.reception.publish_mode == "vector":
            scans = (Scan(0.0, position, yaw, np.arange(len(rss)), rss),)
        else:
            scans = self._scans(t, pose, position, yaw, rss)
        if pose is not None:
            return Tick(position, yaw, rss, None, None, None, scans)
        twist = self._odometry(t, position, yaw)
        return Tick(position, yaw, rss, tuple(self._odom), twist, tuple(self._odom_var), scans)

    def _pose(self, t: float, pose) -> tuple[np.ndarray, float]:
        if pose is None:
            state = self.trajectory.state(t)
            return state.position, float(state.heading)
        return np.array(pose[:2], dtype=float), float(pose[2])

    def _scans(self, t: float, pose, position: np.ndarray, yaw: float, rss: np.ndarray) -> tuple[Scan, ...]:
        """
        Return what the scanner delivers at tick ``t`` (see the module docstring).

        ``rss`` is the tick's full reading.
        """
        cfg, scene = self.reception, self.scene
        k = scene.rss_length
        alive = self.alive(t)
        per_beacon = cfg.publish_mode == "per_beacon"
        offsets = -self._reception_rng.random(k) * cfg.scan_jitter if per_beacon else np.zeros(k)
        poses = [self._pose(t + o, pose) for o in offsets] if per_beacon else [(position, yaw)] * k
        interference = scene.profile.kind == "interference"
        needs_mean = not interference and cfg.detection_width_db > 0 and scene.model.sensitivity_db is not None
        if per_beacon or (interference and not alive.all()):
            # Entry e measured at its own pose, by the beacons still alive: one reading per (pose, entry) pair.
            points = np.array([p for p, _ in poses]) if per_beacon else position[None]
            live = self._alive_scene(alive)
            if live.layout.count:
                terms = live.model.path_terms(live.features(points), live.beacons)
                assignment = live.beacons.assignment
            else:  # nothing transmits: an interference receiver still measures its noise
                terms = torch.zeros((len(points), 1), dtype=torch.float64)
                assignment = torch.zeros((1, k if interference else 1), dtype=torch.float64)
            sample = live.model.sample_from_terms(terms, assignment, self._rss_gen).numpy()
            rows = np.arange(k) if per_beacon else np.zeros(k, dtype=int)
            if interference:
                values, mean_db = sample[rows, np.arange(k)], None
            else:  # entries are beacons: the live layout's columns
                columns = np.cumsum(alive) - 1
                values, mean_db = np.full(k, np.nan), np.full(k, -np.inf)
                values[alive] = sample[rows[alive], columns[alive]]
                mean_db[alive] = terms.numpy()[rows[alive], columns[alive]]
        else:
            values = np.where(alive, rss, np.nan) if not interference else rss.copy()
            mean_db = (scene.model.path_terms(scene.features(position[None]), scene.beacons).numpy()[0]
                       if needs_mean else None)
        p = np.full(k, cfg.detection)
        if needs_mean:
            from scipy.special import ndtr
            p = p * ndtr((mean_db - scene.model.sensitivity_db) / cfg.detection_width_db)
        entries = np.flatnonzero(np.isfinite(values) & (self._reception_rng.random(k) < p))
        if cfg.publish_mode == "vector":
            return (Scan(0.0, position, yaw, entries, values[entries]),) if len(entries) else ()
        order = entries[np.argsort(offsets[entries], kind="stable")]
        return tuple(Scan(float(offsets[e]), np.asarray(poses[e][0]), float(poses[e][1]), np.array([e]),
                          values[[e]]) for e in order)

    def _alive_scene(self, alive: np.ndarray) -> Scene:
        key = alive.tobytes()
        found = self._alive_scenes.get(key)
        if found is None:
            layout = self.scene.layout
            found = self.scene if alive.all() else Scene(self.scene.plan, self.scene.profile, layout.subset(alive))
            self._alive_scenes[key] = found
        return found

    def _odometry(self, t: float, position: np.ndarray, yaw: float) -> tuple[float, float, float]:
        last = self._last
        self._last = (t, position, yaw)
        if last is None or t <= last[0]:
            if self._odom is None:
                self._odom = np.array([position[0], position[1], yaw])
            return (self.trajectory.speed, 0.0, 0.0) if self.trajectory is not None else (0.0, 0.0, 0.0)
        dt = t - last[0]
        c, s = math.cos(last[2]), math.sin(last[2])
        dx, dy = position - last[1]
        twist = np.array([c * dx + s * dy, -s * dx + c * dy, _wrap(yaw - last[2])]) / dt
        if self.odom_noise > 0:
            twist = twist + self.odom_noise * torch.randn(3, generator=self._odom_gen, dtype=torch.float64).numpy()
            self._odom_var += (self.odom_noise * dt) ** 2
        ox, oy, oyaw = self._odom
        c, s = math.cos(oyaw), math.sin(oyaw)
        step = twist * dt
        self._odom = np.array([ox + c * step[0] - s * step[1], oy + s * step[0] + c * step[1],
                               _wrap(oyaw + step[2])])
        return tuple(float(v) for v in twist)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi
