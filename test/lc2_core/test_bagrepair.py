"""Salvage of MCAP files whose writer died: truncated at every kind of offset, bit-flipped,
read back by lc2_core.bagio and rewritten by ``lc2 bag recover`` (no ROS needed)."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from lc2_core.bagio import Bag
from lc2_core.bagrepair import McapMessage, McapScan, flush_chunk, mcap_is_complete, recover_bag
from lc2_core.cli.main import main
from lc2_core.errors import BagError

TOPICS = ("/chatter", "/status")


def _write_bag(out: Path, *, compressed: bool, n: int = 120, every: int = 7) -> list[tuple]:
    """A closed mcap bag of ``n`` String messages; a chunk is flushed every ``every``."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    string = ts.types["std_msgs/msg/String"]
    writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
    if compressed:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    conns = [writer.add_connection(t, "std_msgs/msg/String", typestore=ts) for t in TOPICS]
    sent = []
    for i in range(n):
        conn = conns[i % 3 == 0]
        data = bytes(ts.serialize_cdr(string(data=f"message {i} " + "x" * (i % 50)),
                                      "std_msgs/msg/String"))
        stamp = 1_000_000_000 + i * 10_000_000
        writer.write(conn, stamp, data)
        sent.append((conn.topic, stamp, data))
        if i % every == every - 1:
            assert flush_chunk(writer, fsync=False)
    writer.close()
    return sent


def _chunk_ends(path: Path) -> list[int]:
    """End offsets of the chunks of a complete file, read from its index by rosbags."""
    from rosbags.rosbag2.storage_mcap import McapReader

    reader = McapReader(path)
    reader.open()
    try:
        return sorted(c.chunk_start_offset + c.chunk_length for c in reader.chunks)
    finally:
        reader.close()


def _prefix(sent: list[tuple], ends: list[int], cut: int) -> list[tuple]:
    """Messages of the (equal-sized) chunks that lie wholly before ``cut``."""
    return sent[:sum(1 for e in ends if e <= cut) * (len(sent) // len(ends))]


def _scanned(path: Path) -> tuple[list[tuple], McapScan]:
    scan = McapScan(path)
    channels, out = {}, []
    for rec in scan.records():
        if isinstance(rec, McapMessage):
            out.append((channels.get(rec.channel_id), rec.log_time, rec.data))
        elif hasattr(rec, "topic"):
            channels[rec.id] = rec.topic
    return out, scan


@pytest.mark.parametrize("compressed", [False, True])
def test_bagrepair_truncated_at_any_offset_gives_the_intact_prefix(tmp_path, compressed):
    sent = _write_bag(tmp_path / "bag", compressed=compressed, n=126, every=7)
    full = tmp_path / "bag" / "bag.mcap"
    ends = _chunk_ends(full)
    assert len(ends) == 18  # 126 / 7 chunks, each flushed on its own
    data = full.read_bytes()
    cut_file = tmp_path / "cut.mcap"
    rng = random.Random(0)
    cuts = sorted({*range(0, 64), *(e + d for e in ends for d in (-1, 0, 1)),
                   *(rng.randrange(len(data)) for _ in range(120)), len(data) - 1})
    for cut in cuts:
        cut_file.write_bytes(data[:cut])
        if cut < 8:
            with pytest.raises(BagError, match=r"empty|not an MCAP"):
                _scanned(cut_file)
            continue
        got, scan = _scanned(cut_file)
        assert got == _prefix(sent, ends, cut), cut
        assert scan.valid_bytes <= cut and not mcap_is_complete(cut_file)
    # the whole file: the scan reaches DataEnd and nothing is lost
    got, scan = _scanned(full)
    assert got == sent and scan.complete and scan.stopped == ""


def test_bagrepair_bag_reads_and_recover_rewrites_a_footerless_file(tmp_path, caplog):
    sent = _write_bag(tmp_path / "bag", compressed=False, n=70, every=10)
    full = tmp_path / "bag" / "bag.mcap"
    ends = _chunk_ends(full)
    cut = ends[4] + 30  # five chunks whole, the sixth cut short, no summary, no footer
    crashed = tmp_path / "crashed"
    crashed.mkdir()
    (crashed / "crashed.mcap").write_bytes(full.read_bytes()[:cut])
    want = sent[:50]
    with Bag(crashed) as bag:  # a recorder's folder: no metadata.yaml, a footer-less file
        assert [(m.topic, m.timestamp_ns, m.payload) for m in bag.messages(decode=False)] \
            == want
        assert [m.payload.data for m in bag.messages(["/status"])][:2] == \
            ["message 0 ", "message 3 xxx"]
        assert bag.message_count == 50 and list(bag.recovered) == [crashed / "crashed.mcap"]
        assert bag.recovered[crashed / "crashed.mcap"].lost_bytes == cut - ends[4]
    assert any("never closed" in r.getMessage() and "50 messages" in r.getMessage()
               for r in caplog.records)

    out = tmp_path / "fixed"
    assert main(["bag", "recover", str(crashed), "--out", str(out)]) == 0
    assert (out / "metadata.yaml").exists() and mcap_is_complete(out / "fixed.mcap")
    assert not list(tmp_path.glob(".*recover-tmp"))
    from rosbags.rosbag2 import Reader  # the standard reader takes the repaired bag as is

    with Reader(out) as reader:
        assert reader.message_count == 50
        got = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
    assert got == want
    with Bag(out) as bag:
        assert bag.recovered == {} and bag.topics["/chatter"].count == 33
    # refusals: the output exists, the input is missing or not MCAP
    assert main(["bag", "recover", str(crashed), "--out", str(out)]) == 2
    with pytest.raises(BagError, match="exists"):
        recover_bag(crashed, out)
    with pytest.raises(BagError, match="does not exist"):
        recover_bag(tmp_path / "nope", tmp_path / "o2")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match="not an MCAP file"):
        recover_bag(tmp_path / "junk.mcap", tmp_path / "o3")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="empty"):
        Bag(tmp_path / "empty.mcap").open()


def test_bagrepair_corrupt_bytes_never_crash_the_scan(tmp_path):
    sent = _write_bag(tmp_path / "bag", compressed=True, n=60, every=6)
    data = bytearray((tmp_path / "bag" / "bag.mcap").read_bytes())
    bad = tmp_path / "bad.mcap"
    rng = random.Random(1)
    for _ in range(300):
        mutated = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            mutated[rng.randrange(8, len(data))] = rng.randrange(256)
        bad.write_bytes(mutated)
        got, scan = _scanned(bad)  # any damage ends the scan; never an exception
        assert len(got) <= len(sent) and scan.valid_bytes <= len(data)
