"""The lockstep executor: a node's side of the clock master's steps (rig.runtime.lockstep).

The master sends a step with the deliveries the node must make and the sim time it may advance
to; the node delivers them, fires its due timers, publishes, and acknowledges with what it
published and its next timer. Published messages are buffered by the receiving node until the
master tells it to deliver them; unmanaged (external) ones wait for the next step.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from protocol import codec
from protocol import messages as m
from protocol.topics import LOCKSTEP_ACK, LOCKSTEP_STEP
from rig.runtime import wire
from rig.runtime.actions import Call, Delivery, Incoming, LockstepAction, TimerTick

if TYPE_CHECKING:
    from rig.runtime.node import Node

STEP_KEY = LOCKSTEP_STEP[:-1]
ACK_KEY = LOCKSTEP_ACK[:-1]
TRACE_FIELDS = ["step", "received_ns", "began_ns", "ended_ns", "acknowledged_ns"]
STOP_POLL_S = 0.2  # how often a wait for an announced message checks the stop event
MAX_EXTERNAL = 1024  # unmanaged messages held for the next step; beyond, refused as flood

# Ranks at one instant: operator input and calls, then deliveries, then timers.
RANK_INPUT, RANK_DELIVERY, RANK_TIMER = 0, 1, 2


class StepInterrupted(Exception):
    """The node was stopped while a step waited for a message the master announced."""


class LockstepExecutor:
    def __init__(self, node: Node, control_keys: tuple[str, ...]) -> None:
        self.node = node
        self._control_keys = control_keys
        self._cv = threading.Condition()
        self._waiting = 0  # threads waiting on _cv: a message or a step notifies only when there is one
        # inbox: buffered messages by (topic, publisher name hash, seq), plus unmanaged (external) ones
        self._buffer: dict[tuple[str, bytes, int], tuple[bytes, wire.Meta]] = {}
        self._external: list[tuple[str, bytes, wire.Meta | None]] = []
        self._steps: list[tuple[m.LockstepStep, list[int] | None]] = []  # with its trace row
        # lockstep.trace: per step [step, received, began, ended, acknowledged] (perf_counter ns)
        self._trace: list[list[int]] | None = [] if node.cfg["lockstep"].get("trace") else None
        self._calls: list[Callable[[], None]] = []
        self._stop: threading.Event | None = None  # run()'s: ends a wait for a message
        self.outbox: list[m.Published] = []
        # A step's publications are put together at its end, after the acknowledgement. Subscribers
        # act on them only when the master delivers them, so their wall-clock order does not matter,
        # and Zenoh sends a burst for a fraction of what it charges for a put on an idle link (about
        # 2 against 35 us each here, bench/put_burst.py).
        self.deferred: list[tuple[str, bytes, bytes]] | None = None

    # ---------------------------------------------------------------- receiving threads
    def receive(self, key: str, payload: bytes, meta: wire.Meta | None, src: str) -> None:
        """Buffer a managed message for its delivery; hold an unmanaged one for the next step."""
        full = False
        with self._cv:
            if meta is not None and meta.managed:
                self._buffer[(key, meta.origin, meta.seq)] = (payload, meta)
            elif len(self._external) < MAX_EXTERNAL:
                self._external.append((key, payload, meta))
            else:
                full = True
            if self._waiting:
                self._cv.notify_all()
        if full:
            self.node._refuse(key, "flood", f"more than {MAX_EXTERNAL} unmanaged messages in one step", src)

    def on_step(self, key: str, payload: bytes, att: bytes | None) -> None:
        try:
            step = codec.decode(m.LockstepStep, payload)
        except codec.DecodeError as exc:
            self.node.log.error("bad lockstep step: %s", exc)
            return
        row = [step.step, time.perf_counter_ns(), 0, 0, 0] if self._trace is not None else None
        with self._cv:
            if self._trace is not None and row is not None:
                self._trace.append(row)
            self._steps.append((step, row))
            if self._waiting:
                self._cv.notify_all()

    def call(self, fn: Callable[[], None]) -> None:
        """Run fn on the executor thread at the start of the next step (at the node's current time)."""
        with self._cv:
            self._calls.append(fn)

    # ---------------------------------------------------------------- the step
    def handle_step(self, step: m.LockstepStep) -> m.LockstepAck:
        node = self.node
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
            for tm in node._timers:
                tm.start_at(0)
        actions: list[tuple[int, int, int, LockstepAction]] = []
        if not first:
            # Operator input from outside the lockstep arrives at the node's current time.
            for i, (key, payload, meta) in enumerate(externals):
                actions.append((node._now, RANK_INPUT, i, Incoming(key, payload, meta)))
            for i, fn in enumerate(calls):
                actions.append((node._now, RANK_INPUT, len(externals) + i, Call(fn)))
            for i, d in enumerate(step.deliveries):
                if d.target == node.name:
                    actions.append((d.due_ns, RANK_DELIVERY, i, Delivery(d)))
            for i, tm in enumerate(node._timers):
                while tm.next_ns <= t:
                    actions.append((tm.next_ns, RANK_TIMER, i, TimerTick(tm)))
                    tm.advance()
            actions.sort(key=lambda a: (a[0], a[1], a[2]))
        self.outbox = []
        self.deferred = []
        try:
            self._run_actions(actions)
        except BaseException:
            self.put_deferred()
            raise
        next_timer = min((tm.next_ns for tm in node._timers), default=-1)
        subs: list[str] = []
        pubs: list[str] = []
        if first:
            subs = [k + ("!" if any(s.reactive for s in v) else "") for k, v in sorted(node._subs.items())]
            subs += [k for k in self._control_keys if k not in node._subs]
            pubs = sorted(node._pubs)
        ack = m.LockstepAck(step=step.step, service=node.name, next_timer_ns=next_timer,
                            published=self.outbox, subscriptions=subs, publications=pubs,
                            request_stop=node._stop_request is not None,
                            stop_reason=node._stop_request or "")
        self.outbox = []
        return ack

    def _run_actions(self, actions: list[tuple[int, int, int, LockstepAction]]) -> None:
        node = self.node
        control = self._control_keys
        subs = node._subs
        for when, _rank, _i, action in actions:
            if when > node._now:
                node._now = when
            # Dispatch by class: a match statement costs more per action.
            if type(action) is Delivery:
                d = action.delivery
                topic = d.topic
                payload = self._wait_buffered(topic, d.src, d.seq)
                if topic in control and topic not in subs:
                    node._control(topic, payload)
                else:
                    node._deliver(topic, payload)
                    if topic in control:
                        node._control(topic, payload)
            elif type(action) is TimerTick:
                action.timer.callback()
            elif type(action) is Call:
                action.fn()
            elif type(action) is Incoming:
                key, payload, meta = action
                if key in control:
                    node._control(key, payload)
                if key in subs:
                    node._deliver(key, payload, meta)

    def _wait_buffered(self, topic: str, src: str, seq: int, timeout: float = 30.0) -> bytes:
        key = (topic, wire.name_hash(src), seq)  # the master names the publisher; the GID holds its hash
        with self._cv:
            hit = self._buffer.pop(key, None)  # (in process, always there already)
            if hit is not None:
                return hit[0]
            name = self.node.name
            deadline = time.monotonic() + timeout
            self._waiting += 1
            try:
                while key not in self._buffer:
                    stop = self._stop
                    if stop is not None and stop.is_set():  # SIGTERM, or the supervisor is gone
                        raise StepInterrupted(f"{name}: stopped while waiting for {topic} #{seq} from {src}")
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise RuntimeError(f"{name}: message {topic} #{seq} from {src} never arrived")
                    self._cv.wait(min(left, STOP_POLL_S))
            finally:
                self._waiting -= 1
            payload, _meta = self._buffer.pop(key)
        return payload

    def put_deferred(self) -> None:
        deferred, self.deferred = self.deferred, None
        for key, payload, att in deferred or ():
            self.node.bus.put(key, payload, att)

    # ---------------------------------------------------------------- the loops
    def step_inline(self, step: m.LockstepStep) -> m.LockstepAck:
        """In-process lockstep: the master calls the node directly."""
        row = [step.step, 0, time.perf_counter_ns(), 0, 0] if self._trace is not None else None
        try:
            return self.handle_step(step)
        finally:
            self.put_deferred()
            if self._trace is not None and row is not None:
                row[3] = row[4] = time.perf_counter_ns()
                self._trace.append(row)
                if step.stop:
                    self._write_trace()

    def run(self, stop: threading.Event) -> None:
        """Run the steps the master sends (on STEP_KEY + name) until a stop step or `stop`."""
        node = self.node
        self._stop = stop
        while not stop.is_set():
            with self._cv:
                self._waiting += 1
                try:
                    while not self._steps and not stop.is_set():
                        self._cv.wait(0.2)
                finally:
                    self._waiting -= 1
                if stop.is_set():
                    return
                step, row = self._steps.pop(0)
            if row is not None:
                row[2] = time.perf_counter_ns()
            try:
                try:
                    ack = self.handle_step(step)
                except StepInterrupted as exc:
                    node.log.info("%s (step %d): no acknowledgement", exc, step.step)
                    return
                if row is not None:
                    row[3] = time.perf_counter_ns()
                if step.stop:
                    self._write_trace()  # before the acknowledgement, after which the master reads it
                # The acknowledgement first: the master can send the next step while the data is on
                # its way (a subscriber waits for the messages it is told to deliver).
                node.bus.put(ACK_KEY + node.name, codec.encode(ack))
                if row is not None:
                    row[4] = time.perf_counter_ns()
            finally:
                self.put_deferred()
            if step.stop:
                return

    def _write_trace(self) -> None:
        """lockstep.trace: this node's step times (rig.runtime.lockstep_profile reads them)."""
        node = self.node
        if self._trace is None or not node.cfg["run"].get("out"):
            return
        path = Path(node.cfg["run"]["out"]) / "logs" / f"{node.name}.steps.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"service": node.name, "fields": TRACE_FIELDS, "rows": self._trace}))
