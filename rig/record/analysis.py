"""Read a rig recording back: decoded messages per topic, and the series the summaries use."""

from __future__ import annotations

import logging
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


@dataclass(frozen=True, slots=True)
class Record:
    topic: str
    log_ns: int
    seq: int
    data: bytes


def records(path: Path, topics: Iterable[str] | None = None) -> Iterator[Record]:
    """Every message of `topics` (all when None). A recording cut short (recorder killed: no
    summary or footer) is read up to its last complete chunk, as `rig mcap recover` would keep it."""
    keys = list(topics) if topics else None
    wanted = channel_filter(keys) if keys else None
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            it = reader.iter_messages(topics=wanted, log_time_order=False)
            first = next(it, None)
        except Exception:  # no footer or a damaged summary: a truncated file
            first, it = None, None
        if it is not None:
            if first is not None:
                yield Record(channel_key(first[1].topic), first[2].log_time, first[2].sequence, first[2].data)
                for _schema, channel, message in it:
                    yield Record(channel_key(channel.topic), message.log_time, message.sequence, message.data)
            return
    yield from _records_truncated(path, set(keys) if keys else None)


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


def odom_series(msgs: list[Any]) -> Series:
    t = np.array([stamp_s(o) for o in msgs])
    v = np.array([[o.pose.pose.position.x, o.pose.pose.position.y, o.pose.pose.position.z,
                   o.twist.twist.linear.x, o.twist.twist.linear.y, o.twist.twist.linear.z] for o in msgs])
    return Series(t, v.reshape(-1, 6))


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
