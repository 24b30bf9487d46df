"""Read a rig recording back: decoded messages per topic, and the series the summaries use."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_ns


@dataclass(frozen=True, slots=True)
class Record:
    topic: str
    log_ns: int
    seq: int
    data: bytes


def records(path: Path, topics: Iterable[str] | None = None) -> Iterator[Record]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None,
                                                                log_time_order=False):
            yield Record(channel.topic, message.log_time, message.sequence, message.data)


def messages(path: Path, topic: str) -> list[Any]:
    from protocol.topics import topic_for

    cls = m.message_class(topic_for(topic).type)
    return [codec.decode(cls, r.data) for r in records(path, [topic])]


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
    for key in ("rig/vehicle/odom", "rig/deck/odom", "rig/flow", "rig/control/thrust",
                "rig/controller/status", "rig/vehicle/contact", "rig/events", "rig/deck/info",
                "rig/links"):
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
