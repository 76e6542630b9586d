"""rosbag2 reading and writing on top of ``rosbags`` (ROS-free: works without rclpy).

Writing: :class:`SplitBagWriter` writes a rosbag2 version 9 directory (``mcap`` or ``sqlite3`` storage) that
survives interruption. Messages go into a split file that is finalized ("rolled over") whenever :meth:`flush` is
called (the recorder calls it every ``split_seconds``) and on :meth:`close`; each finished split is moved into the
bag directory and ``metadata.yaml`` is rewritten atomically to list it. So at any moment the bag directory holds only
complete storage files and a valid ``metadata.yaml`` describing exactly those files. What an interruption costs:

* SIGINT/SIGTERM (``close``): nothing; the open split is finalized.
* SIGKILL / power loss: the open split only (at most ``split_seconds`` of data, plus however long the flush timer
  was held up). It lives in the hidden ``.open/`` folder inside the bag, which readers ignore. A bag killed before
  its first split was finalized still has the ``metadata.yaml`` written at open: valid, with no files.

Reading: :func:`open_bag` wraps ``rosbags.rosbag2.Reader`` and turns every way a path can
fail to be a readable bag (missing, not a bag, truncated, corrupt) into a one-line :class:`ConfigError`.
"""
from __future__ import annotations

import os
import shutil
import sqlite3
import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys import Stores, get_typestore

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_text, dump_yaml

from .metrics import StampedPoses

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
STORAGE_SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}
BAG_VERSION = 9
POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TRUTH_TYPE = "geometry_msgs/msg/PoseStamped"
RSS_TYPE = "sensor_msgs/msg/JointState"
NO_MESSAGES_START = 2 ** 63 - 1  # rosbag2's starting_time of a bag without messages (time_point::max)
_INFINITE_NS = 2 ** 63 - 1  # RMW_DURATION_INFINITE in nanoseconds


@lru_cache(maxsize=1)
def typestore():
    """The ROS 2 Jazzy message definitions (std/geometry/sensor/nav/rosgraph msgs and friends)."""
    return get_typestore(Stores.ROS2_JAZZY)


def qos_time(nanoseconds: int) -> QosTime:
    """rmw_time_t of a duration in ns; infinite (>= 2^63 - 1) maps to RMW_DURATION_INFINITE {9223372036, 854775807}."""
    sec, nsec = divmod(min(int(nanoseconds), _INFINITE_NS), 1_000_000_000)
    return QosTime(sec, nsec)


def make_qos(history: int, depth: int, reliability: int, durability: int, deadline_ns: int, lifespan_ns: int,
             liveliness: int, liveliness_lease_ns: int, avoid_ros_namespace_conventions: bool = False) -> Qos:
    """A rosbags :class:`Qos` from rmw enum values (rmw's and rosbags' enum numbering agree) and ns durations."""
    return Qos(QosHistory(int(history)), int(depth), QosReliability(int(reliability)),
               QosDurability(int(durability)), qos_time(deadline_ns), qos_time(lifespan_ns),
               QosLiveliness(int(liveliness)), qos_time(liveliness_lease_ns), bool(avoid_ros_namespace_conventions))


def qos_duration_ns(value: QosTime) -> int:
    """Inverse of :func:`qos_time`: RMW_DURATION_INFINITE back to 2^63 - 1 ns."""
    return min(value.sec * 1_000_000_000 + value.nsec, _INFINITE_NS)


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def normalize_topic(name: str) -> str:
    """Bags store fully qualified names: ``rss`` and ``/rss`` name the same topic."""
    return "/" + name.lstrip("/")


# --------------------------------------------------------------------------------------------------------------
# Writing


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: list[Qos]
    digest: str
    count: int = 0


@dataclass
class _FileInfo:
    path: str
    start: int
    end: int
    count: int


