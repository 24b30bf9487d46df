"""Read a rig recording back: decoded messages per topic, and the series the summaries use."""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_ns
from protocol.topics import (
    CONTROL_THRUST,
    CONTROLLER_STATUS,
    DECK_INFO,
    DECK_ODOM,
    EVENTS,
    FLOW,
    LINKS,
    VEHICLE_CONTACT,
    VEHICLE_ODOM,
)
from rig.record.channel_names import channel_filter, channel_key
from rig.runtime.gc_batch import long_lived


@dataclass(frozen=True, slots=True)
class Record:
    topic: str
    log_ns: int
    seq: int
    data: bytes


def records(path: Path, topics: Iterable[str] | None = None) -> Iterator[Record]:
    """Every message of `topics` (all when None), in file order. A recording cut short (recorder killed:
    no summary or footer) is read up to its last complete chunk, as `rig mcap recover` would keep it."""
    keys = list(topics) if topics else None
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # no footer or a damaged summary: a truncated file
            summary = None
        if summary is not None and summary.chunk_indexes:
            yield from _records_indexed(f, summary, set(keys) if keys else None)
            return
        if summary is not None:  # an unchunked file: the library's linear reader
            f.seek(0)
            wanted = channel_filter(keys) if keys else None
            for _schema, channel, message in make_reader(f).iter_messages(topics=wanted, log_time_order=False):
                yield Record(channel_key(channel.topic), message.log_time, message.sequence, message.data)
            return
    yield from _records_truncated(path, set(keys) if keys else None)


_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQ")  # channel id, sequence, log time (then publish time, data)
_OP_MESSAGE = 0x05


def _records_indexed(f: Any, summary: Any, wanted: set[str] | None) -> Iterator[Record]:
    """The chunks the summary indexes, in file order, parsed here rather than by mcap's record
    classes: the library builds an object per record (every record of a chunk, not only the wanted
    ones), which made reading a recording back cost more than a short run's loop. Same records in
    the same order as mcap's iter_messages(log_time_order=False)."""
    topic_of = {cid: channel_key(ch.topic) for cid, ch in summary.channels.items()}
    keep = {cid for cid, t in topic_of.items() if wanted is None or t in wanted}
    for ci in summary.chunk_indexes:
        if not any(cid in keep for cid in ci.message_index_offsets) and ci.message_index_offsets:
            continue  # no wanted channel in this chunk
        f.seek(ci.chunk_start_offset + 9)  # past the chunk record's opcode and length
        raw = f.read(ci.chunk_length - 9)
        _start, _end, size, _crc = struct.unpack_from("<QQQI", raw, 0)
        (clen,) = struct.unpack_from("<I", raw, 28)
        compression = raw[32:32 + clen].decode()
        (rlen,) = struct.unpack_from("<Q", raw, 32 + clen)
        body = memoryview(raw)[40 + clen:40 + clen + rlen]
        if compression == "zstd":
            import zstandard

            data = memoryview(zstandard.ZstdDecompressor().decompress(body, max_output_size=size))
        elif compression == "lz4":
            import lz4.frame

            data = memoryview(lz4.frame.decompress(body))
        elif compression == "":
            data = body
        else:
            raise ValueError(f"unsupported chunk compression {compression!r}")
        off, n = 0, len(data)
        head, msg_head = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
        while off < n:
            op, length = head(data, off)
            off += 9
            if op == _OP_MESSAGE:
                cid, seq, log_ns = msg_head(data, off)
                if cid in keep:
                    yield Record(topic_of[cid], log_ns, seq, bytes(data[off + 22:off + length]))
            off += length


def _records_truncated(path: Path, wanted: set[str] | None) -> Iterator[Record]:
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30)
        try:
            for rec in reader.records:
                if isinstance(rec, Channel):
                    channels[rec.id] = channel_key(rec.topic)
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic is not None and (wanted is None or topic in wanted):
                        yield Record(topic, rec.log_time, rec.sequence, rec.data)
        except Exception:  # the damaged tail: everything before it was read
            return


def messages(path: Path, topic: str) -> list[Any]:
    """The decoded messages of `topic`; payloads that do not decode (what a fuzzer or a broken
    publisher put on the wire: the recorder keeps everything) are skipped, with a warning."""
    return messages_of(path, [topic])[topic]


