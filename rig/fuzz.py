"""Fuzzing the running rig: random and mutated payloads on every subscribed topic, over Zenoh.

A campaign joins the rig at zenoh.endpoint as a fake publisher (wire header src = "fuzz", its own
seq and publication time, so every payload passes the runtime header and reaches the services'
validation), takes a valid CDR message of each topic's type (captured from the running rig, or
built for the topics that are silent in a hover), and sends mutations of it:

and sends payloads each built with exactly one thing wrong (Mutator lists the kinds: truncated,
a count beyond the end, not CDR, a float made inf/NaN by bit flips or by value, a value beyond its
plausibility bound, a duplicate wire header, a stamp an hour back or ahead). Their stamps are
plausible (a few ms old), so what refuses a payload is the check for what was broken, and the
reason every subscriber must give comes from how the payload was built, not from rig.validation:
if a check were missing, its payloads would be accepted and the campaign would say so. The
campaign then reads every service's counters (rig/param/<service>) and compares the rejections
per (service, topic, reason) with the expected ones: they must match exactly.

Operator commands (rig/ground/command) are fuzzed too, from a command no service knows: the
expectation there covers `decode` only; decodable mutants are refused by the command handlers.
"""

from __future__ import annotations

import json
import math
import random
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.definitions import PRIMITIVES, SEQUENCE
from protocol.stamps import to_ns, to_time
from protocol.topics import BY_KEY, topic_for
from rig import wire
from rig.discovery import ParamAnswer, query_params, subscriber_map
from rig.validation import Limits

SRC = "fuzz"
MAX_FLOOD_SHARE = 0.2  # of a topic's payloads that the admission may drop unread (TopicResult._admitted)
HOUR_NS = 3600 * 10**9
KINDS = ("bitflip", "truncate", "length", "nan", "extreme", "random", "duplicate", "stale", "future")
COMMAND_KEY = "rig/ground/command"
_STAMP = struct.Struct("<iI")  # std_msgs/Header.stamp right after the 4-byte CDR encapsulation header
_INT_MAX = {"int8": 2**7 - 1, "uint8": 2**8 - 1, "int16": 2**15 - 1, "uint16": 2**16 - 1, "int32": 2**31 - 1,
            "uint32": 2**32 - 1, "int64": 2**63 - 1, "uint64": 2**64 - 1, "byte": 255, "char": 255}


# ------------------------------------------------------------------ seeds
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


def capture(session: Any, topics: Iterable[str], timeout: float = 5.0) -> dict[str, bytes]:
    """One payload per topic from the running rig (the rig's own publishers, not the fuzzer)."""
    wanted = set(topics)
    got: dict[str, bytes] = {}
    done = threading.Event()
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        att = sample.attachment
        meta = wire.unpack(att.to_bytes() if att is not None else None)
        if key not in wanted or meta is None or meta.src == SRC:
            return
        with lock:
            got.setdefault(key, sample.payload.to_bytes())
            if wanted <= got.keys():
                done.set()

    subs = [session.declare_subscriber(k, on_sample) for k in wanted]
    done.wait(timeout)
    for s in subs:
        s.undeclare()
    with lock:
        return dict(got)


# ------------------------------------------------------------------ mutation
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
# rejects it from how it was built (never by asking rig.validation): its stamps are plausible (a few
# ms old, the others in the message moved with the header's), so a content check that were missing
# would let the payload through, and the campaign would see the difference.
PLAUSIBLE_AGE_NS = 20_000_000
# Topics whose floats may be NaN or inf ("unknown": flow_age before the first flow sample); every other
# topic refuses a non-finite float anywhere in the message (docs/reliability.md, validation).
NONFINITE_ALLOWED = frozenset({"rig/controller/status"})
# Topics several processes stamp on their own clocks: no order between their messages (every other
# stream refuses a stamp older than the last one accepted).
UNORDERED = frozenset({"rig/events", "rig/ground/command_result", "rig/diagnostics", "rig/links"})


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



# ------------------------------------------------------------------ the campaign
def subscribers(params: dict[str, ParamAnswer]) -> dict[str, list[str]]:
    """topic -> services subscribed to it (operator commands reach every node)."""
    return subscriber_map(params, everyone=COMMAND_KEY)


def _rejected(params: dict[str, ParamAnswer], service: str, topic: str) -> Counter[str]:
    st = params.get(service, {}).get("stats", {}).get(topic, {})
    return Counter(st.get("rejected", {}))


def _arrived(params: dict[str, ParamAnswer], service: str, topic: str) -> int:
    return int(params.get(service, {}).get("stats", {}).get(topic, {}).get("by_source", {}).get(SRC, 0))


