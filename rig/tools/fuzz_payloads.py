"""Fuzz payloads: valid messages of each topic's type and payloads built from them with exactly one
thing wrong (Mutator lists the kinds), each with the reason every subscriber must give for it, from how
it was built (never from rig.runtime.validation). The campaign that sends them is rig/tools/fuzz_campaign.py."""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.definitions import PRIMITIVES, SEQUENCE
from protocol.stamps import to_ns, to_time
from protocol.topics import COMMAND_RESULT, CONTROLLER_STATUS, DIAGNOSTICS, EVENTS, GROUND_COMMAND, LINKS, topic_for
from rig.runtime.validation import Limits

SRC = "fuzz"
HOUR_NS = 3600 * 10**9
KINDS = ("bitflip", "truncate", "length", "nan", "extreme", "random", "duplicate", "stale", "future")
COMMAND_KEY = GROUND_COMMAND
_INT_MAX = {"int8": 2**7 - 1, "uint8": 2**8 - 1, "int16": 2**15 - 1, "uint16": 2**16 - 1, "int32": 2**31 - 1,
            "uint32": 2**32 - 1, "int64": 2**63 - 1, "uint64": 2**64 - 1, "byte": 255, "char": 255}


def built_seed(topic: str, now_ns: int) -> Any:
    """A valid message for topics with no traffic to capture (or as a fallback)."""
    header = m.Header(stamp=to_time(now_ns), frame_id="world_ned")
    cls = m.message_class(topic_for(topic).type)
    if cls is m.Contact:
        return m.Contact(header=header, in_contact=False, height=0.05, relative_velocity=m.Vector3(z=0.2))
    if cls is m.Event:
        return m.Event(header=header, source=SRC, level=20, code="fuzz.seed", text="fuzz seed",
                       data=[m.KeyValue(key="k", value="v")])
    if cls is m.CommandResult:
        return m.CommandResult(header=header, id=7, source=SRC, accepted=False, message="fuzz seed")
    if cls is m.GroundCommand:
        return m.GroundCommand(header=header, id=1, source=SRC, command="nop-fuzz", args=["x=1"])
    if cls is m.CameraInfo:
        return m.CameraInfo(header=header, height=240, width=320, distortion_model="plumb_bob", d=[0.0] * 5,
                            k=(600.0, 0.0, 160.0, 0.0, 600.0, 120.0, 0.0, 0.0, 1.0))
    if cls is m.Image:
        return m.Image(header=header, height=24, width=32, encoding="mono8", step=32, data=bytes(range(256)) * 3)
    if cls is m.FlowTracks:
        return m.FlowTracks(header=header, x=[1.0, 2.0], y=[3.0, 4.0], dx=[0.1, 0.2], dy=[0.3, 0.4],
                            inlier=b"\x01\x00")
    if cls is m.OpticalFlow:
        return m.OpticalFlow(header=header, stamp_prev=to_time(now_ns - 33_000_000), w=m.Vector3(z=0.1),
                             quality=0.9, status=0, source="fuzz")
    return cls(header=header)


@dataclass(slots=True)
class Slot:
    """One number inside a message: obj.name (or obj.name[index])."""

    obj: Any
    name: str
    index: int | None
    type: str

    def get(self) -> Any:
        value = getattr(self.obj, self.name)
        return value if self.index is None else value[self.index]

    def set(self, value: Any) -> None:
        if self.index is None:
            setattr(self.obj, self.name, value)
            return
        seq = getattr(self.obj, self.name)
        items = list(seq)
        items[self.index] = value
        setattr(self.obj, self.name, tuple(items) if isinstance(seq, tuple) else items)


def numeric_slots(msg: Any, floats_only: bool = False) -> list[Slot]:
    out: list[Slot] = []
    for fd in msg.__msgdef__.fields:
        value = getattr(msg, fd.name)
        if fd.is_message:
            for item in (value if fd.array is not None else [value]):
                out.extend(numeric_slots(item, floats_only))
        elif fd.type in ("float32", "float64") or (not floats_only and fd.type in _INT_MAX and not fd.is_bytes):
            if fd.array is None:
                out.append(Slot(msg, fd.name, None, fd.type))
            else:
                out.extend(Slot(msg, fd.name, i, fd.type) for i in range(len(value)))
    return out


