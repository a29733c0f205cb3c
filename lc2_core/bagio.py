"""ROS-free reading of rosbag2 recordings with ``rosbags``.

A :class:`Bag` opens what ``ros2 bag record`` writes: a bag directory with ``metadata.yaml``
(mcap or sqlite3 storage, one file or split into several, optionally zstd-compressed per
file or per message), a directory of storage files whose ``metadata.yaml`` was lost, or a
bare ``.mcap`` / ``.db3`` file. :meth:`Bag.messages` yields :class:`BagMessage` tuples
``(topic, msgtype, timestamp_ns, payload)`` in log-time order across all files, for a
selection of topics and a time window; the payload is the deserialised message
(``rosbags`` classes, read by :mod:`lc2_core.msgs`) or the raw CDR bytes (for republishing).

Why not ``rosbags.rosbag2.Reader(directory).messages()``: it matches each storage file's
topics to ``metadata.yaml`` by comparing their QoS records, and with ``ros2 bag`` bags whose
two records differ (infinite vs zero deadlines, as in rosbag2's own talker bags) it silently
yields nothing; it also reads split files one after the other instead of merging them. So
each storage file is opened as its own raw reader and the streams are merged by timestamp.

Types are looked up in the ROS 2 Jazzy typestore first; a type it does not know is
registered from the definition the bag carries (mcap schemas, sqlite3
``message_definitions``) when there is one. The installed typestore wins over the bag's
definition for known types, because recorders sometimes store truncated definitions (the
talker ``.db3`` stores ``rcl_interfaces/msg/Log`` as just ``uint8 level``). Topics whose type
is still unknown are skipped by a decoding read, with one warning naming them.

An ``.mcap`` file that does not end with the MCAP magic was never closed (its recorder was
killed): it is salvaged with :func:`lc2_core.bagrepair.recover_bag` into a temporary copy
holding every intact message, with one warning saying how much was lost; :attr:`Bag.recovered`
records it. ``lc2 bag recover`` writes such a copy for good.
"""

from __future__ import annotations

import heapq
import logging
import shutil
import tempfile
from collections.abc import Collection, Iterable, Iterator
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path, PurePath
from types import TracebackType
from typing import Any, NamedTuple

import yaml

from lc2_core.bagrepair import RecoverResult, mcap_is_complete, recover_bag
from lc2_core.errors import BagError

__all__ = [
    "Bag",
    "BagMessage",
    "BagTopic",
    "normalize_topic",
    "read_messages",
]

log = logging.getLogger(__name__)

#: storage file suffix -> rosbag2 storage identifier.
_STORAGE_SUFFIX = {".mcap": "mcap", ".db3": "sqlite3"}


class BagMessage(NamedTuple):
    """One recorded message; unpacks as ``topic, msgtype, timestamp_ns, payload``.

    Attributes:
        topic: topic name, absolute (a leading ``/`` is added to relative names).
        msgtype: ROS type name, e.g. ``nav_msgs/msg/Odometry``.
        timestamp_ns: log time (reception time at the recorder), integer nanoseconds.
        payload: the deserialised message, or the raw CDR bytes for a raw read.
    """

    topic: str
    msgtype: str
    timestamp_ns: int
    payload: Any


@dataclass(frozen=True)
class BagTopic:
    """What a bag holds on one topic.

    Attributes:
        name: absolute topic name.
        msgtype: ROS type name.
        count: messages on the topic, summed over the storage files.
        reliable: the recording publisher offered reliable QoS (true when unknown).
        transient_local: it offered transient-local durability (``/tf_static``, maps).
        decodable: the typestore knows the type or the bag defines it.
    """

    name: str
    msgtype: str
    count: int
    reliable: bool
    transient_local: bool
    decodable: bool


def normalize_topic(name: str) -> str:
    """A topic name as ROS resolves it in the root namespace: ``AAA`` -> ``/AAA``."""
    name = name.strip()
    if not name or name == "/":
        raise BagError(f"invalid topic name {name!r}")
    return name if name.startswith("/") else "/" + name


