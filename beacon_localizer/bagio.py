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
rosbag2 reading and writing (ROS-free: works without rclpy; message definitions from ``rosbags``).

Writing: :class:`SplitBagWriter` writes a rosbag2 version 9 directory the way rosbag2 Jazzy does (``mcap`` or
``sqlite3`` storage, ``ros_distro: jazzy``, each topic's ``type_description_hash``; in MCAP each channel's metadata
holds ``offered_qos_profiles`` and ``topic_type_hash``). By default everything goes into one storage file, as
``ros2 bag record`` does (no split); ``split_seconds`` / ``split_bytes`` start a new file like rosbag2's
``--max-bag-duration`` / ``--max-bag-size``. Crash safety comes from :meth:`SplitBagWriter.flush` (the recorder calls
it every second): it makes everything written so far durable and rewrites ``metadata.yaml`` (atomically) to describe
it, so at any moment the bag directory holds a valid ``metadata.yaml`` listing every storage file.

* MCAP, written with the ``mcap`` library's Writer: messages go into chunks (rosbag2's 768 KiB, uncompressed,
  plus a CRC that rosbag2 leaves out); a chunk reaches the file when it is full and at every flush, and the file is
  fsync'ed at every flush. As in the MCAP C++ writer rosbag2 uses, schemas and channels go into the chunk being
  built (and again into the summary at close); a ``rosbag2`` metadata record (the bag's metadata, ``ros_distro``)
  is written when the file is opened and again when it is closed. A killed writer leaves a file without summary
  and footer whose complete chunks :class:`BagReader` recovers.
* sqlite3: rosbag2's "resilient" settings (``journal_mode=WAL``; ``synchronous=FULL`` with ``fsync``, else
  ``NORMAL``) with a commit at every flush; :meth:`SplitBagWriter.close` checkpoints and leaves a plain ``.db3``.
  A killed writer leaves ``<file>.db3-wal`` next to it, which :class:`BagReader` replays on a temporary copy.

What an interruption costs: SIGINT/SIGTERM (``close``): nothing. SIGKILL: the messages written since the last
flush (the recorder: at most ``flush_seconds``, 1 s, plus however long the flush timer was held up). Power loss with
``fsync`` (the default): the same by design (fsync at every flush; not tested).