# Every payload is built so that exactly one thing is wrong with it, and the generator names what
# rejects it from how it was built (never by asking rig.runtime.validation): its stamps are plausible (a few
# ms old, the others in the message moved with the header's), so a content check that were missing
# would let the payload through, and the campaign would see the difference.
PLAUSIBLE_AGE_NS = 20_000_000
# Topics whose floats may be NaN or inf ("unknown": flow_age before the first flow sample); every other
# topic refuses a non-finite float anywhere in the message (docs/reliability.md, validation).
NONFINITE_ALLOWED = frozenset({CONTROLLER_STATUS})
# Topics several processes stamp on their own clocks: no order between their messages (every other
# stream refuses a stamp older than the last one accepted).
UNORDERED = frozenset({EVENTS, COMMAND_RESULT, DIAGNOSTICS, LINKS})


def time_fields(msg: Any) -> list[Any]:
    """Every builtin_interfaces/Time inside a message (header.stamp first)."""
    out: list[Any] = []
    for fd in msg.__msgdef__.fields:
        if not fd.is_message:
            continue
        value = getattr(msg, fd.name)
        for item in (value if fd.array is not None else [value]):
            out.extend([item] if fd.type.endswith("/Time") else time_fields(item))
    return out


def stamped(msg: Any, stamp_ns: int) -> Any:
    """msg with its header stamp at stamp_ns and every other time in it moved by the same amount."""
    head = to_ns(msg.header.stamp)
    for t in time_fields(msg):
        moved = to_time(max(to_ns(t) - head + stamp_ns, 0))
        t.sec, t.nanosec = moved.sec, moved.nanosec
    return msg


@dataclass(frozen=True, slots=True)
class Layout:
    """Where things are in a CDR payload of a message, computed from the .msg definition (not by the codec)."""

    size: int  # bytes, encapsulation header included
    lengths: tuple[int, ...]  # offsets of the uint32 length words of strings and sequences
    floats: tuple[tuple[int, int], ...]  # (offset, 4 or 8) of every float32/float64 in the message


def layout(msg: Any) -> Layout:
    """XCDR1 little endian after a 4-byte encapsulation header: primitives aligned to their size
    (relative to the first byte after the header), strings and sequences as a uint32 count first."""
    pos = 4
    lengths: list[int] = []
    floats: list[tuple[int, int]] = []

    def align(n: int) -> None:
        nonlocal pos
        pos += -(pos - 4) % n

    def walk(obj: Any) -> None:
        nonlocal pos
        for fd in obj.__msgdef__.fields:
            value = getattr(obj, fd.name)
            if fd.array == SEQUENCE:
                align(4)
                lengths.append(pos)
                pos += 4
            items = value if fd.array is not None else [value]
            if fd.is_bytes:
                pos += len(value)
                continue
            for item in items:
                if fd.is_message:
                    walk(item)
                elif fd.type == "string":
                    align(4)
                    lengths.append(pos)
                    pos += 4 + len(item.encode()) + 1
                else:
                    size = PRIMITIVES[fd.type][1]
                    align(size)
                    if fd.type in ("float32", "float64"):
                        floats.append((pos, size))
                    pos += size

    walk(msg)
    return Layout(pos, tuple(lengths), tuple(floats))


def _set_path(msg: Any, path: str, value: Any) -> None:
    *parents, last = path.split(".")
    obj = msg
    for p in parents:
        obj = getattr(obj, p)
    if "[" in last:
        name, index = last[:-1].split("[")
        items = list(getattr(obj, name))
        items[int(index)] = value
        setattr(obj, name, tuple(items) if isinstance(getattr(obj, name), tuple) else items)
    else:
        setattr(obj, last, value)