def _storage_files(path: Path, tmp: Path | None) -> tuple[list[Path], str, str]:
    """Storage files of a bag, its storage identifier and its compression mode.

    Args:
        path: a bag directory (with or without ``metadata.yaml``) or one storage file.
        tmp: a directory for decompressed copies of file-compressed storage files.

    Returns:
        ``(files, storage, compression)``, compression ``''``, ``'file'`` or ``'message'``.

    Raises:
        BagError: path missing, unknown storage, missing files, unsupported compression.
    """
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if path.is_file():
        if path.suffix not in _STORAGE_SUFFIX:
            raise BagError(f"{path}: not a rosbag2 storage file (expected .mcap or .db3)")
        return [path], _STORAGE_SUFFIX[path.suffix], ""
    meta_path = path / "metadata.yaml"
    if not meta_path.exists():
        found = {sfx: sorted(path.glob(f"*{sfx}")) for sfx in _STORAGE_SUFFIX}
        found = {sfx: files for sfx, files in found.items() if files}
        if len(found) != 1:
            raise BagError(f"{path}: no metadata.yaml and "
                           + ("no" if not found else "mixed") + " .mcap / .db3 files")
        ((sfx, files),) = found.items()
        log.info("%s has no metadata.yaml; reading its %d %s file(s)", path, len(files), sfx)
        return files, _STORAGE_SUFFIX[sfx], ""
    try:
        meta = yaml.safe_load(meta_path.read_text())["rosbag2_bagfile_information"]
        storage = str(meta["storage_identifier"])
        names = [PurePath(x).name for x in meta["relative_file_paths"]]
        mode = str(meta.get("compression_mode") or "").lower()
        fmt = str(meta.get("compression_format") or "").lower()
    except (yaml.YAMLError, KeyError, TypeError) as exc:
        raise BagError(f"{meta_path}: invalid rosbag2 metadata ({exc!r})") from exc
    if storage not in _STORAGE_SUFFIX.values():
        raise BagError(f"{path}: storage {storage!r} is not supported (mcap, sqlite3)")
    mode = "" if mode == "none" else mode
    if mode and (mode not in ("file", "message") or fmt != "zstd"):
        raise BagError(f"{path}: compression {mode!r}/{fmt!r} is not supported (zstd only)")
    files = [path / n for n in names]
    if missing := [str(f) for f in files if not f.exists()]:
        raise BagError(f"{path}: storage files listed in metadata.yaml are missing: {missing}")
    if mode == "file":
        from backports import zstd  # rosbags' own dependency for compressed bags

        assert tmp is not None
        plain = []
        for f in files:
            out = tmp / (f.stem if f.suffix == ".zstd" else f.name)
            with zstd.open(f, "rb") as src, out.open("wb") as dst:
                shutil.copyfileobj(src, dst)
            plain.append(out)
        files = plain
    return files, storage, mode


def _offered(qos: Iterable[Any]) -> tuple[bool, bool]:
    """(reliable, transient_local) of a recorded publisher's offered QoS (rosbags Qos)."""
    from rosbags.interfaces import QosDurability, QosReliability

    profiles = list(qos)
    reliable = all(q.reliability != QosReliability.BEST_EFFORT for q in profiles)
    transient = any(q.durability == QosDurability.TRANSIENT_LOCAL for q in profiles)
    return reliable, transient


