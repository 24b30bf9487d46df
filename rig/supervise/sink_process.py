"""`rig up --in-process`, lockstep: the observers (the recorder, the ground station: services that
publish nothing, protocol.interface ServiceInterface.observer) in a forked child fed through a pipe,
off the loop's interpreter.

In the supervisor's process they shared one interpreter lock with the stepped nodes: the recorder's
checks and writes and the ground station's Rerun logging ran on the loop's critical path, and the
ground station's Rerun import (0.4 s) before the first step. The child runs them on another core.

The parent forwards every message of its bus (rig/**, in publication order) through a queue and a
writer thread into the pipe; the child puts them on a bus of its own, where the observers' nodes
subscribe as they would in the parent. The queue is bounded (QUEUE_BYTES): a child that falls that
far behind holds the publisher back; nothing is dropped. At the end the parent closes the pipe; the
child delivers what it has read, closes the nodes (the recorder finishes rig.mcap) and exits; the
parent waits for that before the summary reads the recording.
"""

from __future__ import annotations

import atexit
import logging
import os
import signal
import struct
import threading
import time
import traceback
from collections import deque
from typing import Any

from protocol.topics import ALL
from rig.runtime import wire

QUEUE_BYTES = 64 << 20  # what the parent holds for a child that has not read it yet
BATCH_BYTES = 256 << 10  # the writer is woken when this much is queued ...
TICK_S = 0.02  # ... or after this long
FRAME = struct.Struct("<HII")  # key length (| ENCODED), payload length, attachment length (NO_ATT: None)
NO_ATT = 0xFFFFFFFF
# The key length's top bit: the payload was encoded by the parent's runtime from a typed message
# (rig.runtime.wire.Encoded). The child marks it again, so that its recorder trusts it as the parent's
# would: without the mark it decoded and re-encoded every payload, images included, to check it (half
# of the child's CPU in a vision landing, on the core next to the loop's).
ENCODED = 0x8000

log = logging.getLogger("rig.supervisor")


