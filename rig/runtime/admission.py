"""Real-time input admission: what a node does with a payload on the receiving thread, before any decode.

A flood on a topic (a client putting malformed or valid-looking foreign payloads as fast as it can)
must not delay the genuine stream or starve the timers. So the receiving thread (Zenoh's) only
classifies: it parses the runtime header, counts the arrival per topic and publisher, refuses what
cannot be CDR at all (reason decode, from the first two bytes) and sorts publishers:

- own: the topic's declared publisher (protocol/topics.py; for topics any service publishes, every
  rig service) and the rig's adapters and replay under their default names. Their messages go the
  direct way (link shaping, then the callback at once), as before.
- known: another publisher whose recent messages were valid (score > 0: +1 per valid message up to
  SCORE_MAX, -SCORE_PENALTY per rejected one), e.g. an adapter under another name.
- untrusted: everyone else, payloads without a runtime header included.

Known and untrusted payloads wait in a bounded queue per (topic, publisher) where the newest win
(the oldest is dropped, reason flood; `validation.untrusted_queue` payloads, and
`validation.untrusted_bytes` for all queues of a node together). The executor thread decodes and
validates them a few at a time between its other actions, known publishers first, within token buckets: at most
`validation.known_rate_hz` per known publisher, `validation.untrusted_rate_hz` per untrusted one and
`validation.untrusted_total_hz` for all untrusted ones together, so what a publisher that keeps
sending garbage costs is bounded per unit time.

While a topic's own publisher is alive (delivered within `validation.foreign_hold`), a valid message
of another publisher on it is refused (reason foreign): valid-looking foreign messages cannot steer a
service fed by its genuine source, and do not move the topic's order either (rig.runtime.validation's
out-of-order check); a replacement under another name is accepted, and is the stream, when the own
one is silent.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from rig.services import SUPERVISOR, interfaces, publishers_of

SCORE_MAX = 20
SCORE_PENALTY = 5
BURST_S = 0.25  # token bucket depth of a known publisher, in seconds of its rate
# ... and of the untrusted ones: their payloads are decoded evenly spread, never in a burst that would
# hold the executor (and the genuine deliveries waiting for it) for milliseconds when a flood begins.
UNTRUSTED_BURST_S = 0.01
MAX_TRACKED = 256  # (topic, publisher) states kept; the least recently heard untrusted one is forgotten
NO_HEADER = "?"  # publisher name of a payload without a runtime header
RIG_PUBLISHERS = frozenset(interfaces()) | {SUPERVISOR}
ADAPTERS = frozenset({"camera-adapter", "mavlink-adapter", "replay"})  # rig/adapters, rig/record/replay.py


@dataclass(slots=True)
class RxGate:
    """What the receiving thread knows of one (topic, publisher name) without parsing: whether the
    publisher is the topic's own, and the refusals it made there, counted here (a few attribute
    increments per payload: a flood must cost the receiving thread next to nothing) and folded into
    the node's counters off the hot path (Node.fold_rx)."""

    src: str
    own: bool
    echo: bool = False  # the node's own publication
    # A rig publisher whose name this process has not learnt yet (rig.runtime.wire): named once known.
    provisional: bool = False
    arrivals: int = 0
    decode: int = 0
    flood: int = 0


def cdr_header_ok(payload: bytes) -> bool:
    """The first two bytes of a CDR_LE payload (what the codec requires)."""
    return len(payload) >= 4 and payload[0] == 0 and payload[1] == 1


@dataclass(slots=True)
class Bucket:
    rate: float
    depth: float
    tokens: float
    at: float  # monotonic s of the last refill

    def refill(self, now: float) -> None:
        self.tokens = min(self.depth, self.tokens + (now - self.at) * self.rate)
        self.at = now

    def wait(self) -> float:
        """Seconds until one token is there (0 when there is one)."""
        return 0.0 if self.tokens >= 1.0 else (1.0 - self.tokens) / self.rate


def _bucket(rate: float, now: float, burst_s: float = BURST_S) -> Bucket:
    depth = max(1.0, rate * burst_s)
    return Bucket(rate, depth, depth, now)


@dataclass(slots=True)
class Source:
    topic: str
    src: str
    bucket: Bucket
    score: int = 0
    pending: deque[tuple[bytes, Any]] = field(default_factory=deque)
    in_ring: bool = False