Reading: :func:`open_bag` reads a bag directory or a single ``.mcap`` / ``.db3`` file. A storage file that is
truncated, corrupt or missing costs only itself: the rest of the bag and whatever the damaged file still holds
(every complete MCAP chunk; every committed sqlite transaction) are read, with one warning line naming the file.
A bag with nothing readable, or a path that is not a bag, is a one-line :class:`ConfigError`. MCAP files are read
with ``mcap`` (a complete file through its summary; any other record by record up to the first damaged one),
sqlite3 files and compressed bags with ``rosbags``.
"""
from __future__ import annotations

import heapq
import os
import shutil
import sqlite3
import struct
import sys
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path, PurePath
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np
import yaml
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, WriterError
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader
from rosbags.typesys import Stores, get_typestore

from beacon_sim.errors import ConfigError
from beacon_sim.fileio import atomic_write_text, dump_yaml

from .metrics import StampedPoses

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
STORAGE_SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}
BAG_VERSION = 9
ROS_DISTRO = "jazzy"
POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TRUTH_TYPE = "geometry_msgs/msg/PoseStamped"
RSS_TYPE = "sensor_msgs/msg/JointState"
NO_MESSAGES_START = 2 ** 63 - 1  # rosbag2's starting_time of a bag without messages (time_point::max)
_INFINITE_NS = 2 ** 63 - 1  # RMW_DURATION_INFINITE in nanoseconds
MCAP_CHUNK_SIZE = 768 * 1024  # the MCAP C++ writer's default chunk size, which rosbag2_storage_mcap keeps
SQLITE_SCHEMA_VERSION = 4  # rosbag2_storage_sqlite3 (Jazzy) kDBSchemaVersion_


@lru_cache(maxsize=1)
def typestore():
    """Return the ROS 2 Jazzy message definitions (std/geometry/sensor/nav/rosgraph msgs and friends)."""
    return get_typestore(Stores.ROS2_JAZZY)


def qos_time(nanoseconds: int) -> QosTime:
    """rmw_time_t of a duration in ns; infinite (>= 2^63 - 1) maps to RMW_DURATION_INFINITE {9223372036, 854775807}."""
    sec, nsec = divmod(min(int(nanoseconds), _INFINITE_NS), 1_000_000_000)
    return QosTime(sec, nsec)


def make_qos(history: int, depth: int, reliability: int, durability: int, deadline_ns: int, lifespan_ns: int,
             liveliness: int, liveliness_lease_ns: int, avoid_ros_namespace_conventions: bool = False) -> Qos:
    """Build a rosbags :class:`Qos` from rmw enum values (rmw's and rosbags' enum numbering agree) and ns durations."""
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


def qos_yaml(profiles: Sequence[Qos]) -> str:
    """``offered_qos_profiles`` as rosbag2 (version 9) serializes it into MCAP channels and sqlite3 topics."""
    return yaml.safe_dump(dump_qos_v9(list(profiles)), sort_keys=False, default_flow_style=False).strip()


# --------------------------------------------------------------------------------------------------------------
# Writing: the storage files


class _McapFile:
    """
    One MCAP storage file in rosbag2_storage_mcap's layout, written by ``mcap``'s Writer.

    The layout: profile ``ros2``, ``ros2msg`` schemas, one ``cdr`` channel per topic, uncompressed chunks with
    message indexes, a full summary. A kill loses only the chunk still in memory: the header and metadata reach the
    file at once, each chunk (with the schemas and channels registered since the previous one) when it is full or
    flushed.
    """

    def __init__(self, path: Path, metadata_yaml: str, *, chunk_size: int = MCAP_CHUNK_SIZE):
        self.path = path
        self._fh = open(path, "xb")
        # rosbag2 Jazzy's defaults (chunks uncompressed), but with chunk CRCs, which rosbag2 leaves out
        # (noChunkCRC): they let the reader tell a damaged chunk from a good one.
        self._writer = McapWriter(self._fh, chunk_size=chunk_size, compression=CompressionType.NONE, enable_crcs=True)
        self._schemas: dict[str, int] = {}  # message type -> schema id
        self._channels: dict[int, int] = {}  # our channel id -> the Writer's
        self._pending = 0  # bytes of the messages in the chunk being built
        self._writer.start(profile="ros2")
        self._write_metadata(metadata_yaml)  # rosbag2 writes the bag's metadata (ros_distro...) when it opens a file
        self._fh.flush()

    @property
    def size(self) -> int:
        """Bytes in the file plus the chunk being built (what rosbag2's max_bagfile_size compares with)."""
        return self._fh.tell() + self._pending

    def _write_metadata(self, metadata_yaml: str) -> None:
        self._writer.add_metadata("rosbag2", {"serialized_metadata": metadata_yaml})

    def add_channel(self, channel_id: int, topic: str, msgtype: str, qos: str, type_hash: str) -> None:
        end = self._fh.tell()
        if msgtype not in self._schemas:
            msgdef, _ = typestore().generate_msgdef(msgtype, ros_version=2)
            self._schemas[msgtype] = self._writer.register_schema(msgtype, "ros2msg", msgdef.encode())
        self._channels[channel_id] = self._writer.register_channel(
            topic, "cdr", self._schemas[msgtype], metadata={"offered_qos_profiles": qos, "topic_type_hash": type_hash})
        self._track(end, 0)

    def write(self, channel_id: int, log_time: int, publish_time: int, data: bytes | memoryview) -> None:
        end = self._fh.tell()
        self._writer.add_message(self._channels[channel_id], log_time, data, publish_time)
        self._track(end, 31 + len(data))  # record header, channel id, sequence, log and publish time, data

    def _track(self, end: int, added: int) -> None:
        """After a Writer call made at file offset ``end``: a chunk that went out (it was full) goes on to the OS."""
        if self._fh.tell() != end:
            self._fh.flush()
            self._pending = 0
        else:
            self._pending += added

    def flush(self, fsync: bool) -> None:
        self._writer.flush()  # finishes the chunk in progress and flushes the stream
        self._pending = 0
        if fsync:
            os.fsync(self._fh.fileno())

    def close(self, metadata_yaml: str, fsync: bool) -> None:
        self._write_metadata(metadata_yaml)  # the final metadata, as rosbag2 writes it when it closes a file
        self._writer.finish()  # the last chunk, data end, summary (schemas, channels, statistics, indexes), footer
        self._fh.flush()
        if fsync:
            os.fsync(self._fh.fileno())
        self._fh.close()

    def abort(self) -> None:
        self._fh.close()


class _Sqlite3File:
    """
    One sqlite3 storage file in rosbag2_storage_sqlite3's schema (version 4).

    It is written with rosbag2's "resilient" settings: WAL journal, a transaction per flush. Closing checkpoints and
    leaves a plain (rollback-journal) .db3.
    """

    SCHEMA = """
    CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
    CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);
    CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
      serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL, type_description_hash TEXT NOT NULL);
    CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL, encoding TEXT NOT NULL,
      encoded_message_definition TEXT NOT NULL, type_description_hash TEXT NOT NULL);
    CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL,
      data BLOB NOT NULL);
    CREATE INDEX timestamp_idx ON messages (timestamp ASC);
    """

    def __init__(self, path: Path, metadata_yaml: str, *, fsync: bool = True):
        self.path = path
        if path.exists():
            raise FileExistsError(path)
        self._conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute(f"PRAGMA synchronous={'FULL' if fsync else 'NORMAL'}")
        self._conn.execute("BEGIN")
        for statement in self.SCHEMA.split(";"):
            if statement.strip():
                self._conn.execute(statement)
        self._conn.execute("INSERT INTO schema (schema_version, ros_distro) VALUES (?, ?)",
                           (SQLITE_SCHEMA_VERSION, ROS_DISTRO))
        self._write_metadata(metadata_yaml)
        self._conn.execute("COMMIT")
        self._conn.execute("BEGIN")
        self._types: set[str] = set()
        self._pending = 0
        self._size = self._disk_size()

    def _disk_size(self) -> int:
        size = 0
        for p in (self.path, Path(f"{self.path}-wal")):
            try:
                size += p.stat().st_size
            except OSError:
                pass
        return size

    @property
    def size(self) -> int:
        return self._size + self._pending

    def _write_metadata(self, metadata_yaml: str) -> None:
        self._conn.execute("INSERT INTO metadata (metadata_version, metadata) VALUES (?, ?)",
                           (BAG_VERSION, metadata_yaml))

    def add_channel(self, channel_id: int, topic: str, msgtype: str, qos: str, type_hash: str) -> None:
        if msgtype not in self._types:
            self._types.add(msgtype)
            msgdef, _ = typestore().generate_msgdef(msgtype, ros_version=2)
            self._conn.execute("INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition, "
                               "type_description_hash) VALUES (?, ?, ?, ?)", (msgtype, "ros2msg", msgdef, type_hash))
        self._conn.execute("INSERT INTO topics (id, name, type, serialization_format, offered_qos_profiles, "
                           "type_description_hash) VALUES (?, ?, ?, ?, ?, ?)",
                           (channel_id, topic, msgtype, "cdr", qos, type_hash))

    def write(self, channel_id: int, log_time: int, publish_time: int, data: bytes | memoryview) -> None:
        self._conn.execute("INSERT INTO messages (timestamp, topic_id, data) VALUES (?, ?, ?)",
                           (log_time, channel_id, bytes(data)))
        self._pending += len(data) + 32

    def flush(self, fsync: bool) -> None:
        self._conn.execute("COMMIT")  # synchronous=FULL (with fsync) syncs the WAL here
        self._conn.execute("BEGIN")
        self._pending = 0
        self._size = self._disk_size()

    def close(self, metadata_yaml: str, fsync: bool) -> None:
        self._write_metadata(metadata_yaml)
        self._conn.execute("COMMIT")
        self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        self._conn.execute("PRAGMA journal_mode=DELETE")  # one self-contained file, as rosbag2's default leaves
        self._conn.close()
        if fsync:
            with open(self.path, "rb") as fh:
                os.fsync(fh.fileno())

    def abort(self) -> None:
        try:
            self._conn.close()
        except sqlite3.Error:
            pass


# --------------------------------------------------------------------------------------------------------------
# Writing: the bag


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: list[Qos]
    digest: str
    channel_id: int
    count: int = 0
    durable: int = 0  # messages that a kill now would keep (as of the last flush)


@dataclass
class _FileInfo:
    path: str
    start: int = NO_MESSAGES_START
    end: int = 0
    count: int = 0
    durable: tuple[int, int, int] = (NO_MESSAGES_START, 0, 0)  # (start, end, count) as of the last flush

    def settle(self) -> None:
        self.durable = (self.start, self.end, self.count)


class SplitBagWriter:
    """
    Writer of a rosbag2 (version 9) bag, in one or several storage files.

    Call ``add_topic`` then ``write``; ``flush`` every second or so to bound what a kill loses. One storage file
    unless ``split_seconds`` (bag time since the file's first message, rosbag2's ``--max-bag-duration``) or
    ``split_bytes`` (rosbag2's ``--max-bag-size``) say otherwise, or :meth:`split` is called.

    ``path`` must not exist. Timestamps are the bag (receive) times in ns. Not thread-safe: call from one thread.
    """

    def __init__(self, path: str | os.PathLike, storage: str = "mcap", *, ros_distro: str = ROS_DISTRO,
                 fsync: bool = True, split_seconds: float = 0.0, split_bytes: int = 0,
                 chunk_size: int = MCAP_CHUNK_SIZE):
        if storage not in STORAGES:
            raise ConfigError("storage", None, f"unknown storage {storage!r} (choose {', '.join(STORAGES)})")
        if split_seconds < 0 or split_bytes < 0:
            raise ConfigError("split", None, "split_seconds and split_bytes must be >= 0 (0: no split)")
        self.path = Path(path)
        self.storage = storage
        self.ros_distro = ros_distro
        self.fsync = fsync
        self.split_ns = int(round(split_seconds * 1e9))
        self.split_bytes = int(split_bytes)
        self.chunk_size = int(chunk_size)
        self.topics: dict[str, _Topic] = {}
        self.files: list[_FileInfo] = []  # every storage file of the bag; the last one is open until close()
        self._file: _McapFile | _Sqlite3File | None = None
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
        self._open_file()  # rosbag2 creates the first storage file when the bag is opened
        return self

    def __enter__(self) -> "SplitBagWriter":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def unflushed_count(self) -> int:
        """Messages written since the last flush (what a kill now could lose)."""
        return sum(t.count - t.durable for t in self.topics.values())

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = (), type_hash: str | None = None
                  ) -> None:
        """
        Register a topic of a ROS 2 message type known to :func:`typestore`.

        The topic comes with its publishers' offered QoS and its type hash (``RIHS01_...``; default: the hash of the
        Jazzy definition, which is what rclpy reports).
        """
        self._check_open()
        if topic in self.topics:
            raise ValueError(f"topic {topic} is already in the bag")
        store = typestore()
        if msgtype not in store.fielddefs:
            raise ConfigError(topic, None, f"message type {msgtype} is not a known ROS 2 Jazzy type")
        digest = store.hash_rihs01(msgtype) if type_hash is None else type_hash
        entry = self.topics[topic] = _Topic(topic, msgtype, list(offered_qos), digest, len(self.topics) + 1)
        if self._file is not None:
            self._add_channel(entry)
        self._write_metadata()

    def write(self, topic: str, timestamp: int, data: bytes | memoryview, publish_time: int | None = None) -> None:
        """
        Write one CDR message at bag time ``timestamp``.

        ``publish_time`` (the source timestamp; default: the bag time) goes into MCAP's publish time, as rosbag2
        stores send_timestamp.
        """
        self._check_open()
        entry = self.topics[topic]
        timestamp = int(timestamp)
        if self._file is not None and self._should_split(timestamp):
            self._finish_file()
        if self._file is None:
            self._open_file()
        self._file.write(entry.channel_id, timestamp, timestamp if publish_time is None else int(publish_time), data)
        entry.count += 1
        info = self.files[-1]
        info.start, info.end, info.count = min(info.start, timestamp), max(info.end, timestamp), info.count + 1

    def flush(self) -> bool:
        """
        Make every message written so far durable and describe it in ``metadata.yaml``.

        Durable means, for MCAP: close the chunk, fsync; for sqlite3: commit. Return True if there was something to
        flush.
        """
        self._check_open()
        if self._file is None or not self.unflushed_count:
            return False
        self._file.flush(self.fsync)
        self._settle()
        self._write_metadata()
        return True

    def split(self) -> bool:
        """Finalize the open storage file now if it holds messages; the next write starts a new one."""
        self._check_open()
        if self._file is None or not self.files[-1].count:
            return False
        self._finish_file()
        return True

    def close(self) -> None:
        """Finalize the open storage file and the metadata. A bag always ends with at least one storage file."""
        if not self._opened or self._closed:
            return
        if self._file is None and not self.files:
            self._open_file()
        if self._file is not None:
            self._finish_file()
        self._closed = True

    # -- internals -------------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if not self._opened or self._closed:
            raise RuntimeError("the bag is not open")

    def _should_split(self, timestamp: int) -> bool:
        info = self.files[-1]
        if not info.count:
            return False
        if self.split_ns and timestamp - info.start > self.split_ns:
            return True
        return bool(self.split_bytes) and self._file.size >= self.split_bytes

    def _open_file(self) -> None:
        name = f"{self.path.name}_{len(self.files)}{STORAGE_SUFFIX[self.storage]}"
        self.files.append(_FileInfo(name))
        text = self._metadata_text()
        if self.storage == "mcap":
            self._file = _McapFile(self.path / name, text, chunk_size=self.chunk_size)
        else:
            self._file = _Sqlite3File(self.path / name, text, fsync=self.fsync)
        for topic in self.topics.values():
            self._add_channel(topic)
        if self.storage == "sqlite3":
            self._file.flush(self.fsync)  # the topics table is on disk before metadata.yaml names the file
        self._write_metadata()

    def _add_channel(self, topic: _Topic) -> None:
        self._file.add_channel(topic.channel_id, topic.name, topic.msgtype, qos_yaml(topic.qos), topic.digest)

    def _settle(self) -> None:
        for t in self.topics.values():
            t.durable = t.count
        self.files[-1].settle()

    def _finish_file(self) -> None:
        storage, self._file = self._file, None
        self._settle()
        storage.close(self._metadata_text(), self.fsync)
        self._write_metadata()

    def metadata(self) -> dict:
        """
        Return the ``metadata.yaml`` mapping (rosbag2 Jazzy layout, version 9) of what a kill now would keep.

        That is every storage file, with the open one's messages as of the last flush.
        """
        files = [f.durable for f in self.files]
        with_messages = [d for d in files if d[2]]
        start = min((d[0] for d in with_messages), default=NO_MESSAGES_START)
        end = max((d[1] for d in with_messages), default=NO_MESSAGES_START)
        return {"rosbag2_bagfile_information": {
            "version": BAG_VERSION,
            "storage_identifier": self.storage,
            "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": sum(d[2] for d in files),
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.msgtype, "serialization_format": "cdr",
                                    "offered_qos_profiles": dump_qos_v9(t.qos),
                                    "type_description_hash": t.digest},
                 "message_count": t.durable}
                for t in self.topics.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [f.path for f in self.files],
            "files": [{"path": f.path,
                       "starting_time": {"nanoseconds_since_epoch": d[0] if d[2] else NO_MESSAGES_START},
                       "duration": {"nanoseconds": d[1] - d[0] if d[2] else 0},
                       "message_count": d[2]} for f, d in zip(self.files, files)],
            "custom_data": None,
            "ros_distro": self.ros_distro,
        }}

    def _metadata_text(self) -> str:
        """Return the serialized metadata rosbag2 stores inside each storage file (the inner mapping, as YAML)."""
        return dump_yaml(self.metadata()["rosbag2_bagfile_information"])

    def _write_metadata(self) -> None:
        atomic_write_text(self.path / "metadata.yaml", dump_yaml(self.metadata()))


