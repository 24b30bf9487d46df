"""The node runtime: what a service sees of the rig.

A service is plain logic plus a thin `setup(node)` that declares publishers, subscriptions and
timers. The node runs every callback on one executor thread, in time order, and `node.now_ns()`
is the time of the action being run: sim time in lockstep, Unix time in real time.

Lockstep: the clock master (rig.lockstep) sends the node a step with the deliveries it must make
and the sim time it may advance to; the node delivers them, fires its due timers, publishes, and
acknowledges with what it published and its next timer. Real time: timers run on the wall clock
(drift-free, aligned to multiples of their period) and incoming messages pass this node's link
shapers before delivery.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_ns, to_time
from protocol.topics import topic_for
from rig import wire
from rig.admission import NO_HEADER, Admission, RxGate, cdr_header_ok
from rig.links import LinkTable, parse_link_command
from rig.validation import DuplicateFilter, Validator, limits_from_config

log = logging.getLogger("rig.node")

STEP_KEY = "rig/lockstep/step/"
ACK_KEY = "rig/lockstep/ack/"
TRACE_FIELDS = ["step", "received_ns", "began_ns", "ended_ns", "acknowledged_ns"]
CONTROL_KEYS = ("rig/ground/command",)
MAX_SOURCES = 64  # publisher names counted per topic (TopicStats.by_source); the rest as OTHER_SOURCES
OTHER_SOURCES = "(other)"
LATENCY_SAMPLES = 4096  # per topic, and for timer lateness: the most recent ones
SPIN_S = 0.0004  # real time: busy-wait at most this long before an action is due
STOP_POLL_S = 0.2  # lockstep: how often a wait for an announced message checks the stop event
DRAIN_BATCH = 8  # real time: queued payloads decoded per executor action (rig.admission), between the others
TRACE_LEN = 4096  # realtime.trace: entries kept per topic and per timer
MAX_GATES = 1024  # real time: (topic, publisher) pairs whose classification the receiving thread keeps
MAX_EXTERNAL = 1024  # lockstep: unmanaged messages held for the next step; beyond, refused as flood


class StopNode(Exception):
    """Raised inside the executor to end the node's run loop."""


class StepInterrupted(Exception):
    """Lockstep: the node was stopped while a step waited for a message the master announced."""


@dataclass(slots=True)
class Timer:
    period: Fraction  # ns
    callback: Callable[[], None]
    phase_ns: int
    k: int = 0
    next_ns: int = 0

    def start_at(self, t_ns: int) -> None:
        """First tick at or after t_ns on the grid phase + k * period."""
        k = math.ceil(Fraction(t_ns - self.phase_ns) / self.period)
        self.k = max(k, 0)
        self.next_ns = self.phase_ns + math.floor(self.k * self.period)

    def advance(self) -> None:
        self.k += 1
        self.next_ns = self.phase_ns + math.floor(self.k * self.period)


SCHEDULE_DONE = 2**62  # next_ns of an exhausted ScheduleTimer: never due


@dataclass(slots=True)
class ScheduleTimer:
    """Fires once at each of a sorted list of node-clock times (ns): replay of a recording."""

    times: list[int]
    callback: Callable[[], None]
    k: int = 0
    next_ns: int = SCHEDULE_DONE

    def start_at(self, t_ns: int) -> None:
        self.k = bisect.bisect_left(self.times, t_ns)
        self._update()

    def advance(self) -> None:
        self.k += 1
        self._update()

    def _update(self) -> None:
        self.next_ns = self.times[self.k] if self.k < len(self.times) else SCHEDULE_DONE


@dataclass(slots=True)
class Subscription:
    key: str
    cls: type
    callback: Callable[[Any], None]
    reactive: bool
    validate: Callable[[Any], str | None] | None = None


@dataclass
class TopicStats:
    received: int = 0
    delivered: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    published: int = 0
    last_log: float = 0.0
    by_source: dict[str, int] = field(default_factory=dict)  # arrivals per publishing node (wire header)
    rejected_by_source: dict[str, dict[str, int]] = field(default_factory=dict)  # publisher -> reason -> n
    # Real time: publication (wire header) -> the callback, ns, for the latest deliveries.
    latency_ns: deque[int] = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))
    # Real time, published topics: the header's publication time (the node's time: the timer's due
    # time or the input's arrival) -> the put, ns: the work of the callback that published.
    publish_lag_ns: deque[int] = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))


