"""The rig/param/<service> queryable of a node: its parameters, counters, links and process settings,
the realtime.trace rings, and parameter set requests."""

from __future__ import annotations

import json
import threading
from typing import TYPE_CHECKING, Any

from rig.runtime.topic_stats import percentiles_us

if TYPE_CHECKING:
    from rig.runtime.node import Node


def answer(node: Node, params: str, payload: bytes | None) -> bytes:
    """GET: the node's parameters, counters and links (JSON). With a JSON payload
    {"set": {"KEY": "VALUE", ...}} the service's `set` command runs on the executor thread
    (in the next step in lockstep) and the answer is {"accepted": bool, "message": str}."""
    if payload:
        try:
            req = json.loads(payload)
            changes = {str(k): str(v) for k, v in dict(req["set"]).items()}
        except (ValueError, KeyError, TypeError) as exc:
            return json.dumps({"accepted": False, "message": f"bad request: {exc!r}; expected "
                               '{"set": {"KEY": "VALUE"}}'}).encode()
        return json.dumps(run_set(node, changes)).encode()
    node.fold_rx()
    if "trace" in params.split(";"):  # realtime.trace: the rings, and the timers' periods (ns)
        if node._rt_trace is None:
            return json.dumps({"service": node.name, "error": "realtime.trace is off"}).encode()
        trace: dict[str, Any] = {kind: {k: list(v) for k, v in list(rings.items())}
                                 for kind, rings in node._rt_trace.items()}
        trace["timer_period_ns"] = {str(i): float(getattr(t, "period", 0)) for i, t in enumerate(node._timers)}
        return json.dumps({"service": node.name, "trace": trace}).encode()
    info = {"service": node.name, "clock": "lockstep" if node.lockstep else "realtime",
            "now_ns": node._now,
            "params": node._param_getter() if node._param_getter else {},
            "subscriptions": sorted(node._subs), "publications": sorted(node._pubs),
            "stats": {k: {"received": s.received, "delivered": s.delivered,
                          "published": s.published, "rejected": s.rejected,
                          "by_source": dict(s.by_source),
                          "rejected_by_source": {k: dict(v) for k, v in list(s.rejected_by_source.items())},
                          "queued": node._admission.pending_by_source(k),
                          "latency": percentiles_us(list(s.latency_ns)),
                          "publish_lag": percentiles_us(list(s.publish_lag_ns))}
                      for k, s in list(node._stats.items())},
            "timer_lateness": percentiles_us(list(node._rt.timer_lateness) if node._rt else []),
            "timer_skipped": {"ticks": node._rt.timer_skipped, "stalls": node._rt.stalls} if node._rt else {},
            "links": node.links.statuses(),
            "process": node.process_info() if node.process_info else {}}
    return json.dumps(info).encode()

def run_set(node: Node, changes: dict[str, str], timeout: float = 5.0) -> dict[str, Any]:
    """Run the service's `set` command on the executor thread and wait for its answer."""
    if node._command_handler is None:
        return {"accepted": False, "message": f"{node.name} has no settable parameters"}
    done = threading.Event()
    result: dict[str, Any] = {}

    def call() -> None:
        try:
            res = node._command_handler("set", changes) if node._command_handler else None
        except Exception as exc:  # the asker gets the reason, the service keeps running
            res = (False, f"set failed: {exc}")
        accepted, message = res if res is not None else (False, "set not handled")
        result.update(accepted=accepted, message=message)
        node.event("param." + ("set" if accepted else "refused"), message, level=20 if accepted else 30,
                   via="queryable")
        done.set()

    node.call_soon(call)
    if not done.wait(timeout):
        return {"accepted": False, "message": f"{node.name} did not run the request within {timeout} s"}
    return result