# --------------------------------------------------------------------------------------------------------------
# Reading


def _read_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [ReaderError, WriterError, McapError, OSError, ValueError, KeyError,
                                         IndexError, EOFError, struct.error, sqlite3.Error, AssertionError,
                                         TypeError, yaml.YAMLError]
    try:
        import apsw  # rosbags' sqlite3 reader
        errors.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags pulls it in
        pass
    return tuple(errors)


READ_ERRORS = _read_errors()  # ValueError covers mcap's CRCValidationError


@dataclass(frozen=True)
class BagTopic:
    name: str
    msgtype: str
    count: int
    offered_qos: tuple[Qos, ...]
    type_hash: str = ""


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    timestamp: int  # bag (receive) time, ns
    data: bytes  # CDR


def _reason(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else exc.__class__.__name__


@dataclass
class _StorageTopic:
    name: str
    msgtype: str
    count: int
    qos: tuple[Qos, ...]
    type_hash: str


class _IntactStorage:
    """A complete storage file read with rosbags' own storage reader (immutable sqlite3; a compressed bag)."""

    damage = ""

    def __init__(self, reader):
        self._reader = reader
        self.topics: dict[str, _StorageTopic] = {}
        self._conns: dict[str, list] = {}
        for conn in reader.connections:
            qos = tuple(getattr(conn.ext, "offered_qos_profiles", ()) or ())
            old = self.topics.get(conn.topic)
            count = conn.msgcount + (old.count if old else 0)
            self.topics[conn.topic] = _StorageTopic(conn.topic, conn.msgtype, count, old.qos if old else qos,
                                                    old.type_hash if old else conn.digest)
            self._conns.setdefault(conn.topic, []).append(conn)

    def messages(self, wanted: set[str] | None) -> Iterator[tuple[str, str, int, bytes]]:
        conns = [c for name, cs in self._conns.items() if wanted is None or name in wanted for c in cs]
        if conns:
            for conn, timestamp, data in self._reader.messages(conns):
                yield conn.topic, conn.msgtype, timestamp, bytes(data)

    def close(self) -> None:
        try:
            self._reader.close()
        except READ_ERRORS:
            pass


class _McapStorage:
    """
    An MCAP storage file read with ``mcap``.

    A complete file goes through its summary (``SeekingReader``: time order, chunk CRCs checked). Anything else (what a
    killed writer leaves: no summary or footer; a file cut short; an unreadable summary) is read front to back with
    ``StreamReader`` up to the first record it cannot read: every complete chunk whose CRC holds (a corrupt one is
    skipped) and every message outside chunks. ``damage`` says what was wrong ("" if nothing).
    """

    def __init__(self, path: Path):
        self._fh = open(path, "rb")
        self.damage = ""
        self._chunks: list[tuple[int, int]] = []  # recovered chunks: (first log time, file offset)
        self._loose: list[tuple[int, int]] = []  # recovered messages outside chunks: (log time, file offset)
        try:
            size = os.fstat(self._fh.fileno()).st_size
            try:
                self._indexed = SeekingReader(self._fh, validate_crcs=True, record_size_limit=size)
                summary = self._indexed.get_summary()
                if summary is None:
                    raise McapError("no summary")
            except READ_ERRORS as exc:
                self._indexed = None
                schemas, channels, counts = self._scan(size)
                self.damage = self.damage or f"unreadable summary ({_reason(exc)})"
            else:
                schemas = {sid: s.name for sid, s in summary.schemas.items()}
                channels = summary.channels
                # without a statistics record (optional in MCAP), count the messages by reading the file through
                counts = summary.statistics.channel_message_counts if summary.statistics else self._scan(size)[2]
            self._set_topics(schemas, channels, counts)
        except BaseException:
            self._fh.close()
            raise

    def _set_topics(self, schemas: dict[int, str], channels: dict[int, Any], counts: dict[int, int]) -> None:
        self.topics: dict[str, _StorageTopic] = {}
        self._ids: dict[int, tuple[str, str]] = {}  # channel id -> (topic, message type)
        for cid, channel in channels.items():
            if channel.message_encoding != "cdr":
                continue
            msgtype, meta = schemas.get(channel.schema_id, ""), channel.metadata
            self._ids[cid] = (channel.topic, msgtype)
            old = self.topics.get(channel.topic)
            self.topics[channel.topic] = _StorageTopic(
                channel.topic, msgtype, counts.get(cid, 0) + (old.count if old else 0),
                old.qos if old else tuple(parse_qos(meta.get("offered_qos_profiles", ""))),
                old.type_hash if old else meta.get("topic_type_hash", ""))

    def _scan(self, size: int) -> tuple[dict[int, str], dict[int, Any], dict[int, int]]:
        schemas: dict[int, str] = {}
        channels: dict[int, Any] = {}
        counts: dict[int, int] = {}
        self._fh.seek(0)
        records = StreamReader(self._fh, emit_chunks=True, record_size_limit=size).records
        offset = None  # where the next record starts (None: before the header)
        try:
            for record in records:
                if isinstance(record, (DataEnd, Footer)):
                    break
                inner = [record]
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                        self._chunks.append((record.message_start_time, offset))
                    except Exception as exc:  # CRC mismatch or whatever the decompressor raises: a corrupt chunk
                        inner = []
                        self.damage = f"corrupt chunk at byte {offset} skipped ({_reason(exc)})"
                elif isinstance(record, Message):
                    self._loose.append((record.log_time, offset))
                for r in inner:
                    if isinstance(r, Schema):
                        schemas[r.id] = r.name
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message):
                        counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
                offset = self._fh.tell()
        except READ_ERRORS as exc:
            if offset is None:
                raise ReaderError("not an MCAP file (no MCAP magic and header)") from None
            self.damage = ("unfinished or cut short (no summary or footer)" if offset == size
                           else f"cut short inside a record at byte {offset} ({_reason(exc)})")
        return schemas, channels, counts

    def messages(self, wanted: set[str] | None) -> Iterator[tuple[str, str, int, bytes]]:
        ids = {cid: tm for cid, tm in self._ids.items() if tm[1] and (wanted is None or tm[0] in wanted)}
        if not ids:
            return
        if self._indexed is not None:
            found = self._indexed.iter_messages(topics={topic for topic, _ in ids.values()})
            messages = (m for _, channel, m in found if channel.id in ids)
        else:
            sources = [self._chunk(k, start, offset, ids) for k, (start, offset) in enumerate(self._chunks)]
            sources.append(self._loose_messages(len(sources), ids))
            messages = (m for *_, m in heapq.merge(*sources) if m is not None)
        for m in messages:
            topic, msgtype = ids[m.channel_id]
            yield topic, msgtype, m.log_time, m.data

    def _record_at(self, offset: int):
        self._fh.seek(offset)
        return next(StreamReader(self._fh, skip_magic=True, emit_chunks=True).records)

    def _chunk(self, k: int, start: int, offset: int, ids) -> Iterator[tuple]:
        yield start, k, -1, None  # a chunk is read only when its time comes (bounded memory)
        inner = breakup_chunk(self._record_at(offset), validate_crc=True)
        found = [(m.log_time, k, i, m) for i, m in enumerate(inner) if isinstance(m, Message) and m.channel_id in ids]
        yield from sorted(found, key=lambda item: item[:3])

    def _loose_messages(self, k: int, ids) -> Iterator[tuple]:
        for i, (log_time, offset) in enumerate(sorted(self._loose)):
            m = self._record_at(offset)
            if m.channel_id in ids:
                yield log_time, k, i, m

    def close(self) -> None:
        self._fh.close()


