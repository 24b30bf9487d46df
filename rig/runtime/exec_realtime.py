"""The real-time executor: a node's timers on the rig clock (rig.runtime.clock: never steps) and its
inputs through its links.

Timers are drift-free, aligned to multiples of their period. A tick that comes a whole period and
realtime.timer_stall_ms late (the process or the executor stalled: a busy machine, a paused VM) is
not run: the timer rejoins its grid after the inputs that came meanwhile, and never runs the missed
ticks afterwards (as rcl's timers skip missed periods).

A message from the topic's own publisher passes this node's link shaper and is delivered when due: at
once on the receiving thread when the link is unshaped (under the executor lock), else from the
executor's heap. Other publishers' messages are classified and queued on the receiving thread
(rig.runtime.admission) and drained in small batches between the other actions.
"""

from __future__ import annotations

import heapq
import itertools
import threading
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING

from rig.runtime import wire
from rig.runtime.actions import DRAIN, Call, Drain, Incoming, RealtimeAction, TimerTick
from rig.runtime.admission import NO_HEADER, cdr_header_ok
from rig.runtime.clock import now_ns
from rig.runtime.timers import AnyTimer, Timer

if TYPE_CHECKING:
    from rig.runtime.node import Node

SPIN_S = 0.0004  # busy-wait at most this long before an action is due
DRAIN_BATCH = 8  # queued payloads decoded per executor action (rig.runtime.admission), between the others
LATENCY_SAMPLES = 4096  # timer lateness: the most recent ones
# After a stall the timer's next tick is at least this long (or one period) away: the receiving threads
# deliver what came during the stall first. Catch-up ticks ran first, with the node's old inputs: a
# controller stopped for 1 s saw its flow 0.4 s old and went to its failsafe (tests/test_stall.py).
STALL_SETTLE_NS = 20_000_000

# Ranks at one instant: inputs and calls before timers.
RANK_INPUT, RANK_TIMER = 0, 1


