"""Typed publish/subscribe round trip over Zenoh against raw zenoh-python, side by side.

Two processes on loopback through a router session: the echo process answers every ping. Typed:
rig Nodes publish/subscribe protocol messages (CDR encode, runtime header, decode, callback).
Raw: zenoh-python put/subscribe of the very same bytes. Alternating batches, medians, ratio.

    .venv/bin/python bench/roundtrip.py [--n 2000]
Goal (issue 9): typed <= 1.15 x raw, for a small message and a 320x240 image.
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
import zenoh

from protocol import codec
from protocol import messages as m
from rig.config import load
from rig.runtime import wire
from rig.runtime.declared import ad_hoc
from rig.runtime.node import Node
from rig.runtime.transport import MemoryBus, MemoryHub, open_bus

KINDS = ("small", "image")
# The rig's publishers block rather than drop (lockstep must not lose a message): the raw baseline
# uses the same congestion control, so the ratio measures the rig's own cost.
CC = zenoh.CongestionControl.BLOCK


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sample(kind: str) -> Any:
    if kind == "small":
        return m.OpticalFlow(header=m.Header(frame_id="world_ned"), w=m.Vector3(x=0.1, y=-0.2, z=0.3), quality=1.0)
    return m.Image(header=m.Header(frame_id="camera_optical"), height=240, width=320, encoding="mono8", step=320,
                   data=bytes(320 * 240))



def _cfg(endpoint: str) -> dict[str, Any]:
    cfg = load(None, [f'zenoh.endpoint="{endpoint}"', "run.clock=realtime"])
    sys.setswitchinterval(float(cfg["run"]["switch_interval_ms"]) / 1e3)  # as in the rig's processes
    return cfg


def echo(endpoint: str) -> None:
    cfg = _cfg(endpoint)
    bus = open_bus(cfg)
    node = Node("controller", cfg, bus, lockstep=False, interface=_echo_interface())
    pubs = {k: node.publisher(f"bench/typed/{k}/pong") for k in KINDS}
    _trust(node, "ping", "flow-estimator")
    for kind in KINDS:
        node.subscribe(f"bench/typed/{kind}/ping", lambda msg, k=kind: pubs[k].publish(msg))
    raw_pubs = {k: bus.session.declare_publisher(f"bench/raw/{k}/pong", congestion_control=CC,
                                                  reliability=zenoh.Reliability.RELIABLE) for k in KINDS}
    subs = [bus.session.declare_subscriber(f"bench/raw/{k}/ping",
                                           lambda s, k=k: raw_pubs[k].put(s.payload.to_bytes(),
                                                                          attachment=s.attachment))
            for k in KINDS]
    node.start()
    stop = threading.Event()
    try:
        node.run_realtime(stop, until_ns=time.time_ns() + 600 * 10**9)
    finally:
        del subs
        bus.close()


def _register_topics() -> None:
    from protocol import topics

    for kind in KINDS:  # bench topics, typed like the rig topics they stand for
        for side in ("ping", "pong"):
            key = f"bench/typed/{kind}/{side}"
            topics.BY_KEY[key] = topics.Topic(key, sample(kind).__msgtype__, 0, "-", "benchmark")


def _trust(node: Any, side: str, publisher: str) -> None:
    """The pings' (pongs') publisher is the topics' own, as flow-estimator is rig/flow's: without this the
    admission layer treats it as a stranger, and the hop measured its refusal (rig.runtime.admission)."""
    node._admission._declared.update({f"bench/typed/{k}/{side}": frozenset({publisher}) for k in KINDS})


def _echo_interface() -> Any:
    return ad_hoc("controller", inputs=tuple(f"bench/typed/{k}/ping" for k in KINDS),
                  outputs=tuple(f"bench/typed/{k}/pong" for k in KINDS))


class _InlineBus(MemoryBus):
    direct_delivery = True  # as ZenohBus: a due message is delivered in the receiving thread


def runtime_hop(n: int = 3000) -> dict[str, Any]:
    """The runtime's own work for one hop of the echo, without a transport: header, link shaper,
    duplicate filter, decode, validation, callback, encode, header, put (into an in-memory bus with
    no subscriber). Hot: back to back. Cold: with 8 MB of memory and some unrelated Python run
    between two hops, as a process between two messages goes through Zenoh's code and other
    processes take the core, which evicts the interpreter's working set from the caches."""
    _register_topics()
    cfg = load(None, ["run.clock=realtime"])
    node = Node("controller", cfg, _InlineBus(MemoryHub()), lockstep=False, interface=_echo_interface())
    for kind in KINDS:
        pub = node.publisher(f"bench/typed/{kind}/pong")
        node.subscribe(f"bench/typed/{kind}/ping", lambda msg, p=pub: p.publish(msg))
    _trust(node, "ping", "flow-estimator")
    node.start()
    node._realtime_exec().running = True  # deliver in this thread, as run_realtime's node does on Zenoh's threads
    junk = np.ones(1 << 20)
    seq = 0

    def evict() -> None:
        junk.sum()
        scratch = {i: str(i) for i in range(3000)}
        del scratch

    out: dict[str, Any] = {}
    for kind in KINDS:
        payload = codec.encode(sample(kind))
        key = f"bench/typed/{kind}/ping"
        for label, between in (("hot", None), ("cold", evict)):
            times = []
            for _ in range(n):
                if between is not None:
                    between()
                seq += 1
                att = wire.attach("flow-estimator", key, seq, time.time_ns())
                t0 = time.perf_counter_ns()
                node._on_data(key, payload, att)
                times.append(time.perf_counter_ns() - t0)
            out[f"{kind}_{label}_us"] = float(np.median(times)) / 1e3
    return out


