"""The per-message metadata of the rig, carried in rmw_zenoh's attachment (issue 17).

The attachment is exactly rmw_zenoh's 33 bytes (protocol.ros2_names.pack_attachment): int64 LE
sequence number (from 1, per publisher), int64 LE source timestamp (ns: Unix time in real time, sim
time in lockstep), a length byte 16 and the publisher's 16-byte GID. A ROS 2 node reads the rig's
messages as any other publisher's, and the rig reads theirs.

What the rig needs beyond that travels in its GIDs, which rmw_zenoh treats as opaque identifiers
(stable per publisher, as its lost-message count requires):

    b"rig" | flags (bit 0: managed, published by a lockstep participant) | 8 bytes blake2b(publisher
    name) | 4 bytes blake2b(topic key)

The publisher's name is resolved from the 8-byte hash: every registered service's name is known
here, a process learns the names it publishes under, and a Zenoh bus learns the others from the
rig's liveliness tokens (rig.runtime.transport). Lockstep never needs the name: the master names a
message by (topic, publisher, seq) and the receiver compares hashes. A GID that is not the rig's (a
ROS 2 node's) resolves through `foreign_resolver` (the bus's ROS 2 graph: the publisher token that
hashes to it, else the topic's one ROS 2 publisher) to "/<node>", else to "ros2:<first 8 hex digits>".
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Callable
from functools import lru_cache
from typing import NamedTuple

from protocol.ros2_names import ATTACHMENT_SIZE, GID_SIZE

_ATT = struct.Struct(f"<qqB{GID_SIZE}s")
SIZE = ATTACHMENT_SIZE  # 33
GID_AT = SIZE - GID_SIZE  # the GID is the attachment's last 16 bytes
RIG_GID = b"rig"
MANAGED = 1  # published by a lockstep participant: the clock master schedules its delivery
UNRESOLVED = "rig:"  # prefix of a rig publisher whose name this process has not learnt (yet)
FOREIGN = "ros2:"  # prefix of a foreign publisher the ROS 2 graph does not name


class Encoded(bytes):
    """A payload that this process's runtime encoded from a typed message of the topic's type
    (rig.runtime.node.Publisher.publish, on the in-memory bus): it decodes by construction, so the
    in-process recorder writes it without its check. Only made in this process, and in the child of
    the in-process observers for what its parent marked (rig.supervise.sink_process): whatever arrives
    over Zenoh, from any other pipe or from publish_raw is plain bytes, and checked."""

    __slots__ = ()


class Meta(NamedTuple):  # a tuple: built for every message received, at a third of a dataclass's cost
    src: str
    seq: int
    pub_ns: int
    flags: int = 0
    origin: bytes = b""  # the publisher's name hash (a rig GID's bytes 4-12), or a foreign GID

    @property
    def managed(self) -> bool:
        return bool(self.flags & MANAGED)


@lru_cache(maxsize=4096)
def name_hash(name: str) -> bytes:
    return hashlib.blake2b(name.encode(), digest_size=8).digest()


_names: dict[bytes, str] = {}
# (src, flags, origin) of each GID heard, once its name is known.
_resolved: dict[bytes, tuple[str, int, bytes]] = {}
# Set by a Zenoh bus: the ROS 2 node name of a foreign publisher, from (rig key, GID), or None.
foreign_resolver: Callable[[str, bytes], str | None] | None = None


def learn(name: str) -> bytes:
    """Make `name` resolvable from its hash in this process; returns the hash."""
    h = name_hash(name)
    _names.setdefault(h, name)
    return h


def known(h: bytes) -> bool:
    return h in _names


def name_of(h: bytes) -> str | None:
    return _names.get(h)


@lru_cache(maxsize=4096)
def gid(src: str, key: str, flags: int = 0) -> bytes:
    """The GID of `src`'s publisher on `key` (cached: the master attaches one to every clock tick)."""
    return RIG_GID + bytes((flags,)) + learn(src) + hashlib.blake2b(key.encode(), digest_size=4).digest()


def pack(gid_: bytes, seq: int, pub_ns: int) -> bytes:
    return _ATT.pack(seq, pub_ns, GID_SIZE, gid_)


def attach(src: str, key: str, seq: int, pub_ns: int, flags: int = 0) -> bytes:
    """The attachment of one message of `src` on `key` (for publishers outside a node)."""
    return pack(gid(src, key, flags), seq, pub_ns)


def publisher_id(att: bytes | None) -> bytes | None:
    """The GID of an attachment without parsing it (the receiving thread's cache key)."""
    if att is None or len(att) != SIZE:
        return None
    return att[GID_AT:]


# The last attachment unpacked, with its key and result: on the in-memory bus one attachment object
# reaches every subscriber and the recorder in turn. Held, so that its identity stays its own.
_last: tuple[bytes | None, str, Meta | None] = (None, "", None)


def unpack(att: bytes | None, key: str = "") -> Meta | None:
    """The metadata of a message, or None without a valid attachment. `key`: the rig key it came on
    (names a foreign publisher through the ROS 2 graph)."""
    global _last
    last = _last
    if att is last[0] and key == last[1] and att is not None:
        return last[2]
    meta = _unpack(att, key)
    if meta is not None and type(att) is bytes and not meta.src.startswith((UNRESOLVED, FOREIGN)):
        _last = (att, key, meta)  # (immutable bytes only; a name still to be learnt is looked up again)
    return meta


def _unpack(att: bytes | None, key: str) -> Meta | None:
    if att is None or len(att) != SIZE:
        return None
    seq, pub_ns, size, g = _ATT.unpack(att)
    if size != GID_SIZE:
        return None
    hit = _resolved.get(g)
    if hit is not None:
        return Meta(hit[0], seq, pub_ns, hit[1], hit[2])
    if g[:3] == RIG_GID:
        flags, h = g[3], g[4:12]
        name = _names.get(h)
        if name is None:
            return Meta(UNRESOLVED + h.hex(), seq, pub_ns, flags, h)
        _resolved[g] = (name, flags, h)
        return Meta(name, seq, pub_ns, flags, h)
    resolver = foreign_resolver
    name = resolver(key, g) if resolver is not None else None
    if name is None:
        return Meta(FOREIGN + g[:4].hex(), seq, pub_ns, 0, g)
    _resolved[g] = (name, 0, g)
    return Meta(name, seq, pub_ns, 0, g)


def _seed() -> None:
    from rig.runtime.admission import ADAPTERS, RIG_PUBLISHERS

    for name in (*RIG_PUBLISHERS, *ADAPTERS, "operator"):
        learn(name)


_seed()
