"""Fuzzing the running rig: random and mutated payloads on every subscribed topic, over Zenoh.

A campaign joins the rig at zenoh.endpoint as a fake publisher (wire header src = "fuzz", its own
seq and publication time, so every payload passes the runtime header and reaches the services'
validation), takes a valid CDR message of each topic's type (captured from the running rig, or
built for the topics that are silent in a hover), and sends mutations of it:

- bitflip    1-8 random bits flipped
- truncate   cut at a random length
- length     a 4-byte word that looks like a string or sequence length set to a wrong value
- nan        a float field set to NaN, inf or -inf
- extreme    a number set to an absurd value (1e12, -1e12, 0, the integer's maximum)
- random     random bytes of a random length
- duplicate  an earlier payload's wire header (src, seq, publication time) sent again
- stale      a valid message stamped an hour ago (ordered streams only)
- future     a valid message stamped an hour ahead

Every payload that still decodes is re-stamped an hour ahead (or, for `stale`, an hour back), so
that no fuzz payload can pass validation and reach the vehicle, and the reason each subscriber
gives is known in advance: `decode` when the codec refuses it, else the first failing stateless
check of rig.validation (non-finite, out-of-range, not-unit, size, encoding), else future-stamp or
out-of-order. The campaign then reads every service's counters (rig/param/<service>) and compares
the rejections per (service, topic, reason) with the prediction: they must match exactly.

Operator commands (rig/ground/command) are fuzzed too, from a command no service knows: the
prediction there covers `decode` only; decodable mutants are refused by the command handlers.
"""

from __future__ import annotations

import json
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
from protocol.stamps import to_time
from protocol.topics import BY_KEY, topic_for
from rig import wire
from rig.validation import Limits, content_reason, policy, stamp_of

SRC = "fuzz"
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


def restamp(payload: bytes, stamp_ns: int) -> bytes:
    if len(payload) < 12:
        return payload
    sec, nsec = divmod(stamp_ns, 10**9)
    return payload[:4] + _STAMP.pack(sec, nsec) + payload[12:]


def predict(topic: str, payload: bytes, now_ns: int, lim: Limits, cls: type) -> str | None:
    """The reason every subscriber of `topic` gives for `payload` arriving at about now_ns (None:
    it would be accepted, or its fate depends on the subscriber's state)."""
    try:
        msg = codec.decode(cls, payload)
    except Exception:  # the runtime counts anything the codec raises as decode
        return "decode"
    reason = content_reason(topic, msg, lim)
    if reason:
        return reason
    stamp = stamp_of(msg)
    if stamp is None:
        return None
    if stamp > now_ns + lim.future_tolerance_ns + 60 * 10**9:
        return "future-stamp"
    if policy(topic).ordered and stamp < now_ns - 60 * 10**9:
        return "out-of-order"  # older than anything a live stream delivered a minute ago
    return None


@dataclass
class Payload:
    kind: str
    data: bytes
    reason: str | None  # predicted; None only for operator commands that decode
    header: tuple[int, int] | None = None  # (seq, pub_ns) to reuse: a duplicate