def content_breaks(msg: Any, lim: Limits) -> list[tuple[str, Callable[[Any], None]]]:
    """For a message type with content checks: ways to break one thing each, with the reason the spec
    (docs/reliability.md, the plausibility bounds validation.*) gives for it. [] for other types."""
    big_pos, big_v, big_w = 10 * lim.max_position, 10 * lim.max_speed, 10 * lim.max_rate

    def put(path: str, value: Any) -> Callable[[Any], None]:
        return lambda x: _set_path(x, path, value)

    def quat(path: str, w: float) -> Callable[[Any], None]:
        def f(x: Any) -> None:
            for c, v in zip("xyzw", (0.0, 0.0, 0.0, w), strict=True):
                _set_path(x, f"{path}.{c}", v)
        return f

    t = msg.__msgtype__
    if t == "nav_msgs/msg/Odometry":
        return [("out-of-range", put("pose.pose.position.x", big_pos)),
                ("out-of-range", put("pose.pose.position.z", -big_pos)),
                ("out-of-range", put("twist.twist.linear.z", big_v)),
                ("out-of-range", put("twist.twist.angular.x", big_w)),
                ("not-unit", quat("pose.pose.orientation", 2.0))]
    if t == "sensor_msgs/msg/Imu":
        def bad_orientation(x: Any) -> None:
            _set_path(x, "orientation_covariance[0]", 0.0)  # an orientation estimate is given ...
            quat("orientation", 0.5)(x)  # ... and it is not a rotation
        return [("out-of-range", put("angular_velocity.y", big_w)),
                ("out-of-range", put("linear_acceleration.z", 10 * lim.max_accel)),
                ("not-unit", bad_orientation)]
    if t == "rig_msgs/msg/Contact":
        return [("out-of-range", put("height", lim.min_contact_height - 1.0)),
                ("out-of-range", put("height", big_pos)),
                ("out-of-range", put("relative_velocity.z", big_v))]
    if t == "rig_msgs/msg/DeckInfo":
        return [("out-of-range", put("max_vertical_acceleration", -1.0)),
                ("out-of-range", put("max_vertical_acceleration", 10 * lim.max_deck_accel)),
                ("out-of-range", put("max_vertical_velocity", -1.0)),
                ("out-of-range", put("max_vertical_displacement", -1.0))]
    if t == "rig_msgs/msg/OpticalFlow":
        def prev_after_stamp(x: Any) -> None:
            x.stamp_prev = to_time(to_ns(x.header.stamp) + 10**9)
        return [("out-of-range", put("w.z", 10 * lim.max_flow)),
                ("out-of-range", put("w_body.x", -10 * lim.max_flow)),
                ("out-of-range", put("quality", 1.5)), ("out-of-range", put("quality", -0.5)),
                ("out-of-range", put("residual", -1.0)), ("out-of-range", put("status", 9)),
                ("out-of-range", prev_after_stamp)]
    if t == "rig_msgs/msg/ThrustCommand":
        return [("out-of-range", put("u.z", -10 * lim.max_thrust)),
                ("out-of-range", put("thrust", -1.0)), ("out-of-range", put("thrust", 10 * lim.max_thrust)),
                ("out-of-range", put("yaw", 5 * math.pi)), ("not-unit", quat("attitude", 2.0))]
    if t == "sensor_msgs/msg/Image":
        def short_data(x: Any) -> None:
            x.data = bytes(x.data[:-1])
        return [("encoding", put("encoding", "no-such-format")), ("size", put("width", 0)),
                ("size", put("height", lim.max_image_side + 1)), ("size", short_data),
                ("size", put("step", 0)), ("out-of-range", put("is_bigendian", 2))]
    if t == "sensor_msgs/msg/CameraInfo":
        return [("size", put("width", 0)), ("size", put("height", lim.max_image_side + 1)),
                ("out-of-range", put("k[0]", -600.0)), ("out-of-range", put("k[2]", float(msg.width) + 10.0))]
    if t == "rig_msgs/msg/FlowTracks":
        return [("size", lambda x: setattr(x, "x", [*x.x, 1.0])),
                ("size", lambda x: setattr(x, "inlier", bytes(x.inlier) + b"\x01"))]
    return []


@dataclass
class Payload:
    kind: str
    data: bytes
    reason: str  # what every subscriber must answer, from how the payload was built
    header: tuple[int, int] | None = None  # (seq, pub_ns) to reuse: a duplicate


