"""The real-time executor run in stretches (Node.run_realtime with until_ns): the first action due
after the horizon stays queued, and the next run goes on from it with the timers in phase."""

from __future__ import annotations

import itertools
import threading
import time

from rig.config import defaults
from rig.runtime.node import Node
from rig.runtime.transport import MemoryBus, MemoryHub
from tests.conftest import declared

MS = 1_000_000
PERIOD = 10 * MS  # the timer: 100 Hz


def test_a_run_to_a_horizon_keeps_what_is_due_after_it_and_the_next_run_goes_on() -> None:
    cfg = defaults()
    cfg["run"].update(clock="realtime", epoch_ns=time.time_ns())
    node = Node("t", cfg, MemoryBus(MemoryHub()), lockstep=False, interface=declared(timers={"tick": 100.0}))
    due: list[int] = []  # the ticks' due times (the executor's clock while the callback runs)
    node.timer("tick", lambda: due.append(node.now_ns()))
    node.start()
    stop = threading.Event()
    try:
        horizon = time.time_ns() + 60 * MS
        node.run_realtime(stop, until_ns=horizon)
        first = list(due)
        assert first and all(t <= horizon for t in first), (first, horizon)
        called: list[int] = []
        node.call_soon(lambda: called.append(node.now_ns()))  # queued between the runs
        node.run_realtime(stop, until_ns=horizon + 60 * MS)
    finally:
        node.close()
    assert called, "the call queued between the runs never ran"
    # The tick due after the first horizon was kept, not lost: the ticks are one period apart across
    # both runs (a lost tick leaves a gap of two), and a second run does not start the timers again
    # (that would give two ticks a period).
    steps = {b - a for a, b in itertools.pairwise(due)}
    assert steps == {PERIOD}, sorted(steps)
    assert len(due) > len(first) and due[len(first)] > horizon
