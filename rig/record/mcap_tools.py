"""MCAP helpers: the recorder's chunked writer, and the recovery of a truncated MCAP (recorder killed
with SIGKILL: keep every complete chunk)."""

from __future__ import annotations

import itertools
import logging
import struct
import zlib
from collections import defaultdict
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

log = logging.getLogger("rig.mcap")

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_HEAD_SIZE = _MESSAGE_HEAD.size
_OP_MESSAGE = int(Opcode.MESSAGE)
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, start, end, uncompressed size, uncompressed crc


def message_index_record(channel_id: int, records: list[tuple[int, int]]) -> bytes:
    """The MessageIndex record of a chunk's channel, as mcap's MessageIndex.write builds it, in one pack
    (the library packs two integers a call: a third of a chunk's close)."""
    n = len(records)
    return struct.pack(f"<BQHI{2 * n}Q", Opcode.MESSAGE_INDEX, 6 + 16 * n, channel_id, 16 * n,
                       *itertools.chain.from_iterable(records))


class ChunkedWriter:
    """An MCAP writer for long recordings, with the output of mcap's Writer (chunks, message indexes,
    summary with schemas, channels, statistics, chunk and metadata indexes, summary offsets, CRCs).

    What differs is the memory: a chunk is kept as the list of its records (the payloads are
    referenced, not copied into a growing buffer) and joined once when it is closed; one
    compression context serves every chunk; each chunk index is kept serialized (about 100 bytes
    plus 10 per channel) instead of as objects. mcap's Writer grows a BytesIO by reallocation for
    every chunk and makes a new zstd context (3 MB) for each, which fragmented the recorder's heap
    (docs/reliability.md, section 6)."""

    def __init__(self, stream: BinaryIO, chunk_size: int = 1024 * 1024,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._compression = compression
        if compression == CompressionType.ZSTD:
            self._zstd = zstandard.ZstdCompressor()  # mcap's level (3)
            self._compression_name = "zstd"
        elif compression == CompressionType.LZ4:
            import lz4.frame

            self._lz4 = lz4.frame
            self._compression_name = "lz4"
        else:
            self._compression_name = ""
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._metadata_indexes: list[MetadataIndex] = []
        self._chunk_indexes: list[bytes] = []
        self._stats = Statistics(attachment_count=0, channel_count=0, channel_message_counts=defaultdict(int),
                                 chunk_count=0, message_count=0, metadata_count=0, message_start_time=0,
                                 message_end_time=0, schema_count=0)
        self._reset_chunk()

    def _reset_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._size = 0
        self._n = 0
        self._start = 0
        self._end = 0
        self._index: dict[int, list[tuple[int, int]]] = {}

    def _write(self, record: Schema | Channel | Header | Metadata | DataEnd | Footer | MessageIndex) -> int:
        rb = RecordBuilder()
        record.write(rb)
        data = rb.end()
        self._stream.write(data)
        return len(data)

    def _add_to_chunk(self, record: Schema | Channel) -> None:
        rb = RecordBuilder()
        record.write(rb)
        data = rb.end()
        self._parts.append(data)
        self._size += len(data)
        if self._size > self._chunk_size:
            self._close_chunk()

    def start(self, profile: str = "", library: str = "") -> None:
        self._stream.write(MCAP0_MAGIC)
        self._write(Header(profile, library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        schema = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._schemas[sid] = schema
        self._stats.schema_count += 1
        self._add_to_chunk(schema)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        channel = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata or {}))
        self._channels[cid] = channel
        self._stats.channel_count += 1
        self._add_to_chunk(channel)
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        # The statistics take a chunk's counts and times when it closes (_close_chunk).
        if self._n == 0:
            self._start = self._end = log_time
        elif log_time < self._start:
            self._start = log_time
        elif log_time > self._end:
            self._end = log_time
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = []
        size = self._size
        idx.append((log_time, size))
        n = len(data)
        parts = self._parts
        parts.append(_MESSAGE_HEAD.pack(_OP_MESSAGE, 22 + n, channel_id, sequence, log_time, publish_time))
        parts.append(data)
        self._size = size + _MESSAGE_HEAD_SIZE + n
        self._n += 1
        if self._size > self._chunk_size:
            self._close_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._stream.tell()
        self._stats.metadata_count += 1
        length = self._write(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def _close_chunk(self) -> None:
        if self._n == 0:
            return
        st = self._stats
        st.message_start_time = self._start if st.message_count == 0 else min(self._start, st.message_start_time)
        st.message_end_time = max(self._end, st.message_end_time)
        st.message_count += self._n
        for cid, records in self._index.items():
            st.channel_message_counts[cid] += len(records)
        st.chunk_count += 1
        raw = b"".join(self._parts)
        self._parts.clear()
        if self._compression == CompressionType.ZSTD:
            data = self._zstd.compress(raw)
        elif self._compression == CompressionType.LZ4:
            data = self._lz4.compress(raw)
        else:
            data = raw
        name = self._compression_name.encode()
        crc = zlib.crc32(raw)
        size = len(raw)
        del raw
        length = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(data)
        chunk_start = self._stream.tell()
        self._stream.write(_CHUNK_HEAD.pack(Opcode.CHUNK, length, self._start, self._end, size, crc)
                           + struct.pack("<I", len(name)) + name + struct.pack("<Q", len(data)))
        self._stream.write(data)
        index_start = chunk_start + 9 + length
        offsets: dict[int, int] = {}
        pos = index_start
        for cid, records in self._index.items():
            offsets[cid] = pos
            record = message_index_record(cid, records)
            self._stream.write(record)
            pos += len(record)
        rb = RecordBuilder()
        ChunkIndex(message_start_time=self._start, message_end_time=self._end, chunk_start_offset=chunk_start,
                   chunk_length=9 + length, message_index_offsets=offsets, message_index_length=pos - index_start,
                   compression=self._compression_name, compressed_size=len(data),
                   uncompressed_size=size).write(rb)
        self._chunk_indexes.append(rb.end())
        self._reset_chunk()

    def flush(self) -> None:
        """Close the open chunk (if it holds a message) and flush the stream."""
        self._close_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Close the open chunk, write DataEnd, the summary, the footer and the closing magic."""
        self._close_chunk()
        self._write(DataEnd(0))
        summary_start = self._stream.tell()
        rb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, start: int) -> None:
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=rb.count - start))

        start = rb.count
        for schema in self._schemas.values():
            schema.write(rb)
        group(Opcode.SCHEMA, start)
        start = rb.count
        for channel in self._channels.values():
            channel.write(rb)
        group(Opcode.CHANNEL, start)
        start = rb.count
        self._stats.write(rb)
        group(Opcode.STATISTICS, start)
        start = rb.count
        for index in self._chunk_indexes:
            rb.write(index)
        group(Opcode.CHUNK_INDEX, start)
        start = rb.count
        group(Opcode.ATTACHMENT_INDEX, start)
        start = rb.count
        for mindex in self._metadata_indexes:
            mindex.write(rb)
        group(Opcode.METADATA_INDEX, start)
        offset_start = summary_start + rb.count
        for off in offsets:
            off.write(rb)
        summary = rb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start), crc)
        self._stream.write(summary)
        self._write(Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc))
        self._stream.write(MCAP0_MAGIC)


def recover(src: Path, dst: Path) -> int:
    """Copy every readable record of `src` into a well-formed `dst`; return the message count.

    Reading stops at the first incomplete or corrupt record (the end of a killed recording)."""
    n = 0
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="flowdeck-rig recover")
        reader = StreamReader(fin, validate_crcs=True, record_size_limit=1 << 30)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channels:
                        channels[rec.id] = writer.register_channel(
                            rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata)
                elif isinstance(rec, Message):
                    if rec.channel_id in channels:
                        writer.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                                           rec.publish_time, rec.sequence)
                        n += 1
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, rec.metadata)
        except Exception as exc:  # truncated tail: everything before it is kept
            log.info("stopped reading %s at a damaged record: %s", src, exc)
        writer.finish()
    return n
