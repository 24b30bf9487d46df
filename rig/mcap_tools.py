"""Recover a truncated MCAP (recorder killed with SIGKILL): keep every complete chunk."""

from __future__ import annotations

import logging
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

log = logging.getLogger("rig.mcap")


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