class RealtimeExecutor:
    def __init__(self, node: Node, control_keys: tuple[str, ...]) -> None:
        self.node = node
        self._control_keys = control_keys
        self._cv = threading.Condition()
        self._heap: list[tuple[int, int, int, RealtimeAction]] = []
        self._order = itertools.count()
        self.exec_lock = threading.RLock()  # callbacks run one at a time, in any thread
        self.running = False  # run() is on: a due message may be delivered on the receiving thread
        self._timers_started = False  # the first run() put them on the heap
        self.timer_lateness: deque[int] = deque(maxlen=LATENCY_SAMPLES)  # fired - due, ns
        self.timer_skipped = 0  # ticks not run because they came a whole period late (a stall)
        rt = node.cfg.get("realtime") or {}
        self.stall_ns = round(float(rt.get("timer_stall_ms", 50.0)) * 1e6)  # 0: every missed tick runs
        self.stalls = 0  # times a timer rejoined its grid after one
        self._stall_logged = -(2**62)
        # The callback that runs under exec_lock (RunawayWatch): since when (rig clock, ns; 0: none), on
        # which thread (threading.get_ident()).
        self.busy_since = 0
        self.busy_thread = 0

    # ---------------------------------------------------------------- the heap
    def push(self, due: int, action: RealtimeAction) -> None:
        with self._cv:
            heapq.heappush(self._heap, (due, RANK_INPUT, next(self._order), action))
            self._cv.notify_all()

    def _push_timer(self, tm: AnyTimer) -> None:
        with self._cv:
            heapq.heappush(self._heap, (tm.next_ns, RANK_TIMER, next(self._order), TimerTick(tm)))
            self._cv.notify_all()

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run fn on the executor thread."""
        self.push(now_ns(), Call(fn))

    def wake(self) -> None:
        """End the executor's current wait (a stop event set since is seen now, not at its next poll)."""
        with self._cv:
            self._cv.notify_all()

    # ---------------------------------------------------------------- the receiving threads
    def receive(self, key: str, payload: bytes, att: bytes | None) -> None:
        """The receiving thread (Zenoh's): classify, count, and deliver or queue (rig.runtime.admission)."""
        node = self.node
        name = wire.publisher_id(att)
        gate = node._gates.get((key, name)) or node._gate(key, name, att)
        if gate.provisional and name is not None and wire.known(name[4:12]):
            node._name_gate(gate, key, att)
        if gate.echo:
            return
        if not gate.own:
            # Another publisher: counted in its gate; refused unread when it cannot be CDR or its
            # queue is full, else queued for the executor (rig.runtime.admission).
            gate.arrivals += 1
            if not cdr_header_ok(payload):
                gate.decode += 1
                return
            adm = node._admission
            if adm.saturated(key, gate.src):
                gate.flood += 1
                return
            dropped, schedule = adm.offer(key, gate.src, payload, wire.unpack(att, key))
            gate.flood += dropped
            if schedule:
                self.push(now_ns(), DRAIN)
            return
        meta = wire.unpack(att, key)
        if meta is not None and meta.src == node.name:
            return
        src = node._count_source(key, meta)
        # The topic's own publisher, from here on (the others went through their gate above).
        if not cdr_header_ok(payload):  # random bytes, empty payloads: refused without decoding
            node._refuse(key, "decode", "not a CDR_LE payload", src)
            return
        now = now_ns()
        if meta is None or (key in self._control_keys and key not in node._subs):
            self.push(now, Incoming(key, payload, meta))
            return
        decision = node.links.shaper(key, node.name).offer(meta.seq, meta.pub_ns)
        if decision.due is None:
            return
        if decision.due <= now and self.running and getattr(node.bus, "direct_delivery", False):
            # Due already (an unshaped link): run the callback here, under the executor lock, rather
            # than waking the executor thread (one thread hop less on every message).
            with self.exec_lock:
                self.busy_since, self.busy_thread = now, threading.get_ident()
                node._now = max(node._now, now)
                try:
                    self._dispatch(key, payload, meta)
                finally:
                    self.busy_since = 0
            return
        self.push(max(decision.due, now), Incoming(key, payload, meta))

    # ---------------------------------------------------------------- the executor thread
    def run(self, stop: threading.Event, until_ns: int | None = None) -> None:
        """Run the timers and the queued actions until `stop`, or until the first action is due after
        until_ns: that one stays queued, and a later run goes on from it (the timers keep their phase)."""
        if not self._timers_started:
            now = now_ns()
            for tm in self.node._timers:
                tm.start_at(now)
                self._push_timer(tm)
            self._timers_started = True
        self.running = True
        try:
            self._loop(stop, until_ns)
        finally:
            self.running = False

    def _loop(self, stop: threading.Event, until_ns: int | None) -> None:
        node = self.node
        while not stop.is_set():
            with self._cv:
                while True:
                    if stop.is_set():
                        return
                    wait = 0.2
                    if self._heap:
                        wait = (self._heap[0][0] - now_ns()) / 1e9
                        if wait <= 0:
                            break
                    if wait > SPIN_S:
                        hook = node.idle_hook
                        if hook is not None and hook(wait):
                            continue  # it took some of the wait: look again
                        self._cv.wait(min(wait - SPIN_S / 2, 0.2))
                    else:
                        break
                if not self._heap:
                    continue
                due = self._heap[0][0]
                if until_ns is not None and due > until_ns:
                    return  # left queued for the next run
            # Spin the last stretch (at most SPIN_S: the rig clock never steps): condition waits
            # overshoot by ~0.1 ms.
            while now_ns() < due:
                pass
            with self._cv:
                _due, _rank, _n, action = heapq.heappop(self._heap)
            with self.exec_lock:
                self.busy_since, self.busy_thread = now_ns(), threading.get_ident()
                node._now = max(node._now, due)
                try:
                    match action:
                        case TimerTick(tm):
                            fired = now_ns()
                            late = fired - due
                            self.timer_lateness.append(late)
                            if (self.stall_ns and late >= self.stall_ns and isinstance(tm, Timer)
                                    and late * tm.period.denominator >= tm.period.numerator):
                                self._rejoin(tm, fired)
                                continue
                            if node._rt_trace is not None:
                                node._traced("timer", str(node._timers.index(tm))).append((due, fired))
                            tm.callback()
                            tm.advance()
                            self._push_timer(tm)
                        case Incoming(key, payload, meta):
                            self._dispatch(key, payload, meta)
                        case Drain():
                            self._drain()
                        case Call(fn):
                            fn()
                finally:
                    self.busy_since = 0

    def _rejoin(self, tm: Timer, now: int) -> None:
        """A tick a whole period late, not run: the timer goes on at its first grid tick STALL_SETTLE_NS
        (at most one period) after now; the ticks it missed are counted."""
        k = tm.k
        tm.start_at(now + min(int(tm.period), STALL_SETTLE_NS))
        skipped = tm.k - k
        self.timer_skipped += skipped
        self.stalls += 1
        if now - self._stall_logged > 1_000_000_000:  # (a machine that stalls often: once a second)
            self._stall_logged = now
            self.node.log.warning("timer %d (%.4g Hz): %d ticks not run after a stall of %.3f s, on its grid "
                                  "again (%d ticks in %d stalls so far)", self.node._timers.index(tm),
                                  1e9 / float(tm.period), skipped, (now - tm.due(k)) / 1e9,
                                  self.timer_skipped, self.stalls)
        self._push_timer(tm)

    def _dispatch(self, key: str, payload: bytes, meta: wire.Meta | None) -> None:
        """Deliver and/or run a command; a publisher that is not the topic's declared one is judged
        by the outcome (rig.runtime.admission)."""
        node = self.node
        ok = None
        if key in node._subs:
            ok = node._deliver(key, payload, meta)
        if key in self._control_keys:
            decoded = node._control(key, payload, meta.src if meta is not None else NO_HEADER)
            ok = decoded if ok is None else ok
        src = meta.src if meta is not None else NO_HEADER
        if ok is not None and not node._admission.own(key, src):
            node._admission.verdict(key, src, ok)

    def _drain(self) -> None:
        """Decode and validate a few queued untrusted payloads, within their budgets."""
        batch, delay = self.node._admission.take(DRAIN_BATCH)
        for key, _src, payload, meta in batch:
            self._dispatch(key, payload, meta)
        if delay is not None:
            self.push(now_ns() + round(delay * 1e9), DRAIN)
