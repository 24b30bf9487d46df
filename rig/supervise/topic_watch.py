"""Real time: every stream that a running service consumes must have a publisher.

A service left out with `rig up --without NAME` is replaced by hardware or an adapter that joins the
rig at zenoh.endpoint. If nothing takes its place, its consumers would wait forever; instead the
supervisor asks each running service what it subscribes to (its `rig/param/<service>` queryable),
watches the traffic of every continuous topic of the contract (protocol/topics.py, rate > 0) among
them, and names the topics still silent run.startup_timeout seconds after start-up.
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from protocol.topics import BY_KEY
from rig.runtime.ros2_graph import zenoh_key
from rig.services import interface, publishers_of, replays_anything
from rig.tools.discovery import query_service, subscriptions


def required_topics(subscriptions: dict[str, list[str]]) -> dict[str, list[str]]:
    """topic -> consuming services, for the continuous contract topics (rate > 0, not runtime-internal,
    no wildcards) among the given subscriptions (service -> subscribed keys)."""
    out: dict[str, list[str]] = {}
    for service, keys in sorted(subscriptions.items()):
        for key in keys:
            entry = BY_KEY.get(key)
            if entry is None or entry.internal or entry.rate_hz <= 0 or "*" in key:
                continue
            out.setdefault(key, []).append(service)
    return out


def query_subscriptions(session: Any, services: list[str], timeout: float = 3.0) -> dict[str, list[str]]:
    """What each service subscribes to, from its parameter queryable (rig.tools.discovery)."""
    answers = {name: a for name in services if (a := query_service(session, name, timeout)) is not None}
    return subscriptions(answers)


@dataclass
class TopicWatch:
    """Marks each required topic as soon as one sample of it is seen."""

    required: dict[str, list[str]]
    deadline: float  # time.monotonic() after which silent topics are missing
    seen: set[str] = field(default_factory=set)
    reported: bool = False
    _subs: list[Any] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self, session: Any, domain: int | None = None) -> None:
        """Watch on a plain Zenoh session (the contract topics under their ROS 2 keys of `domain`)."""
        for key in self.required:
            self._subs.append(session.declare_subscriber(zenoh_key(key, domain), lambda s, k=key: self._on_sample(k)))

    def _on_sample(self, key: str) -> None:
        with self._lock:
            self.seen.add(key)

    def missing(self) -> list[str]:
        with self._lock:
            return [k for k in self.required if k not in self.seen]

    def due(self, now: float | None = None) -> bool:
        return not self.reported and (time.monotonic() if now is None else now) >= self.deadline

    def report(self, timeout_s: float, running: tuple[str, ...] = ()) -> str:
        """The diagnosis of the silent topics (empty when every required topic was seen). Topics whose
        usual publisher runs (it waits on a missing input of its own) are listed after the others."""
        self.reported = True
        missing = self.missing()
        self.close()
        if not missing:
            return ""
        root = [k for k in missing if not publishers_of(k) & set(running)]
        downstream = [k for k in missing if k not in root]
        parts = [f"{k} (consumed by {', '.join(self.required[k])}; normally published by "
                 f"{' or '.join(sorted(publishers_of(k)))})" for k in root or downstream]
        text = f"no publisher within run.startup_timeout = {timeout_s:g} s for: {'; '.join(parts)}."
        if root and downstream:
            text += (f" Also silent, as their publishers wait on those inputs: {', '.join(downstream)}.")
        return text + (" Start the adapter or hardware that replaces the service left out with --without, or "
                       "run that service.")

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):  # the session may already be closed
                sub.undeclare()
        self._subs.clear()


def start_watch(session: Any, services: list[str], timeout_s: float, domain: int | None = None) -> TopicWatch:
    # Observers (no outputs: nothing waits on them) and the replayer do not make a topic required.
    consumers = [s for s in services if not interface(s).observer and not replays_anything(s)]
    required = required_topics(query_subscriptions(session, consumers))
    watch = TopicWatch(required, time.monotonic() + timeout_s)
    watch.start(session, domain)
    return watch