@dataclass
class TopicResult:
    topic: str
    subscribers: list[str]
    sent: int = 0
    kinds: Counter[str] = field(default_factory=Counter)
    predicted: Counter[str] = field(default_factory=Counter)
    observed: dict[str, Counter[str]] = field(default_factory=dict)  # service -> reason counts (delta)
    arrived: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    def mismatches(self) -> list[str]:
        out = []
        for service in self.subscribers:
            got = self.observed.get(service, Counter())
            if self.arrived.get(service, 0) != self.sent:
                out.append(f"{service} on {self.topic}: {self.arrived.get(service, 0)} of {self.sent} arrived")
            want = Counter({"decode": self.predicted["decode"]}) if self.topic == COMMAND_KEY else self.predicted
            got_cmp = Counter({"decode": got["decode"]}) if self.topic == COMMAND_KEY else got
            if self.topic != COMMAND_KEY:
                got_cmp = self._admitted(got_cmp, want, out, service)
            if +got_cmp != +want:
                out.append(f"{service} on {self.topic}: rejected {dict(+got_cmp)}, predicted {dict(+want)}")
        return out

    def _admitted(self, got: Counter[str], want: Counter[str], out: list[str], service: str) -> Counter[str]:
        """The real-time admission (rig.admission) may refuse a payload before its content is judged,
        and both refusals are right for the campaign's publisher: `foreign` for a valid message (the
        `duplicate` kind: a valid message under an earlier header) while the topic's own publisher is
        alive, and `flood` for one dropped unread by the untrusted queue or budget. Those stand in
        for the predicted reasons they replace; every other payload must get its own. At most
        MAX_FLOOD_SHARE of the payloads may be dropped unread, or the campaign tested too little."""
        got = Counter(got)
        foreign = got.pop("foreign", 0)
        if foreign > want["duplicate"] - got["duplicate"]:
            out.append(f"{service} on {self.topic}: {foreign} refused as foreign, more than the "
                       f"{want['duplicate'] - got['duplicate']} valid duplicates that were not counted as such")
        got["duplicate"] += foreign
        flood = got.pop("flood", 0)
        if flood > MAX_FLOOD_SHARE * self.sent:
            out.append(f"{service} on {self.topic}: {flood} of {self.sent} dropped unread (flood): the campaign "
                       "outran the subscriber's admission budget")
        missing = +(want - got)
        if flood and flood == sum(missing.values()):
            got += missing  # every payload not judged was dropped unread, none was accepted
        elif flood:
            out.append(f"{service} on {self.topic}: {flood} dropped unread (flood) but {sum(missing.values())} "
                       "payloads short of the prediction")
        return got

    def as_dict(self) -> dict[str, Any]:
        return {"topic": self.topic, "subscribers": self.subscribers, "sent": self.sent, "kinds": dict(self.kinds),
                "predicted": dict(self.predicted), "observed": {s: dict(c) for s, c in self.observed.items()},
                "arrived": self.arrived, "seconds": round(self.seconds, 2), "mismatches": self.mismatches()}


