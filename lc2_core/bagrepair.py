"""Recordings that survive a crash: flushed MCAP chunks, and salvage of footer-less files.

An MCAP file (https://mcap.dev/spec) is the magic ``\\x89MCAP0\\r\\n``, a header record, data
records (schemas, channels, messages, or chunks that hold them, optionally zstd / lz4
compressed), a ``DataEnd`` record, the summary (indexes, statistics), a footer and the magic
again. Every record is an opcode byte, a uint64 little-endian length and that many bytes. A
writer that is killed never writes the summary or the footer, and readers that start from
the footer (``rosbags`` among them: ``File end magic is invalid.``) refuse the whole file.

:class:`McapScan` reads such a file from the start, record by record, as ``ros2 bag
reindex`` and ``mcap recover`` do, and stops at the first record that is cut short or
malformed: what it yields is exactly the intact prefix. A chunk counts as a whole (its
records are yielded only once it decompressed and parsed completely), so a crash during a
chunk write costs that chunk and nothing before it. :func:`recover_bag` writes what
survives as a new, complete rosbag2 bag (mcap with its index and ``metadata.yaml``), and
:class:`lc2_core.bagio.Bag` uses it to read footer-less files directly.

:func:`flush_chunk` is the writing half: ``rosbags`` keeps the open chunk in memory until it
holds 1 MiB, so a slow topic can stay unwritten for minutes; the recorder (``lc2 record``)
calls it every ``bags.record_flush_s`` so a crash loses at most about that much time.
"""

from __future__ import annotations

import logging
import os
import shutil
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

from lc2_core.errors import BagError

__all__ = [
    "MCAP_MAGIC",
    "McapChannel",
    "McapMessage",
    "McapScan",
    "McapSchema",
    "RecoverResult",
    "flush_chunk",
    "mcap_is_complete",
    "recover_bag",
]

log = logging.getLogger(__name__)

#: first and last 8 bytes of every MCAP file.
MCAP_MAGIC = b"\x89MCAP0\r\n"

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL = 0x01, 0x02, 0x03, 0x04
_OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x05, 0x06, 0x0F
_RECORD_HEAD = struct.Struct("<BQ")
#: RIHS01 type hash written for a type that neither the typestore nor the file can hash
#: (MCAP schemas carry no hash; lc2, rosbags and ``ros2 bag play`` do not check it).
_UNKNOWN_HASH = "RIHS01_" + "0" * 64


class McapSchema(NamedTuple):
    """A schema record: the message type's name and definition (``ros2msg`` / ``ros2idl``)."""

    id: int
    name: str
    encoding: str
    data: bytes


class McapChannel(NamedTuple):
    """A channel record: one topic of one type; ``metadata`` holds the offered QoS."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


class McapMessage(NamedTuple):
    """A message record: its channel, log time (ns) and serialised payload."""

    channel_id: int
    log_time: int
    data: bytes


McapRecord = McapSchema | McapChannel | McapMessage


class _Corrupt(Exception):
    """A record's body does not parse (internal: ends the scan)."""


class _Cursor:
    """Little-endian reads from one record body; short reads raise :class:`_Corrupt`."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise _Corrupt(f"field of {n} bytes runs past the record end")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return int.from_bytes(self.take(2), "little")

    def u32(self) -> int:
        return int.from_bytes(self.take(4), "little")

    def u64(self) -> int:
        return int.from_bytes(self.take(8), "little")

    def blob(self) -> bytes:
        return self.take(self.u32())

    def text(self) -> str:
        try:
            return self.blob().decode()
        except UnicodeDecodeError as exc:
            raise _Corrupt(f"string is not UTF-8: {exc}") from exc

    @property
    def rest(self) -> bytes:
        return self.data[self.pos:]


def _parse(op: int, body: bytes) -> McapRecord | None:
    """One schema / channel / message record; None for the kinds a salvage does not need."""
    cur = _Cursor(body)
    if op == _OP_SCHEMA:
        return McapSchema(cur.u16(), cur.text(), cur.text(), cur.blob())
    if op == _OP_CHANNEL:
        cid, sid, topic, enc = cur.u16(), cur.u16(), cur.text(), cur.text()
        meta, items = _Cursor(cur.blob()), {}
        while meta.pos < len(meta.data):
            key = meta.text()
            items[key] = meta.text()
        return McapChannel(cid, sid, topic, enc, items)
    if op == _OP_MESSAGE:
        cid, _seq, log_time, _pub = cur.u16(), cur.u32(), cur.u64(), cur.u64()
        return McapMessage(cid, log_time, cur.rest)
    return None


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    """A chunk's records, decompressed; at most ``size`` + 1 bytes are ever produced."""
    if compression == "":
        return data
    try:
        if compression == "zstd":
            from backports import zstd  # rosbags' own dependency

            return zstd.ZstdDecompressor().decompress(data, max_length=size + 1)
        if compression == "lz4":
            import lz4.frame  # rosbags' own dependency

            return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    except Exception as exc:  # each decompressor raises its own kind on corrupt input
        raise _Corrupt(f"{compression} chunk does not decompress: {exc}") from exc
    raise _Corrupt(f"unsupported chunk compression {compression!r}")


