"""Link shaping: latency, jitter, drops and rate limits per topic (optionally per subscriber).

One LinkShaper per (topic, subscriber). It turns each offered message (sequence number and
publication time) into a delivery time or a removal. The same class runs in the lockstep clock
master (times in sim ns) and in each subscriber in real time (times in wall ns), so both clock
modes have identical semantics. Random decisions are counter-based: a hash of (seed, topic,
subscriber, seq), so they do not depend on arrival order or on which process computes them.

A link may be shaped for a time window only (`start`, `stop`: scenario seconds, judged by the
message's publication time): outside it the message passes untouched, so a test can cut a topic
at the same instant of a lockstep run each time, and a real-time run the same way.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class LinkSettings:
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    drop: float = 0.0
    rate_hz: float = 0.0
    rate_mode: str = "decimate"  # or "hold"
    start: float = 0.0  # (s, scenario time) the shaping applies from publication time start ...
    stop: float = math.inf  # ... up to stop

    @property
    def is_identity(self) -> bool:
        return self.latency_ms == 0 and self.jitter_ms == 0 and self.drop == 0 and self.rate_hz == 0

    @property
    def windowed(self) -> bool:
        """Shaped only for part of the run: a delay bound must also allow for no delay at all."""
        return self.start > 0.0 or self.stop < math.inf

    def updated(self, **changes: Any) -> LinkSettings:
        unknown = set(changes) - set(self.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown link setting(s): {', '.join(sorted(unknown))} "
                             f"(known: {', '.join(self.__dataclass_fields__)})")
        new = replace(self, **changes)
        new.check()
        return new

    def check(self) -> None:
        for name in ("latency_ms", "jitter_ms", "rate_hz"):
            value = getattr(self, name)
            if not (value >= 0 and value < float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if not 0.0 <= self.drop <= 1.0:
            raise ValueError(f"drop must be within 0..1, got {self.drop}")
        if not (self.start >= 0.0 and self.stop >= 0.0 and self.start < math.inf):
            raise ValueError(f"start and stop must be >= 0 (s), got start={self.start}, stop={self.stop}")
        if self.rate_mode not in ("decimate", "hold"):
            raise ValueError(f"rate_mode must be decimate or hold, got {self.rate_mode!r}")


@dataclass(slots=True)
class Decision:
    """Outcome of offering one message: deliver at `due` (ns) or not (due is None).

    `cancels` is the seq of an earlier pending message that this one supersedes (sample-and-hold:
    only the newest message at a sampling instant is delivered)."""

    due: int | None
    reason: str = ""
    cancels: int | None = None


def _unit_floats(seed: int, topic: str, subscriber: str, seq: int) -> tuple[float, float]:
    digest = hashlib.blake2b(f"{seed}/{topic}/{subscriber}/{seq}".encode(), digest_size=16).digest()
    a, b = struct.unpack("<QQ", digest)
    return a / 2.0**64, b / 2.0**64


@dataclass(slots=True)
class LinkShaper:
    topic: str
    subscriber: str
    settings: LinkSettings = field(default_factory=LinkSettings)
    seed: int = 0
    epoch_ns: int = 0  # publication time of scenario time 0 (0 in lockstep, run.epoch_ns in real time)
    delivered: int = 0
    dropped: int = 0
    limited: int = 0
    _last_kept_pub: int | None = None
    _pending_hold: tuple[int, int] | None = None  # (seq, sampling instant)

    def offer(self, seq: int, pub_ns: int) -> Decision:
        s = self.settings
        if s.is_identity or (s.windowed and not s.start <= (pub_ns - self.epoch_ns) / NS < s.stop):
            self.delivered += 1
            return Decision(pub_ns)
        u_drop, u_jitter = _unit_floats(self.seed, self.topic, self.subscriber, seq)
        if s.drop > 0.0 and u_drop < s.drop:
            self.dropped += 1
            return Decision(None, "drop")
        delay_ms = s.latency_ms + (2.0 * u_jitter - 1.0) * s.jitter_ms
        arrival = pub_ns + max(0, round(delay_ms * 1e6))
        if s.rate_hz > 0.0:
            period = NS / s.rate_hz
            if s.rate_mode == "decimate":
                # Keep a message when a full period has elapsed since the last kept one (0.5% slack
                # so that a 30 Hz stream decimated to 15 Hz keeps exactly every other message).
                if self._last_kept_pub is not None and pub_ns - self._last_kept_pub < period * 0.995:
                    self.limited += 1
                    return Decision(None, "rate")
                self._last_kept_pub = pub_ns
            else:
                k = -(-arrival * s.rate_hz // NS)  # ceil(arrival / period), exact for integer rates
                instant = _instant(int(k), s.rate_hz)
                if instant < arrival:
                    instant = _instant(int(k) + 1, s.rate_hz)
                cancels = None
                if self._pending_hold is not None and self._pending_hold[1] == instant:
                    cancels = self._pending_hold[0]
                    self.limited += 1
                    self.delivered -= 1
                self._pending_hold = (seq, instant)
                self.delivered += 1
                return Decision(instant, cancels=cancels)
        self.delivered += 1
        return Decision(arrival)

    def status(self) -> dict[str, Any]:
        s = self.settings
        return {"topic": self.topic, "subscriber": self.subscriber, "latency_ms": s.latency_ms,
                "jitter_ms": s.jitter_ms, "drop": s.drop, "rate_hz": s.rate_hz,
                "rate_mode": s.rate_mode, "delivered": self.delivered, "dropped": self.dropped,
                "limited": self.limited}


def _instant(k: int, rate_hz: float) -> int:
    if float(rate_hz).is_integer():
        return k * NS // int(rate_hz)
    return round(k * NS / rate_hz)


class LinkTable:
    """The shaping settings from config and run-time changes, resolved per (topic, subscriber)."""

    def __init__(self, links: list[dict[str, Any]], seed: int, epoch_ns: int = 0) -> None:
        self.seed = seed
        self.epoch_ns = epoch_ns
        self._rules: dict[tuple[str, str], LinkSettings] = {}
        self._shapers: dict[tuple[str, str], LinkShaper] = {}
        for link in links:
            self.set(link["topic"], link.get("subscriber", "*"),
                     **{k: v for k, v in link.items() if k not in ("topic", "subscriber")})

    def settings_for(self, topic: str, subscriber: str) -> LinkSettings:
        return self._rules.get((topic, subscriber)) or self._rules.get((topic, "*")) or LinkSettings()

    def shaper(self, topic: str, subscriber: str) -> LinkShaper:
        key = (topic, subscriber)
        shaper = self._shapers.get(key)
        if shaper is None:
            shaper = LinkShaper(topic, subscriber, self.settings_for(topic, subscriber), self.seed, self.epoch_ns)
            self._shapers[key] = shaper
        return shaper

    def set(self, topic: str, subscriber: str = "*", **changes: Any) -> LinkSettings:
        """Change the shaping of a topic (for one subscriber or all); returns the new settings."""
        base = self._rules.get((topic, subscriber)) or self._rules.get((topic, "*")) or LinkSettings()
        new = base.updated(**changes)
        self._rules[(topic, subscriber)] = new
        for (t, sub), shaper in self._shapers.items():
            if t == topic:
                shaper.settings = self.settings_for(t, sub)
        return new

    def statuses(self) -> list[dict[str, Any]]:
        rows = [s.status() for s in self._shapers.values() if not s.settings.is_identity or s.dropped]
        # Rules with no subscriber seen yet are still reported, so the recording shows the intent.
        seen = {(r["topic"], r["subscriber"]) for r in rows}
        for (topic, sub), st in self._rules.items():
            if not any(t == topic and (sub in ("*", s)) for t, s in seen):
                rows.append(LinkShaper(topic, sub, st, self.seed, self.epoch_ns).status())
        return sorted(rows, key=lambda r: (r["topic"], r["subscriber"]))


@dataclass(frozen=True, slots=True)
class LinkCommand:
    """`rig cmd link TOPIC [subscriber=NAME] KEY=VALUE...`, parsed once for every place that applies
    or answers it (the real-time nodes, the lockstep master, the supervisor)."""

    topic: str
    subscriber: str  # "*": every subscriber of the topic
    changes: dict[str, Any]


def parse_link_command(args: Sequence[str]) -> LinkCommand:
    """The arguments of a link command (GroundCommand.args): a topic of the contract first, then at
    most one `subscriber=NAME` (a rig service or `*`) anywhere, then settings (parse_link_args).
    ValueError names what is wrong."""
    from protocol.topics import BY_KEY
    from rig.config_schema import SERVICES

    if not args or "=" in args[0]:
        raise ValueError("expected TOPIC [subscriber=NAME] KEY=VALUE...")
    topic = args[0]
    if topic not in BY_KEY:
        raise ValueError(f"unknown topic {topic!r}")
    subs = [a.split("=", 1)[1].strip() for a in args[1:] if a.startswith("subscriber=")]
    if len(subs) > 1:
        raise ValueError(f"more than one subscriber= ({', '.join(subs)})")
    sub = subs[0] if subs else "*"
    if sub != "*" and sub not in SERVICES:
        raise ValueError(f"unknown subscriber {sub!r} (services: {', '.join(SERVICES)})")
    changes = parse_link_args([a for a in args[1:] if not a.startswith("subscriber=")])
    return LinkCommand(topic, sub, changes)


def parse_link_args(args: Sequence[str]) -> dict[str, Any]:
    """`latency_ms=80 rate_hz=15 rate_mode=hold` -> settings changes (numbers as floats)."""
    out: dict[str, Any] = {}
    for arg in args:
        key, sep, value = arg.partition("=")
        if not sep:
            raise ValueError(f"expected KEY=VALUE, got {arg!r}")
        key = key.strip()
        if key == "rate_mode":
            out[key] = value.strip()
        else:
            try:
                out[key] = float(value)
            except ValueError:
                raise ValueError(f"{key}: expected a number, got {value!r}") from None
    LinkSettings().updated(**out)
    return out