def percentiles_us(samples: Any) -> dict[str, float | int]:
    """n, median and p99 (µs) of a collection of ns durations."""
    xs = sorted(samples)
    if not xs:
        return {"n": 0}
    return {"n": len(xs), "median_us": xs[len(xs) // 2] / 1e3,
            "p99_us": xs[min(len(xs) - 1, math.ceil(0.99 * len(xs)) - 1)] / 1e3}


class Publisher:
    def __init__(self, node: Node, key: str) -> None:
        self.node = node
        self.key = key
        self.seq = 0
        self._src = node.name.encode()
        self.msgtype = topic_for(key).type

    def publish(self, msg: Any) -> None:
        if msg.__msgtype__ != self.msgtype:
            raise TypeError(f"{self.key} carries {self.msgtype}, not {msg.__msgtype__}")
        self.publish_raw(codec.encode(msg))

    def publish_raw(self, payload: bytes) -> None:
        node = self.node
        self.seq += 1
        now = node.now_ns()
        flags = wire.MANAGED if node.lockstep else 0
        att = wire.pack(self._src, self.seq, now, flags)
        if node._deferred is not None:
            node._deferred.append((self.key, payload, att))
        else:
            node.bus.put(self.key, payload, att)
        st = node._st(self.key)
        st.published += 1
        if node.lockstep:
            node._outbox.append(m.Published(topic=self.key, seq=self.seq, stamp_ns=now))
        else:
            done = time.time_ns()
            st.publish_lag_ns.append(done - now)
            if node._rt_trace is not None:
                node._traced("tx", self.key).append((self.seq, now, done))


class Node:
    def __init__(self, name: str, cfg: dict[str, Any], bus: Any, *, lockstep: bool) -> None:
        self.name = name
        self.cfg = cfg
        self.bus = bus
        self.lockstep = lockstep
        self.seed = int(cfg["run"]["seed"])
        self.log = logging.getLogger(f"rig.{name}")
        self._now = 0 if lockstep else time.time_ns()
        # Scenario time 0: sim time 0 in lockstep, the supervisor's start in real time.
        self.epoch_ns = 0 if lockstep else int(cfg["run"].get("epoch_ns") or time.time_ns())
        self._timers: list[Timer] = []
        self._subs: dict[str, list[Subscription]] = {}
        self._pubs: dict[str, Publisher] = {}
        self._stats: dict[str, TopicStats] = {}
        self._gates: dict[tuple[str, bytes | None], RxGate] = {}  # real time, the receiving threads'
        # realtime.trace: (src, seq, pub_ns, arrival_ns, callback_ns) per delivery, (seq, pub_ns, put_done_ns)
        # per publication, (due_ns, fired_ns) per timer tick; the node's time at a delivery (arrival_ns)
        # is the publication time of what its callback publishes, which links the hops of a chain.
        self._rt_trace: dict[str, dict[str, deque[tuple[Any, ...]]]] | None = None
        if not lockstep and (cfg.get("realtime") or {}).get("trace"):
            self._rt_trace = {"rx": {}, "tx": {}, "timer": {}}
        self._outbox: list[Any] = []
        # Lockstep: a step's publications are put together at its end, after the acknowledgement.
        # Subscribers act on them only when the master delivers them, so their wall-clock order does
        # not matter, and Zenoh sends a burst for a fraction of what it charges for a put on an idle
        # link (about 2 against 35 us each here, bench/put_burst.py).
        self._deferred: list[tuple[str, bytes, bytes]] | None = None
        self._stop_request: str | None = None
        self._command_handler: Callable[[str, dict[str, str]], tuple[bool, str] | None] | None = None
        self._param_getter: Callable[[], dict[str, Any]] | None = None
        self._running = False
        self._started = False
        self._shutdown_hooks: list[Callable[[], None]] = []
        self.links = LinkTable(cfg["links"], self.seed, self.epoch_ns)
        # lockstep inbox: buffered messages by (topic, src, seq), plus unmanaged (external) ones
        self._cv = threading.Condition()
        self._buffer: dict[tuple[str, str, int], tuple[bytes, wire.Meta]] = {}
        self._external: list[tuple[str, bytes, wire.Meta | None]] = []
        self._steps: list[tuple[Any, list[int] | None]] = []  # with its trace row (lockstep.trace)
        # lockstep.trace: per step [step, received, began, ended, acknowledged] (perf_counter ns)
        self._trace: list[list[int]] | None = [] if lockstep and cfg["lockstep"].get("trace") else None
        self._calls: list[Callable[[], None]] = []
        self._lockstep_stop: threading.Event | None = None  # run_lockstep's: ends a wait for a message
        # real-time executor queue
        self._heap: list[tuple[int, int, int, Any]] = []
        self._exec_lock = threading.RLock()  # real time: callbacks run one at a time, in any thread
        self._rt_running = False
        self._timer_lateness: deque[int] = deque(maxlen=LATENCY_SAMPLES)  # real time: fired - due, ns
        self._order = itertools.count()
        self._seen_commands: set[tuple[str, int]] = set()
        self._events_pub: Publisher | None = None
        self._results_pub: Publisher | None = None
        # Real time: the same (publisher, seq, publication time) twice on a topic is a duplicate.
        vcfg = cfg.get("validation") or {}
        self._dups = DuplicateFilter() if vcfg.get("duplicates", True) else None
        self._stats_rate = float(vcfg.get("stats_rate_hz", 0.0))
        self._limits = limits_from_config(cfg)
        # Real time: called by the executor when its next action is far enough away (rig.realtime's
        # idle garbage collection); returns True when it did work (the wait is then computed again).
        self.idle_hook: Callable[[float], bool] | None = None
        # The process's real-time settings (rig.realtime), in the rig/param answer as "process".
        self.process_info: Callable[[], dict[str, Any]] | None = None
        self._stats_lock = threading.Lock()  # rejections are counted on the receiving threads too
        self._admission = Admission(known_hz=float(vcfg.get("known_rate_hz", 2000.0)),
                                    untrusted_hz=float(vcfg.get("untrusted_rate_hz", 200.0)),
                                    untrusted_total_hz=float(vcfg.get("untrusted_total_hz", 400.0)),
                                    queue=int(vcfg.get("untrusted_queue", 64)),
                                    max_bytes=int(vcfg.get("untrusted_bytes", 8_000_000)),
                                    foreign_hold_s=float(vcfg.get("foreign_hold", 1.0)))

    # ---------------------------------------------------------------- service API
    def now_ns(self) -> int:
        return self._now

    def now(self) -> float:
        return self._now / 1e9

    def elapsed(self) -> float:
        """Scenario time (s): what the models integrate against (0 at the start of the run)."""
        return (self._now - self.epoch_ns) / 1e9

    def model_time(self, stamp: m.Time) -> float:
        """A header stamp as scenario time (s)."""
        return (to_ns(stamp) - self.epoch_ns) / 1e9

    def stamp_at(self, model_time: float) -> m.Time:
        """Scenario time (s) as a header stamp."""
        return to_time(self.epoch_ns + round(model_time * 1e9))

    def stamp(self) -> m.Time:
        return to_time(self._now)

    def publisher(self, key: str) -> Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = Publisher(self, key)
            self._pubs[key] = pub
        return pub

    def subscribe(self, key: str, callback: Callable[[Any], None], *, reactive: bool = False,
                  validate: Callable[[Any], str | None] | None = None, checks: bool = True) -> None:
        """Deliver decoded messages of `key` to `callback` on the executor thread.

        reactive=True: the callback publishes at once (lockstep wakes the node at the delivery
        time). Otherwise delivery may be batched into the node's next step, still in time order
        and with now_ns() equal to the delivery time. Every message first passes the topic's
        standard checks (rig.validation: non-finite, ranges, sizes, future or out-of-order stamps;
        checks=False skips them), then `validate(msg)`, the service's own check, which returns a
        rejection reason or None; rejected messages are counted and never reach the callback."""
        if self._started:
            raise RuntimeError("subscribe() must be called in setup()")
        cls = m.message_class(topic_for(key).type)
        check = Validator(key, self.now_ns, self._limits, extra=validate) if checks else validate
        self._subs.setdefault(key, []).append(Subscription(key, cls, callback, reactive, check))

    def timer(self, rate_hz: float, callback: Callable[[], None], *, phase_s: float = 0.0) -> Timer:
        if not rate_hz > 0:
            raise ValueError(f"timer rate must be > 0, got {rate_hz}")
        period = Fraction(10**9) / Fraction(rate_hz).limit_denominator(1_000_000)
        t = Timer(period, callback, self.epoch_ns + round(phase_s * 1e9))
        self._timers.append(t)
        return t

    def schedule(self, times_ns: list[int], callback: Callable[[], None]) -> ScheduleTimer:
        """A timer that fires once at each given node-clock time (ns, sorted, distinct; sim time in
        lockstep, Unix time in real time); times before the node starts are skipped."""
        times = list(times_ns)
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError("schedule times must be strictly increasing")
        t = ScheduleTimer(times, callback)
        self._timers.append(t)  # type: ignore[arg-type]  # (the executors take a ScheduleTimer as a Timer: the same next_ns/advance/start_at)
        return t

    def event(self, code: str, text: str = "", level: int = 20, **data: Any) -> None:
        if self._events_pub is None:
            self._events_pub = self.publisher("rig/events")
        header = m.Header(stamp=self.stamp(), frame_id="")
        kv = [m.KeyValue(key=k, value=str(v)) for k, v in data.items()]
        self._events_pub.publish(m.Event(header=header, source=self.name, level=level, code=code,
                                         text=text, data=kv))
        self.log.log(level, "%s %s %s", code, text, " ".join(f"{k}={v}" for k, v in data.items()))

    def on_command(self, handler: Callable[[str, dict[str, str]], tuple[bool, str] | None]) -> None:
        """Operator commands (rig/ground/command) for this service. The handler returns
        (accepted, message), or None when the command is not for this service."""
        self._command_handler = handler

    def on_params(self, getter: Callable[[], dict[str, Any]]) -> None:
        self._param_getter = getter

    def on_shutdown(self, hook: Callable[[], None]) -> None:
        self._shutdown_hooks.append(hook)

    def request_stop(self, reason: str) -> None:
        """Ask the rig to end the run (e.g. scenario complete)."""
        if self._stop_request is None:
            self._stop_request = reason
            self.event("run.stop_requested", reason)

    def stats_for(self, key: str) -> TopicStats:
        """The input counters of `key`, with what the receiving threads counted so far."""
        self.fold_rx()
        return self._st(key)

    def _st(self, key: str) -> TopicStats:
        st = self._stats.get(key)
        if st is None:
            st = TopicStats()
            self._stats[key] = st
        return st

    def reject(self, key: str, reason: str, detail: str = "", src: str | None = None, n: int = 1) -> None:
        """Count `n` bad inputs per topic, reason and publisher, and log it once per burst (at most once
        a second per topic)."""
        st = self._st(key)
        with self._stats_lock:
            st.rejected[reason] = st.rejected.get(reason, 0) + n
            if src is not None:
                per = st.rejected_by_source
                if src not in per and len(per) >= MAX_SOURCES:
                    src = OTHER_SOURCES
                counts = per.get(src)
                if counts is None:
                    counts = per[src] = {}
                counts[reason] = counts.get(reason, 0) + n
            wall = time.monotonic()
            log_now = wall - st.last_log > 1.0
            if log_now:
                st.last_log = wall
        if log_now:
            self.log.warning("rejected %s on %s from %s (%d so far): %s", reason, key, src or "?",
                             sum(st.rejected.values()), detail)

    def _refuse(self, key: str, reason: str, detail: str, src: str) -> None:
        """Refused on the receiving thread, undecoded: counted as received and rejected."""
        if key in self._subs:
            st = self._st(key)
            with self._stats_lock:
                st.received += 1
        self.reject(key, reason, detail, src)

    def _gate(self, key: str, name: bytes | None, att: bytes | None) -> RxGate:
        """Classify a (topic, publisher name) once (rig.admission); kept for MAX_GATES pairs."""
        meta = wire.unpack(att)
        src = meta.src if meta is not None else NO_HEADER
        gate = RxGate(src, self._admission.own(key, src), echo=src == self.name)
        if len(self._gates) < MAX_GATES:
            self._gates[(key, name)] = gate
        return gate

    def _traced(self, kind: str, key: str) -> deque[tuple[Any, ...]]:
        assert self._rt_trace is not None
        ring = self._rt_trace[kind].get(key)
        if ring is None:
            ring = self._rt_trace[kind][key] = deque(maxlen=TRACE_LEN)
        return ring

    def fold_rx(self) -> None:
        """Move what the receiving threads counted in their gates into the topic counters (and log it
        once per burst, as every rejection). Called before the counters are read and once a second."""
        for (key, _name), g in list(self._gates.items()):
            arrivals, decode, flood = g.arrivals, g.decode, g.flood
            if not (arrivals or decode or flood):
                continue
            g.arrivals -= arrivals
            g.decode -= decode
            g.flood -= flood
            st = self._st(key)
            with self._stats_lock:
                counts = st.by_source
                name = g.src if g.src in counts or len(counts) < MAX_SOURCES else OTHER_SOURCES
                counts[name] = counts.get(name, 0) + arrivals
                if key in self._subs:
                    st.received += decode + flood
            if decode:
                self.reject(key, "decode", "not a CDR_LE payload", g.src, n=decode)
            if flood:
                self.reject(key, "flood", f"publisher {g.src} over its budget: its queue is full", g.src, n=flood)

    # ---------------------------------------------------------------- wiring
    def start(self) -> None:
        """Declare the transport side. Called once, after the service's setup()."""
        self._started = True
        keys = set(self._subs) | set(CONTROL_KEYS)
        for key in sorted(keys):
            self.bus.subscribe(key, self._on_data)
        if self.lockstep:
            self.bus.subscribe(STEP_KEY + self.name, self._on_step)
        self.bus.queryable(f"rig/param/{self.name}", self._on_param_query)
        if not self.lockstep and self.links.statuses():
            # Real time: each subscriber shapes its own links, so each one reports what it injects.
            self.timer(1.0, self._publish_links)
        if not self.lockstep:
            self.timer(1.0, self.fold_rx)  # the refusals counted on the receiving threads, logged
        # Input counters on rig/diagnostics; in a lockstep run only from the participants (sim time,
        # deterministic), not from wall-clock nodes such as the ground station.
        if self._subs and self._stats_rate > 0 and (self.lockstep or self.cfg["run"]["clock"] != "lockstep"):
            self.publisher("rig/diagnostics")
            self.timer(self._stats_rate, self._publish_diagnostics)
        self.bus.liveliness_token(f"rig/alive/{self.name}")
        self._running = True

    def _publish_links(self) -> None:
        rows = [m.LinkStatus(**r) for r in self.links.statuses() if r["subscriber"] in ("*", self.name)]
        if rows:
            self.publisher("rig/links").publish(m.LinkState(header=m.Header(stamp=self.stamp()), owner=self.name,
                                                            links=rows))

    def input_stats(self) -> Any:
        """The input counters of this node's subscriptions (rig_msgs/InputStats)."""
        topics = []
        self.fold_rx()
        for key in sorted(self._subs):
            st = self._stats.get(key) or TopicStats()
            reasons = [m.RejectCount(reason=r, count=n) for r, n in sorted(st.rejected.items())]
            topics.append(m.TopicInput(topic=key, received=st.received, delivered=st.delivered,
                                       rejected=sum(st.rejected.values()), reasons=reasons))
        return m.InputStats(header=m.Header(stamp=self.stamp()), service=self.name, topics=topics)

    def _publish_diagnostics(self) -> None:
        self.publisher("rig/diagnostics").publish(self.input_stats())

    def _on_data(self, key: str, payload: bytes, att: bytes | None) -> None:
        """The receiving thread (Zenoh's): classify, count, and deliver or queue (rig.admission)."""
        if not self.lockstep:
            name = att[wire.HEAD_SIZE:] if att is not None and len(att) >= wire.HEAD_SIZE else None
            gate = self._gates.get((key, name)) or self._gate(key, name, att)
            if gate.echo:
                return
            if not gate.own:
                # Another publisher: counted in its gate; refused unread when it cannot be CDR or its
                # queue is full, else queued for the executor (rig.admission).
                gate.arrivals += 1
                if not cdr_header_ok(payload):
                    gate.decode += 1
                    return
                adm = self._admission
                if adm.saturated(key, gate.src):
                    gate.flood += 1
                    return
                dropped, schedule = adm.offer(key, gate.src, payload, wire.unpack(att))
                gate.flood += dropped
                if schedule:
                    self._push(time.time_ns(), ("drain",))
                return
        meta = wire.unpack(att)
        if meta is not None and meta.src == self.name:
            return
        src = meta.src if meta is not None else NO_HEADER
        counts = self._st(key).by_source
        counted = src if src in counts or len(counts) < MAX_SOURCES else OTHER_SOURCES
        counts[counted] = counts.get(counted, 0) + 1  # a peer inventing publisher names cannot grow the table
        if self.lockstep:
            full = False
            with self._cv:
                if meta is not None and meta.managed:
                    self._buffer[(key, meta.src, meta.seq)] = (payload, meta)
                elif len(self._external) < MAX_EXTERNAL:
                    self._external.append((key, payload, meta))
                else:
                    full = True
                self._cv.notify_all()
            if full:
                self._refuse(key, "flood", f"more than {MAX_EXTERNAL} unmanaged messages in one step", src)
            return
        # Real time, from here on: the topic's own publisher (the others went through their gate above).
        if not cdr_header_ok(payload):  # random bytes, empty payloads: refused without decoding
            self._refuse(key, "decode", "not a CDR_LE payload", src)
            return
        now = time.time_ns()
        if key in CONTROL_KEYS and key not in self._subs:
            self._push(now, ("control", key, payload, meta))
            return
        if meta is None:
            self._push(now, ("data", key, payload, meta))
            return
        decision = self.links.shaper(key, self.name).offer(meta.seq, meta.pub_ns)
        if decision.due is None:
            return
        if decision.due <= now and self._rt_running and getattr(self.bus, "direct_delivery", False):
            # Due already (an unshaped link): run the callback here, under the executor lock, rather
            # than waking the executor thread (one thread hop less on every message).
            with self._exec_lock:
                self._now = max(self._now, now)
                self._dispatch(key, payload, meta)
            return
        self._push(max(decision.due, now), ("data", key, payload, meta))

    def _dispatch(self, key: str, payload: bytes, meta: wire.Meta | None) -> None:
        """Real time: deliver and/or run a command; a publisher that is not the topic's declared one
        is judged by the outcome (rig.admission)."""
        ok = None
        if key in self._subs:
            ok = self._deliver(key, payload, meta)
        if key in CONTROL_KEYS:
            decoded = self._control(key, payload, meta.src if meta is not None else NO_HEADER)
            ok = decoded if ok is None else ok
        src = meta.src if meta is not None else NO_HEADER
        if ok is not None and not self._admission.own(key, src):
            self._admission.verdict(key, src, ok)

    def _drain(self) -> None:
        """Real time: decode and validate a few queued untrusted payloads, within their budgets."""
        batch, delay = self._admission.take(DRAIN_BATCH)
        for key, _src, payload, meta in batch:
            self._dispatch(key, payload, meta)
        if delay is not None:
            self._push(time.time_ns() + round(delay * 1e9), ("drain",))

    def _on_step(self, key: str, payload: bytes, att: bytes | None) -> None:
        try:
            step = codec.decode(m.LockstepStep, payload)
        except codec.DecodeError as exc:
            self.log.error("bad lockstep step: %s", exc)
            return
        row = [step.step, time.perf_counter_ns(), 0, 0, 0] if self._trace is not None else None
        with self._cv:
            if row is not None:
                self._trace.append(row)  # type: ignore[union-attr]  # (row is made only when the trace is on)
            self._steps.append((step, row))
            self._cv.notify_all()

    def _on_param_query(self, params: str, payload: bytes | None) -> bytes:
        """GET: the node's parameters, counters and links (JSON). With a JSON payload
        {"set": {"KEY": "VALUE", ...}} the service's `set` command runs on the executor thread
        (in the next step in lockstep) and the answer is {"accepted": bool, "message": str}."""
        if payload:
            try:
                req = json.loads(payload)
                changes = {str(k): str(v) for k, v in dict(req["set"]).items()}
            except (ValueError, KeyError, TypeError) as exc:
                return json.dumps({"accepted": False, "message": f"bad request: {exc!r}; expected "
                                   '{"set": {"KEY": "VALUE"}}'}).encode()
            return json.dumps(self._run_set(changes)).encode()
        self.fold_rx()
        if "trace" in params.split(";"):  # realtime.trace: the rings, and the timers' periods (ns)
            if self._rt_trace is None:
                return json.dumps({"service": self.name, "error": "realtime.trace is off"}).encode()
            trace: dict[str, Any] = {kind: {k: list(v) for k, v in list(rings.items())}
                                     for kind, rings in self._rt_trace.items()}
            trace["timer_period_ns"] = {str(i): float(getattr(t, "period", 0)) for i, t in enumerate(self._timers)}
            return json.dumps({"service": self.name, "trace": trace}).encode()
        info = {"service": self.name, "clock": "lockstep" if self.lockstep else "realtime",
                "now_ns": self._now,
                "params": self._param_getter() if self._param_getter else {},
                "subscriptions": sorted(self._subs), "publications": sorted(self._pubs),
                "stats": {k: {"received": s.received, "delivered": s.delivered,
                              "published": s.published, "rejected": s.rejected,
                              "by_source": dict(s.by_source),
                              "rejected_by_source": {k: dict(v) for k, v in list(s.rejected_by_source.items())},
                              "queued": self._admission.pending_by_source(k),
                              "latency": percentiles_us(list(s.latency_ns)),
                              "publish_lag": percentiles_us(list(s.publish_lag_ns))}
                          for k, s in list(self._stats.items())},
                "timer_lateness": percentiles_us(list(self._timer_lateness)),
                "links": self.links.statuses(),
                "process": self.process_info() if self.process_info else {}}
        return json.dumps(info).encode()

    def _run_set(self, changes: dict[str, str], timeout: float = 5.0) -> dict[str, Any]:
        if self._command_handler is None:
            return {"accepted": False, "message": f"{self.name} has no settable parameters"}
        done = threading.Event()
        result: dict[str, Any] = {}

        def call() -> None:
            try:
                res = self._command_handler("set", changes) if self._command_handler else None
            except Exception as exc:  # the asker gets the reason, the service keeps running
                res = (False, f"set failed: {exc}")
            accepted, message = res if res is not None else (False, "set not handled")
            result.update(accepted=accepted, message=message)
            self.event("param." + ("set" if accepted else "refused"), message, level=20 if accepted else 30,
                       via="queryable")
            done.set()

        if self.lockstep:
            with self._cv:
                self._calls.append(call)
        else:
            self.call_soon(call)
        if not done.wait(timeout):
            return {"accepted": False, "message": f"{self.name} did not run the request within {timeout} s"}
        return result

    # ---------------------------------------------------------------- delivery
    def _deliver(self, key: str, payload: bytes, meta: wire.Meta | None = None) -> bool | None:
        """Decode, validate (rig.validation) and hand to the callbacks; never raises for bad input.

        meta: the wire header of an unmanaged message (real time, or external in lockstep), checked
        for duplicates; None for lockstep deliveries, which the clock master makes exactly once.
        Returns True when a callback got the message, False when it was rejected, None without a
        subscription."""
        subs = self._subs.get(key)
        st = self._st(key)
        st.received += 1
        if not subs:
            return None
        src = None
        if meta is not None and not meta.managed:
            src = meta.src
            if self._dups is not None and self._dups.seen(key, meta.src, meta.seq, meta.pub_ns):
                self.reject(key, "duplicate", f"{meta.src} #{meta.seq}", src)
                return False
            if not self.lockstep:
                t_cb = time.time_ns()
                st.latency_ns.append(t_cb - meta.pub_ns)
                if self._rt_trace is not None:
                    self._traced("rx", key).append((src, meta.seq, meta.pub_ns, self._now, t_cb))
        try:
            msg = codec.decode(subs[0].cls, payload)
        except Exception as exc:  # DecodeError; anything else from a hostile payload is the same
            self.reject(key, "decode", str(exc), src)
            return False
        adm = self._admission
        own = src is None or adm.own(key, src)
        # Another publisher's valid message is refused while the own one is alive (foreign): it must not
        # move the topic's order either. Without the own publisher, it is the stream, as it always was.
        foreign = not own and key not in CONTROL_KEYS and adm.own_alive(key)
        ok = False
        for sub in subs:
            if sub.validate is not None:
                try:
                    reason = (sub.validate(msg, not foreign, src) if type(sub.validate) is Validator
                              else sub.validate(msg))
                except Exception as exc:  # a check that cannot judge the message refuses it
                    reason = "invalid"
                    self.log.debug("validator of %s raised %r", key, exc)
                if reason:
                    self.reject(key, reason, repr(msg)[:200], src)
                    continue
            if foreign:
                self.reject(key, "foreign", f"{src}: valid, but the topic's own publisher is alive", src)
                continue
            st.delivered += 1
            ok = True
            if own and src is not None:
                adm.heard_own(key)
            try:
                sub.callback(msg)
            except StopNode:
                raise
            except Exception as exc:  # a message the service cannot handle must not take it down
                st.delivered -= 1
                self.reject(key, "callback-error", repr(exc), src)
                if st.rejected["callback-error"] == 1:
                    self.log.exception("callback of %s failed", key)
        return ok

    def _control(self, key: str, payload: bytes, src: str | None = None) -> bool:
        """Run an operator command; False when it does not decode."""
        try:
            cmd = codec.decode(m.GroundCommand, payload)
        except codec.DecodeError as exc:
            self.reject(key, "decode", str(exc), src)
            return False
        ident = (cmd.source, cmd.id)
        if ident in self._seen_commands:
            return True  # senders repeat a command until it is answered
        self._seen_commands.add(ident)
        if cmd.command == "link":
            self._apply_link_command(cmd)
            return True
        if self._command_handler is None:
            return True
        args: dict[str, str] = {}
        for a in cmd.args:
            k, _, v = a.partition("=")
            args[k.strip()] = v.strip()
        try:
            result = self._command_handler(cmd.command, args)
        except Exception as exc:  # a bad command must not take the service down
            result = (False, f"{cmd.command} failed: {exc}")
        if result is None:
            return True
        accepted, message = result
        if self._results_pub is None:
            self._results_pub = self.publisher("rig/ground/command_result")
        self._results_pub.publish(m.CommandResult(
            header=m.Header(stamp=self.stamp()), id=cmd.id, source=self.name, accepted=accepted,
            message=message))
        self.event("command." + ("accepted" if accepted else "refused"), message,
                   level=20 if accepted else 30, command=cmd.command, id=cmd.id)
        return True

    def _apply_link_command(self, cmd: Any) -> None:
        """Real time: each subscriber shapes its own links. (Lockstep: the master does.)"""
        if self.lockstep:
            return
        try:
            lc = parse_link_command(cmd.args)
            self.links.set(lc.topic, lc.subscriber, **lc.changes)
        except ValueError as exc:  # the supervisor answers the sender with the same reason
            self.log.warning("link command refused: %s", exc)

    # ---------------------------------------------------------------- lockstep loop
    def _handle_step(self, step: Any) -> Any:
        t = step.time_ns
        externals: list[tuple[str, bytes, wire.Meta | None]] = []
        calls: list[Callable[[], None]] = []
        with self._cv:
            if self._external:
                externals, self._external = self._external, []
            if self._calls:
                calls, self._calls = self._calls, []
        first = step.step == 0
        if first:
            for tm in self._timers:
                tm.start_at(0)
        actions: list[tuple[int, int, int, Any]] = []
        if not first:
            # Operator input from outside the lockstep arrives at the node's current time.
            for i, (key, payload, meta) in enumerate(externals):
                actions.append((self._now, 0, i, ("ext", key, payload, meta)))
            for i, fn in enumerate(calls):
                actions.append((self._now, 0, len(externals) + i, ("call", fn)))
            for i, d in enumerate(step.deliveries):
                if d.target == self.name:
                    actions.append((d.due_ns, 1, i, ("delivery", d)))
            for i, tm in enumerate(self._timers):
                while tm.next_ns <= t:
                    actions.append((tm.next_ns, 2, i, ("timer", tm)))
                    tm.advance()
            actions.sort(key=lambda a: (a[0], a[1], a[2]))
        self._outbox = []
        self._deferred = []
        try:
            self._run_actions(actions)
        except BaseException:
            self._put_deferred()
            raise
        next_timer = min((tm.next_ns for tm in self._timers), default=-1)
        subs: list[str] = []
        pubs: list[str] = []
        if first:
            subs = [k + ("!" if any(s.reactive for s in v) else "") for k, v in sorted(self._subs.items())]
            subs += [k for k in CONTROL_KEYS if k not in self._subs]
            pubs = sorted(self._pubs)
        ack = m.LockstepAck(step=step.step, service=self.name, next_timer_ns=next_timer,
                            published=self._outbox, subscriptions=subs, publications=pubs,
                            request_stop=self._stop_request is not None,
                            stop_reason=self._stop_request or "")
        self._outbox = []
        return ack

    def _put_deferred(self) -> None:
        deferred, self._deferred = self._deferred, None
        for key, payload, att in deferred or ():
            self.bus.put(key, payload, att)

    def _run_actions(self, actions: list[tuple[int, int, int, Any]]) -> None:
        for when, _kind, _i, action in actions:
            self._now = max(self._now, when)
            if action[0] == "delivery":
                d = action[1]
                payload = self._wait_buffered(d.topic, d.src, d.seq)
                if d.topic in CONTROL_KEYS and d.topic not in self._subs:
                    self._control(d.topic, payload)
                else:
                    self._deliver(d.topic, payload)
                    if d.topic in CONTROL_KEYS:
                        self._control(d.topic, payload)
            elif action[0] == "timer":
                action[1].callback()
            elif action[0] == "call":
                action[1]()
            else:
                _, key, payload, meta = action
                if key in CONTROL_KEYS:
                    self._control(key, payload)
                if key in self._subs:
                    self._deliver(key, payload, meta)

    def _wait_buffered(self, topic: str, src: str, seq: int, timeout: float = 30.0) -> bytes:
        key = (topic, src, seq)
        with self._cv:
            deadline = time.monotonic() + timeout
            while key not in self._buffer:
                stop = self._lockstep_stop
                if stop is not None and stop.is_set():  # SIGTERM, or the supervisor is gone
                    raise StepInterrupted(f"{self.name}: stopped while waiting for {topic} #{seq} from {src}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RuntimeError(f"{self.name}: message {topic} #{seq} from {src} never arrived")
                self._cv.wait(min(left, STOP_POLL_S))
            payload, _meta = self._buffer.pop(key)
        return payload

    def step_inline(self, step: Any) -> Any:
        """In-process lockstep: the master calls the node directly."""
        row = [step.step, 0, time.perf_counter_ns(), 0, 0] if self._trace is not None else None
        try:
            return self._handle_step(step)
        finally:
            self._put_deferred()
            if row is not None:
                row[3] = row[4] = time.perf_counter_ns()
                self._trace.append(row)  # type: ignore[union-attr]  # (row is made only when the trace is on)
                if step.stop:
                    self._write_trace()

    def run_lockstep(self, stop: threading.Event) -> None:
        self._lockstep_stop = stop
        while not stop.is_set():
            with self._cv:
                while not self._steps and not stop.is_set():
                    self._cv.wait(0.2)
                if stop.is_set():
                    return
                step, row = self._steps.pop(0)
            if row is not None:
                row[2] = time.perf_counter_ns()
            try:
                try:
                    ack = self._handle_step(step)
                except StepInterrupted as exc:
                    self.log.info("%s (step %d): no acknowledgement", exc, step.step)
                    return
                if row is not None:
                    row[3] = time.perf_counter_ns()
                if step.stop:
                    self._write_trace()  # before the acknowledgement, after which the master reads it
                # The acknowledgement first: the master can send the next step while the data is on
                # its way (a subscriber waits for the messages it is told to deliver).
                self.bus.put(ACK_KEY + self.name, codec.encode(ack))
                if row is not None:
                    row[4] = time.perf_counter_ns()
            finally:
                self._put_deferred()
            if step.stop:
                return

    def _write_trace(self) -> None:
        """lockstep.trace: this node's step times (rig.lockstep_profile reads them)."""
        if self._trace is None or not self.cfg["run"].get("out"):
            return
        path = Path(self.cfg["run"]["out"]) / "logs" / f"{self.name}.steps.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"service": self.name, "fields": TRACE_FIELDS, "rows": self._trace}))

    # ---------------------------------------------------------------- real-time loop
    def _push(self, due: int, action: Any) -> None:
        with self._cv:
            heapq.heappush(self._heap, (due, 0, next(self._order), action))
            self._cv.notify_all()

    def run_realtime(self, stop: threading.Event, until_ns: int | None = None) -> None:
        now = time.time_ns()
        for tm in self._timers:
            tm.start_at(now)
            self._push_timer(tm)
        self._rt_running = True
        try:
            self._realtime_loop(stop, until_ns)
        finally:
            self._rt_running = False

    def _realtime_loop(self, stop: threading.Event, until_ns: int | None) -> None:
        while not stop.is_set():
            with self._cv:
                while True:
                    if stop.is_set():
                        return
                    wait = 0.2
                    if self._heap:
                        wait = (self._heap[0][0] - time.time_ns()) / 1e9
                        if wait <= 0:
                            break
                    if wait > SPIN_S:
                        if self.idle_hook is not None and self.idle_hook(wait):
                            continue  # it took some of the wait: look again
                        self._cv.wait(min(wait - SPIN_S / 2, 0.2))
                    else:
                        break
                if not self._heap:
                    continue
                due = self._heap[0][0]
            # Spin the last stretch (at most SPIN_S, on the monotonic clock too, so that a step of the
            # wall clock cannot make a SCHED_FIFO thread spin): condition waits overshoot by ~0.1 ms.
            spin_end = time.perf_counter_ns() + int(SPIN_S * 1e9)
            while time.time_ns() < due and time.perf_counter_ns() < spin_end:
                pass
            with self._cv:
                _due, _kind, _n, action = heapq.heappop(self._heap)
            if until_ns is not None and due > until_ns:
                return
            with self._exec_lock:
                self._now = max(self._now, due)
                kind = action[0]
                if kind == "timer":
                    fired = time.time_ns()
                    self._timer_lateness.append(fired - due)
                    tm = action[1]
                    if self._rt_trace is not None:
                        self._traced("timer", str(self._timers.index(tm))).append((due, fired))
                    tm.callback()
                    tm.advance()
                    self._push_timer(tm)
                elif kind == "data":
                    self._dispatch(action[1], action[2], action[3])
                elif kind == "drain":
                    self._drain()
                elif kind == "control":
                    self._dispatch(action[1], action[2], action[3])
                elif kind == "call":
                    action[1]()

    def _push_timer(self, tm: Timer) -> None:
        with self._cv:
            heapq.heappush(self._heap, (tm.next_ns, 1, next(self._order), ("timer", tm)))
            self._cv.notify_all()

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run fn on the executor thread (real time)."""
        self._push(time.time_ns(), ("call", fn))

    def close(self) -> None:
        for hook in self._shutdown_hooks:
            try:
                hook()
            except Exception:
                self.log.exception("shutdown hook failed")
        self._running = False
