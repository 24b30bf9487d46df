"""The one client of the services' `rig/param/<service>` queryables: the parameter answer as a typed
shape, one query for every service or for one, and the subscriber map derived from the answers.
`rig top`, the topic watch of the supervisor, the fuzzer and the benches ask through here."""

from __future__ import annotations

import json
from typing import Any, TypedDict

from protocol.topics import PARAM

PARAM_KEY = PARAM


class Percentiles(TypedDict, total=False):
    n: int
    median_us: float
    p99_us: float


class TopicCounters(TypedDict, total=False):
    """One topic's input and output counters in a node (rig.runtime.topic_stats.TopicStats)."""

    received: int
    delivered: int
    published: int
    rejected: dict[str, int]  # reason -> count
    by_source: dict[str, int]  # publisher -> arrivals
    rejected_by_source: dict[str, dict[str, int]]
    queued: dict[str, int]  # publisher -> payloads waiting for the executor (rig.runtime.admission)
    latency: Percentiles
    publish_lag: Percentiles


class ParamAnswer(TypedDict, total=False):
    """What a node answers on rig/param/<service> (rig.runtime.param_answer)."""

    service: str
    clock: str  # "lockstep" | "realtime"
    now_ns: int
    params: dict[str, Any]  # the service's own (Node.on_params)
    subscriptions: list[str]
    publications: list[str]
    stats: dict[str, TopicCounters]
    timer_lateness: Percentiles
    timer_skipped: dict[str, int]  # real time: "ticks" not run after a stall, in "stalls" (realtime.timer_stall_ms)
    links: list[dict[str, Any]]
    process: dict[str, Any]  # rig.runtime.realtime's report


def _answers(replies: Any) -> list[ParamAnswer]:
    out: list[ParamAnswer] = []
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        if isinstance(info, dict) and "service" in info:
            out.append(info)  # type: ignore[arg-type]  # (JSON of the shape above, from rig.runtime.node)
    return out


def query_params(session: Any, timeout: float = 2.0) -> dict[str, ParamAnswer]:
    """service -> its answer, from every running service in one query."""
    import zenoh

    # Every queryable answers on the query's key expression: no consolidation, or one answer is left.
    replies = session.get(PARAM_KEY + "*", timeout=timeout, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    return {a["service"]: a for a in _answers(replies)}


def query_service(session: Any, service: str, timeout: float = 5.0, attempts: int = 1,
                  parameters: str = "") -> ParamAnswer | None:
    """One service's answer (None when it does not answer in `attempts` x `timeout`). parameters:
    the selector's, e.g. "trace" (realtime.trace: the timing rings instead of the counters)."""
    key = PARAM_KEY + service + (f"?{parameters}" if parameters else "")
    for _ in range(attempts):
        got = _answers(session.get(key, timeout=timeout))
        if got:
            return got[0]
    return None


def subscriber_map(params: dict[str, ParamAnswer], *, everyone: str | None = None) -> dict[str, list[str]]:
    """topic -> the services subscribed to it (sorted). everyone: a key every node takes (the operator
    commands), listed with every answering service."""
    out: dict[str, list[str]] = {everyone: sorted(params)} if everyone is not None else {}
    for service, info in sorted(params.items()):
        for topic in info.get("subscriptions", []):
            if topic != everyone:
                out.setdefault(topic, []).append(service)
    return out


def subscriptions(params: dict[str, ParamAnswer]) -> dict[str, list[str]]:
    """service -> the keys it subscribes to."""
    return {s: [str(k) for k in info.get("subscriptions", [])] for s, info in params.items()}
