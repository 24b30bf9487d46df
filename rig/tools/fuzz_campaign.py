"""Fuzzing the running rig: random and mutated payloads on every subscribed topic, over Zenoh.

A campaign joins the rig at zenoh.endpoint as a fake publisher (wire header src = "fuzz", its own
seq and publication time, so every payload passes the runtime header and reaches the services'
validation), takes a valid CDR message of each topic's type (captured from the running rig, or
built for the topics that are silent in a hover), and sends payloads each built with exactly one
thing wrong (rig/tools/fuzz_payloads.py; Mutator lists the kinds: truncated, a count beyond the end, not
CDR, a float made inf/NaN by bit flips or by value, a value beyond its plausibility bound, a
duplicate wire header, a stamp an hour back or ahead). Their stamps are plausible (a few ms old), so
what refuses a payload is the check for what was broken, and the reason every subscriber must give
comes from how the payload was built, not from rig.runtime.validation: if a check were missing, its payloads
would be accepted and the campaign would say so. The campaign then reads every service's counters
(rig/param/<service>) and compares the rejections per (service, topic, reason) with the expected
ones: they must match exactly.

Operator commands (rig/ground/command) are fuzzed too, from a command no service knows: the
expectation there covers `decode` only; decodable mutants are refused by the command handlers.
Fuzzing a flying rig and checking it survived: rig/tools/fuzz_rig.py.
"""

from __future__ import annotations

import random
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from protocol import codec
from protocol.topics import BY_KEY
from rig.runtime import clock, wire
from rig.runtime.ros2_graph import NAME, rig_key, zenoh_key
from rig.runtime.validation import Limits
from rig.tools.discovery import ParamAnswer, query_params, subscriber_map
from rig.tools.fuzz_payloads import COMMAND_KEY, SRC, Mutator, built_seed

MAX_FLOOD_SHARE = 0.2  # of a topic's payloads that the admission may drop unread (TopicResult._admitted)


def capture(session: Any, topics: Iterable[str], timeout: float = 5.0) -> dict[str, bytes]:
    """One payload per topic from the running rig (the rig's own publishers, not the fuzzer)."""
    wanted = set(topics)
    got: dict[str, bytes] = {}
    done = threading.Event()
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        key = rig_key(str(sample.key_expr))
        att = sample.attachment
        meta = wire.unpack(att.to_bytes() if att is not None else None, key)
        if key not in wanted or meta is None or meta.src == SRC:
            return
        with lock:
            got.setdefault(key, sample.payload.to_bytes())
            if wanted <= got.keys():
                done.set()

    subs = [session.declare_subscriber(zenoh_key(k), on_sample) for k in wanted]
    done.wait(timeout)
    for s in subs:
        s.undeclare()
    with lock:
        return dict(got)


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
        """The real-time admission (rig.runtime.admission) may refuse a payload before its content is judged,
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
        # The fuzzer's name, for the rig's counters (rig.runtime.wire names publishers from tokens).
        self._name_token = session.liveliness().declare_token(NAME + SRC)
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

    def _publisher(self, topic: str) -> Any:
        import zenoh

        pub = self._pubs.get(topic)
        if pub is None:
            pub = self.session.declare_publisher(zenoh_key(topic), congestion_control=zenoh.CongestionControl.BLOCK,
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
            now = clock.now_ns()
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
            pub.put(p.data, attachment=wire.attach(SRC, topic, hseq, hpub))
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
        seed_payload = captured.get(topic) or codec.encode(built_seed(topic, clock.now_ns()))
        res = camp.run_topic(topic, subs[topic], seed_payload, per_topic, live=topic in captured)
        log(f"{topic}: {res.sent} sent to {', '.join(res.subscribers)} in {res.seconds:.1f} s; predicted "
            f"{dict(res.predicted)}; {'OK' if not res.mismatches() else '; '.join(res.mismatches())}")
        out.append(res)
    return out
