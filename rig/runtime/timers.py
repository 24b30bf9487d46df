"""The node's timers: a periodic one on a drift-free grid, and a schedule of given times (replay)."""

from __future__ import annotations

import bisect
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction


@dataclass(slots=True)
class Timer:
    period: Fraction  # ns
    callback: Callable[[], None]
    phase_ns: int
    k: int = 0
    next_ns: int = 0

    def due(self, k: int) -> int:
        """Tick k's time: phase + floor(k * period), in integers (Fraction arithmetic cost a few µs a tick)."""
        period = self.period
        return self.phase_ns + k * period.numerator // period.denominator

    def start_at(self, t_ns: int) -> None:
        """First tick at or after t_ns on the grid phase + k * period."""
        num, den = self.period.numerator, self.period.denominator
        k = -((self.phase_ns - t_ns) * den // num)  # ceil((t - phase) / period), in integers
        self.k = max(k, 0)
        self.next_ns = self.due(self.k)

    def advance(self) -> None:
        self.k += 1
        self.next_ns = self.due(self.k)


SCHEDULE_DONE = 2**62  # next_ns of an exhausted ScheduleTimer: never due


@dataclass(slots=True)
class ScheduleTimer:
    """Fires once at each of a sorted list of node-clock times (ns): replay of a recording."""

    times: list[int]
    callback: Callable[[], None]
    k: int = 0
    next_ns: int = SCHEDULE_DONE

    def start_at(self, t_ns: int) -> None:
        self.k = bisect.bisect_left(self.times, t_ns)
        self._update()

    def advance(self) -> None:
        self.k += 1
        self._update()

    def _update(self) -> None:
        self.next_ns = self.times[self.k] if self.k < len(self.times) else SCHEDULE_DONE


AnyTimer = Timer | ScheduleTimer
