"""The node runtime: what a service sees of the rig.

A service is plain logic plus a thin `setup(node)` that makes the publishers, subscriptions and
timers its interface declares (protocol.interface). The node runs every callback on one executor
thread, in time order; `node.now_ns()` is the time of the action being run: sim time in lockstep,
Unix time on the rig clock (rig.runtime.clock) in real time. Here: the service API (Node, Publisher)
and the checks every input passes before a callback (decode, rig.runtime.validation,
rig.runtime.admission); the executors are rig.runtime.exec_lockstep and rig.runtime.exec_realtime
(a node builds the one its clock needs).
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.interface import ServiceInterface, timer_rate
from protocol.stamps import to_ns, to_time
from protocol.topics import ALIVE, DIAGNOSTICS, EVENTS, GROUND_COMMAND, LINKS, PARAM, topic_for
from rig import services
from rig.runtime import clock, operator_commands, param_answer, wire
from rig.runtime.admission import NO_HEADER, Admission, RxGate
from rig.runtime.declared import check_input, check_output, declared_outputs, raw_inputs
from rig.runtime.exec_lockstep import ACK_KEY, STEP_KEY, LockstepExecutor, StepInterrupted
from rig.runtime.exec_realtime import RealtimeExecutor
from rig.runtime.links import LinkTable
from rig.runtime.timers import SCHEDULE_DONE, AnyTimer, ScheduleTimer, Timer
from rig.runtime.topic_stats import TopicStats, input_stats
from rig.runtime.validation import DuplicateFilter, Validator, limits_from_config

log = logging.getLogger("rig.node")

CONTROL_KEYS = (GROUND_COMMAND,)
MAX_SOURCES = 64  # publisher names counted per topic (TopicStats.by_source); the rest as OTHER_SOURCES
OTHER_SOURCES = "(other)"
TRACE_LEN = 4096  # realtime.trace: entries kept per topic and per timer
MAX_GATES = 1024  # real time: (topic, publisher) pairs whose classification the receiving thread keeps

__all__ = ["ACK_KEY", "CONTROL_KEYS", "SCHEDULE_DONE", "STEP_KEY", "Node", "Publisher", "ScheduleTimer",
           "StepInterrupted", "StopNode", "Timer", "TopicStats"]


class StopNode(Exception):
    """Raised inside the executor to end the node's run loop."""


@dataclass(slots=True)
class Subscription:
    key: str
    cls: type
    callback: Callable[[Any], None]
    reactive: bool
    validate: Callable[[Any], str | None] | None = None


class Publisher:
    def __init__(self, node: Node, key: str) -> None:
        self.node = node
        self.key = key
        self.seq = 0
        self._gid = wire.gid(node.name, key, wire.MANAGED if node.lockstep else 0)
        self.msgtype = topic_for(key).type
        # In-memory bus: a payload encoded here from the topic's own class is marked (wire.Encoded).
        self._marked = m.message_class(self.msgtype) if getattr(node.bus, "in_memory", False) else None

    def publish(self, msg: Any) -> None:
        if msg.__msgtype__ != self.msgtype:
            raise TypeError(f"{self.key} carries {self.msgtype}, not {msg.__msgtype__}")
        payload = codec.encode(msg)
        self.publish_raw(wire.Encoded(payload) if msg.__class__ is self._marked else payload)

    def publish_raw(self, payload: bytes) -> None:
        node = self.node
        self.seq += 1
        now = node.now_ns()
        att = wire.pack(self._gid, self.seq, now)
        ls = node._ls
        if ls is not None and ls.deferred is not None:
            ls.deferred.append((self.key, payload, att))
        else:
            node.bus.put(self.key, payload, att)
        st = node._st(self.key)
        st.published += 1
        if ls is not None:
            ls.outbox.append(m.Published(topic=self.key, seq=self.seq, stamp_ns=now))
        else:
            done = clock.now_ns()
            st.publish_lag_ns.append(done - now)
            if node._rt_trace is not None:
                node._traced("tx", self.key).append((self.seq, now, done))


