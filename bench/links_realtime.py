"""Real-time link shaping accuracy: 50 ms latency injected on a 15 Hz topic, across two processes.

The publisher process runs a 15 Hz timer on rig/flow; the subscriber node (another process, its
own Zenoh session) shapes the link with 50 ms and records when each message is delivered to its
callback. Reports the median and p99 of |delivery - (publication + 50 ms)| and the delivered rate.

    .venv/bin/python bench/links_realtime.py [--seconds 20]
Goals (issue 2): median <= 0.5 ms, p99 <= 2 ms, rate within 0.5 % of 15 Hz.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from protocol import messages as m
from protocol.stamps import to_ns
from protocol.topics import FLOW
from rig.config import load
from rig.runtime.declared import ad_hoc
from rig.runtime.node import Node
from rig.runtime.transport import open_bus

LATENCY_MS = 50.0
RATE_HZ = 15.0


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def publisher(endpoint: str, seconds: float) -> None:
    cfg = load(None, [f'zenoh.endpoint="{endpoint}"', "run.clock=realtime"])
    bus = open_bus(cfg)
    node = Node("flow-estimator", cfg, bus, lockstep=False,
                interface=ad_hoc("flow-estimator", outputs=(FLOW,), timers={"flow": RATE_HZ}))
    pub = node.publisher(FLOW)
    node.timer("flow", lambda: pub.publish(m.OpticalFlow(header=m.Header(stamp=node.stamp()))))
    node.start()
    stop = threading.Event()
    threading.Timer(seconds, stop.set).start()
    try:
        node.run_realtime(stop)
    finally:
        bus.close()


def run(seconds: float = 20.0) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = load(None, [f'zenoh.endpoint="{endpoint}"', "run.clock=realtime",
                      f'links=[{{topic="rig/flow", subscriber="controller", latency_ms={LATENCY_MS}}}]'])
    router = open_bus(cfg, listen=True)
    bus = open_bus(cfg)
    node = Node("controller", cfg, bus, lockstep=False, interface=ad_hoc("controller", inputs=(FLOW,)))
    errors: list[float] = []
    deliveries: list[int] = []

    def on_flow(msg: Any) -> None:
        now = time.time_ns()  # when the callback runs, against publication + injected latency
        errors.append((now - (to_ns(msg.header.stamp) + LATENCY_MS * 1e6)) / 1e6)
        deliveries.append(now)

    node.subscribe("rig/flow", on_flow)
    node.start()
    stop = threading.Event()
    th = threading.Thread(target=node.run_realtime, args=(stop,), daemon=True)
    th.start()
    pub = subprocess.Popen([sys.executable, __file__, "--role", "pub", "--endpoint", endpoint,
                            "--seconds", str(seconds)])
    pub.wait(seconds + 30)
    stop.set()
    th.join(5)
    bus.close()
    router.close()
    err = np.abs(np.array(errors[1:]))
    t = np.array(deliveries[1:]) / 1e9
    rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 2 else float("nan")
    return {"samples": len(err), "latency_ms": LATENCY_MS, "rate_hz_nominal": RATE_HZ,
            "median_error_ms": float(np.median(err)), "p99_error_ms": float(np.percentile(err, 99)),
            "max_error_ms": float(err.max()), "rate_hz_measured": float(rate),
            "rate_error_pct": float(100 * (rate - RATE_HZ) / RATE_HZ)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--role", default="bench")
    ap.add_argument("--endpoint")
    args = ap.parse_args()
    if args.role == "pub":
        publisher(args.endpoint, args.seconds)
        return
    print(json.dumps(run(args.seconds), indent=2))


if __name__ == "__main__":
    main()
