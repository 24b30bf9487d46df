"""`rig top`: a live table of the rig's topics (rate, latency, drops, publisher, rejections).

It joins the rig at zenoh.endpoint, subscribes to rig/** without decoding anything, and reads the
runtime header of each message (rig/runtime/wire.py): rate = messages per wall second over the window,
latency = arrival time minus publication time (real time only: in lockstep the publication time
is sim time), drops = gaps in the sequence numbers of each publisher. Rejections and subscribers
come from each service's `rig/param/<service>` queryable.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from protocol.topics import ALL, LOCKSTEP_ALL
from rig.runtime import clock, wire
from rig.runtime.transport import key_matches, open_bus
from rig.tools.discovery import ParamAnswer, query_params, subscriber_map

INTERNAL = (LOCKSTEP_ALL,)


@dataclass
class Stream:
    """One (topic, publisher) pair."""

    arrivals: deque[int] = field(default_factory=deque)  # receipt times (ns) within the window
    latencies: deque[tuple[int, int]] = field(default_factory=deque)  # (receipt ns, latency ns)
    total: int = 0
    last_seq: int | None = None
    drops: int = 0
    sim: bool = False  # published by a lockstep participant: the publication time is sim time

    def add(self, now: int, meta: wire.Meta | None) -> None:
        self.total += 1
        self.arrivals.append(now)
        if meta is None:
            return
        self.sim = meta.managed
        if not meta.managed:
            self.latencies.append((now, now - meta.pub_ns))
        if self.last_seq is not None and meta.seq > self.last_seq + 1:
            self.drops += meta.seq - self.last_seq - 1
        # A publisher that restarts counts from 1 again: follow it rather than count a huge gap.
        self.last_seq = meta.seq

    def trim(self, since: int) -> None:
        while self.arrivals and self.arrivals[0] < since:
            self.arrivals.popleft()
        while self.latencies and self.latencies[0][0] < since:
            self.latencies.popleft()


class Monitor:
    def __init__(self, bus: Any, window_s: float, include_internal: bool = False) -> None:
        self.bus = bus
        self.window_ns = round(window_s * 1e9)
        self.include_internal = include_internal
        self.streams: dict[tuple[str, str], Stream] = {}
        self.started = clock.now_ns()
        self._lock = threading.Lock()
        bus.subscribe(ALL, self._on_data)

    def _on_data(self, key: str, payload: bytes, att: bytes | None) -> None:
        if not self.include_internal and any(key_matches(p, key) for p in INTERNAL):
            return
        meta = wire.unpack(att, key)
        now = clock.now_ns()
        with self._lock:
            st = self.streams.setdefault((key, meta.src if meta else "?"), Stream())
            st.add(now, meta)

    def params(self, timeout: float = 1.0) -> dict[str, ParamAnswer]:
        return query_params(self.bus.session, timeout)

    def rows(self, params: dict[str, ParamAnswer]) -> list[dict[str, Any]]:
        now = clock.now_ns()
        span = min(self.window_ns, max(now - self.started, 1))
        rejected: dict[str, list[str]] = {}
        subscribers = subscriber_map(params)
        for service, info in sorted(params.items()):
            for topic, st in info.get("stats", {}).items():
                reasons = st.get("rejected", {})
                n = sum(reasons.values())
                if n:
                    # controller:12(decode=10/future-stamp=2): the reasons are those of rig.runtime.validation
                    detail = "/".join(f"{r}={c}" for r, c in sorted(reasons.items()))
                    rejected.setdefault(topic, []).append(f"{service}:{n}({detail})")
        out = []
        with self._lock:
            for (topic, src), stream in sorted(self.streams.items()):
                stream.trim(now - self.window_ns)
                lat = [x for _, x in stream.latencies]
                out.append({
                    "topic": topic, "publisher": src, "rate_hz": len(stream.arrivals) / (span / 1e9),
                    "latency_ms": (sum(lat) / len(lat) / 1e6) if lat else None, "sim": stream.sim,
                    "drops": stream.drops, "total": stream.total,
                    "rejected": rejected.get(topic, []), "subscribers": subscribers.get(topic, [])})
        return out


def format_table(rows: list[dict[str, Any]]) -> str:
    head = ("TOPIC", "PUBLISHER", "RATE(Hz)", "LATENCY(ms)", "DROPS", "TOTAL", "REJECTED", "SUBSCRIBERS")
    body = []
    for r in rows:
        latency = "sim" if r["sim"] else ("-" if r["latency_ms"] is None else f"{r['latency_ms']:.2f}")
        body.append((r["topic"], r["publisher"], f"{r['rate_hz']:.1f}", latency, str(r["drops"]), str(r["total"]),
                     ",".join(r["rejected"]) or "-", ",".join(r["subscribers"]) or "-"))
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in (head, *body)]
    return "\n".join(lines)


def top(cfg: dict[str, Any], *, once: bool = False, window: float = 2.0, include_internal: bool = False) -> int:
    bus = open_bus(cfg, tool=True)
    try:
        mon = Monitor(bus, window, include_internal)
        if once:
            time.sleep(window)  # the measurement window itself, not a synchronisation
            rows = mon.rows(mon.params())
            print(format_table(rows), flush=True)
            return 0 if rows else 1
        try:
            while True:
                time.sleep(1.0)
                table = format_table(mon.rows(mon.params(timeout=0.5)))
                sys.stdout.write("\x1b[H\x1b[2J" + f"rig top  {cfg['zenoh']['endpoint']}  "
                                 f"(window {window:g} s, Ctrl-C to quit)\n\n" + table + "\n")
                sys.stdout.flush()
        except KeyboardInterrupt:
            return 0
    finally:
        bus.close()
