"""A node's input and output counters per topic (in the rig/param answer and on rig/diagnostics)."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from protocol import messages as m

LATENCY_SAMPLES = 4096  # per topic: the most recent ones


@dataclass
class TopicStats:
    received: int = 0
    delivered: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    published: int = 0
    last_log: float = 0.0
    by_source: dict[str, int] = field(default_factory=dict)  # arrivals per publishing node (wire header)
    rejected_by_source: dict[str, dict[str, int]] = field(default_factory=dict)  # publisher -> reason -> n
    # Real time: publication (wire header) -> the callback, ns, for the latest deliveries.
    latency_ns: deque[int] = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))
    # Real time, published topics: the header's publication time (the node's time: the timer's due
    # time or the input's arrival) -> the put, ns: the work of the callback that published.
    publish_lag_ns: deque[int] = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))


def percentiles_us(samples: Iterable[int]) -> dict[str, float | int]:
    """n, median and p99 (µs) of a collection of ns durations."""
    xs = sorted(samples)
    if not xs:
        return {"n": 0}
    return {"n": len(xs), "median_us": xs[len(xs) // 2] / 1e3,
            "p99_us": xs[min(len(xs) - 1, math.ceil(0.99 * len(xs)) - 1)] / 1e3}




def input_stats(service: str, stamp: m.Time, stats: dict[str, TopicStats | None]) -> m.InputStats:
    """rig_msgs/InputStats of a node's subscriptions (topic -> its counters, None before any arrival)."""
    topics = []
    for key, st in stats.items():
        st = st or TopicStats()
        reasons = [m.RejectCount(reason=r, count=n) for r, n in sorted(st.rejected.items())]
        topics.append(m.TopicInput(topic=key, received=st.received, delivered=st.delivered,
                                   rejected=sum(st.rejected.values()), reasons=reasons))
    return m.InputStats(header=m.Header(stamp=stamp), service=service, topics=topics)
