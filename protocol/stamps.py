"""builtin_interfaces/Time <-> integer nanoseconds and float seconds."""

from __future__ import annotations

from typing import Any

from protocol.messages import Time

NS_PER_S = 1_000_000_000


def to_time(ns: int) -> Time:
    """Nanoseconds -> Time; floor division, so -1 ns is Time(sec=-1, nanosec=999999999)."""
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return Time(sec, nanosec)


def to_ns(t: Any) -> int:
    """Time (or anything with sec, nanosec) -> nanoseconds."""
    ns: int = t.sec * NS_PER_S + t.nanosec
    return ns


def to_sec(t: Any) -> float:
    """Time -> float seconds (ns-exact only below ~104 days; ~0.2 us steps at Unix times)."""
    sec: float = t.sec + t.nanosec / NS_PER_S
    return sec