class Mutator:
    """Payloads for one topic, each a valid message of the topic (from `seed`, a CDR payload of its
    type) with one thing broken, and the reason it must get:

    - truncate   the payload cut short                                  -> decode
    - length     a string or sequence count beyond the payload's end    -> decode
    - random     random bytes that are not a CDR_LE payload             -> decode
    - bitflip    bits of one float flipped until its exponent is all ones (inf/NaN) -> non-finite
                 (where NaN is allowed: a bit of the representation id   -> decode)
    - nan        float fields set to NaN, inf or -inf                   -> non-finite
    - extreme    one value beyond its plausibility bound                -> out-of-range, not-unit, size, encoding
    - duplicate  the valid message under an earlier wire header         -> duplicate
    - stale      the valid message stamped an hour ago (live ordered streams) -> out-of-order
    - future     the valid message stamped an hour ahead                -> future-stamp

    Operator commands: decodable payloads are a command no service knows (-> refused by the handlers)."""

    def __init__(self, topic: str, seed: bytes, lim: Limits, rng: random.Random, *, streaming: bool) -> None:
        self.topic = topic
        self.cls = m.message_class(topic_for(topic).type)
        self.base = codec.decode(self.cls, seed)  # a seed must be valid
        self.seed = seed
        self.lim = lim
        self.rng = rng
        self.command = topic == COMMAND_KEY
        self.finite = topic not in NONFINITE_ALLOWED
        self.breaks = content_breaks(self.base, lim)
        kinds = [k for k in KINDS if k != "stale" or (streaming and topic not in UNORDERED)]
        if not self.finite:
            kinds = [k for k in kinds if k != "nan"]
        if not self.breaks:
            kinds = [k for k in kinds if k != "extreme"]
        if self.command:
            kinds = [k for k in kinds if k not in ("duplicate", "stale")]
        self.kinds = kinds

    def message(self, stamp_ns: int) -> Any:
        """A fresh copy of the valid seed message, stamped at stamp_ns."""
        return stamped(codec.decode(self.cls, self.seed), stamp_ns)

    def next(self, now_ns: int, sent: list[tuple[int, int]]) -> Payload:
        kind = self.rng.choice(self.kinds)
        if kind == "duplicate" and not sent:
            kind = "future"
        p = self._build(kind, now_ns, sent)
        if self.command and p.reason != "decode":
            p.reason = "refused"
        return p

    def _build(self, kind: str, now_ns: int, sent: list[tuple[int, int]]) -> Payload:
        rng = self.rng
        msg = self.message(now_ns - PLAUSIBLE_AGE_NS)
        if kind == "duplicate":
            return Payload(kind, codec.encode(msg), "duplicate", header=rng.choice(sent[-200:]))
        if kind == "future":
            return Payload(kind, codec.encode(stamped(msg, now_ns + HOUR_NS)), "future-stamp")
        if kind == "stale":
            return Payload(kind, codec.encode(stamped(msg, now_ns - HOUR_NS)), "out-of-order")
        if kind == "truncate":
            data = codec.encode(msg)
            return Payload(kind, data[: rng.randrange(len(data))], "decode")
        if kind == "length":
            return self._length(msg)
        if kind == "random":
            return Payload(kind, random_not_cdr(rng, 2 * len(self.seed) + 16), "decode")
        if kind == "bitflip":
            return self._bitflip(msg)
        if kind == "nan":
            slots = numeric_slots(msg, floats_only=True)
            if not slots:
                return self._bitflip(msg)
            for slot in rng.sample(slots, min(len(slots), rng.randint(1, 3))):
                slot.set(rng.choice((float("nan"), float("inf"), -float("inf"))))
            return Payload(kind, codec.encode(msg), "non-finite")
        reason, apply = rng.choice(self.breaks)  # extreme
        apply(msg)
        return Payload(kind, codec.encode(msg), reason)

    def _length(self, msg: Any) -> Payload:
        data = bytearray(codec.encode(msg))
        lay = layout(msg)
        if lay.size != len(data):
            raise AssertionError(f"{self.topic}: layout {lay.size} B, codec {len(data)} B")
        if not lay.lengths:
            return Payload("length", bytes(data[:-1]), "decode")
        i = self.rng.choice(lay.lengths)
        beyond = len(data) - (i + 4) + 1  # more items (of one byte at least) than bytes left
        struct.pack_into("<I", data, i, self.rng.choice((beyond, beyond + 3, 2 * len(data) + 7, 0x7FFFFFFF,
                                                         0xFFFFFFFF, self.rng.randint(beyond, 2**32 - 1))))
        return Payload("length", bytes(data), "decode")

    def _bitflip(self, msg: Any) -> Payload:
        rng = self.rng
        data = bytearray(codec.encode(msg))
        floats = layout(msg).floats if self.finite else ()
        if not floats:
            data[rng.randrange(2)] ^= 1 << rng.randrange(8)  # the representation id is no longer CDR_LE
            return Payload("bitflip", bytes(data), "decode")
        off, size = rng.choice(floats)
        word = int.from_bytes(data[off:off + size], "little")
        mantissa_bits, exponent = (52, 0x7FF) if size == 8 else (23, 0xFF)
        word |= exponent << mantissa_bits  # flip every exponent bit that is 0: inf or NaN
        word ^= rng.getrandbits(3) << rng.randrange(mantissa_bits - 3)  # and maybe some mantissa bits
        data[off:off + size] = word.to_bytes(size, "little")
        return Payload("bitflip", bytes(data), "non-finite")


def random_not_cdr(rng: random.Random, max_len: int) -> bytes:
    """Random bytes that do not start with the CDR_LE representation id 00 01."""
    data = bytearray(rng.randbytes(rng.randrange(0, max_len)))
    if len(data) >= 2 and data[:2] == b"\x00\x01":
        data[1] = rng.choice([b for b in range(256) if b != 1])
    return bytes(data)


def flip_bits(payload: bytes, rng: random.Random, max_bits: int = 8) -> bytes:
    """1..max_bits random bits flipped anywhere (the in-process hypothesis tests: any outcome is fine
    there as long as nothing crashes)."""
    data = bytearray(payload)
    for _ in range(rng.randint(1, max_bits)):
        i = rng.randrange(len(data) * 8)
        data[i // 8] ^= 1 << (i % 8)
    return bytes(data)
