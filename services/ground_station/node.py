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

import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from protocol.service_api import ServiceNode
from services.ground_station.timelines import KEYS

BACKLOG_MAX = 50_000  # messages held while Rerun opens (a few seconds of a fast lockstep run)
SPACE_CHECK_S = 1.0  # (s) how often the free space of the run's folder is looked at,
SPACE_CHECK_EVERY = 100  # or after this many messages (a fast lockstep run logs MBs in a second)


def setup(node: ServiceNode) -> None:
    counts: dict[str, int] = {}
    backlog: deque[tuple[str, Any, int]] = deque()  # (key, message, arrival wall ns) while Rerun opens
    state: dict[str, Any] = {"live": None, "error": None, "dropped": 0, "rrd_stopped": 0}
    out = Path(node.cfg["run"]["out"] or ".")
    # ground.rrd gives way to rig.mcap on a filling disk: it is closed at twice the run's reserve
    # (run.min_free_mb; the recorder stops at the reserve itself). Only without a live viewer: Rerun
    # cannot drop one sink of a stream, and the operator's view goes first.
    reserve = 2 * float(node.cfg["run"]["min_free_mb"]) * 2**20 if node.cfg["ground"]["viewer"] == "none" else 0.0
    next_check = [time.monotonic(), 0]  # (time, messages) until the next look

    def space_left(now_too: bool = False) -> bool:
        """False once ground.rrd was closed for the disk (looked at every SPACE_CHECK_S or SPACE_CHECK_EVERY
        messages, or now)."""
        if state["rrd_stopped"]:
            return False
        if reserve <= 0:
            return True
        now = time.monotonic()
        next_check[1] -= 1
        if not now_too and now < next_check[0] and next_check[1] > 0:
            return True
        next_check[0], next_check[1] = now + SPACE_CHECK_S, SPACE_CHECK_EVERY
        st = os.statvfs(out)
        free = st.f_bavail * st.f_frsize
        if free >= reserve:
            return True
        state["rrd_stopped"] = 1
        state["live"].rec.disconnect()  # the file is closed as it stands: complete, what came before
        node.event("ground.rrd_stopped", f"ground.rrd closed: {free / 2**20:.1f} MB free in {out}, below twice "
                   f"run.min_free_mb = {reserve / 2**20:g} MB; the ground station logs nothing more", level=40,
                   free_mb=round(free / 2**20, 1))
        return False

    def arrive(key: str) -> Any:
        def on_msg(msg: Any) -> None:
            live = state["live"]
            if live is not None:
                if space_left():
                    live.handlers[key](msg)
                else:
                    state["rrd_stopped"] += 1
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
        state["live"] = live
        if space_left(now_too=True):  # (a backlog of a fast run can be MBs of ground.rrd)
            live.log_many(entries)
        else:
            state["rrd_stopped"] += len(entries)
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
        if state["error"] is None and "opened" in state and not state["rrd_stopped"]:
            go_live()  # what is still in the backlog, when the executor stopped before it ran
            state["live"].rec.flush(timeout_sec=5.0)
            state["live"].rec.disconnect()

    node.on_shutdown(close)
    g = node.cfg["ground"]
    rrd = str(Path(node.cfg["run"]["out"] or ".") / "ground.rrd")
    node.on_params(lambda: {"viewer": g["viewer"], "rrd": rrd,
                            "where": state["live"].where if state["live"] is not None else "opening",
                            "logged": dict(counts), "backlog": len(backlog), "dropped": state["dropped"],
                            "dropped_for_disk": max(state["rrd_stopped"] - 1, 0)})
