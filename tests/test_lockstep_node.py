"""The node's side of a lockstep step, on the in-memory transport: when its publications go out."""

from __future__ import annotations

from protocol import codec
from protocol import messages as m
from rig.config import defaults
from rig.runtime import wire
from rig.runtime.node import Node
from rig.runtime.transport import MemoryBus, MemoryHub
from tests.conftest import declared


def test_a_steps_publications_go_out_at_its_end_in_order() -> None:
    hub = MemoryHub()
    node = Node("t", defaults(), MemoryBus(hub), lockstep=True, interface=declared(timers={"tick": 100.0}))
    pub = node.publisher("rig/events")
    tap: list[tuple[int, int]] = []  # (seq, publication time) as a subscriber sees them
    MemoryBus(hub).subscribe("rig/events", lambda k, p, a: tap.append(wire.unpack(a)[1:3]))
    seen_during: list[int] = []

    def tick() -> None:
        pub.publish(m.Event(code="tick", text=str(node.now_ns())))
        seen_during.append(len(tap))

    node.timer("tick", tick)
    node.start()
    node.step_inline(m.LockstepStep(step=0, time_ns=0, services=["t"]))
    ack = node.step_inline(m.LockstepStep(step=1, time_ns=50_000_000, services=["t"]))
    # six ticks (0, 10, ..., 50 ms); none of their messages was out while the step ran
    assert seen_during == [0] * 6
    assert tap == [(k + 1, k * 10_000_000) for k in range(6)]
    assert [(p.seq, p.stamp_ns) for p in ack.published] == tap
    assert ack.next_timer_ns == 60_000_000
    # outside a step a publication goes out at once
    pub.publish(m.Event(code="late"))
    assert len(tap) == 7


def test_a_step_that_fails_still_sends_what_it_published() -> None:
    hub = MemoryHub()
    node = Node("t", defaults(), MemoryBus(hub), lockstep=True, interface=declared(timers={"tick": 10.0}))
    pub = node.publisher("rig/events")
    got: list[str] = []
    MemoryBus(hub).subscribe("rig/events", lambda k, p, a: got.append(codec.decode(m.Event, p).code))

    def tick() -> None:
        pub.publish(m.Event(code="before"))
        raise RuntimeError("service bug")

    node.timer("tick", tick)
    node.start()
    node.step_inline(m.LockstepStep(step=0, time_ns=0, services=["t"]))
    try:
        node.step_inline(m.LockstepStep(step=1, time_ns=0, services=["t"]))
    except RuntimeError:
        pass
    else:
        raise AssertionError("the timer's error was swallowed")
    assert got == ["before"]
    pub.publish(m.Event(code="after"))  # and the node is not left deferring
    assert got == ["before", "after"]


def test_a_stop_ends_a_step_waiting_for_a_message_that_never_comes() -> None:
    """SIGTERM or a dead supervisor sets the stop event: a step told to deliver a message that is
    not there (its producer died) ends then, without an acknowledgement, not after the 30 s wait."""
    import threading
    import time

    from rig.runtime.node import ACK_KEY, STEP_KEY

    hub = MemoryHub()
    node = Node("t", defaults(), MemoryBus(hub), lockstep=True, interface=declared(inputs=("rig/events",)))
    node.subscribe("rig/events", lambda msg: None)
    node.start()
    master = MemoryBus(hub)
    acks: list[int] = []
    master.subscribe(ACK_KEY + "t", lambda k, p, a: acks.append(codec.decode(m.LockstepAck, p).step))
    stop = threading.Event()
    runner = threading.Thread(target=node.run_lockstep, args=(stop,))
    runner.start()
    master.put(STEP_KEY + "t", codec.encode(m.LockstepStep(step=0, time_ns=0, services=["t"])))
    lost = m.Delivery(target="t", topic="rig/events", src="gone", seq=1, due_ns=1)
    master.put(STEP_KEY + "t", codec.encode(m.LockstepStep(step=1, time_ns=10, services=["t"], deliveries=[lost])))
    runner.join(0.5)
    assert runner.is_alive()  # waiting for the message
    t0 = time.monotonic()
    stop.set()
    runner.join(5.0)
    assert not runner.is_alive() and time.monotonic() - t0 < 1.0
    assert acks == [0]