class SinkProcess:
    """The parent's side: a subscriber of everything, a queue, a writer thread, the child's pid."""

    def __init__(self, names: list[str], pid: int, wfd: int) -> None:
        self.names = names
        self.pid = pid
        self._wfd = wfd
        self._q: deque[bytes] = deque()
        self._bytes = 0
        self._cv = threading.Condition()
        self._closed = False
        self._broken = False
        self._writer = threading.Thread(target=self._write_loop, daemon=True, name="sink-feed")
        self._writer.start()

    def on_data(self, key: str, payload: bytes, att: bytes | None) -> None:
        frame = encode_frame(key, payload, att)
        with self._cv:
            while self._bytes > QUEUE_BYTES and not self._broken:
                self._cv.wait(0.1)
            if self._broken:
                return  # the child is gone: its exit code says so (close)
            self._q.append(frame)
            self._bytes += len(frame)
            if self._bytes >= BATCH_BYTES:  # else the writer's next tick: a wake-up per message would hand
                self._cv.notify_all()  # the interpreter lock back and forth with the loop's thread

    def _write_loop(self) -> None:
        while True:
            with self._cv:
                while not self._closed and self._bytes < BATCH_BYTES:
                    self._cv.wait(TICK_S)
                    if self._q:
                        break
                if not self._q:
                    break
                batch = b"".join(self._q)
                self._q.clear()
                self._bytes = 0
                self._cv.notify_all()
            view = memoryview(batch)
            try:
                while view:
                    view = view[os.write(self._wfd, view):]
            except OSError:  # the child exited early (EPIPE)
                with self._cv:
                    self._broken = True
                    self._q.clear()
                    self._cv.notify_all()
                break
        os.close(self._wfd)

    def close(self, timeout: float) -> str:
        """End of the feed; the child finishes and exits. "" when it exited cleanly, else what went wrong."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._writer.join()
        deadline = time.monotonic() + timeout
        while True:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                code = os.waitstatus_to_exitcode(status)
                return "" if code == 0 else f"{', '.join(self.names)} (pid {self.pid}) exited with code {code}"
            if time.monotonic() > deadline:
                break
            time.sleep(0.005)  # polling a child's exit: nothing else to wait on
        os.kill(self.pid, signal.SIGKILL)
        os.waitpid(self.pid, 0)
        return f"{', '.join(self.names)} (pid {self.pid}) not done {timeout:.1f} s after the run: killed"


def encode_frame(key: str, payload: bytes, att: bytes | None) -> bytes:
    k = key.encode()
    if len(k) >= ENCODED:
        raise ValueError(f"key of {len(k)} bytes: at most {ENCODED - 1}")
    klen = len(k) | (ENCODED if type(payload) is wire.Encoded else 0)
    return b"".join((FRAME.pack(klen, len(payload), NO_ATT if att is None else len(att)), k, payload, att or b""))


def start(names: list[str], cfg: dict[str, Any], hub: Any) -> SinkProcess:
    """Fork the child that runs the observers `names`, and feed it everything published on `hub`.
    Only where rig.supervise.forked.why_not() allows a fork, before any other node exists."""
    from rig.runtime.transport import MemoryBus

    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child (the tests see its outputs)
        os.close(wfd)
        _child(names, cfg, rfd)
    os.close(rfd)
    sink = SinkProcess(names, pid, wfd)
    MemoryBus(hub).subscribe(ALL, sink.on_data)
    return sink


def _child(names: list[str], cfg: dict[str, Any], rfd: int) -> None:
    """Never returns (os._exit: the supervisor's stack above is not the child's)."""
    from rig.runtime.node import Node
    from rig.runtime.transport import MemoryBus, MemoryHub
    from rig.services import setup_function, stop_order

    code = 1
    try:
        # Ctrl-C is the parent's to handle: it ends the feed, and the child ends with it.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        atexit._clear()
        hub = MemoryHub()
        nodes = {}
        for name in names:
            node = Node(name, cfg, MemoryBus(hub), lockstep=False)
            setup_function(name)(node)  # its node module imported here (Rerun's starts threads: never in the parent)
            node.start()
            nodes[name] = node
        stops = {name: threading.Event() for name in names}
        threads = [threading.Thread(target=node.run_realtime, args=(stops[name],), name=name)
                   for name, node in nodes.items()]
        for th in threads:
            th.start()
        try:
            _read_feed(rfd, MemoryBus(hub))
        finally:
            for name, node in nodes.items():  # after what was delivered before it: each runs its queue in order
                node.call_soon(stops[name].set)
            for th in threads:
                th.join()
            for name in stop_order(list(nodes)):
                nodes[name].close()
        code = 0
    except BaseException:
        traceback.print_exc()
    finally:
        try:
            threading._shutdown()  # type: ignore[attr-defined]  # (the interpreter's own exit step)
            atexit._run_exitfuncs()
            logging.shutdown()
        finally:
            os._exit(code)


def _read_feed(rfd: int, bus: Any) -> None:
    buf = bytearray()
    try:
        while True:
            chunk = os.read(rfd, 1 << 20)
            if not chunk:
                return
            buf += chunk
            off, n = 0, len(buf)
            while n - off >= FRAME.size:
                flagged, plen, alen = FRAME.unpack_from(buf, off)
                klen = flagged & ~ENCODED
                p = off + FRAME.size
                end = p + klen + plen + (0 if alen == NO_ATT else alen)
                if end > n:
                    break
                payload = buf[p + klen:p + klen + plen]
                bus.put(buf[p:p + klen].decode(), wire.Encoded(payload) if flagged & ENCODED else bytes(payload),
                        None if alen == NO_ATT else bytes(buf[p + klen + plen:end]))
                off = end
            del buf[:off]
    finally:
        os.close(rfd)
