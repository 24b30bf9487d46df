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
    cfg["realtime"]["timer_stall_ms"] = 0  # every tick runs, however late (a busy machine): the grid is exact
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


def test_after_a_stall_the_timer_skips_the_missed_ticks_and_rejoins_its_grid() -> None:
    """A stall of the executor (here a call that takes 0.3 s) longer than realtime.timer_stall_ms (50 ms)
    and a period: the missed ticks are not run at once afterwards; the next one comes on the grid, at
    least STALL_SETTLE_NS (at most a period) after the stall."""
    from rig.runtime.clock import now_ns
    from rig.runtime.exec_realtime import STALL_SETTLE_NS

    cfg = defaults()
    cfg["run"].update(clock="realtime", epoch_ns=time.time_ns())
    node = Node("t", cfg, MemoryBus(MemoryHub()), lockstep=False, interface=declared(timers={"tick": 100.0}))
    ticks: list[tuple[int, int]] = []  # (the tick's due time, when it ran)
    node.timer("tick", lambda: ticks.append((node.now_ns(), now_ns())))
    stall: list[int] = []

    def stalled() -> None:
        stall.append(now_ns())
        time.sleep(0.3)  # the fault: the executor held for 0.3 s
        stall.append(now_ns())

    node.start()
    stop = threading.Event()
    try:
        t0 = now_ns()
        node.run_realtime(stop, until_ns=t0 + 100 * MS)
        node.call_soon(stalled)
        node.run_realtime(stop, until_ns=t0 + 700 * MS)
        rt = node._rt
        assert rt is not None
        skipped, stalls = rt.timer_skipped, rt.stalls
    finally:
        node.close()
    assert len(stall) == 2
    end = stall[1]
    after = [(d, r) for d, r in ticks if r >= end]
    assert len(after) >= 10, after
    # No burst: the first tick after the stall is a fresh one, on the grid, after the settle.
    first_due = after[0][0]
    assert first_due >= end + min(PERIOD, STALL_SETTLE_NS), (first_due - end) / MS
    steps = [b[0] - a[0] for a, b in itertools.pairwise(ticks)]
    assert all(st % PERIOD == 0 for st in steps), sorted(set(steps))  # on the grid throughout
    assert sum(st > PERIOD for st in steps) >= 1 and skipped >= 29 and stalls >= 1, (skipped, stalls)
    print(f"{skipped} ticks skipped in {stalls} stalls; first tick {(first_due - end) / MS:.1f} ms after the stall")
