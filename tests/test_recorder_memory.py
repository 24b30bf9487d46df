"""The recorder's memory (docs/reliability.md, section 6): its chunked writer writes what mcap's Writer
writes, keeps little per chunk, and the recorder process keeps glibc's mmap threshold fixed."""

from __future__ import annotations

import ctypes
import io
import os
import random
import tracemalloc

import pytest
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from rig.record.mcap_tools import ChunkedWriter, message_index_record
from rig.record.recorder import HeapKeeper


def _feed(w: Writer | ChunkedWriter, rng: random.Random) -> None:
    w.start(profile="ros2", library="test")
    w.add_metadata("config", {"json": "{}"})
    sid = w.register_schema("rig_msgs/msg/A", "ros2msg", b"int32 x")
    a = w.register_channel("rig/a", "cdr", sid)
    b = 0
    for i in range(3000):
        if i == 100:  # a channel registered while a chunk is open
            b = w.register_channel("rig/b", "cdr", sid)
        ch = a if i < 100 or i % 3 else b
        w.add_message(ch, log_time=1000 + (i * 7919) % 5000, data=rng.randbytes(50 * (1 + i % 40)),
                      publish_time=5 + i, sequence=i)
        if i % 500 == 499:
            w.flush()  # the recorder's time bound
    w.add_metadata("late", {"k": "v"})
    w.finish()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_chunked_writer_writes_the_bytes_of_mcaps_writer(compression: CompressionType) -> None:
    out = []
    for cls in (Writer, ChunkedWriter):
        buf = io.BytesIO()
        _feed(cls(buf, chunk_size=20_000, compression=compression), random.Random(1))
        out.append(buf.getvalue())
    assert out[0] == out[1]
    reader = make_reader(io.BytesIO(out[1]))
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 3000 and summary.statistics.chunk_count > 6
    assert sum(1 for _ in reader.iter_messages()) == 3000


class _Sink(io.RawIOBase):
    """A file that keeps nothing (its size only)."""

    def __init__(self) -> None:
        self.size = 0

    def writable(self) -> bool:
        return True

    def write(self, data: bytes) -> int:  # type: ignore[override]
        self.size += len(data)
        return len(data)

    def tell(self) -> int:
        return self.size


def test_chunked_writer_keeps_little_per_chunk() -> None:
    """Once written, a chunk of the soak's 18 channels leaves its serialized index (about 300 bytes)."""
    w = ChunkedWriter(_Sink(), compression=CompressionType.ZSTD)
    w.start()
    sid = w.register_schema("rig_msgs/msg/A", "ros2msg", b"int32 x")
    chans = [w.register_channel(f"rig/t{k}", "cdr", sid) for k in range(18)]
    payload = bytes(200)

    def chunks(n: int, t0: int) -> None:
        for c in range(n):
            for k, ch in enumerate(chans):
                w.add_message(ch, log_time=t0 + c * 100 + k, data=payload, publish_time=0, sequence=c)
            w.flush()

    chunks(50, 0)  # warm-up
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        chunks(2000, 10_000)
        per_chunk = (tracemalloc.get_traced_memory()[0] - before) / 2000
    finally:
        tracemalloc.stop()
    assert per_chunk < 400, per_chunk


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                     "fsmblks", "uordblks", "fordblks", "keepcost")]


def _mallinfo() -> _Mallinfo2:
    """glibc's own account of malloc (mallinfo2): hblkhd = bytes in mmapped blocks, fordblks = free heap."""
    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = _Mallinfo2
    return libc.mallinfo2()


def test_heap_keeper_fixes_the_mmap_threshold_on_glibc() -> None:
    # Which C library this is, asked of the C library's build configuration (confstr), not as the recorder asks.
    try:
        glibc = os.confstr("CS_GNU_LIBC_VERSION") or ""
    except (ValueError, OSError):
        glibc = ""
    keeper = HeapKeeper(trim_seconds=0.0)
    assert keeper.active == glibc.startswith("glibc")  # elsewhere it does nothing, and says so
    if not keeper.active:
        return
    # What the keeper is for, observed: glibc raises its mmap threshold to the size of a freed mmapped
    # block (here 30 MB), after which a buffer of a few MB that the free heap cannot hold would grow the
    # heap arena (and stay there). With the threshold kept at 64 kB it is mapped, and unmapped when freed.
    # (Without the keeper this buffer adds 0 mapped bytes: measured in a fresh interpreter.)
    big = bytearray(30_000_000)
    del big
    # Larger than all the free heap together (a free chunk that holds it would serve it unmapped, whatever
    # the threshold: a cap of 20 MB failed once in a process with more free heap than that).
    n = _mallinfo().fordblks + 2_000_000
    before = _mallinfo().hblkhd
    buf = bytearray(n)
    held = _mallinfo().hblkhd
    del buf
    assert held - before >= n, (n, before, held)
    assert _mallinfo().hblkhd - before < n
    keeper.tick()  # malloc_trim


@pytest.mark.parametrize("n", [0, 1, 7, 5000])
def test_message_index_record_is_the_librarys(n: int) -> None:
    rng = random.Random(n)
    records = sorted((rng.randrange(2**64), rng.randrange(2**63)) for _ in range(n))
    rb = RecordBuilder()
    MessageIndex(channel_id=rng.randrange(2**16), records=records).write(rb)
    lib = rb.end()
    cid = int.from_bytes(lib[9:11], "little")
    assert message_index_record(cid, records) == lib