class Campaign:
    """Send fuzz payloads on the rig's subscribed topics through one Zenoh session."""

    def __init__(self, session: Any, lim: Limits, seed: int = 1, rate_hz: float = 1000.0,
                 bytes_per_s: float = 8e6, burst: int = 0) -> None:
        self.session = session
        # burst > 0: after every `burst` payloads, wait until every subscriber has judged them (its
        # counters), so the slowest one never has more than that queued: the campaign then tests the
        # content checks at any machine speed instead of the admission budget (bench/flood.py does).
        self.burst = burst
        self.lim = lim
        self.rng = random.Random(seed)
        self.rate_hz = rate_hz
        # Large payloads (images) at a lower rate: the campaign is about content, not a flood (a
        # subscriber decoding 100 MB/s of images on a loaded machine starves its own flight loop).
        self.bytes_per_s = bytes_per_s
        self._pubs: dict[str, Any] = {}
        self._src = SRC.encode()

    def _publisher(self, topic: str) -> Any:
        import zenoh

        pub = self._pubs.get(topic)
        if pub is None:
            pub = self.session.declare_publisher(topic, congestion_control=zenoh.CongestionControl.BLOCK,
                                                 reliability=zenoh.Reliability.RELIABLE)
            self._pubs[topic] = pub
        return pub

    def run_topic(self, topic: str, subs: list[str], seed_payload: bytes, n: int, *, live: bool,
                  settle_timeout: float = 30.0) -> TopicResult:
        """live: the rig publishes this topic (its subscribers hold a recent stamp, so `stale` is refused)."""
        mut = Mutator(topic, seed_payload, self.lim, self.rng, streaming=live)
        res = TopicResult(topic, list(subs))
        before = query_params(self.session)
        pub = self._publisher(topic)
        sent_headers: list[tuple[int, int]] = []
        seq = 0
        rate = min(self.rate_hz, self.bytes_per_s / max(len(seed_payload), 1))
        t0 = time.monotonic()
        for i in range(n):
            now = time.time_ns()
            p = mut.next(now, sent_headers)
            if p.header is not None:
                hseq, hpub = p.header
            else:
                seq += 1
                hseq, hpub = seq, now
                if p.data[:2] == b"\x00\x01":
                    # Only a header whose payload looks like CDR_LE can be duplicated: the runtime may
                    # refuse anything else unread on its receiving thread, before it is recorded as seen.
                    sent_headers.append((hseq, hpub))
            pub.put(p.data, attachment=wire.pack(self._src, hseq, hpub, 0))
            res.sent += 1
            res.kinds[p.kind] += 1
            res.predicted[p.reason] += 1  # commands that decode: "refused" (an unknown command)
            if self.burst and res.sent % self.burst == 0 and i + 1 < n:
                self._settle(res, before, settle_timeout)
            # Pace the stream (a load shape, not a synchronisation): at most rate_hz payloads a second.
            ahead = t0 + (i + 1) / rate - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
        res.seconds = time.monotonic() - t0
        self._settle(res, before, settle_timeout)
        return res

    def _settle(self, res: TopicResult, before: dict[str, ParamAnswer], timeout: float) -> None:
        """Wait until every subscriber has counted every payload, then record what it rejected."""
        deadline = time.monotonic() + timeout
        while True:
            after = query_params(self.session)
            done = True
            for s in res.subscribers:
                res.arrived[s] = _arrived(after, s, res.topic) - _arrived(before, s, res.topic)
                res.observed[s] = _rejected(after, s, res.topic) - _rejected(before, s, res.topic)
                if res.arrived[s] < res.sent:
                    done = False
                elif res.topic == COMMAND_KEY:
                    done = done and res.observed[s]["decode"] >= res.predicted["decode"]
                elif sum(res.observed[s].values()) < sum(res.predicted.values()):
                    done = False  # arrived, maybe still queued for the executor
            if done or time.monotonic() > deadline:
                return
            time.sleep(0.2)  # polling the counters of other processes


def run_campaign(session: Any, lim: Limits, per_topic: int, *, seed: int = 1, rate_hz: float = 1000.0, burst: int = 0,
                 topics: list[str] | None = None, log: Callable[[str], None] = print) -> list[TopicResult]:
    """Fuzz every topic some service subscribes to (or `topics`), `per_topic` payloads each."""
    params = query_params(session)
    subs = subscribers(params)
    chosen = [t for t in sorted(subs) if topics is None or t in topics]
    captured = capture(session, [t for t in chosen if BY_KEY[t].rate_hz > 0 and t != COMMAND_KEY])
    camp = Campaign(session, lim, seed, rate_hz, burst=burst)
    out = []
    for topic in chosen:
        if not query_params(session):
            log("the rig does not answer any more: campaign aborted")
            break
        seed_payload = captured.get(topic) or codec.encode(built_seed(topic, time.time_ns()))
        res = camp.run_topic(topic, subs[topic], seed_payload, per_topic, live=topic in captured)
        log(f"{topic}: {res.sent} sent to {', '.join(res.subscribers)} in {res.seconds:.1f} s; predicted "
            f"{dict(res.predicted)}; {'OK' if not res.mismatches() else '; '.join(res.mismatches())}")
        out.append(res)
    return out