class Admission:
    """Per-(topic, publisher) trust, queues and budgets of one node. Thread-safe."""

    def __init__(self, *, known_hz: float = 2000.0, untrusted_hz: float = 200.0, untrusted_total_hz: float = 400.0,
                 queue: int = 64, max_bytes: int = 8_000_000, foreign_hold_s: float = 1.0) -> None:
        self.known_hz = known_hz
        self.untrusted_hz = untrusted_hz
        self.queue = queue
        self.max_bytes = max_bytes
        self._bytes = 0  # queued payload bytes, every publisher
        self.foreign_hold_s = foreign_hold_s
        self._lock = threading.Lock()
        self._sources: dict[tuple[str, str], Source] = {}
        self._ring: deque[Source] = deque()
        self._total = _bucket(untrusted_total_hz, time.monotonic(), UNTRUSTED_BURST_S)
        self._declared: dict[str, frozenset[str]] = {}
        self._own_heard: dict[str, float] = {}  # topic -> monotonic s of the own publisher's last delivery
        self.scheduled = False

    def declared(self, topic: str) -> frozenset[str]:
        names = self._declared.get(topic)
        if names is None:
            names = publishers_of(topic)  # declared by the services' interfaces (rig.services)
            self._declared[topic] = names
        return names

    def own(self, topic: str, src: str) -> bool:
        """The topic's own publisher (declared, or a rig adapter): delivered directly."""
        return src in ADAPTERS or src in self.declared(topic)

    def heard_own(self, topic: str) -> None:
        self._own_heard[topic] = time.monotonic()

    def own_alive(self, topic: str) -> bool:
        t = self._own_heard.get(topic)
        return t is not None and time.monotonic() - t <= self.foreign_hold_s

    def _source(self, topic: str, src: str) -> Source:
        key = (topic, src)
        s = self._sources.get(key)
        if s is None:
            if len(self._sources) >= MAX_TRACKED:
                self._forget()
            s = self._sources[key] = Source(topic, src, _bucket(self.untrusted_hz, time.monotonic(), UNTRUSTED_BURST_S))
        return s

    def _forget(self) -> None:
        """Drop the state of an untrusted publisher with nothing pending (a peer inventing names)."""
        for key, s in self._sources.items():
            if s.score <= 0 and not s.pending:
                del self._sources[key]
                return
        self._sources.pop(next(iter(self._sources)))

    def saturated(self, topic: str, src: str) -> bool:
        """An untrusted publisher whose queue is full: its next payload is refused unread (flood)
        rather than pushing out an older one, so that a flood costs a dictionary look-up. Read
        without the lock: a stale answer refuses or queues one payload too many."""
        s = self._sources.get((topic, src))
        return s is not None and s.score <= 0 and len(s.pending) >= self.queue

    def offer(self, topic: str, src: str, payload: bytes, meta: Any) -> tuple[int, bool]:
        """Queue the payload of a publisher that is not the topic's own (the newest win: beyond the
        queue length or the node's byte bound, its oldest queued ones are dropped, or this one when it
        has none). Returns (payloads dropped, a drain must be scheduled)."""
        with self._lock:
            s = self._source(topic, src)
            dropped = 0
            while s.pending and (len(s.pending) >= self.queue or self._bytes + len(payload) > self.max_bytes):
                self._bytes -= len(s.pending.popleft()[0])
                dropped += 1
            if self._bytes + len(payload) > self.max_bytes:
                return dropped + 1, False
            s.pending.append((payload, meta))
            self._bytes += len(payload)
            if not s.in_ring:
                s.in_ring = True
                self._ring.append(s)
            schedule = not self.scheduled
            self.scheduled = True
        return dropped, schedule

    def take(self, limit: int) -> tuple[list[tuple[str, str, bytes, Any]], float | None]:
        """Up to `limit` queued payloads within the budgets, known publishers first, round robin within
        a class, and the delay (s) before the next drain: 0 = at once, None = nothing left."""
        out: list[tuple[str, str, bytes, Any]] = []
        now = time.monotonic()
        with self._lock:
            total = self._total
            total.refill(now)
            visit = sorted(self._ring, key=lambda s: s.score <= 0)  # stable: round robin within a class
            self._ring.clear()
            served: list[Source] = []
            waiting: list[Source] = []  # not served this time: first in line next time
            for s in visit:
                before = len(out)
                known = s.score > 0
                rate = self.known_hz if known else self.untrusted_hz
                if rate != s.bucket.rate:  # the publisher changed class: the bucket of its new class
                    s.bucket = _bucket(rate, now) if known else Bucket(rate, max(1.0, rate * UNTRUSTED_BURST_S),
                                                                       min(s.bucket.tokens, 1.0), now)
                s.bucket.refill(now)
                while (s.pending and len(out) < limit and s.bucket.tokens >= 1.0
                       and (known or total.tokens >= 1.0)):
                    payload, meta = s.pending.popleft()
                    self._bytes -= len(payload)
                    s.bucket.tokens -= 1.0
                    if not known:
                        total.tokens -= 1.0
                    out.append((s.topic, s.src, payload, meta))
                if not s.pending:
                    s.in_ring = False
                elif len(out) > before:
                    served.append(s)
                else:
                    waiting.append(s)
            self._ring.extend(waiting + served)
            if not self._ring:
                self.scheduled = False
                return out, None
            waits = [s.bucket.wait() if s.score > 0 else max(s.bucket.wait(), total.wait()) for s in self._ring]
            return out, min(waits)

    def verdict(self, topic: str, src: str, ok: bool) -> None:
        """The outcome of a decoded message of `src`: valid ones earn trust, rejected ones lose it."""
        with self._lock:
            s = self._source(topic, src)
            s.score = min(SCORE_MAX, s.score + 1) if ok else max(-SCORE_MAX, s.score - SCORE_PENALTY)

    def pending(self) -> int:
        with self._lock:
            return sum(len(s.pending) for s in self._ring)

    def pending_by_source(self, topic: str) -> dict[str, int]:
        """Payloads of `topic` still queued, per publisher."""
        with self._lock:
            return {s.src: len(s.pending) for s in self._ring if s.topic == topic and s.pending}