class SplitBagWriter:
    """Interruption-safe rosbag2 (version 9) writer: ``add_topic`` then ``write``; ``flush`` every second or so.

    ``path`` must not exist. Timestamps are the bag (receive) times in ns. Not thread-safe: call from one thread.
    """

    def __init__(self, path: str | os.PathLike, storage: str = "mcap", *, ros_distro: str = "jazzy",
                 fsync: bool = True):
        if storage not in STORAGES:
            raise ConfigError("storage", None, f"unknown storage {storage!r} (choose {', '.join(STORAGES)})")
        self.path = Path(path)
        self.storage = storage
        self.ros_distro = ros_distro
        self.fsync = fsync
        self.topics: dict[str, _Topic] = {}
        self.files: list[_FileInfo] = []
        self._split: Writer | None = None
        self._connections: dict[str, Any] = {}
        self._split_info: _FileInfo | None = None
        self._split_counts: dict[str, int] = {}
        self._opened = False
        self._closed = False

    # -- lifecycle -------------------------------------------------------------------------------------------
    def open(self) -> "SplitBagWriter":
        if self.path.exists():
            raise ConfigError(self.path, None, "exists already; a recording never overwrites (pick a new output)")
        try:
            self.path.mkdir(parents=True)
        except OSError as exc:
            raise ConfigError(self.path, None, f"cannot create the bag directory ({exc.strerror})") from None
        self._opened = True
        self._write_metadata()
        return self

    def __enter__(self) -> "SplitBagWriter":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def split_message_count(self) -> int:
        """Messages in the open split (lost on SIGKILL)."""
        return self._split_info.count if self._split_info else 0

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = ()) -> None:
        """Register a topic of a ROS 2 message type known to :func:`typestore` with its publishers' offered QoS."""
        self._check_open()
        if topic in self.topics:
            raise ValueError(f"topic {topic} is already in the bag")
        store = typestore()
        if msgtype not in store.fielddefs:
            raise ConfigError(topic, None, f"message type {msgtype} is not a known ROS 2 Jazzy type")
        self.topics[topic] = _Topic(topic, msgtype, list(offered_qos), store.hash_rihs01(msgtype))
        if self._split is not None:
            self._add_connection(self.topics[topic])

    def write(self, topic: str, timestamp: int, data: bytes | memoryview) -> None:
        self._check_open()
        entry = self.topics[topic]
        if self._split is None:
            self._open_split()
        self._split.write(self._connections[topic], int(timestamp), data)
        entry.count += 1
        self._split_counts[topic] += 1
        info = self._split_info
        info.start, info.end, info.count = min(info.start, timestamp), max(info.end, timestamp), info.count + 1

    def flush(self) -> bool:
        """Finalize the open split if it holds messages (the next write starts a new one). True if it did."""
        self._check_open()
        if self._split is None or not self._split_info.count:
            return False
        self._finish_split()
        return True

    def close(self) -> None:
        """Finalize the open split and the metadata. A bag always ends with at least one storage file."""
        if not self._opened or self._closed:
            return
        if self._split is None and not self.files:
            self._open_split()  # an empty recording still gets a (message-less) storage file, as rosbag2 does
        if self._split is not None:
            self._finish_split()
        shutil.rmtree(self.path / ".open", ignore_errors=True)
        self._closed = True

    # -- internals -------------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if not self._opened or self._closed:
            raise RuntimeError("the bag is not open")

    def _open_split(self) -> None:
        index = len(self.files)
        name = f"{self.path.name}_{index}"
        staging = self.path / ".open" / name
        shutil.rmtree(staging, ignore_errors=True)
        staging.parent.mkdir(exist_ok=True)
        writer = Writer(staging, version=BAG_VERSION, storage_plugin=STORAGES[self.storage])
        writer.open()
        self._split = writer
        self._connections = {}
        self._split_counts = {}
        self._split_info = _FileInfo(name + STORAGE_SUFFIX[self.storage], NO_MESSAGES_START, 0, 0)
        for topic in self.topics.values():
            self._add_connection(topic)

    def _add_connection(self, topic: _Topic) -> None:
        self._connections[topic.name] = self._split.add_connection(
            topic.name, topic.msgtype, typestore=typestore(), offered_qos_profiles=topic.qos)
        self._split_counts[topic.name] = 0

    def _finish_split(self) -> None:
        writer, info = self._split, self._split_info
        self._split = None
        writer.close()
        staged = writer.path / info.path
        if self.fsync:
            with open(staged, "rb") as fh:
                os.fsync(fh.fileno())
        os.replace(staged, self.path / info.path)
        shutil.rmtree(writer.path, ignore_errors=True)
        self.files.append(info)
        self._write_metadata()

    def metadata(self) -> dict:
        """The ``metadata.yaml`` mapping of the finished splits (rosbag2 0.26 / Jazzy layout, version 9)."""
        # Only messages in finished files count; the open split's messages are not in the bag yet.
        pending = self._split_counts if self._split is not None else {}
        counts = {t.name: t.count - pending.get(t.name, 0) for t in self.topics.values()}
        with_messages = [f for f in self.files if f.count]
        start = min((f.start for f in with_messages), default=NO_MESSAGES_START)
        end = max((f.end for f in with_messages), default=NO_MESSAGES_START)
        return {"rosbag2_bagfile_information": {
            "version": BAG_VERSION,
            "storage_identifier": self.storage,
            "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": sum(f.count for f in self.files),
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.msgtype, "serialization_format": "cdr",
                                    "offered_qos_profiles": dump_qos_v9(t.qos),
                                    "type_description_hash": t.digest},
                 "message_count": counts[t.name]}
                for t in self.topics.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [f.path for f in self.files],
            "files": [{"path": f.path,
                       "starting_time": {"nanoseconds_since_epoch": f.start if f.count else NO_MESSAGES_START},
                       "duration": {"nanoseconds": f.end - f.start if f.count else 0},
                       "message_count": f.count} for f in self.files],
            "custom_data": None,
            "ros_distro": self.ros_distro,
        }}

    def _write_metadata(self) -> None:
        atomic_write_text(self.path / "metadata.yaml", dump_yaml(self.metadata()))


