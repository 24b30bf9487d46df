"""The lockstep clock master: advances sim time event by event.

At each instant t (the earliest timer or reactive delivery due anywhere, never a fixed tick) the
master steps the services that have something due, one after the other in the causal order of
`lockstep.order` (producers first), so that a service acting at t has seen every input stamped
at or before t minus the latency injected on it. Each acknowledgement lists what the service
published; the master shapes every (message, subscriber) pair with the same LinkShaper as real
time uses and schedules the delivery at its exact sim time. Lazy subscriptions are delivered in
the subscriber's next step (with now_ns() = the delivery time), reactive ones wake it at once.

Nothing here depends on wall time or arrival order, so a config and seed give the same message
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
from rig.links import LinkTable, parse_link_args
from rig.node import ACK_KEY, STEP_KEY

log = logging.getLogger("rig.lockstep")

NEVER = 2**62


class LockstepError(RuntimeError):
    pass


@dataclass
class Participant:
    name: str
    next_timer: int = NEVER
    reactive: set[str] = field(default_factory=set)
    pending: list[tuple[int, int, str, str, int]] = field(default_factory=list)  # heap
    cancelled: set[tuple[str, str, int]] = field(default_factory=set)

    def next_reactive(self) -> int:
        best = NEVER
        for due, _pub, topic, src, seq in self.pending:
            if due < best and topic in self.reactive and (topic, src, seq) not in self.cancelled:
                best = due
        return best

    def due(self) -> int:
        return min(self.next_timer, self.next_reactive())

    def take(self, t: int) -> list[m.Delivery]:
        out = []
        while self.pending and self.pending[0][0] <= t:
            due, _pub, topic, src, seq = heapq.heappop(self.pending)
            if (topic, src, seq) in self.cancelled:
                self.cancelled.discard((topic, src, seq))
                continue
            out.append(m.Delivery(target=self.name, topic=topic, src=src, seq=seq, due_ns=due))
        return out


class ZenohStepper:
    """Sends steps over the bus and waits for acknowledgements."""

    def __init__(self, bus: Any, timeout: float, alive: Callable[[str], bool] | None = None) -> None:
        self.bus = bus
        self.timeout = timeout
        self.alive = alive
        self._acks: dict[str, Any] = {}
        self._cv = threading.Condition()
        bus.subscribe(ACK_KEY + "*", self._on_ack)

    def _on_ack(self, key: str, payload: bytes, att: bytes | None) -> None:
        ack = codec.decode(m.LockstepAck, payload)
        with self._cv:
            self._acks[ack.service] = ack
            self._cv.notify_all()

    def step(self, name: str, step: Any, retry_s: float | None = None) -> Any:
        payload = codec.encode(step)
        with self._cv:
            self._acks.pop(name, None)
        self.bus.put(STEP_KEY + name, payload)
        deadline = time.monotonic() + self.timeout
        last_send = time.monotonic()
        with self._cv:
            while True:
                ack = self._acks.get(name)
                if ack is not None and ack.step == step.step:
                    del self._acks[name]
                    return ack
                now = time.monotonic()
                if now > deadline:
                    raise LockstepError(f"{name} did not acknowledge step {step.step} "
                                        f"(t = {step.time_ns / 1e9:.6f} s) within {self.timeout} s")
                if self.alive is not None and not self.alive(name):
                    raise LockstepError(f"{name} died during step {step.step} "
                                        f"(t = {step.time_ns / 1e9:.6f} s)")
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

    def step(self, name: str, step: Any, retry_s: float | None = None) -> Any:
        return self.nodes[name].step_inline(step)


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
        self.parts = {name: Participant(name) for name in order}
        self.subscribers: dict[str, list[str]] = {}
        self.watermarks: dict[tuple[str, str], int] = {}
        self.step_no = 0
        self._order = 0
        self._commands: list[Any] = []
        self._cmd_lock = threading.Lock()
        self._clock_seq = 0
        self._links_seq = 0
        self._src = b"supervisor"
        clock_hz = float(cfg["lockstep"]["clock_hz"])
        self._clock_period = int(1e9 / clock_hz) if clock_hz > 0 else 0
        self._next_clock = 0
        self._next_links = 0
        self._result_seq = 0
        bus.subscribe("rig/ground/command", self._on_command)

    # ------------------------------------------------------------- commands (link changes)
    def _on_command(self, key: str, payload: bytes, att: bytes | None) -> None:
        try:
            cmd = codec.decode(m.GroundCommand, payload)
        except codec.DecodeError:
            return
        if cmd.command == "link":
            with self._cmd_lock:
                self._commands.append(cmd)

    def _apply_commands(self, t: int) -> None:
        with self._cmd_lock:
            cmds, self._commands = self._commands, []
        for cmd in cmds:
            ok, text = self._link_command(cmd)
            self._publish_result(cmd, ok, text, t)
            self._publish_links(t)

    def _link_command(self, cmd: Any) -> tuple[bool, str]:
        if not cmd.args:
            return False, "link: expected TOPIC KEY=VALUE..."
        topic, rest = cmd.args[0], list(cmd.args[1:])
        sub = "*"
        if rest and rest[0].startswith("subscriber="):
            sub = rest.pop(0).split("=", 1)[1]
        try:
            new = self.links.set(topic, sub, **parse_link_args(rest))
        except ValueError as exc:
            return False, f"link {topic}: {exc}"
        return True, f"link {topic} ({sub}): {new}"

    def _publish_result(self, cmd: Any, ok: bool, text: str, t: int) -> None:
        self._result_seq += 1
        res = m.CommandResult(header=m.Header(stamp=to_time(t)), id=cmd.id, source="supervisor",
                              accepted=ok, message=text)
        self._put("rig/ground/command_result", codec.encode(res), self._result_seq, t)
        ev = m.Event(header=m.Header(stamp=to_time(t)), source="supervisor", level=20 if ok else 30,
                     code="link.changed" if ok else "command.refused", text=text)
        self._result_seq += 1
        self._put("rig/events", codec.encode(ev), self._result_seq, t)

    def _put(self, key: str, payload: bytes, seq: int, t: int) -> None:
        from rig import wire

        self.bus.put(key, payload, wire.pack(self._src, seq, t, 0))

    def _publish_links(self, t: int) -> None:
        rows = [m.LinkStatus(**r) for r in self.links.statuses()]
        msg = m.LinkState(header=m.Header(stamp=to_time(t)), owner="lockstep-master", links=rows)
        self._links_seq += 1
        self._put("rig/links", codec.encode(msg), self._links_seq, t)

    def _publish_clock(self, t: int) -> None:
        if not self._clock_period:
            return
        while self._next_clock <= t:
            self._clock_seq += 1
            clk = m.Clock(clock=to_time(self._next_clock))
            self._put("rig/clock", codec.encode(clk), self._clock_seq, self._next_clock)
            self._next_clock += self._clock_period

    # ------------------------------------------------------------- main loop
    def register(self, retry_s: float = 0.5) -> None:
        for name in self.order:
            ack = self.stepper.step(name, m.LockstepStep(step=0, time_ns=0, services=[name]),
                                    retry_s=retry_s)
            part = self.parts[name]
            part.next_timer = ack.next_timer_ns if ack.next_timer_ns >= 0 else NEVER
            for sub in ack.subscriptions:
                reactive = sub.endswith("!")
                key = sub.rstrip("!")
                if reactive:
                    part.reactive.add(key)
                self.subscribers.setdefault(key, []).append(name)

    def run(self, duration_s: float, stop: threading.Event | None = None,
            on_step: Callable[[int], None] | None = None) -> RunResult:
        wall0 = time.monotonic()
        end = round(duration_s * 1e9)
        self.register()
        self._publish_links(0)
        self._next_links = 10**9
        stop_reason = "duration"
        t = 0
        while True:
            if stop is not None and stop.is_set():
                stop_reason = "interrupted"
                break
            t = min(p.due() for p in self.parts.values())
            if t > end or t >= NEVER:
                t = min(t, end)
                break
            self._apply_commands(t)
            self._publish_clock(t)
            if t >= self._next_links:
                self._publish_links(t)
                self._next_links += 10**9
            requested = self._instant(t)
            if on_step is not None:
                on_step(t)
            if requested:
                stop_reason = requested
                break
        self._finish(t)
        return RunResult(t, self.step_no, stop_reason, dict(self.watermarks), time.monotonic() - wall0)

    def _instant(self, t: int) -> str:
        """Run every service due at t, in causal order, until nothing more is due at t."""
        requested = ""
        while True:
            ran = False
            for name in self.order:
                part = self.parts[name]
                if part.due() > t:
                    continue
                ran = True
                self.step_no += 1
                deliveries = part.take(t)
                ack = self.stepper.step(name, m.LockstepStep(step=self.step_no, time_ns=t,
                                                             services=[name], deliveries=deliveries))
                part.next_timer = ack.next_timer_ns if ack.next_timer_ns >= 0 else NEVER
                if part.next_timer <= t:
                    raise LockstepError(f"{name} reported a timer at {part.next_timer} <= now {t}")
                self._route(name, ack.published)
                if ack.request_stop and not requested:
                    requested = ack.stop_reason or f"{name} requested stop"
            if not ran:
                return requested

    def _route(self, src: str, published: list[Any]) -> None:
        for p in published:
            self.watermarks[(p.topic, src)] = p.seq
            for sub in self.subscribers.get(p.topic, ()):
                if sub == src:
                    continue
                decision = self.links.shaper(p.topic, sub).offer(p.seq, p.stamp_ns)
                part = self.parts[sub]
                if decision.cancels is not None:
                    part.cancelled.add((p.topic, src, decision.cancels))
                if decision.due is not None:
                    # Same due time: delivered in publication order (a camera's info before its image).
                    self._order += 1
                    heapq.heappush(part.pending, (decision.due, self._order, p.topic, src, p.seq))

    def _finish(self, t: int) -> None:
        self._publish_links(t)
        for name in self.order:
            self.step_no += 1
            try:
                self.stepper.step(name, m.LockstepStep(step=self.step_no, time_ns=t, services=[name],
                                                       stop=True))
            except LockstepError as exc:
                log.warning("%s", exc)
