"""The node's periodic timer: its integer grid arithmetic against exact Fraction arithmetic."""

from __future__ import annotations

import math
import random
from fractions import Fraction

from rig.runtime.timers import Timer


def test_timer_grid_equals_the_exact_fraction_grid() -> None:
    rng = random.Random(1)
    for _ in range(5000):
        rate = rng.choice([15.0, 30.0, 120.0, 240.0, 7.3, 1 / 3, 999.9, rng.uniform(0.1, 5000.0)])
        period = Fraction(10**9) / Fraction(rate).limit_denominator(1_000_000)
        phase, t0 = rng.randint(-10**10, 10**10), rng.randint(-10**10, 10**11)
        timer = Timer(period, lambda: None, phase)
        timer.start_at(t0)
        k = max(math.ceil(Fraction(t0 - phase) / period), 0)
        assert (timer.k, timer.next_ns) == (k, phase + math.floor(k * period))
        assert timer.next_ns >= t0 or k == 0
        for _ in range(3):
            timer.advance()
            k += 1
            assert timer.next_ns == phase + math.floor(k * period)
