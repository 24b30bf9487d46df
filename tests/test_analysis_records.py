"""rig.record.analysis.records parses the chunks itself: it must give what mcap's reader gives."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from rig.record.analysis import records

TOPICS = ["rig/a", "rig/b", "rig/c"]


def write(path: Path, compression: CompressionType, chunk_size: int, n: int = 500) -> None:
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=compression)
        w.start()
        sid = w.register_schema("s", "cdr", b"")
        ids = [w.register_channel(t, "cdr", sid) for t in TOPICS]
        for i in range(n):
            k = (i * 7) % 3
            # Log times out of order across channels: the file order is what records() promises.
            w.add_message(ids[k], log_time=10_000 - i if k == 1 else i, publish_time=i,
                          data=bytes([i % 256]) * (i % 40), sequence=i)
        w.finish()


def library(path: Path, topics: list[str] | None) -> list[tuple[str, int, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.sequence, m.data)
                for _s, c, m in make_reader(f).iter_messages(topics=topics, log_time_order=False)]


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("chunk_size", [256, 1 << 20])
def test_records_match_the_mcap_library(tmp_path: Path, compression: CompressionType, chunk_size: int) -> None:
    path = tmp_path / "r.mcap"
    write(path, compression, chunk_size)
    for topics in (None, ["rig/b"], ["rig/a", "rig/c"], ["rig/none"]):
        got = [(r.topic, r.log_ns, r.seq, r.data) for r in records(path, topics)]
        want = library(path, topics)
        assert got == want
        assert len(got) == {None: 500, "rig/b": 167, "rig/a": 500 - 167}.get(topics[0] if topics else None, 0)


def test_records_of_an_unindexed_file_match(tmp_path: Path) -> None:
    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        cid = w.register_channel("rig/a", "cdr", w.register_schema("s", "cdr", b""))
        for i in range(20):
            w.add_message(cid, log_time=i, publish_time=i, data=bytes([i]), sequence=i)
        w.finish()
    assert [(r.topic, r.log_ns, r.seq, r.data) for r in records(path)] == library(path, None)
    assert len(library(path, None)) == 20


def test_records_name_ros2_channels_by_their_rig_key(tmp_path: Path) -> None:
    path = tmp_path / "ros2.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("s", "cdr", b"")
        a, b = w.register_channel("/rig/a", "cdr", sid), w.register_channel("/rig/b", "cdr", sid)
        for i in range(10):
            w.add_message(a if i % 2 else b, log_time=i, publish_time=i, data=bytes([i]), sequence=i)
        w.finish()
    got = [(r.topic, r.data) for r in records(path, ["rig/a"])]
    assert got == [("rig/a", bytes([i])) for i in range(1, 10, 2)]
    assert {r.topic for r in records(path)} == {"rig/a", "rig/b"}