class Node:
    """A service's node. `interface`: what the service declared (protocol.interface); by default the
    registered declaration of `name` (rig.services), so an undeclared name cannot start. Publishing
    or subscribing to a topic the declaration does not name raises UndeclaredTopic."""

    def __init__(self, name: str, cfg: dict[str, Any], bus: Any, *, lockstep: bool,
                 interface: ServiceInterface | None = None) -> None:
        self.name = name
        self.interface = interface if interface is not None else services.interface(name)
        self.cfg = cfg
        self.bus = bus
        self.lockstep = lockstep
        self.seed = int(cfg["run"]["seed"])
        self.log = logging.getLogger(f"rig.{name}")
        if not lockstep:  # the rig clock of the supervisor's host, where this process runs on it too
            clock.adopt(int(cfg["run"].get("clock_offset_ns") or 0), str(cfg["run"].get("clock_boot_id") or ""))
        self._now = 0 if lockstep else clock.now_ns()
        # Scenario time 0: sim time 0 in lockstep, the supervisor's start in real time.
        self.epoch_ns = 0 if lockstep else int(cfg["run"].get("epoch_ns") or clock.now_ns())
        self._timers: list[AnyTimer] = []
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
        self._stop_request: str | None = None
        self._command_handler: Callable[[str, dict[str, str]], tuple[bool, str] | None] | None = None
        self._param_getter: Callable[[], dict[str, Any]] | None = None
        self._running = False
        self._started = False
        self._shutdown_hooks: list[Callable[[], None]] = []
        self.links = LinkTable(cfg["links"], self.seed, self.epoch_ns)
        # The executor of the node's clock (exactly one of the two).
        self._ls = LockstepExecutor(self, CONTROL_KEYS) if lockstep else None
        self._rt = None if lockstep else RealtimeExecutor(self, CONTROL_KEYS)
        self._seen_commands: set[tuple[str, int]] = set()
        self._events_pub: Publisher | None = None
        self._results_pub: Publisher | None = None
        # Real time: the same (publisher, seq, publication time) twice on a topic is a duplicate.
        vcfg = cfg.get("validation") or {}
        self._dups = DuplicateFilter() if vcfg.get("duplicates", True) else None
        self._stats_rate = float(vcfg.get("stats_rate_hz", 0.0))
        self._limits = limits_from_config(cfg)
        # Real time: called by the executor when its next action is far enough away (rig.runtime.realtime's
        # idle garbage collection); returns True when it did work (the wait is then computed again).
        self.idle_hook: Callable[[float], bool] | None = None
        # The process's real-time settings (rig.runtime.realtime), in the rig/param answer as "process".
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
        """The publication of a declared output (or of one of the runtime's own topics)."""
        pub = self._pubs.get(key)
        if pub is None:
            if not services.is_runtime_topic(key):
                check_output(self.interface, self.cfg, key)
            pub = Publisher(self, key)
            self._pubs[key] = pub
        return pub

    def subscribe(self, key: str, callback: Callable[[Any], None], *,
                  validate: Callable[[Any], str | None] | None = None) -> None:
        """Deliver decoded messages of a declared input to `callback` on the executor thread.

        A reactive input (its declaration) makes lockstep wake the node at the delivery time; a lazy
        one may be batched into the node's next step, in time order, now_ns() = the delivery time.
        Every message passes the topic's standard checks (rig.runtime.validation), then, if declared
        "standard+own", `validate(msg)` (a rejection reason or None); rejections are counted."""
        if self._started:
            raise RuntimeError("subscribe() must be called in setup()")
        decl = check_input(self.interface, self.cfg, key, validate is not None)
        cls = m.message_class(topic_for(key).type)
        check = Validator(key, self.now_ns, self._limits, extra=validate) if decl.validation != "none" else validate
        self._subs.setdefault(key, []).append(Subscription(key, cls, callback, decl.reactive, check))

    def timer(self, name: str, callback: Callable[[], None], *, phase_s: float = 0.0) -> Timer:
        """The declared timer `name`, at its declared rate (a config key or a fixed rate)."""
        return self._timer(timer_rate(self.interface.timer(name), self.cfg), callback, phase_s=phase_s)

    def _timer(self, rate_hz: float, callback: Callable[[], None], *, phase_s: float = 0.0) -> Timer:
        if not rate_hz > 0:
            raise ValueError(f"timer rate must be > 0, got {rate_hz}")
        period = Fraction(10**9) / Fraction(rate_hz).limit_denominator(1_000_000)
        t = Timer(period, callback, self.epoch_ns + round(phase_s * 1e9))
        self._timers.append(t)
        return t

    def schedule(self, name: str, times_ns: list[int], callback: Callable[[], None]) -> ScheduleTimer:
        """The declared timer `name`, firing once at each given node-clock time (ns, sorted, distinct;
        sim time in lockstep, Unix time in real time); times before the node starts are skipped."""
        self.interface.timer(name)
        times = list(times_ns)
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError("schedule times must be strictly increasing")
        t = ScheduleTimer(times, callback)
        self._timers.append(t)
        return t

    def event(self, code: str, text: str = "", level: int = 20, **data: Any) -> None:
        if self._events_pub is None:
            self._events_pub = self.publisher(EVENTS)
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
        """Classify a (topic, publisher name) once (rig.runtime.admission); kept for MAX_GATES pairs."""
        meta = wire.unpack(att, key)
        src = meta.src if meta is not None else NO_HEADER
        gate = RxGate(src, self._admission.own(key, src), echo=src == self.name,
                      provisional=src.startswith(wire.UNRESOLVED))
        if len(self._gates) < MAX_GATES:
            self._gates[(key, name)] = gate
        return gate

    def _name_gate(self, gate: RxGate, key: str, att: bytes | None) -> None:
        """A provisional gate's publisher, once its liveliness token has named it (rig.runtime.wire)."""
        meta = wire.unpack(att, key)
        if meta is None or meta.src.startswith(wire.UNRESOLVED):
            return
        gate.src, gate.own, gate.echo = meta.src, self._admission.own(key, meta.src), meta.src == self.name
        gate.provisional = False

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
        if self._ls is not None:
            self.bus.subscribe(STEP_KEY + self.name, self._ls.on_step)
        self.bus.queryable(f"{PARAM}{self.name}", self._on_param_query)
        if not self.lockstep and self.links.statuses():
            # Real time: each subscriber shapes its own links, so each one reports what it injects.
            self._timer(1.0, self._publish_links)
        if not self.lockstep:
            self._timer(1.0, self.fold_rx)  # the refusals counted on the receiving threads, logged
        # Input counters on rig/diagnostics; in a lockstep run only from the participants (sim time,
        # deterministic), not from wall-clock nodes such as the ground station.
        if self._subs and self._stats_rate > 0 and (self.lockstep or self.cfg["run"]["clock"] != "lockstep"):
            self.publisher(DIAGNOSTICS)
            self._timer(self._stats_rate, self._publish_diagnostics)
        self.bus.liveliness_token(f"{ALIVE}{self.name}")
        self.bus.ros2_node(self.name, [*declared_outputs(self.interface, self.cfg), *self._pubs],
                           [*self._subs, *raw_inputs(self.interface, self.cfg)])
        self._running = True

    def _publish_links(self) -> None:
        rows = [m.LinkStatus(**r) for r in self.links.statuses() if r["subscriber"] in ("*", self.name)]
        if rows:
            self.publisher(LINKS).publish(m.LinkState(header=m.Header(stamp=self.stamp()), owner=self.name,
                                                            links=rows))

    def input_stats(self) -> m.InputStats:
        """The input counters of this node's subscriptions (rig_msgs/InputStats)."""
        self.fold_rx()
        return input_stats(self.name, self.stamp(), {k: self._stats.get(k) for k in sorted(self._subs)})

    def _publish_diagnostics(self) -> None:
        self.publisher(DIAGNOSTICS).publish(self.input_stats())

    def _on_data(self, key: str, payload: bytes, att: bytes | None) -> None:
        """The receiving thread (Zenoh's): handed to the executor, after the count by publisher."""
        if self._rt is not None:
            self._rt.receive(key, payload, att)
            return
        meta = wire.unpack(att, key)
        if meta is not None and meta.src == self.name:
            return
        src = self._count_source(key, meta)
        assert self._ls is not None
        self._ls.receive(key, payload, meta, src)

    def _count_source(self, key: str, meta: wire.Meta | None) -> str:
        """Count an arrival by its publisher (the wire header's name); returns that name."""
        src = meta.src if meta is not None else NO_HEADER
        counts = self._st(key).by_source
        name = src if src in counts or len(counts) < MAX_SOURCES else OTHER_SOURCES
        counts[name] = counts.get(name, 0) + 1  # a peer inventing publisher names cannot grow the table
        return src

    def _on_param_query(self, params: str, payload: bytes | None) -> bytes:
        """The rig/param/<service> queryable (rig.runtime.param_answer)."""
        return param_answer.answer(self, params, payload)

    # ---------------------------------------------------------------- delivery
    def _deliver(self, key: str, payload: bytes, meta: wire.Meta | None = None) -> bool | None:
        """Decode, validate (rig.runtime.validation) and hand to the callbacks; never raises for bad input.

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
                t_cb = clock.now_ns()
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
        """Run an operator command (rig.runtime.operator_commands); False when it does not decode."""
        return operator_commands.run_command(self, key, payload, src)

    # ---------------------------------------------------------------- running (the executors)
    def run_lockstep(self, stop: threading.Event) -> None:
        """Run the clock master's steps until a stop step or `stop` (rig.runtime.exec_lockstep)."""
        self._lockstep_exec().run(stop)

    def step_inline(self, step: m.LockstepStep) -> m.LockstepAck:
        """In-process lockstep: the master calls the node directly."""
        return self._lockstep_exec().step_inline(step)

    def run_realtime(self, stop: threading.Event, until_ns: int | None = None) -> None:
        """Run on the wall clock until `stop`, or the first action due after until_ns (rig.runtime.exec_realtime)."""
        self._realtime_exec().run(stop, until_ns)

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run fn on the executor thread: soon in real time, at the start of the next step in lockstep."""
        if self._ls is not None:
            self._ls.call(fn)
        else:
            self._realtime_exec().call_soon(fn)

    def wake(self) -> None:
        """Real time: have the executor look at its stop event now (after it was set)."""
        if self._rt is not None:
            self._rt.wake()

    def _lockstep_exec(self) -> LockstepExecutor:
        if self._ls is None:
            raise RuntimeError(f"{self.name} runs in real time, not in lockstep")
        return self._ls

    def callback_busy(self) -> tuple[int, int]:
        """Real time: since when (rig clock, ns) the callback that runs now began (0 while none runs), and
        its thread's ident."""
        rt = self._rt
        return (rt.busy_since, rt.busy_thread) if rt is not None else (0, 0)

    def _realtime_exec(self) -> RealtimeExecutor:
        if self._rt is None:
            raise RuntimeError(f"{self.name} runs in lockstep, not in real time")
        return self._rt

    def close(self) -> None:
        for hook in self._shutdown_hooks:
            try:
                hook()
            except Exception:
                self.log.exception("shutdown hook failed")
        self._running = False