# ------------------------------------------------------------------ the rig under fuzz
class FlightWatch:
    """What the rig does while it is fuzzed: the controller's status (its own, by the wire header),
    and the supervisor's service.* events."""

    def __init__(self, session: Any) -> None:
        self.status: list[tuple[float, str]] = []  # (monotonic receipt time, phase)
        self.alarms: list[tuple[float, str]] = []  # (time, alarm) of failsafe statuses
        self.service_events: list[str] = []
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber("rig/controller/status", self._on_status),
                      session.declare_subscriber("rig/events", self._on_event)]

    @staticmethod
    def _src(sample: Any) -> str:
        att = sample.attachment
        meta = wire.unpack(att.to_bytes() if att is not None else None)
        return meta.src if meta is not None else "?"

    def _on_status(self, sample: Any) -> None:
        if self._src(sample) != "controller":
            return
        try:
            st = codec.decode(m.ControllerStatus, sample.payload.to_bytes())
        except codec.DecodeError:
            return
        with self._lock:
            self.status.append((time.monotonic(), st.phase))
            if st.phase == "failsafe":
                self.alarms.append((time.monotonic(), st.alarm))

    def _on_event(self, sample: Any) -> None:
        if self._src(sample) != "supervisor":
            return
        try:
            ev = codec.decode(m.Event, sample.payload.to_bytes())
        except codec.DecodeError:
            return
        if ev.code.startswith("service."):
            with self._lock:
                self.service_events.append(f"{ev.code}: {ev.text}")

    def wait_phase(self, phase: str, timeout: float) -> bool:
        """Until the controller reports `phase` (polling what its status stream delivered)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self.status and self.status[-1][1] == phase:
                    return True
            time.sleep(0.05)
        return False

    def window(self, t0: float, t1: float) -> list[str]:
        with self._lock:
            return [p for t, p in self.status if t0 <= t <= t1]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _process_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def fuzz_rig(session: Any, out_dir: Any, lim: Limits, per_topic: int, *, seed: int = 1, rate_hz: float = 1000.0,
             burst: int = 0,
             controller_rate_hz: float = 15.0, phase: str = "hover", tolerate: tuple[str, ...] = (),
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """Fuzz a running rig (run folder `out_dir`) and check it survived: the report of one campaign.

    ok means: every prediction matched, no service process died or was replaced, every liveliness
    token is still there, no callback raised, and the controller kept publishing its status at
    >= 80% of its rate, in `phase` throughout, except for failsafe episodes whose alarm starts with
    one of `tolerate` (e.g. "flow status failed": a vision frame whose tracking failed, which a
    long vision hover on a loaded machine shows without any fuzzing; reported, not hidden)."""
    from pathlib import Path

    procs = Path(out_dir) / "processes.json"
    pids_before = json.loads(procs.read_text())["services"]
    watch = FlightWatch(session)
    if not watch.wait_phase(phase, 60.0):
        watch.close()
        return {"ok": False, "problems": [f"the controller never reached {phase}"], "per_topic": []}
    t0 = time.monotonic()
    results = run_campaign(session, lim, per_topic, seed=seed, rate_hz=rate_hz, burst=burst, log=log)
    t1 = time.monotonic()
    pids_after = json.loads(procs.read_text())["services"]
    alive = sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get("rig/alive/*", timeout=2.0)
                   if r.ok is not None)
    params = query_params(session)
    watch.close()
    phases = watch.window(t0, t1)
    errors = {f"{s}/{t}": {r: n for r, n in st.get("rejected", {}).items() if r in ("callback-error", "invalid")}
              for s, info in params.items() for t, st in info.get("stats", {}).items()}
    errors = {k: v for k, v in errors.items() if v}
    problems = [x for r in results for x in r.mismatches()]
    if pids_after != pids_before:
        problems.append(f"service processes changed: {pids_before} -> {pids_after}")
    dead = [n for n, pid in pids_after.items() if not _process_alive(pid)]
    if dead:
        problems.append(f"dead: {dead}")
    missing = sorted(set(pids_after) - set(alive))
    if missing:
        problems.append(f"liveliness tokens missing: {missing}")
    if watch.service_events:
        problems.append(f"supervisor events: {watch.service_events}")
    if errors:
        problems.append(f"callbacks raised: {errors}")
    expected = controller_rate_hz * (t1 - t0)
    if len(phases) < 0.8 * expected:
        problems.append(f"controller status: {len(phases)} in {t1 - t0:.1f} s (expected about {expected:.0f})")
    with watch._lock:
        alarms = [a for t, a in watch.alarms if t0 <= t <= t1]
    tolerated = bool(alarms) and all(a.startswith(tolerate) for a in alarms) if tolerate else False
    other = sorted(set(phases) - {phase} - ({"failsafe"} if tolerated else set()))
    if other:
        problems.append(f"controller phases {other} (expected {phase} throughout)")
    sent = sum(r.sent for r in results)
    deliveries = sum(r.sent * len(r.subscribers) for r in results)
    report = {"ok": not problems, "problems": problems, "payloads": sent, "deliveries": deliveries,
              "topics": len(results), "seconds": round(t1 - t0, 1), "status_messages": len(phases),
              "phases": sorted(set(phases)), "failsafe_alarms": sorted(set(alarms)),
              "failsafe_statuses": len(alarms), "services": sorted(pids_after), "alive": alive,
              "per_topic": [r.as_dict() for r in results]}
    log(f"fuzz: {sent} payloads on {len(results)} topics ({deliveries} deliveries) in {t1 - t0:.1f} s: "
        f"{'OK' if not problems else 'PROBLEMS: ' + '; '.join(problems)}")
    return report
