"""Command-line tools that join a running rig at zenoh.endpoint: rig cmd, rig echo."""

from __future__ import annotations

import json
import random
import sys
import threading
import time
from dataclasses import fields, is_dataclass
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_time
from protocol.topics import COMMAND_RESULT, GROUND_COMMAND, topic_for
from rig.runtime import clock, wire
from rig.runtime.transport import open_bus

PHASE_COMMANDS = ("hover", "land", "abort", "resume", "set")


def to_plain(msg: Any, max_bytes: int = 16) -> Any:
    """A message as JSON-friendly data (byte arrays shortened)."""
    if is_dataclass(msg):
        return {f.name: to_plain(getattr(msg, f.name), max_bytes) for f in fields(msg)}
    if isinstance(msg, bytes | bytearray | memoryview):
        b = bytes(msg)
        return f"<{len(b)} bytes>" if len(b) > max_bytes else list(b)
    if isinstance(msg, list | tuple):
        return [to_plain(x, max_bytes) for x in msg]
    return msg


LINK_SETTLE = 0.5  # (s) a link command is repeated this long after its answer (send_command)


def send_command(cfg: dict[str, Any], command: str, args: list[str], timeout: float = 3.0,
                 source: str = "rig-cmd") -> int:
    """Publish a GroundCommand and print the answer; exit code 0 when accepted."""
    if command == "link" and (not args or "=" in args[0]):
        print("rig cmd link: expected TOPIC KEY=VALUE...", file=sys.stderr)
        return 2
    bus = open_bus(cfg, tool=True)
    try:
        cid = random.randrange(1, 2**31)
        answers: list[Any] = []
        got = threading.Event()

        def on_result(key: str, payload: bytes, att: bytes | None) -> None:
            try:
                res = codec.decode(m.CommandResult, payload)
            except codec.DecodeError:
                return
            if res.id == cid:
                answers.append(res)
                got.set()

        bus.subscribe(COMMAND_RESULT, on_result)
        cmd = m.GroundCommand(header=m.Header(stamp=to_time(clock.now_ns())), id=cid, source=source,
                              command=command, args=list(args))
        payload = codec.encode(cmd)
        deadline = time.monotonic() + timeout
        # Re-send until answered: the first put may precede route propagation to the rig.
        seq = 0
        while not got.is_set() and time.monotonic() < deadline:
            seq += 1
            if seq == 1 or seq % 10 == 0:
                bus.put(GROUND_COMMAND, payload, wire.attach(source, GROUND_COMMAND, cid, clock.now_ns()))
            got.wait(0.05)
        if command == "link" and answers:
            # The supervisor answers a link command, but in real time each subscriber applies it,
            # silently: the first put may have reached the supervisor (beside the router) before
            # the routes to the services were up. Repeat it a little (they skip a repeated id).
            settle = time.monotonic() + LINK_SETTLE
            while time.monotonic() < settle:
                bus.put(GROUND_COMMAND, payload, wire.attach(source, GROUND_COMMAND, cid, clock.now_ns()))
                time.sleep(0.1)
        if not answers:
            print(f"rig cmd {command}: no answer within {timeout} s (is a rig running at "
                  f"{cfg['zenoh']['endpoint']}?)", file=sys.stderr)
            return 3
        res = answers[0]
        print(f"{'accepted' if res.accepted else 'refused'} by {res.source}: {res.message}")
        return 0 if res.accepted else 1
    finally:
        bus.close()


def echo(cfg: dict[str, Any], topic: str, count: int = 0, timeout: float = 0.0) -> int:
    try:
        cls = m.message_class(topic_for(topic).type)
    except KeyError as exc:
        print(f"rig echo: {exc}", file=sys.stderr)
        return 2
    bus = open_bus(cfg, tool=True)
    done = threading.Event()
    n = [0]
    lock = threading.Lock()

    def on_data(key: str, payload: bytes, att: bytes | None) -> None:
        try:
            msg = codec.decode(cls, payload)
        except codec.DecodeError as exc:
            print(json.dumps({"topic": key, "error": str(exc)}), flush=True)
            return
        meta = wire.unpack(att, key)
        with lock:
            if done.is_set():
                return
            print(json.dumps({"topic": key, "src": meta.src if meta else None,
                              "seq": meta.seq if meta else None, "msg": to_plain(msg)}), flush=True)
            n[0] += 1
            if count and n[0] >= count:
                done.set()

    try:
        bus.subscribe(topic, on_data)
        done.wait(timeout if timeout > 0 else None)
    except KeyboardInterrupt:
        pass
    finally:
        done.set()
        bus.close()
    return 0 if (not count or n[0] >= count) else 1