# --------------------------------------------------------------------------------------------------------------
# Reading


def _read_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [ReaderError, WriterError, OSError, ValueError, KeyError, IndexError,
                                         EOFError, struct.error, sqlite3.Error, AssertionError]
    try:
        import apsw  # rosbags' sqlite3 reader
        errors.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags pulls it in
        pass
    return tuple(errors)


READ_ERRORS = _read_errors()


@dataclass(frozen=True)
class BagTopic:
    name: str
    msgtype: str
    count: int
    offered_qos: tuple[Qos, ...]


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    timestamp: int  # bag (receive) time, ns
    data: bytes  # CDR


class BagReader:
    """An open bag: :attr:`topics`, :meth:`messages`, :meth:`decode`. Use as a context manager."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.source = str(path)
        if not self.path.exists():
            raise ConfigError(self.source, None, "no such bag (path not found)")
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            raise ConfigError(self.source, None, "not a rosbag2 bag (directory without metadata.yaml)")
        if self.path.is_file() and self.path.suffix not in STORAGE_SUFFIX.values():
            raise ConfigError(self.source, None, "not a rosbag2 bag (expected a bag directory, .mcap or .db3 file)")
        if self.path.is_dir():
            _remove_empty_staging(self.path / ".open")
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except READ_ERRORS as exc:
            raise self._error(exc) from None
        topics: dict[str, BagTopic] = {}
        for conn in self._reader.connections:
            qos = tuple(getattr(conn.ext, "offered_qos_profiles", ()) or ())
            old = topics.get(conn.topic)
            count = conn.msgcount + (old.count if old else 0)
            topics[conn.topic] = BagTopic(conn.topic, conn.msgtype, count, old.offered_qos if old else qos)
        self.topics = topics

    def _error(self, exc: BaseException) -> ConfigError:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        return ConfigError(self.source, None, f"cannot read bag, truncated or corrupt? ({reason})")

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            self._reader.close()
        except READ_ERRORS:
            pass

    @property
    def start_time(self) -> int:
        return self._reader.start_time

    def find_topic(self, name: str) -> str | None:
        """The bag's name for ``name`` (exact, or with the leading slash bags use)."""
        if name in self.topics:
            return name
        full = normalize_topic(name)
        return full if full in self.topics else None

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Messages of ``topics`` (all when None) in storage order (time order within each split)."""
        wanted = None if topics is None else set(topics)
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        try:
            for conn, timestamp, data in self._reader.messages(connections=conns):
                yield BagMessage(conn.topic, conn.msgtype, timestamp, bytes(data))
        except READ_ERRORS as exc:
            raise self._error(exc) from None

    def decode(self, message: BagMessage) -> Any:
        try:
            return typestore().deserialize_cdr(message.data, message.msgtype)
        except Exception as exc:  # a malformed payload is bad input, whatever rosbags raises for it
            raise ConfigError(self.source, message.topic,
                              f"cannot decode a {message.msgtype} message ({exc.__class__.__name__})") from None


def _remove_empty_staging(staging: Path) -> None:
    """Remove a recorder's staging folder that holds no file (what a SIGKILL between splits leaves behind). One with
    files is a split being written (or a killed one) and stays; a read-only bag stays as it is."""
    if not staging.is_dir():
        return
    try:
        if any(f for _, _, files in os.walk(staging) for f in files):
            return
        shutil.rmtree(staging)
    except OSError:
        pass


def open_bag(path: str | os.PathLike) -> BagReader:
    return BagReader(path)


# --------------------------------------------------------------------------------------------------------------
# Localization recordings


@dataclass(frozen=True)
class LocalizationRecording:
    """Arrays ``bag-eval`` needs: ground truth (stamp -> position), RSS (stamp -> receive time), poses per topic."""

    truth_stamp: np.ndarray  # (T,) int64, header.stamp in ns
    truth_position: np.ndarray  # (T, 2)
    rss_stamp: np.ndarray | None  # (R,) int64; None when the bag has no RSS topic
    rss_received: np.ndarray | None  # (R,) int64 bag time
    poses: dict[str, StampedPoses]


def pose_topics(bag: BagReader) -> list[str]:
    return sorted(t.name for t in bag.topics.values() if t.msgtype == POSE_TYPE)


def read_localization(bag: BagReader, truth_topic: str = "ground_truth", rss_topic: str = "rss",
                      pose_topic_names: Sequence[str] | None = None) -> LocalizationRecording:
    """One pass over the bag collecting ground truth, RSS receive times and the poses of each pose topic.

    Raises :class:`ConfigError` when the ground truth or every pose topic is missing, or a topic has the wrong type.
    """
    truth = bag.find_topic(truth_topic)
    if truth is None:
        raise ConfigError(bag.source, truth_topic, "the bag has no ground-truth topic "
                          f"(topics: {', '.join(sorted(bag.topics)) or 'none'})")
    _check_type(bag, truth, TRUTH_TYPE)
    if pose_topic_names is None:
        poses = pose_topics(bag)
        if not poses:
            raise ConfigError(bag.source, None, f"the bag has no {POSE_TYPE} topic to evaluate "
                              f"(topics: {', '.join(sorted(bag.topics))})")
    else:
        poses = []
        for name in pose_topic_names:
            found = bag.find_topic(name)
            if found is None:
                raise ConfigError(bag.source, name, "pose topic not in the bag")
            _check_type(bag, found, POSE_TYPE)
            poses.append(found)
    rss = bag.find_topic(rss_topic)
    if rss is not None:
        _check_type(bag, rss, RSS_TYPE)

    truth_rows: list[tuple[int, float, float]] = []
    rss_rows: list[tuple[int, int]] = []
    pose_rows: dict[str, list[tuple]] = {name: [] for name in poses}
    for message in bag.messages([truth, *poses] + ([rss] if rss else [])):
        msg = bag.decode(message)
        stamp = stamp_ns(msg.header.stamp)
        if message.topic == truth:
            truth_rows.append((stamp, msg.pose.position.x, msg.pose.position.y))
        elif message.topic == rss:
            rss_rows.append((stamp, message.timestamp))
        else:
            c = msg.pose.covariance  # 6x6 row-major over (x, y, z, roll, pitch, yaw)
            pose_rows[message.topic].append((stamp, msg.pose.pose.position.x, msg.pose.pose.position.y,
                                             c[0], c[1], c[6], c[7], message.timestamp))
    if not truth_rows:
        raise ConfigError(bag.source, truth, "the ground-truth topic has no messages")

    truth_arr = np.array([(x, y) for _, x, y in truth_rows], dtype=np.float64).reshape(-1, 2)
    result = {}
    for name, rows in pose_rows.items():
        n = len(rows)
        result[name] = StampedPoses(
            stamp=np.array([r[0] for r in rows], dtype=np.int64),
            position=np.array([r[1:3] for r in rows], dtype=np.float64).reshape(n, 2),
            covariance=np.array([r[3:7] for r in rows], dtype=np.float64).reshape(n, 2, 2),
            received=np.array([r[7] for r in rows], dtype=np.int64))
    return LocalizationRecording(
        truth_stamp=np.array([r[0] for r in truth_rows], dtype=np.int64), truth_position=truth_arr,
        rss_stamp=np.array([r[0] for r in rss_rows], dtype=np.int64) if rss else None,
        rss_received=np.array([r[1] for r in rss_rows], dtype=np.int64) if rss else None,
        poses=result)


def _check_type(bag: BagReader, topic: str, msgtype: str) -> None:
    found = bag.topics[topic].msgtype
    if found != msgtype:
        raise ConfigError(bag.source, topic, f"expected {msgtype}, the bag has {found}")
