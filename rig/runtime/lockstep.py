"""The lockstep clock master: advances sim time event by event, in windows, with few messages.

Every service acts in the causal order of `lockstep.order` (producers first within a sim
instant). A message published at t reaches a subscriber at t + L (the link's injected latency);
a subscriber acting at (t, its position in the order) must have seen every message delivered
before that, lexicographically. The master knows what each service subscribes to and publishes,
its next timer, and every message published so far (each acknowledgement lists them), so it can
bound the earliest future publication of every service (`next_out`) and grant each service, in
one step, every event up to the latest time that no future message can precede (a conservative
time window, as in parallel discrete-event simulation). The service runs those events in time
order, with now_ns() = each event's time, publishes, and acknowledges. The master then shapes
every (message, subscriber) pair with the same LinkShaper as real time uses and schedules the
delivery at its exact sim time. Lazy subscriptions are delivered with the subscriber's next
grant; reactive ones bound the consumer's window and the producer's.

A service that only reads its inputs when its own timers fire (most of them) therefore runs a
whole controller period per step: a few round trips per period instead of one per event.
Nothing depends on wall time or arrival order, so a config and seed give the same message
stream, byte for byte.
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_time
from protocol.topics import CLOCK, COMMAND_RESULT, EVENTS, GROUND_COMMAND, LINKS
from rig.runtime.links import LinkTable, parse_link_command
from rig.runtime.node import ACK_KEY, STEP_KEY

log = logging.getLogger("rig.lockstep")

NEVER = 2**62


class LockstepError(RuntimeError):
    pass


@dataclass
class Participant:
    name: str
    index: int
    next_timer: int = NEVER
    done: int = -1  # every event at or before this time has been processed
    reactive: set[str] = field(default_factory=set)
    subscriptions: set[str] = field(default_factory=set)
    publications: set[str] = field(default_factory=set)
    pending: list[tuple[int, int, str, str, int]] = field(default_factory=list)  # heap
    cancelled: set[tuple[str, str, int]] = field(default_factory=set)

    def next_reactive(self) -> int:
        if not self.reactive:
            return NEVER
        best = NEVER
        for due, _order, topic, src, seq in self.pending:
            if due < best and topic in self.reactive and (topic, src, seq) not in self.cancelled:
                best = due
        return best

    def next_event(self) -> int:
        """The earliest thing this service must do itself (lazy deliveries ride along)."""
        return min(self.next_timer, self.next_reactive())

    def take(self, grant: int) -> list[m.Delivery]:
        out = []
        while self.pending and self.pending[0][0] <= grant:
            due, _order, topic, src, seq = heapq.heappop(self.pending)
            if (topic, src, seq) in self.cancelled:
                self.cancelled.discard((topic, src, seq))
                continue
            out.append(m.Delivery(target=self.name, topic=topic, src=src, seq=seq, due_ns=due))
        return out


class ZenohStepper:
    """Sends steps over the bus and waits for acknowledgements."""

    def __init__(self, bus: Any, timeout: float,
                 dead: Callable[[frozenset[str]], str | None] | None = None) -> None:
        self.bus = bus
        self.timeout = timeout
        # Which participant's process has ended, if any, other than those given: a step waits on the
        # others' data too (the oracle estimator on the plant's odometry), so any death ends the wait,
        # not only the stepped one's. A participant that acknowledged its stop step (the end of the run)
        # may exit while the next one gets its own: that is no death.
        self.dead = dead
        self.released: set[str] = set()
        self._acks: dict[str, Any] = {}
        self._ack_ns: dict[str, int] = {}
        self._cv = threading.Condition()
        # lockstep.trace: [service, step, put began, put ended, ack received, master resumed] (ns)
        self.trace: list[list[Any]] | None = None
        bus.subscribe(ACK_KEY + "*", self._on_ack)

    def _on_ack(self, key: str, payload: bytes, att: bytes | None) -> None:
        t = time.perf_counter_ns()
        ack = codec.decode(m.LockstepAck, payload)
        with self._cv:
            self._acks[ack.service] = ack
            self._ack_ns[ack.service] = t
            self._cv.notify_all()

    def step(self, name: str, step: Any, retry_s: float | None = None) -> Any:
        payload = codec.encode(step)
        with self._cv:
            self._acks.pop(name, None)
        t0 = time.perf_counter_ns()
        self.bus.put(STEP_KEY + name, payload)
        t1 = time.perf_counter_ns()
        ack = self._wait(name, step, payload, retry_s)
        if self.trace is not None:
            self.trace.append([name, step.step, t0, t1, self._ack_ns.get(name, 0), time.perf_counter_ns()])
        return ack

    def _wait(self, name: str, step: Any, payload: bytes, retry_s: float | None) -> Any:
        deadline = time.monotonic() + self.timeout
        last_send = time.monotonic()
        with self._cv:
            while True:
                ack = self._acks.get(name)
                if ack is not None and ack.step == step.step:
                    del self._acks[name]
                    if step.stop:
                        self.released.add(name)
                    return ack
                now = time.monotonic()
                if now > deadline:
                    raise LockstepError(f"{name} did not acknowledge step {step.step} "
                                        f"(t = {step.time_ns / 1e9:.6f} s) within {self.timeout} s")
                gone = self.dead(frozenset(self.released)) if self.dead is not None else None
                if gone is not None:
                    waiting = "" if gone == name else f", while {name} was stepped"
                    raise LockstepError(f"{gone} died during step {step.step} "
                                        f"(t = {step.time_ns / 1e9:.6f} s){waiting}")
                if retry_s is not None and now - last_send > retry_s:
                    self._cv.release()
                    try:
                        self.bus.put(STEP_KEY + name, payload)
                    finally:
                        self._cv.acquire()
                    last_send = now
                self._cv.wait(0.05 if retry_s is None else min(0.05, retry_s))


class InlineStepper:
    """In-process mode: call the nodes directly."""

    def __init__(self, nodes: dict[str, Any]) -> None:
        self.nodes = nodes
        self.trace: list[list[Any]] | None = None

    def step(self, name: str, step: Any, retry_s: float | None = None) -> Any:
        t0 = time.perf_counter_ns()
        ack = self.nodes[name].step_inline(step)
        if self.trace is not None:
            t1 = time.perf_counter_ns()
            self.trace.append([name, step.step, t0, t0, t1, t1])
        return ack


@dataclass
class RunResult:
    end_ns: int
    steps: int
    stop_reason: str
    watermarks: dict[tuple[str, str], int]
    wall_s: float


class Master:
    def __init__(self, cfg: dict[str, Any], order: list[str], stepper: Any, bus: Any) -> None:
        self.cfg = cfg
        self.order = order
        self.stepper = stepper
        self.bus = bus
        self.links = LinkTable(cfg["links"], int(cfg["run"]["seed"]))
        self.parts = {name: Participant(name, i) for i, name in enumerate(order)}
        self.window = round(float(cfg["lockstep"]["window"]) * 1e9)
        self.inputs: dict[str, list[tuple[str, str]]] = {}  # service -> [(topic, producer)]
        self.late = 0
        self.subscribers: dict[str, list[str]] = {}
        # (topic, publisher) -> its subscribers and their links (_fanout)
        self._fanouts: dict[tuple[str, str], list[tuple[Participant, Any]]] = {}
        self.watermarks: dict[tuple[str, str], int] = {}
        self.step_no = 0
        self._order = 0
        self._commands: list[Any] = []
        self._cmd_lock = threading.Lock()
        self._seen: set[tuple[str, int]] = set()
        self._clock_seq = 0
        self._links_seq = 0
        clock_hz = float(cfg["lockstep"]["clock_hz"])
        self._clock_period = int(1e9 / clock_hz) if clock_hz > 0 else 0
        self._next_clock = 0
        self._next_links = 0
        self._result_seq = 0
        bus.subscribe(GROUND_COMMAND, self._on_command)

    # ------------------------------------------------------------- commands (link changes)
    def _on_command(self, key: str, payload: bytes, att: bytes | None) -> None:
        try:
            cmd = codec.decode(m.GroundCommand, payload)
        except codec.DecodeError:
            return
        if cmd.command == "link":
            with self._cmd_lock:
                if (cmd.source, cmd.id) in self._seen:  # senders repeat a command (rig cmd link)
                    return
                self._seen.add((cmd.source, cmd.id))
                self._commands.append(cmd)

    def _apply_commands(self, t: int) -> None:
        with self._cmd_lock:
            cmds, self._commands = self._commands, []
        for cmd in cmds:
            ok, text = self._link_command(cmd)
            self._publish_result(cmd, ok, text, t)
            self._publish_links(t)

    def _link_command(self, cmd: Any) -> tuple[bool, str]:
        try:
            lc = parse_link_command(cmd.args)
            new = self.links.set(lc.topic, lc.subscriber, **lc.changes)
        except ValueError as exc:
            return False, f"link refused: {exc}"
        return True, f"link {lc.topic} ({lc.subscriber}): {new}"

    def _publish_result(self, cmd: Any, ok: bool, text: str, t: int) -> None:
        self._result_seq += 1
        res = m.CommandResult(header=m.Header(stamp=to_time(t)), id=cmd.id, source="supervisor",
                              accepted=ok, message=text)
        self._put(COMMAND_RESULT, codec.encode(res), self._result_seq, t)
        ev = m.Event(header=m.Header(stamp=to_time(t)), source="supervisor", level=20 if ok else 30,
                     code="link.changed" if ok else "command.refused", text=text)
        self._result_seq += 1
        self._put(EVENTS, codec.encode(ev), self._result_seq, t)

    def _put(self, key: str, payload: bytes, seq: int, t: int) -> None:
        from rig.runtime import wire

        self.bus.put(key, payload, wire.attach("supervisor", key, seq, t))

    def _publish_links(self, t: int) -> None:
        rows = [m.LinkStatus(**r) for r in self.links.statuses()]
        msg = m.LinkState(header=m.Header(stamp=to_time(t)), owner="lockstep-master", links=rows)
        self._links_seq += 1
        self._put(LINKS, codec.encode(msg), self._links_seq, t)

    def _publish_clock(self, t: int) -> None:
        if not self._clock_period:
            return
        while self._next_clock <= t:
            self._clock_seq += 1
            clk = m.Clock(clock=to_time(self._next_clock))
            self._put(CLOCK, codec.encode(clk), self._clock_seq, self._next_clock)
            self._next_clock += self._clock_period

    # ------------------------------------------------------------- main loop
    def register(self, retry_s: float = 0.5) -> None:
        for name in self.order:
            ack = self.stepper.step(name, m.LockstepStep(step=0, time_ns=0, services=[name]),
                                    retry_s=retry_s)
            part = self.parts[name]
            part.next_timer = ack.next_timer_ns if ack.next_timer_ns >= 0 else NEVER
            part.publications = set(ack.publications)
            for sub in ack.subscriptions:
                reactive = sub.endswith("!")
                key = sub.rstrip("!")
                if reactive:
                    part.reactive.add(key)
                part.subscriptions.add(key)
                self.subscribers.setdefault(key, []).append(name)
        for name, part in self.parts.items():
            self.inputs[name] = sorted((topic, p.name) for topic in part.subscriptions
                                       for p in self.parts.values() if p.name != name and topic in p.publications)

    def run(self, duration_s: float, stop: threading.Event | None = None) -> RunResult:
        wall0 = time.monotonic()
        end = round(duration_s * 1e9)
        self.register()
        self._publish_links(0)
        self._next_links = 10**9
        stop_reason = "duration"
        gvt = 0
        while True:
            if stop is not None and stop.is_set():
                stop_reason = "interrupted"
                break
            gvt = min(p.next_event() for p in self.parts.values())
            if gvt > end or gvt >= NEVER:
                gvt = end
                break
            self._apply_commands(gvt)
            self._publish_clock(gvt)
            while gvt >= self._next_links:  # stamped on the second, whatever the steps were
                self._publish_links(self._next_links)
                self._next_links += 10**9
            ran, requested = self._round(gvt, end)
            if requested:
                stop_reason = requested
                break
            if not ran:
                raise LockstepError(f"lockstep stalled at t = {gvt / 1e9:.6f} s: " + self._explain(gvt, end))
        self._finish(gvt)
        return RunResult(gvt, self.step_no, stop_reason, dict(self.watermarks), time.monotonic() - wall0)

    def _lmin(self, topic: str, subscriber: str) -> int:
        s = self.links.settings_for(topic, subscriber)
        if s.windowed:
            return 0  # outside its window the link adds no delay
        return max(0, round((s.latency_ms - s.jitter_ms) * 1e6))

    def _next_out(self, name: str, seen: frozenset[str] = frozenset()) -> int:
        """Lower bound of the time of the next message `name` may publish."""
        part = self.parts[name]
        best = part.next_event()
        for topic, producer in self.inputs[name]:
            if topic in part.reactive and producer not in seen:
                best = min(best, self._next_out(producer, seen | {name}) + self._lmin(topic, name))
        return max(best, part.done + 1)

    def _bound(self, name: str, gvt: int, end: int) -> int:
        """Latest time up to which `name` may process events: no future message can precede it."""
        part = self.parts[name]
        bound = min(end, gvt + self.window)
        for topic, producer in self.inputs[name]:
            arrival = self._next_out(producer) + self._lmin(topic, name)
            # At equal times a producer later in the causal order comes after this service.
            bound = min(bound, arrival if self.parts[producer].index > part.index else arrival - 1)
        return bound

    def _round(self, gvt: int, end: int) -> tuple[bool, str]:
        """One pass over the services in causal order, each granted as far as it safely can go."""
        ran = False
        requested = ""
        for name in self.order:
            part = self.parts[name]
            grant = self._bound(name, gvt, end)
            if part.next_event() > grant:
                continue
            if not self.inputs[name] and part.next_event() > gvt + self.window // 2:
                # A source (no inputs from the others) runs a window ahead and is stepped again only
                # once the others have used half of its lead: a step every few rounds, not every one.
                continue
            ran = True
            self.step_no += 1
            deliveries = part.take(grant)
            ack = self.stepper.step(name, m.LockstepStep(step=self.step_no, time_ns=grant, services=[name],
                                                         deliveries=deliveries))
            part.done = grant
            part.next_timer = ack.next_timer_ns if ack.next_timer_ns >= 0 else NEVER
            if part.next_timer <= grant:
                raise LockstepError(f"{name} reported a timer at {part.next_timer} within its grant {grant}")
            self._route(name, ack.published)
            if ack.request_stop and not requested:
                requested = ack.stop_reason or f"{name} requested stop"
                break
        return ran, requested

    def _explain(self, gvt: int, end: int) -> str:
        rows = []
        for name, part in self.parts.items():
            rows.append(f"{name}: next event {part.next_event()}, done {part.done}, "
                        f"bound {self._bound(name, gvt, end)}")
        return "; ".join(rows)

    def _fanout(self, topic: str, src: str) -> list[tuple[Participant, Any]]:
        """The subscribers of `topic` other than its publisher `src`, with their links' shapers."""
        subs = [sub for sub in self.subscribers.get(topic, ()) if sub != src]
        if subs and topic not in self.parts[src].publications:
            raise LockstepError(f"{src} published {topic} without declaring its publisher in setup(); "
                                f"the clock master cannot schedule {', '.join(subs)} safely")
        out = [(self.parts[sub], self.links.shaper(topic, sub)) for sub in subs]
        self._fanouts[(topic, src)] = out
        return out

    def _route(self, src: str, published: list[Any]) -> None:
        fanouts = self._fanouts
        watermarks = self.watermarks
        for p in published:
            topic, seq = p.topic, p.seq
            watermarks[(topic, src)] = seq
            targets = fanouts.get((topic, src))
            if targets is None:
                targets = self._fanout(topic, src)
            for part, shaper in targets:
                decision = shaper.offer(seq, p.stamp_ns)
                if decision.cancels is not None:
                    part.cancelled.add((topic, src, decision.cancels))
                if decision.due is not None and decision.due <= part.done:
                    # Only after a run-time link change that shortened the delay: deliver at once.
                    self.late += 1
                    decision.due = part.done + 1
                if decision.due is not None:
                    # Same due time: delivered in publication order (a camera's info before its image).
                    self._order += 1
                    heapq.heappush(part.pending, (decision.due, self._order, topic, src, seq))

    def _finish(self, t: int) -> None:
        self._publish_clock(t)
        self._publish_links(t)
        for name in self.order:
            self.step_no += 1
            try:
                self.stepper.step(name, m.LockstepStep(step=self.step_no, time_ns=t, services=[name],
                                                       stop=True))
            except LockstepError as exc:
                log.warning("%s", exc)
