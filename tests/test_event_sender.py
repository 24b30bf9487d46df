"""The supervisor's real-time puts go out from a thread of their own (rig.supervise.event_sender): a link
whose queue is full holds that thread, never the supervisor. Real Zenoh: the supervisor's router
session, and a subscriber in another process that is frozen (SIGSTOP) so that its link fills."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from protocol.topics import EVENTS
from rig.config import defaults
from rig.runtime.transport import ZenohBus, zenoh_config
from rig.supervise.event_sender import Sender
from tests.conftest import ROOT, endpoint


def _subscriber(ep: str) -> subprocess.Popen[str]:
    code = textwrap.dedent(f"""
        import sys, time
        from protocol.topics import EVENTS
        from rig.config import defaults
        from rig.runtime.transport import ZenohBus, zenoh_config
        cfg = defaults(); cfg["zenoh"]["endpoint"] = {ep!r}
        bus = ZenohBus(zenoh_config(cfg, tool=True))
        bus.subscribe(EVENTS, lambda key, payload, att: None)
        print("ready", flush=True)
        sys.stdin.read()  # until the test closes it
        bus.close()
    """)
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)


def test_a_full_link_holds_the_sender_thread_not_the_caller() -> None:
    ep = endpoint()
    cfg = defaults()
    cfg["zenoh"]["endpoint"] = ep
    cfg["zenoh"]["lease_ms"] = 10_000  # the frozen subscriber keeps its link (and its full queue) for 10 s
    bus = ZenohBus(zenoh_config(cfg, listen=True))
    sub = _subscriber(ep)
    try:
        assert sub.stdout is not None and sub.stdout.readline().strip() == "ready"
        assert bus.wait_matching(EVENTS, 30.0), "the subscriber never matched"
        sender = Sender(bus)
        os.kill(sub.pid, signal.SIGSTOP)
        payload = b"x" * 65_536
        longest = 0.0
        # 40 MB for a subscriber that reads nothing: more than its link's queue and socket buffers take.
        for _ in range(640):
            t = time.monotonic()
            sender.put(EVENTS, payload, None)
            longest = max(longest, time.monotonic() - t)
        # Watch the thread stay held by the full link for 2 s (Zenoh closes a link blocked for 5 s:
        # queue/congestion_control/block/wait_before_close).
        left = []
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            left.append(sender.backlog())
            time.sleep(0.05)  # (sampling a counter)
        held = time.monotonic() - sender.busy_since if sender.busy_since else 0.0
        print(f"longest put by the caller {longest * 1e3:.2f} ms; puts left over 2 s: {left[0]} -> {left[-1]}; "
              f"the put under way has waited {held:.2f} s")
        assert min(left) > 0 and held > 1.0, (left, held)  # one put waited for the full link: the caller did not
        assert longest < 0.05, longest
        os.kill(sub.pid, signal.SIGCONT)
        assert sender.close(60.0), f"{sender.backlog()} puts never went out"
        assert sender.failed == 0
    finally:
        os.kill(sub.pid, signal.SIGCONT)
        sub.communicate("", timeout=30)
        bus.close()