class Bag:
    """A rosbag2 recording opened for reading; use as a context manager.

    Args:
        path: bag directory or bare ``.mcap`` / ``.db3`` file.
        typestore: a ``rosbags`` typestore for deserialising; default a fresh ROS 2 Jazzy
            store. Types registered from the bag are added to it.
        use_bag_definitions: register types the typestore lacks from the definitions
            stored in the bag.

    Raises:
        BagError: (on :meth:`open`) the bag cannot be read.
    """

    def __init__(self, path: str | Path, *, typestore: Any = None,
                 use_bag_definitions: bool = True) -> None:
        self.path = Path(path)
        self._typestore_arg = typestore
        self._use_bag_definitions = use_bag_definitions
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._readers: list[Any] = []
        self._conns: list[dict[str, list[Any]]] = []
        self.files: list[Path] = []
        self.storage = ""
        self.compression = ""
        self.topics: dict[str, BagTopic] = {}
        self.start_ns = 0
        self.end_ns = 0
        self.message_count = 0
        self.typestore: Any = None
        self.recovered: dict[Path, RecoverResult] = {}

    # -- lifecycle -------------------------------------------------------------------------
    def open(self) -> Bag:
        """Open every storage file and gather topics and types; returns ``self``."""
        from rosbags.rosbag2 import Reader, ReaderError
        from rosbags.typesys import Stores, get_typestore

        if self._readers:
            raise BagError(f"bag {self.path} is already open")
        self._tmp = tempfile.TemporaryDirectory(prefix="lc2-bag-")
        try:
            self.files, self.storage, self.compression = _storage_files(
                self.path, Path(self._tmp.name))
            self.recovered = {}
            for f in self.files:
                reader = Reader(self._readable(f))
                reader.open()
                self._readers.append(reader)
            self.typestore = self._typestore_arg or get_typestore(Stores.ROS2_JAZZY)
            self._gather()
        except (ReaderError, OSError, ValueError, KeyError) as exc:
            self.close()
            if isinstance(exc, BagError):
                raise
            raise BagError(f"cannot read bag {self.path}: {exc}") from exc
        return self

    def _readable(self, f: Path) -> Path:
        """``f``, or a salvaged copy of it when it is an MCAP file its writer never closed."""
        if f.suffix != ".mcap" or mcap_is_complete(f):
            return f
        assert self._tmp is not None
        rec = recover_bag(f, Path(self._tmp.name) / f"recovered-{len(self.recovered)}")
        self.recovered[f] = rec
        log.warning("%s was never closed (its recorder died?): reading the %d messages that "
                    "survive, %d bytes at its end cut off (%s); `lc2 bag recover` writes a "
                    "repaired copy", f, rec.total, rec.lost_bytes,
                    "; ".join(n.split("; ", 1)[-1] for n in rec.notes) or "complete")
        return rec.mcap

    def close(self) -> None:
        """Close the storage files and remove decompressed copies."""
        for reader in self._readers:
            reader.close()
        self._readers, self._conns = [], []
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> Bag:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _gather(self) -> None:
        """Topics (merged over files), time range, and types registered from the bag."""
        types: dict[str, str] = {}
        counts: dict[str, int] = {}
        qos: dict[str, tuple[bool, bool]] = {}
        starts, ends = [], []
        for reader in self._readers:
            by_topic: dict[str, list[Any]] = {}
            for conn in reader.connections:
                name = normalize_topic(conn.topic)
                if types.setdefault(name, conn.msgtype) != conn.msgtype:
                    raise BagError(f"bag {self.path}: topic {name} has two types, "
                                   f"{types[name]} and {conn.msgtype}")
                by_topic.setdefault(name, []).append(conn)
                counts[name] = counts.get(name, 0) + int(conn.msgcount)
                if name not in qos:
                    qos[name] = _offered(getattr(conn.ext, "offered_qos_profiles", ()))
                self._register(conn)
            self._conns.append(by_topic)
            if reader.message_count:
                starts.append(reader.start_time)
                ends.append(reader.end_time - 1)
        self.message_count = sum(counts.values())
        self.start_ns = min(starts) if starts else 0
        self.end_ns = max(ends) if ends else 0
        known = self.typestore.fielddefs
        self.topics = {name: BagTopic(name, types[name], counts[name], *qos[name],
                                      decodable=types[name] in known)
                       for name in sorted(types)}

    def _register(self, conn: Any) -> None:
        """Register ``conn.msgtype`` from the bag's definition when the typestore lacks it."""
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        fmt, text = conn.msgdef.format, conn.msgdef.data
        if (not self._use_bag_definitions or conn.msgtype in self.typestore.fielddefs
                or fmt == MessageDefinitionFormat.NONE or not text):
            return
        try:
            if fmt == MessageDefinitionFormat.MSG:
                found = get_types_from_msg(text, conn.msgtype)
            else:
                sep = "=" * 80 + "\n"
                found = {}
                parts = text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]
                for part in parts:
                    found.update(get_types_from_idl(part.split("\n", 1)[1]
                                                    if part.startswith("IDL: ") else part))
            new = {k: v for k, v in found.items() if k not in self.typestore.fielddefs}
            self.typestore.register(new)
            log.debug("registered %s from the bag's definition", sorted(new))
        except Exception as exc:  # any parse failure leaves the type unknown
            log.debug("cannot register %s from the bag's definition: %s", conn.msgtype, exc)

    # -- queries ---------------------------------------------------------------------------
    @property
    def duration_ns(self) -> int:
        """Time from the first to the last message."""
        return self.end_ns - self.start_ns

    @property
    def unknown_types(self) -> dict[str, str]:
        """Topic -> type for topics whose type cannot be deserialised."""
        return {t.name: t.msgtype for t in self.topics.values() if not t.decodable}

    def select(self, topics: Iterable[str] | None = None) -> list[str]:
        """Validated, normalised topic names; ``None`` or empty selects every topic.

        Raises:
            BagError: a requested topic is not in the bag (the message lists those that are).
        """
        self._check_open()
        if not topics:
            return list(self.topics)
        wanted = list(dict.fromkeys(normalize_topic(t) for t in topics))
        if missing := [t for t in wanted if t not in self.topics]:
            raise BagError(f"bag {self.path} has no topic {', '.join(missing)}; it has "
                           f"{', '.join(self.topics) or 'no topics'}")
        return wanted

    def typed(self, topic: str, types: Collection[str], role: str) -> str:
        """The normalised name of ``topic``, which must be in the bag with one of ``types``.

        Args:
            topic: the topic asked for.
            types: the ROS type names the caller can read (``sensor_msgs/msg/PointCloud2``).
            role: what the topic is for, for the message (e.g. ``--points-topic``).

        Raises:
            BagError: the topic is missing, or carries another type (``offline
                --odom-topic /points`` would otherwise read no odometry and end with 0
                keyframes; ``--points-topic /camera/disparity`` met an AttributeError).
        """
        (name,) = self.select([topic])
        msgtype = self.topics[name].msgtype
        if msgtype not in types:
            raise BagError(f"bag {self.path}: {role} {name} carries {msgtype}, expected "
                           f"{' or '.join(sorted(types))}")
        return name

    def window(self, start_offset_s: float = 0.0,
               duration_s: float | None = None) -> tuple[int, int | None]:
        """``(start, stop)`` log times in ns of a window; ``stop`` is exclusive or None.

        Raises:
            BagError: a negative offset or a non-positive duration.
        """
        if start_offset_s < 0:
            raise BagError(f"start offset must be >= 0 s, got {start_offset_s}")
        if duration_s is not None and duration_s <= 0:
            raise BagError(f"duration must be > 0 s, got {duration_s}")
        start = self.start_ns + round(start_offset_s * 1e9)
        return start, None if duration_s is None else start + round(duration_s * 1e9)

    def messages(self, topics: Iterable[str] | None = None, *, start_offset_s: float = 0.0,
                 duration_s: float | None = None, decode: bool = True) -> Iterator[BagMessage]:
        """Messages in log-time order (ties keep file order), merged over all files.

        Args:
            topics: topic names (relative names are made absolute); default all.
            start_offset_s: skip messages earlier than the first message + this.
            duration_s: stop after this much bag time from the start of the window.
            decode: deserialise payloads; topics of unknown types are then skipped with
                one warning. ``False`` yields raw CDR bytes of every selected topic.

        Yields:
            :class:`BagMessage`.

        Raises:
            BagError: unknown topic, bad window, or a message that fails to deserialise.
        """
        selected = self.select(topics)
        start, stop = self.window(start_offset_s, duration_s)
        if decode and (unknown := [t for t in selected if not self.topics[t].decodable]):
            log.warning("skipping %d topic(s) of unknown message types: %s", len(unknown),
                        ", ".join(f"{t} ({self.topics[t].msgtype})" for t in unknown))
            selected = [t for t in selected if t not in unknown]
        if not selected:
            return
        compressed = self.compression == "message"
        if compressed:
            from backports import zstd
        streams = []
        for reader, by_topic in zip(self._readers, self._conns, strict=True):
            conns = [c for t in selected for c in by_topic.get(t, ())]
            if conns:
                streams.append(self._stream(reader, conns, start, stop))
        for topic, msgtype, stamp, data in heapq.merge(*streams, key=itemgetter(2)):
            if compressed:
                data = zstd.decompress(data)
            if decode:
                try:
                    data = self.typestore.deserialize_cdr(data, msgtype)
                except Exception as exc:  # rosbags raises several kinds
                    raise BagError(f"bag {self.path}: cannot deserialise {msgtype} on "
                                   f"{topic} at {stamp} ns: {exc}") from exc
            yield BagMessage(topic, msgtype, stamp, data)

    @staticmethod
    def _stream(reader: Any, conns: list[Any], start: int,
                stop: int | None) -> Iterator[tuple[str, str, int, bytes]]:
        """One file's messages as ``(topic, msgtype, timestamp, raw)``."""
        for conn, stamp, data in reader.messages(conns, start=start, stop=stop):
            yield normalize_topic(conn.topic), conn.msgtype, stamp, data

    def deserialize(self, msgtype: str, data: bytes) -> Any:
        """Deserialise raw CDR bytes of ``msgtype`` with this bag's typestore."""
        self._check_open()
        return self.typestore.deserialize_cdr(data, msgtype)

    def _check_open(self) -> None:
        if not self._readers:
            raise BagError(f"bag {self.path} is not open")


def read_messages(path: str | Path, topics: Iterable[str] | None = None, *,
                  start_offset_s: float = 0.0, duration_s: float | None = None,
                  decode: bool = True) -> Iterator[BagMessage]:
    """Open ``path``, yield its messages (see :meth:`Bag.messages`), close it at the end.

    Raises:
        BagError: the bag cannot be read, or a topic is not in it.
    """
    with Bag(path) as bag:
        yield from bag.messages(topics, start_offset_s=start_offset_s,
                                duration_s=duration_s, decode=decode)
