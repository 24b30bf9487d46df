"""The rig's real-time clock: the host's wall clock read once, then advanced by its monotonic clock.

Header stamps, timers, link shaping and the recorder's log times all read now_ns() in real time.
A step of the wall clock while a rig runs (NTP or PTP stepping it, an operator's `date -s`, a
virtual machine resumed from a pause) used to stall every timer for as long as the clock went back,
or fire all the missed ticks at once when it went forward; the flow, the estimates and the
failsafes of the controller differentiate stamps, and a 3 s step back left the height estimate
0.4 m below the deck. On the monotonic clock a step changes nothing the rig computes; the rig only
departs from the wall clock by the step, which the supervisor reports (`clock.wall_step`).

The processes of one rig on one host share the supervisor's offset (run.clock_offset_ns, valid on
the boot named by run.clock_boot_id), so that their clocks agree to the nanosecond even when the
wall clock stepped between their starts. A process on another host, or started by hand, reads its
own offset at start: its clock agrees with the rig's as far as the hosts' wall clocks agree.
"""

from __future__ import annotations

import time
from pathlib import Path

BOOT_ID = Path("/proc/sys/kernel/random/boot_id")


def boot_id() -> str:
    """The kernel's boot id ("" where there is none): a monotonic clock is only valid within one boot."""
    try:
        return BOOT_ID.read_text().strip()
    except OSError:
        return ""


def measure_offset(tries: int = 5) -> int:
    """Wall clock minus monotonic clock (ns), from the tightest of a few bracketed readings."""
    best_span, best = None, 0
    for _ in range(tries):
        a = time.monotonic_ns()
        wall = time.time_ns()
        b = time.monotonic_ns()
        if best_span is None or b - a < best_span:
            best_span, best = b - a, wall - (a + b) // 2
    return best


_offset = measure_offset()


def now_ns() -> int:
    """The rig clock (Unix time in ns, as the wall clock read at start, never stepping)."""
    return time.monotonic_ns() + _offset


def offset_ns() -> int:
    return _offset


def adopt(offset: int, boot: str) -> bool:
    """Take the rig's offset when it was read on this boot of this host (True); else keep this
    process's own."""
    global _offset
    if offset and boot and boot == boot_id():
        _offset = int(offset)
        return True
    return False


def wall_departure_ns() -> int:
    """Wall clock minus rig clock now: 0 but for the steps of the wall clock since the offset was read."""
    return time.time_ns() - now_ns()
