"""`rig up --in-process`: every service's node in the supervisor's process, on the in-memory bus
(rig.runtime.transport.MemoryBus); the lockstep master steps them inline. Same results in lockstep."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any

from protocol import codec
from protocol import messages as m
from protocol.topics import EVENTS
from rig.runtime.lockstep import InlineStepper, Master
from rig.services import setup_function, stop_order

if TYPE_CHECKING:
    from rig.supervise.supervisor import Supervisor


def run_in_process(sup: Supervisor) -> None:
    from rig.runtime.node import Node
    from rig.runtime.transport import MemoryBus, MemoryHub

    hub = MemoryHub()
    sup.bus = MemoryBus(hub)
    nodes: dict[str, Node] = {}
    threads: list[threading.Thread] = []
    node_stop = threading.Event()
    try:
        for name in sup.services:
            lock = sup.lockstep and name in sup.participants
            node = Node(name, sup.cfg, MemoryBus(hub), lockstep=lock)
            setup_function(name)(node)
            node.start()
            nodes[name] = node
        sup.event("rig.up", f"services up: {', '.join(sup.services)}")
        for name, node in nodes.items():
            if not (sup.lockstep and name in sup.participants):
                th = threading.Thread(target=node.run_realtime, args=(node_stop,), daemon=True,
                                      name=name)
                th.start()
                threads.append(th)
        if sup.lockstep:
            inline = InlineStepper(nodes)
            master = Master(sup.cfg, sup.participants, inline, sup.bus)
            sup._trace_steps(inline)
            sup.result = master.run(float(sup.cfg["run"]["duration"]), stop=sup.stop)
            sup.stop_reason = sup.result.stop_reason
            sup._write_step_profile(inline)
        else:
            wait_in_process_realtime(sup, nodes)
    finally:
        node_stop.set()
        for th in threads:
            th.join(5.0)
        for name in stop_order(list(nodes)):
            nodes[name].close()

def wait_in_process_realtime(sup: Supervisor, nodes: dict[str, Any]) -> None:
    stop_requested = threading.Event()

    def on_event(key: str, payload: bytes, att: bytes | None) -> None:
        ev = codec.decode(m.Event, payload)
        if ev.code == "run.stop_requested":
            sup.stop_reason = ev.text
            stop_requested.set()

    sup.bus.subscribe(EVENTS, on_event)
    deadline = time.monotonic() + float(sup.cfg["run"]["duration"])
    while not sup.stop.is_set() and not stop_requested.is_set() and time.monotonic() < deadline:
        stop_requested.wait(0.05)
    sup.stop_reason = sup.stop_reason or ("interrupted" if sup.stop.is_set() else "duration")