class _RecoveredSqlite(_IntactStorage):
    """
    A sqlite3 file that a killed writer left with its WAL (or a hot rollback journal) beside it.

    It is replayed on a temporary copy (the bag stays as it is), so every committed transaction is read.
    """

    def __init__(self, path: Path, sidecars: list[Path]):
        self._tmp = tempfile.TemporaryDirectory(prefix="bagio-")
        try:
            copy = Path(self._tmp.name) / path.name
            shutil.copyfile(path, copy)
            for side in sidecars:
                shutil.copyfile(side, Path(self._tmp.name) / side.name)
            conn = sqlite3.connect(copy)
            try:
                conn.execute("PRAGMA journal_mode=DELETE")  # checkpoints the WAL / rolls back the hot journal
            finally:
                conn.close()
            reader = Sqlite3Reader(copy)
            reader.open()
            super().__init__(reader)
        except BaseException:
            self._tmp.cleanup()
            raise
        self.damage = "interrupted recording (unfinished write-ahead log)"

    def close(self) -> None:
        super().close()
        self._tmp.cleanup()


def _open_sqlite(path: Path):
    sidecars = [p for p in (Path(f"{path}-wal"), Path(f"{path}-journal")) if p.is_file() and p.stat().st_size]
    if sidecars:
        return _RecoveredSqlite(path, sidecars)
    reader = Sqlite3Reader(path)
    reader.open()
    return _IntactStorage(reader)