def messages_of(path: Path, topics: Iterable[str]) -> dict[str, list[Any]]:
    """The decoded messages of each of `topics`, in one pass over the file (as messages())."""
    from protocol.topics import topic_for

    wanted = list(topics)
    classes = {t: m.message_class(topic_for(t).type) for t in wanted}
    out: dict[str, list[Any]] = {t: [] for t in wanted}
    bad: dict[str, int] = {}
    # Decoded messages hold no cycles (tests/test_gc_batch.py): reference counts free them, and in a
    # run's summary they live to its end (rig.runtime.gc_batch.long_lived).
    with long_lived():
        for r in records(path, wanted):
            try:
                out[r.topic].append(codec.decode(classes[r.topic], r.data))
            except codec.DecodeError:
                bad[r.topic] = bad.get(r.topic, 0) + 1
    for topic, n in bad.items():
        logging.getLogger("rig.analysis").warning("%s: %d payloads on %s do not decode, skipped", path, n, topic)
    return out


def stamp_s(msg: Any) -> float:
    return to_ns(msg.header.stamp) / 1e9


@dataclass
class Series:
    t: np.ndarray
    values: np.ndarray  # (n, k)


# The arrays of the last few lists odom_series was given: a summary and an experiment's analysis take
# them from the same lists a dozen times. Held with the list itself, so that its id stays its own.
_ODOM_CACHE: dict[int, tuple[list[Any], int, Any, Any, np.ndarray, np.ndarray]] = {}
_ODOM_CACHE_SIZE = 2  # a run's vehicle and deck: a sweep's worker lets the previous run's go


def odom_series(msgs: list[Any]) -> Series:
    """Stamps and (x, y, z, vx, vy, vz) of Odometry messages (fresh arrays on every call)."""
    hit = _ODOM_CACHE.get(id(msgs))
    if (hit is not None and hit[0] is msgs and hit[1] == len(msgs)
            and (not msgs or (hit[2] is msgs[0] and hit[3] is msgs[-1]))):
        return Series(hit[4].copy(), hit[5].copy())
    t = np.array([stamp_s(o) for o in msgs])
    v = np.array([[o.pose.pose.position.x, o.pose.pose.position.y, o.pose.pose.position.z,
                   o.twist.twist.linear.x, o.twist.twist.linear.y, o.twist.twist.linear.z] for o in msgs])
    v = v.reshape(-1, 6)
    if type(msgs) is list:
        _ODOM_CACHE.pop(id(msgs), None)
        _ODOM_CACHE[id(msgs)] = (msgs, len(msgs), msgs[0] if msgs else None, msgs[-1] if msgs else None, t, v)
        while len(_ODOM_CACHE) > _ODOM_CACHE_SIZE:
            del _ODOM_CACHE[next(iter(_ODOM_CACHE))]
        return Series(t.copy(), v.copy())
    return Series(t, v)


def load_run(path: Path) -> dict[str, list[Any]]:
    """Every recorded topic of a run, decoded (images excluded unless asked for separately)."""
    from protocol.topics import BY_KEY

    out: dict[str, list[Any]] = {}
    for key in (VEHICLE_ODOM, DECK_ODOM, FLOW, CONTROL_THRUST,
                CONTROLLER_STATUS, VEHICLE_CONTACT, EVENTS, DECK_INFO,
                LINKS):
        assert key in BY_KEY
        out[key] = messages(path, key)
    return out


def height_series(vehicle: list[Any], deck: list[Any]) -> Series:
    """h = z_G - z at the vehicle odom stamps (deck interpolated)."""
    vs, ds = odom_series(vehicle), odom_series(deck)
    if len(ds.t) == 0 or len(vs.t) == 0:
        return Series(np.zeros(0), np.zeros((0, 1)))
    zg = np.interp(vs.t, ds.t, ds.values[:, 2])
    return Series(vs.t, (zg - vs.values[:, 2]).reshape(-1, 1))


def relative_position(vehicle: list[Any], deck: list[Any]) -> Series:
    """xi~ = xi - xi_G (world NED) at the vehicle odom stamps."""
    vs, ds = odom_series(vehicle), odom_series(deck)
    if len(ds.t) == 0 or len(vs.t) == 0:
        return Series(np.zeros(0), np.zeros((0, 3)))
    deck_xyz = np.column_stack([np.interp(vs.t, ds.t, ds.values[:, i]) for i in range(3)])
    return Series(vs.t, vs.values[:, :3] - deck_xyz)


def fit_decay_rate(t: np.ndarray, h: np.ndarray) -> float:
    """Least-squares slope of -ln h: the exponential decay rate of h (eq 29 predicts alpha)."""
    ok = h > 0
    if ok.sum() < 3:
        return float("nan")
    slope = np.polyfit(t[ok], np.log(h[ok]), 1)[0]
    return float(-slope)