def run(n: int = 2000) -> dict[str, Any]:
    _register_topics()
    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = _cfg(endpoint)
    router = open_bus(cfg, listen=True)
    child = subprocess.Popen([sys.executable, __file__, "--role", "echo", "--endpoint", endpoint])
    bus = open_bus(cfg)
    node = Node("flow-estimator", cfg, bus, lockstep=False, interface=ad_hoc(
        "flow-estimator", inputs=tuple(f"bench/typed/{k}/pong" for k in KINDS),
        outputs=tuple(f"bench/typed/{k}/ping" for k in KINDS)))
    got = threading.Event()
    _trust(node, "pong", "controller")
    for kind in KINDS:
        node.subscribe(f"bench/typed/{kind}/pong", lambda msg: got.set())
    typed_pubs = {k: node.publisher(f"bench/typed/{k}/ping") for k in KINDS}
    raw_pubs = {k: bus.session.declare_publisher(f"bench/raw/{k}/ping", congestion_control=CC,
                                                  reliability=zenoh.Reliability.RELIABLE) for k in KINDS}
    raw_subs = [bus.session.declare_subscriber(f"bench/raw/{k}/pong", lambda s: got.set()) for k in KINDS]
    node.start()
    stop = threading.Event()
    th = threading.Thread(target=node.run_realtime, args=(stop,), daemon=True)
    th.start()
    results: dict[str, Any] = {}
    try:
        for kind in KINDS:
            msg = sample(kind)
            payload = codec.encode(msg)
            att = b"\x00" * 17 + b"flow-estimator"

            def typed(msg: Any = msg, kind: str = kind) -> None:
                typed_pubs[kind].publish(msg)

            def raw(payload: bytes = payload, kind: str = kind, att: bytes = att) -> None:
                raw_pubs[kind].put(payload, attachment=att)

            times: dict[str, list[float]] = {"typed": [], "raw": []}
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not got.is_set():  # warm up: routes and matching
                got.clear()
                typed()
                got.wait(0.2)
                raw()
                got.wait(0.2)
            for i in range(n):
                for name, send in (("typed", typed), ("raw", raw)) if i % 2 else (("raw", raw), ("typed", typed)):
                    got.clear()
                    t0 = time.perf_counter()
                    send()
                    if not got.wait(2.0):
                        raise RuntimeError(f"{kind} {name}: no answer")
                    times[name].append(time.perf_counter() - t0)
            med = {k: float(np.median(v)) * 1e6 for k, v in times.items()}
            results[kind] = {"typed_us": med["typed"], "raw_us": med["raw"], "ratio": med["typed"] / med["raw"],
                             "p90_typed_us": float(np.percentile(times["typed"], 90)) * 1e6,
                             "p90_raw_us": float(np.percentile(times["raw"], 90)) * 1e6, "n": n}
        hop = runtime_hop()
        for kind in KINDS:
            results[kind]["runtime_hop_hot_us"] = hop[f"{kind}_hot_us"]
            results[kind]["runtime_hop_cold_us"] = hop[f"{kind}_cold_us"]
    finally:
        stop.set()
        child.kill()
        child.wait()
        del raw_subs
        bus.close()
        router.close()
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--role", default="bench")
    ap.add_argument("--endpoint")
    args = ap.parse_args()
    if args.role == "echo":
        _register_topics()
        echo(args.endpoint)
        return
    print(json.dumps(run(args.n), indent=2))


if __name__ == "__main__":
    main()
