"""What the executors run (rig.runtime.exec_lockstep, rig.runtime.exec_realtime): one typed action per kind.

An executor orders its actions by (time, rank, arrival) in a list (lockstep) or a heap (real time);
the action itself is never compared. NamedTuples: one is built per message received."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from protocol import messages as m
from rig.runtime import wire
from rig.runtime.timers import AnyTimer


class TimerTick(NamedTuple):
    """A timer's tick, due at its next_ns."""

    timer: AnyTimer


class Incoming(NamedTuple):
    """A received message to deliver and/or run as an operator command: real time, or unmanaged
    (external) input in lockstep."""

    key: str
    payload: bytes
    meta: wire.Meta | None


class Delivery(NamedTuple):
    """Lockstep: a message the clock master told this node to deliver (buffered, or on its way)."""

    delivery: m.Delivery


class Drain(NamedTuple):
    """Real time: decode a batch of queued untrusted payloads (rig.runtime.admission)."""


DRAIN = Drain()


class Call(NamedTuple):
    """A function to run on the executor thread (call_soon, a parameter set request)."""

    fn: Callable[[], None]


LockstepAction = Delivery | TimerTick | Incoming | Call
RealtimeAction = TimerTick | Incoming | Drain | Call
