"""ground-station node: logs the rig to Rerun (DIR/ground.rrd always, a live viewer by ground.viewer).

Not a lockstep participant: it runs on the real-time executor in both clock modes and only
watches. It must not slow the rig: it subscribes only to what it draws (services.ground_station.live
logs it, decimated).

Rerun's import and the recording's set-up take about half a second of CPU. They run in a thread of
their own after the subscriptions are declared, so the ground station is up (its liveliness token,
which the supervisor waits for before the first lockstep step) without them; what arrives meanwhile
waits in a bounded backlog and is logged, in arrival order and each series as one column, once the
recording is open. A recording that cannot be opened ends the service with the error, as a failed
set-up does.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from protocol.service_api import ServiceNode
from services.ground_station.timelines import KEYS

BACKLOG_MAX = 50_000  # messages held while Rerun opens (a few seconds of a fast lockstep run)


def setup(node: ServiceNode) -> None:
    counts: dict[str, int] = {}
    backlog: deque[tuple[str, Any, int]] = deque()  # (key, message, arrival wall ns) while Rerun opens
    state: dict[str, Any] = {"live": None, "error": None, "dropped": 0}

    def arrive(key: str) -> Any:
        def on_msg(msg: Any) -> None:
            live = state["live"]
            if live is not None:
                live.handlers[key](msg)
                return
            if len(backlog) >= BACKLOG_MAX:  # oldest first: what a late viewer misses least
                backlog.popleft()
                state["dropped"] += 1
            backlog.append((key, msg, time.time_ns()))

        return on_msg

    for key in KEYS:
        node.subscribe(key, arrive(key))

    def open_in_thread() -> None:
        from services.ground_station.live import open_live

        try:
            state["opened"] = open_live(node, counts)
        except BaseException as exc:
            state["error"] = exc
        node.call_soon(go_live)

    def go_live() -> None:  # on the executor's thread, so in order with the callbacks
        if state["live"] is not None:
            return
        if state["error"] is not None:
            raise RuntimeError(f"ground station: the Rerun recording could not be opened: {state['error']}") \
                from state["error"]
        live = state["opened"]
        entries = list(backlog)
        backlog.clear()
        live.log_many(entries)
        state["live"] = live
        if state["dropped"]:
            node.log.warning("ground station: %d messages dropped while Rerun opened (backlog bound %d)",
                             state["dropped"], BACKLOG_MAX)

    # Started by the executor once the node is up: Rerun's import holds the interpreter lock for most
    # of half a second, and the node's start (a liveliness token per endpoint) would wait on it.
    opener = threading.Thread(target=open_in_thread, daemon=True, name="rerun-open")
    node.call_soon(opener.start)

    def close() -> None:
        if opener.ident is None:  # the executor never ran: open now, to log what arrived
            opener.start()
        opener.join(60.0)
        if state["error"] is None and "opened" in state:
            go_live()  # what is still in the backlog, when the executor stopped before it ran
            state["live"].rec.flush(timeout_sec=5.0)
            state["live"].rec.disconnect()

    node.on_shutdown(close)
    g = node.cfg["ground"]
    rrd = str(Path(node.cfg["run"]["out"] or ".") / "ground.rrd")
    node.on_params(lambda: {"viewer": g["viewer"], "rrd": rrd,
                            "where": state["live"].where if state["live"] is not None else "opening",
                            "logged": dict(counts), "backlog": len(backlog), "dropped": state["dropped"]})
