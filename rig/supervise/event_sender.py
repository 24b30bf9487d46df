"""The supervisor's own publications in real time, put by a thread of their own.

The supervisor's Zenoh session is the rig's router. A flood that it forwards to the services
(bench/rt_flood_landing.py) fills the queues of its links, and a put of its own waits behind them
(congestion control BLOCK): one `service.died` event took 0.36 s and 1.23 s in two such runs, during
which the supervisor handled no other exit and judged no liveliness token. The sender keeps the order
of the puts and drops none; the supervisor drains it before it stops the recorder.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any


class Sender:
    def __init__(self, bus: Any) -> None:
        self._bus = bus
        self._queue: deque[tuple[str, bytes, bytes | None]] = deque()
        self._cv = threading.Condition()
        self.busy_since = 0.0  # monotonic start of the put under way; 0: none
        self._closed = False
        self.failed = 0  # puts that raised (a closing session); counted, never raised to the caller
        self._thread = threading.Thread(target=self._run, name="rig-events", daemon=True)
        self._thread.start()

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        with self._cv:
            self._queue.append((key, payload, attachment))
            self._cv.notify_all()

    def backlog(self) -> int:
        """Puts queued or under way."""
        with self._cv:
            return len(self._queue) + (self.busy_since > 0)

    def drain(self, timeout: float) -> bool:
        """Until every queued put is done (True), or `timeout` s (False)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._queue or self.busy_since:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def close(self, timeout: float) -> bool:
        """Drain (at most `timeout` s), then end the thread; True when nothing was left unsent."""
        done = self.drain(timeout)
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        return done

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                item = self._queue.popleft()
                self.busy_since = time.monotonic()
            try:
                self._bus.put(*item)
            except Exception:  # the session is closing: nothing to deliver to
                self.failed += 1
            finally:
                with self._cv:
                    self.busy_since = 0.0
                    self._cv.notify_all()
