"""The process side of an adapter: one real-time rig node on the rig's Zenoh endpoint.

`run_node(name, cfg, setup)` opens the session (zenoh_config with the adapter's name, so that
services.NAME.zenoh_config is not needed: zenoh.config applies), builds the node, lets `setup(node,
ctx)` declare publishers, subscriptions, timers and start its device threads, and runs the executor
until SIGTERM / SIGINT or `ctx.finish(code)` (e.g. the end of a video file).
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol.interface import ServiceInterface
from rig.runtime.logs import setup_logging
from rig.runtime.node import Node
from rig.runtime.transport import open_bus


@dataclass
class AdapterContext:
    stop: threading.Event = field(default_factory=threading.Event)
    exit_code: int = 0
    threads: list[threading.Thread] = field(default_factory=list)

    def finish(self, code: int = 0, reason: str = "") -> None:
        if not self.stop.is_set():
            self.exit_code = code
            if reason:
                logging.getLogger("rig.adapter").log(logging.INFO if code == 0 else logging.ERROR, "%s", reason)
        self.stop.set()

    def thread(self, target: Callable[[], None], name: str) -> threading.Thread:
        """A device thread; an exception in it ends the adapter with exit code 1."""

        def run() -> None:
            try:
                target()
            except Exception as exc:
                logging.getLogger("rig.adapter").exception("%s failed", name)
                self.finish(1, f"{name}: {exc}")

        th = threading.Thread(target=run, name=name, daemon=True)
        self.threads.append(th)
        return th


def run_node(name: str, cfg: dict[str, Any], setup: Callable[[Node, AdapterContext], None],
             interface: ServiceInterface) -> int:
    """`interface`: what the adapter declares (protocol.interface), under whatever name it runs."""
    setup_logging(name)
    ctx = AdapterContext()

    def on_signal(signum: int, _frame: object) -> None:
        ctx.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    bus = open_bus(cfg, service=name)
    try:
        node = Node(name, cfg, bus, lockstep=False, interface=dataclasses.replace(interface, name=name))
        setup(node, ctx)
        node.start()
        for th in ctx.threads:
            th.start()
        logging.getLogger("rig").info("%s up at %s", name, cfg["zenoh"]["endpoint"])
        try:
            node.run_realtime(ctx.stop)
        finally:
            ctx.stop.set()
            for th in ctx.threads:
                th.join(2.0)
            node.close()
    finally:
        bus.close()
    return ctx.exit_code
