"""The runtime's per-message header, carried in the Zenoh attachment next to the CDR payload.

Layout (little-endian): u64 seq, i64 publication time (ns; sim time in lockstep, Unix time in
real time), u8 flags, then the publishing node's name in UTF-8. The CDR payload is exactly what
ROS 2 writes (an MCAP or rosbags reader decodes it), but the keys and this attachment are not
rmw_zenoh's: a ROS 2 node on rmw_zenoh does not see these topics yet (protocol/ros2_names.py holds
rmw_zenoh's encodings, tested against a PyPI rmw_zenoh client).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

_HEAD = struct.Struct("<QqB")
HEAD_SIZE = _HEAD.size  # the publisher's name follows
MANAGED = 1  # published by a lockstep participant: the clock master schedules its delivery


class Meta(NamedTuple):  # a tuple: built for every message received, at a third of a dataclass's cost
    src: str
    seq: int
    pub_ns: int
    flags: int = 0

    @property
    def managed(self) -> bool:
        return bool(self.flags & MANAGED)


def pack(src_utf8: bytes, seq: int, pub_ns: int, flags: int) -> bytes:
    return _HEAD.pack(seq, pub_ns, flags) + src_utf8


def unpack(att: bytes | None) -> Meta | None:
    if att is None or len(att) < _HEAD.size:
        return None
    seq, pub_ns, flags = _HEAD.unpack_from(att)
    try:
        src = att[_HEAD.size:].decode()
    except UnicodeDecodeError:
        return None
    return Meta(src, seq, pub_ns, flags)