def _open_storage(path: Path, storage: str):
    if not path.is_file():
        raise ReaderError("file missing")
    return _McapStorage(path) if storage == "mcap" else _open_sqlite(path)


def _bag_metadata(path: Path) -> dict:
    """Return the parts of ``metadata.yaml`` the reader needs (raises ReaderError for anything it cannot use)."""
    try:
        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        version = int(info["version"])
        if version > 9:
            raise ReaderError(f"rosbag2 version {version} is not supported")
        storage = info["storage_identifier"]
        if storage not in STORAGES:
            raise ReaderError(f"storage {storage!r} is not supported")
        files = [PurePath(str(p)).name for p in info["relative_file_paths"]]
        topics = {}
        for entry in info.get("topics_with_message_count") or []:
            meta = entry["topic_metadata"]
            if meta.get("serialization_format", "cdr") != "cdr":
                raise ReaderError(f"serialization format {meta['serialization_format']!r} is not supported")
            qos = tuple(parse_qos(meta.get("offered_qos_profiles") or []))
            topics[meta["name"]] = _StorageTopic(meta["name"], meta["type"], int(entry.get("message_count", 0)), qos,
                                                 meta.get("type_description_hash", ""))
        compression = (info.get("compression_mode") or "").lower()
    except ReaderError:
        raise
    except (OSError, yaml.YAMLError) as exc:
        raise ReaderError(f"cannot read metadata.yaml ({_reason(exc)})") from None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ReaderError(f"bad metadata.yaml ({exc.__class__.__name__}: {_reason(exc)})") from None
    return {"storage": storage, "files": files, "topics": topics, "compression": compression not in ("", "none")}


