"""`rig up --in-process`: every service's node in the supervisor's process, on the in-memory bus
(rig.runtime.transport.MemoryBus); the lockstep master steps them inline. Same results in lockstep.
Lockstep: the observers (recorder, ground station) in a forked child fed by that bus
(rig.supervise.sink_process), where the process can fork (run.fork_start)."""

from __future__ import annotations

import logging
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

log = logging.getLogger("rig.supervisor")


def run_in_process(sup: Supervisor) -> None:
    from rig.runtime.node import Node
    from rig.runtime.transport import MemoryBus, MemoryHub

    hub = MemoryHub()
    sup.bus = MemoryBus(hub)
    nodes: dict[str, Node] = {}
    threads: list[threading.Thread] = []
    node_stop = threading.Event()
    sink = _start_sink(sup, hub)
    feed = _ReadBack.start(sup, hub) if sink is not None else None
    try:
        for name in sup.services:
            if sink is not None and name in sink.names:
                continue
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
        for node in nodes.values():
            node.wake()  # its executor sees the stop now, not at its next timer or its 0.2 s poll
        for th in threads:
            th.join(5.0)
        for name in stop_order(list(nodes)):
            nodes[name].close()
        if feed is not None:  # decoded here while the child writes out its backlog
            sup.messages = feed.messages()
        if sink is not None:
            problem = sink.close(float(sup.cfg["run"]["stop_timeout"]) + 60.0)
            if problem:
                sup.failed.append(problem)


class _ReadBack:
    """What the summary and the caller (Supervisor.read_back) read from the recording, taken from the
    bus as it is published: with the recorder in a child, the parent decodes it while the child
    finishes rig.mcap, instead of reading the file after. Per topic in the recording's order (log
    time, publisher, sequence number); what does not decode is left out, as messages_of does."""

    def __init__(self, topics: list[str]) -> None:
        self.got: dict[str, list[tuple[bytes, bytes | None]]] = {t: [] for t in topics}

    @classmethod
    def start(cls, sup: Supervisor, hub: Any) -> _ReadBack | None:
        from rig.record.summary import SUMMARY_TOPICS
        from rig.runtime.transport import MemoryBus, key_matches

        topics = sorted({*SUMMARY_TOPICS, *sup.read_back})
        rc = sup.cfg["recorder"]
        if "recorder" not in sup.services or any(key_matches(p, t) for p in rc["exclude"] for t in topics):
            return None  # the recording is not all of it: read the file
        feed = cls(topics)
        bus = MemoryBus(hub)
        for topic in topics:
            bus.subscribe(topic, feed.on_data)
        return feed

    def on_data(self, key: str, payload: bytes, att: bytes | None) -> None:
        self.got[key].append((payload, att))

    def messages(self) -> dict[str, list[Any]]:
        from rig.runtime.gc_batch import long_lived

        with long_lived():  # (as messages_of: the decoded messages live to the end of the run)
            return {topic: self._decoded(topic, rows) for topic, rows in self.got.items()}

    @staticmethod
    def _decoded(topic: str, rows: list[tuple[bytes, bytes | None]]) -> list[Any]:
        from protocol.topics import topic_for
        from rig.runtime import wire

        cls = m.message_class(topic_for(topic).type)
        keyed = []
        for i, (_payload, att) in enumerate(rows):
            meta = wire.unpack(att, topic)
            keyed.append(((max(meta.pub_ns, 0), meta.src, meta.seq) if meta is not None else (0, "", 0), i))
        decoded = []
        for _key, i in sorted(keyed):
            try:
                decoded.append(codec.decode(cls, rows[i][0]))
            except codec.DecodeError:
                continue
        return decoded


def _start_sink(sup: Supervisor, hub: Any) -> Any:
    """Lockstep: the observers in a child process (rig.supervise.sink_process), where a fork is safe."""
    if not (sup.lockstep and sup.cfg["run"]["fork_start"]):
        return None
    from rig.services import interface
    from rig.supervise import forked, sink_process

    names = [n for n in sup.services if interface(n).observer and n not in sup.participants]
    why = forked.why_not()
    if not names or why:
        if names:
            log.info("observers in the supervisor's process, not forked: %s", why)
        return None
    sink = sink_process.start(names, sup.cfg, hub)
    log.info("observers in a child process (pid %d): %s", sink.pid, ", ".join(names))
    return sink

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