class Mutator:
    """Payloads for one topic, mutations of `seed` (a valid CDR payload of the topic's type)."""

    def __init__(self, topic: str, seed: bytes, lim: Limits, rng: random.Random, *, streaming: bool) -> None:
        self.topic = topic
        self.cls = m.message_class(topic_for(topic).type)
        codec.decode(self.cls, seed)  # a seed must be valid
        self.seed = seed
        self.lim = lim
        self.rng = rng
        self.command = topic == COMMAND_KEY
        kinds = [k for k in KINDS if not (k == "stale" and not (streaming and policy(topic).ordered))]
        if self.command:
            kinds = [k for k in kinds if k not in ("duplicate", "stale")]
        self.kinds = kinds

    def next(self, now_ns: int, sent: list[tuple[int, int]]) -> Payload:
        rng = self.rng
        kind = rng.choice(self.kinds)
        if kind == "duplicate" and not sent:
            kind = "future"
        if kind == "duplicate":
            return Payload(kind, self._bytes_mutant(rng.choice(("bitflip", "random"))), "duplicate",
                           header=rng.choice(sent[-200:]))
        if kind in ("bitflip", "truncate", "length", "random"):
            data = self._bytes_mutant(kind)
        elif kind in ("nan", "extreme"):
            data = self._value_mutant(kind)
        else:
            data = self.seed
        target = now_ns - HOUR_NS if kind == "stale" else now_ns + HOUR_NS
        data = self._stamped(data, target)
        reason = predict(self.topic, data, now_ns, self.lim, self.cls)
        if reason is None and not self.command:
            # Still acceptable (a flip that left a plausible stamp somewhere else): stamp it ahead.
            data = self._stamped(data, now_ns + HOUR_NS, canonical=True)
            reason = predict(self.topic, data, now_ns, self.lim, self.cls)
            if reason is None:
                raise AssertionError(f"{self.topic}: a {kind} payload the rig would accept")
        return Payload(kind, data, reason)

    def _stamped(self, data: bytes, stamp_ns: int, canonical: bool = False) -> bytes:
        try:
            msg = codec.decode(self.cls, data)
        except codec.DecodeError:
            return data
        if not canonical:
            return restamp(data, stamp_ns)
        msg.header.stamp = to_time(stamp_ns)
        return codec.encode(msg)

    def _bytes_mutant(self, kind: str) -> bytes:
        rng, seed = self.rng, bytearray(self.seed)
        if kind == "bitflip":
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(seed) * 8)
                seed[i // 8] ^= 1 << (i % 8)
            return bytes(seed)
        if kind == "truncate":
            return bytes(seed[: rng.randrange(len(seed))])
        if kind == "length":
            words = [i for i in range(4, len(seed) - 3, 4)
                     if struct.unpack_from("<I", seed, i)[0] <= len(seed)]
            if not words:
                return bytes(seed[:-1])
            i = rng.choice(words)
            old = struct.unpack_from("<I", seed, i)[0]
            new = rng.choice((0, 1, old + 1, max(old - 1, 0), old + 4, len(seed), 2 * len(seed) + 7, 0x7FFFFFFF,
                              0xFFFFFFFF, rng.getrandbits(32)))
            struct.pack_into("<I", seed, i, new)
            return bytes(seed)
        # random bytes, sometimes behind a valid CDR encapsulation header
        n = rng.randrange(0, 2 * len(seed) + 16)
        body = rng.randbytes(n)
        return (codec.HEADER + body) if rng.random() < 0.5 else body

    def _value_mutant(self, kind: str) -> bytes:
        rng = self.rng
        msg = codec.decode(self.cls, self.seed)
        slots = numeric_slots(msg, floats_only=kind == "nan")
        slots = [s for s in slots if s.obj is not msg.header.stamp]
        if not slots:
            return self._bytes_mutant("bitflip")
        for _ in range(rng.randint(1, 3)):
            slot = rng.choice(slots)
            if slot.type in ("float32", "float64"):
                choices = (float("nan"), float("inf"), -float("inf")) if kind == "nan" else (1e12, -1e12, 1e30, -1.0)
                slot.set(rng.choice(choices))
            else:
                slot.set(rng.choice((0, _INT_MAX[slot.type], _INT_MAX[slot.type] // 2 + 1)))
        try:
            return codec.encode(msg)
        except codec.EncodeError:
            return self._bytes_mutant("bitflip")


# ------------------------------------------------------------------ the campaign
def query_params(session: Any, timeout: float = 2.0) -> dict[str, dict[str, Any]]:
    import zenoh

    out: dict[str, dict[str, Any]] = {}
    replies = session.get("rig/param/*", timeout=timeout, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        if "service" in info:
            out[info["service"]] = info
    return out


def subscribers(params: dict[str, dict[str, Any]]) -> dict[str, list[str]]:
    """topic -> services subscribed to it (operator commands reach every node)."""
    out: dict[str, list[str]] = {COMMAND_KEY: sorted(params)}
    for service, info in sorted(params.items()):
        for topic in info.get("subscriptions", []):
            if topic != COMMAND_KEY:
                out.setdefault(topic, []).append(service)
    return out


def _rejected(params: dict[str, dict[str, Any]], service: str, topic: str) -> Counter[str]:
    st = params.get(service, {}).get("stats", {}).get(topic, {})
    return Counter(st.get("rejected", {}))


def _arrived(params: dict[str, dict[str, Any]], service: str, topic: str) -> int:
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
            if +got_cmp != +want:
                out.append(f"{service} on {self.topic}: rejected {dict(+got_cmp)}, predicted {dict(+want)}")
        return out

    def as_dict(self) -> dict[str, Any]:
        return {"topic": self.topic, "subscribers": self.subscribers, "sent": self.sent, "kinds": dict(self.kinds),
                "predicted": dict(self.predicted), "observed": {s: dict(c) for s, c in self.observed.items()},
                "arrived": self.arrived, "seconds": round(self.seconds, 2), "mismatches": self.mismatches()}


class Campaign:
    """Send fuzz payloads on the rig's subscribed topics through one Zenoh session."""

    def __init__(self, session: Any, lim: Limits, seed: int = 1, rate_hz: float = 1000.0,
                 bytes_per_s: float = 8e6) -> None:
        self.session = session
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
                sent_headers.append((hseq, hpub))
            pub.put(p.data, attachment=wire.pack(self._src, hseq, hpub, 0))
            res.sent += 1
            res.kinds[p.kind] += 1
            if topic == COMMAND_KEY and p.reason != "decode":
                res.predicted["refused"] += 1  # decodes: an unknown command, refused by the handlers
            elif p.reason is not None:
                res.predicted[p.reason] += 1
            # Pace the stream (a load shape, not a synchronisation): at most rate_hz payloads a second.
            ahead = t0 + (i + 1) / rate - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
        res.seconds = time.monotonic() - t0
        self._settle(res, before, settle_timeout)
        return res

    def _settle(self, res: TopicResult, before: dict[str, dict[str, Any]], timeout: float) -> None:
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


def run_campaign(session: Any, lim: Limits, per_topic: int, *, seed: int = 1, rate_hz: float = 1000.0,
                 topics: list[str] | None = None, log: Callable[[str], None] = print) -> list[TopicResult]:
    """Fuzz every topic some service subscribes to (or `topics`), `per_topic` payloads each."""
    params = query_params(session)
    subs = subscribers(params)
    chosen = [t for t in sorted(subs) if topics is None or t in topics]
    captured = capture(session, [t for t in chosen if BY_KEY[t].rate_hz > 0 and t != COMMAND_KEY])
    camp = Campaign(session, lim, seed, rate_hz)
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
    results = run_campaign(session, lim, per_topic, seed=seed, rate_hz=rate_hz, log=log)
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