def _chunk_records(body: bytes) -> list[McapRecord]:
    """Every record of one chunk, or :class:`_Corrupt` (a chunk is kept whole or not at all)."""
    cur = _Cursor(body)
    _start, _end, size, crc = cur.u64(), cur.u64(), cur.u64(), cur.u32()
    compression = cur.text()
    packed = cur.take(cur.u64())
    raw = _decompress(packed, compression, size)
    if len(raw) != size:
        raise _Corrupt(f"chunk holds {len(raw)} bytes, its header says {size}")
    if crc and zlib.crc32(raw) != crc:
        raise _Corrupt("chunk CRC mismatch")
    records, inner = [], _Cursor(raw)
    while inner.pos < len(raw):
        op, length = inner.take(1)[0], inner.u64()
        if op == _OP_CHUNK:
            raise _Corrupt("nested chunk")
        if (rec := _parse(op, inner.take(length))) is not None:
            records.append(rec)
    return records


class McapScan:
    """The intact records of an MCAP file, read from the start (no summary needed).

    Iterate :meth:`records`; once it is exhausted, :attr:`valid_bytes` is the offset just
    past the last record read whole, :attr:`complete` tells whether the scan reached the
    end of the data section (``DataEnd`` or footer: nothing was lost) and :attr:`stopped`
    says why it stopped early (``''`` when complete).

    Args:
        path: the ``.mcap`` file.

    Raises:
        BagError: (from :meth:`records`) the file cannot be opened or is not an MCAP file.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.size = 0
        self.valid_bytes = 0
        self.complete = False
        self.stopped = ""

    def records(self) -> Iterator[McapRecord]:
        """Schemas, channels and messages in file order, up to the first damaged record."""
        try:
            f = self.path.open("rb")
        except OSError as exc:
            raise BagError(f"cannot open {self.path}: {exc.strerror}") from exc
        with f:
            self.size = os.fstat(f.fileno()).st_size
            magic = f.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC:
                why = ("is empty (its writer stopped before writing anything)"
                       if len(magic) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(magic)
                       else "is not an MCAP file (no MCAP magic at the start)")
                raise BagError(f"{self.path} {why}")
            self.valid_bytes = len(MCAP_MAGIC)
            yield from self._scan(f)

    def _scan(self, f: BinaryIO) -> Iterator[McapRecord]:
        first = True
        while True:
            head = f.read(_RECORD_HEAD.size)
            if not head:
                self.stopped = "the file ends without a DataEnd record or footer"
                return
            if len(head) < _RECORD_HEAD.size:
                self.stopped = f"record header cut short at byte {self.valid_bytes}"
                return
            op, length = _RECORD_HEAD.unpack(head)
            if length > self.size - self.valid_bytes - _RECORD_HEAD.size:
                self.stopped = (f"record 0x{op:02x} at byte {self.valid_bytes} is cut short "
                                f"({length} bytes announced)")
                return
            if op in (_OP_DATA_END, _OP_FOOTER):
                self.complete = True
                return
            body = f.read(length)
            try:
                if first and op != _OP_HEADER:
                    raise _Corrupt("the first record is not a header")
                found = _chunk_records(body) if op == _OP_CHUNK else [_parse(op, body)]
            except _Corrupt as exc:
                self.stopped = f"record 0x{op:02x} at byte {self.valid_bytes}: {exc}"
                return
            first = False
            self.valid_bytes += _RECORD_HEAD.size + length
            yield from (r for r in found if r is not None)


def mcap_is_complete(path: str | Path) -> bool:
    """The file ends with the MCAP magic (a writer that was killed never wrote it)."""
    with Path(path).open("rb") as f:
        if os.fstat(f.fileno()).st_size < 2 * len(MCAP_MAGIC):
            return False
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return f.read() == MCAP_MAGIC


def flush_chunk(writer: Any, *, fsync: bool = True) -> bool:
    """Write a ``rosbags`` mcap Writer's open chunk to the file now and flush it to disk.

    ``rosbags`` (0.11.9) buffers messages in ``writer.storage.chunk`` until it holds 1 MiB;
    ``close_chunk`` writes it with its message index, exactly as the size trigger would. A
    chunk without messages (only a new topic's schema and channel) is left open: written
    alone it would carry an empty time range, and nothing of it is needed before a message.

    Args:
        writer: an open ``rosbags.rosbag2.Writer`` with mcap storage.
        fsync: also ``fsync`` the file, so a power cut (not only a killed process) keeps it.

    Returns:
        Whether a chunk was written (False when no message was pending).
    """
    storage = writer.storage
    if storage is None or not storage.chunk.msgs:
        return False
    storage.close_chunk()
    storage.bio.flush()
    if fsync:
        os.fsync(storage.bio.fileno())
    return True


@dataclass
class RecoverResult:
    """What :func:`recover_bag` salvaged.

    Attributes:
        path: the new bag directory.
        mcap: its storage file.
        counts: topic -> messages written.
        complete: every input file was whole (nothing was lost).
        lost_bytes: bytes of the inputs past their last intact record.
        notes: one line per input file that was cut short, saying where and why.
        skipped: topic -> type of channels that could not be rewritten (no usable schema).
        orphans: messages dropped because their channel record was never found.
    """

    path: Path
    mcap: Path
    counts: dict[str, int] = field(default_factory=dict)
    complete: bool = True
    lost_bytes: int = 0
    notes: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    orphans: int = 0

    @property
    def total(self) -> int:
        """All messages written."""
        return sum(self.counts.values())


def _inputs(src: Path) -> list[Path]:
    """The ``.mcap`` files of ``src`` (a file, or a bag directory) in name order."""
    if src.is_file():
        if src.suffix != ".mcap":
            raise BagError(f"{src}: not an .mcap file")
        return [src]
    if not src.is_dir():
        raise BagError(f"bag {src} does not exist")
    files = sorted(src.glob("*.mcap"))
    if not files:
        raise BagError(f"{src}: no .mcap files to recover")
    return files


class _Rewriter:
    """Adds channels to a ``rosbags`` Writer as the scan finds them and writes messages."""

    def __init__(self, writer: Any, result: RecoverResult) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.writer, self.result = writer, result
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.schemas: dict[int, McapSchema] = {}
        self.conns: dict[tuple[str, str], Any] = {}

    def channel(self, ch: McapChannel) -> Any:
        """The writer's connection for ``ch``, created on first sight; None if unusable."""
        from rosbags.rosbag2 import WriterError
        from rosbags.rosbag2.metadata import parse_qos

        schema = self.schemas.get(ch.schema_id)
        msgtype = schema.name if schema else ""
        key = (ch.topic, msgtype)
        if key in self.conns or ch.topic in self.result.skipped:
            return self.conns.get(key)
        try:
            qos = parse_qos(ch.metadata.get("offered_qos_profiles", ""))
        except Exception:  # a damaged QoS string costs the QoS, not the topic
            qos = []
        try:
            if schema is None:
                raise WriterError(f"channel {ch.id} has no schema")
            if msgtype in self.typestore.fielddefs:
                conn = self.writer.add_connection(ch.topic, msgtype, typestore=self.typestore,
                                                  serialization_format=ch.message_encoding,
                                                  offered_qos_profiles=qos)
            else:
                conn = self.writer.add_connection(
                    ch.topic, msgtype, msgdef=schema.data.decode(),
                    rihs01=ch.metadata.get("topic_type_hash") or _UNKNOWN_HASH,
                    serialization_format=ch.message_encoding, offered_qos_profiles=qos)
        except (WriterError, UnicodeDecodeError) as exc:
            log.warning("not recovering %s (%s): %s", ch.topic, msgtype or "?", exc)
            self.result.skipped[ch.topic] = msgtype
            return None
        self.conns[key] = conn
        self.result.counts.setdefault(ch.topic, 0)
        return conn

    def copy(self, path: Path) -> None:
        """Every intact record of one input file into the writer."""
        scan, channels = McapScan(path), {}
        for rec in scan.records():
            if isinstance(rec, McapSchema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, McapChannel):
                channels[rec.id] = self.channel(rec)
            elif rec.channel_id not in channels:
                self.result.orphans += 1
            elif (conn := channels[rec.channel_id]) is not None:
                self.writer.write(conn, rec.log_time, rec.data)
                self.result.counts[conn.topic] += 1
        if not scan.complete:
            self.result.complete = False
            self.result.lost_bytes += scan.size - scan.valid_bytes
            self.result.notes.append(
                f"{path}: kept {scan.valid_bytes} of {scan.size} bytes; {scan.stopped}")
        self.schemas.clear()


def recover_bag(src: str | Path, out: str | Path) -> RecoverResult:
    """Write the intact messages of ``src`` as a new, complete rosbag2 (mcap) bag ``out``.

    Args:
        src: an ``.mcap`` file, or a bag directory (its ``.mcap`` files are read in name
            order; ``metadata.yaml`` is not needed).
        out: bag directory to create (it must not exist); written in a staging folder
            beside it and renamed into place, so it never exists half-written.

    Returns:
        A :class:`RecoverResult`.

    Raises:
        BagError: ``src`` missing or not MCAP, ``out`` exists or cannot be written.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

    src, out = Path(src), Path(out)
    files = _inputs(src)
    if out.exists():
        raise BagError(f"output {out} exists; not overwriting it")
    staging = out.parent / f".{out.name}.recover-tmp"
    shutil.rmtree(staging, ignore_errors=True)
    result = RecoverResult(path=out, mcap=out / f"{out.name}.mcap")
    try:
        writer = Writer(staging / out.name, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        rewriter = _Rewriter(writer, result)
        for f in files:
            rewriter.copy(f)
        writer.close()
        os.replace(staging / out.name, out)
    except (WriterError, OSError) as exc:
        raise BagError(f"cannot write recovered bag {out}: {exc}") from exc
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return result