def _warn_stderr(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


class BagReader:
    """
    An open bag: :attr:`topics`, :meth:`messages`, :meth:`decode`. Use as a context manager.

    Each storage file is read on its own: a truncated, corrupt or missing one costs only what it lost (see the
    module docstring). ``warn`` (default: a ``warning: ...`` line on stderr) is called once per damaged file with a
    line naming it; :attr:`warnings` keeps those lines. Raises :class:`ConfigError` when nothing could be read.
    """

    def __init__(self, path: str | os.PathLike, warn: Callable[[str], None] | None = _warn_stderr):
        self.path = Path(path)
        self.source = str(path)
        self.warnings: list[str] = []
        self._warn = warn
        self._warned: set[str] = set()
        self._storages: list[tuple[str, Any]] = []
        self._whole = None
        if not self.path.exists():
            raise ConfigError(self.source, None, "no such bag (path not found)")
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            raise ConfigError(self.source, None, "not a rosbag2 bag (directory without metadata.yaml)")
        if self.path.is_file() and self.path.suffix not in STORAGE_SUFFIX.values():
            raise ConfigError(self.source, None, "not a rosbag2 bag (expected a bag directory, .mcap or .db3 file)")
        try:
            self._open()
        except READ_ERRORS as exc:
            self.close()
            raise self._error(exc) from None
        except ConfigError:
            self.close()
            raise

    def _open(self) -> None:
        if self.path.is_dir():
            meta = _bag_metadata(self.path)
            if meta["compression"]:  # compressed bags (never ours): rosbags' reader, all or nothing
                self._open_whole()
                return
            storage, names, listed = meta["storage"], meta["files"], meta["topics"]
            paths = [self.path / name for name in names]
        else:
            storage = "mcap" if self.path.suffix == ".mcap" else "sqlite3"
            paths, listed = [self.path], {}
        damaged: list[tuple[Path, str, str]] = []  # (file, what is wrong, what was done about it)
        salvaged = 0
        for path in paths:
            try:
                opened = _open_storage(path, storage)
            except READ_ERRORS as exc:
                damaged.append((path, f"unreadable ({_reason(exc)})", "skipped"))
                continue
            self._storages.append((str(path), opened))
            if opened.damage:
                n = sum(t.count for t in opened.topics.values())
                salvaged += n
                damaged.append((path, opened.damage, f"read the {n} message(s) it still holds"))
        intact = [s for _, s in self._storages if not s.damage]
        if paths and not intact and not salvaged:
            reasons = "; ".join(f"{p.name}: {what}" for p, what, _ in damaged)
            raise ReaderError(f"no readable message in {len(paths)} storage file(s): {reasons}")
        for path, what, done in damaged:
            self._warn_once(str(path), f"{path}: {what}; {done}")
        self.topics = self._merge_topics(listed)

    def _open_whole(self) -> None:
        reader = Reader(self.path)
        reader.open()
        self._whole = reader
        self._storages.append((self.source, _IntactStorage(reader.storage)))
        self.topics = self._merge_topics({})

    def _merge_topics(self, listed: dict[str, _StorageTopic]) -> dict[str, BagTopic]:
        found: dict[str, _StorageTopic] = {}
        counts: dict[str, int] = {}
        for _, storage in self._storages:
            for name, t in storage.topics.items():
                found.setdefault(name, t)
                counts[name] = counts.get(name, 0) + t.count
        topics = {}
        for name in [*found, *(n for n in listed if n not in found)]:
            f, m = found.get(name), listed.get(name)
            msgtype = (f.msgtype if f and f.msgtype else "") or (m.msgtype if m else "")
            if not msgtype:
                continue
            qos = (m.qos if m and m.qos else ()) or (f.qos if f else ())
            type_hash = (m.type_hash if m and m.type_hash else "") or (f.type_hash if f else "")
            topics[name] = BagTopic(name, msgtype, counts.get(name, 0), tuple(qos), type_hash)
        return topics

    def _warn_once(self, key: str, line: str) -> None:
        if key in self._warned:
            return
        self._warned.add(key)
        self.warnings.append(line)
        if self._warn is not None:
            self._warn(line)

    def _error(self, exc: BaseException) -> ConfigError:
        return ConfigError(self.source, None, f"cannot read bag, truncated or corrupt? ({_reason(exc)})")

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        storages, self._storages = self._storages, []
        whole, self._whole = self._whole, None
        if whole is not None:
            try:
                whole.close()
            except READ_ERRORS:
                pass
            return
        for _, storage in storages:
            storage.close()

    @property
    def start_time(self) -> int:
        """Bag time of the first message (2^63 - 1 without messages)."""
        for message in self.messages():
            return message.timestamp
        return NO_MESSAGES_START

    def find_topic(self, name: str) -> str | None:
        """Return the bag's name for ``name`` (exact, or with the leading slash bags use)."""
        if name in self.topics:
            return name
        full = normalize_topic(name)
        return full if full in self.topics else None

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """
        Yield the messages of ``topics`` (all when None), file after file, in time order within each file.

        A file that fails part-way costs what is left of it (one warning); with a compressed bag it is a ConfigError.
        """
        wanted = None if topics is None else set(topics)
        for source, storage in list(self._storages):
            if wanted is not None and not wanted & set(storage.topics):
                continue
            try:
                for topic, msgtype, timestamp, data in storage.messages(wanted):
                    yield BagMessage(topic, msgtype, timestamp, data)
            except READ_ERRORS as exc:
                if self._whole is not None:
                    raise self._error(exc) from None
                self._warn_once(source, f"{source}: corrupt part-way ({_reason(exc)}); read up to there")

    def decode(self, message: BagMessage) -> Any:
        try:
            return typestore().deserialize_cdr(message.data, message.msgtype)
        except Exception as exc:  # a malformed payload is bad input, whatever rosbags raises for it
            raise ConfigError(self.source, message.topic,
                              f"cannot decode a {message.msgtype} message ({exc.__class__.__name__})") from None


def open_bag(path: str | os.PathLike, warn: Callable[[str], None] | None = _warn_stderr) -> BagReader:
    return BagReader(path, warn)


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
    """
    One pass over the bag collecting ground truth, RSS receive times and the poses of each pose topic.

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
