"""Operator commands (rig/ground/command) at a node: repeats ignored, `link` applied to the node's own
link shapers in real time, the rest handed to the service's handler and answered."""

from __future__ import annotations

from typing import TYPE_CHECKING

from protocol import codec
from protocol import messages as m
from protocol.topics import COMMAND_RESULT
from rig.runtime.links import parse_link_command

if TYPE_CHECKING:
    from rig.runtime.node import Node


def run_command(node: Node, key: str, payload: bytes, src: str | None = None) -> bool:
    """Run an operator command; False when it does not decode."""
    try:
        cmd = codec.decode(m.GroundCommand, payload)
    except codec.DecodeError as exc:
        node.reject(key, "decode", str(exc), src)
        return False
    ident = (cmd.source, cmd.id)
    if ident in node._seen_commands:
        return True  # senders repeat a command until it is answered
    node._seen_commands.add(ident)
    if cmd.command == "link":
        apply_link_command(node, cmd)
        return True
    if node._command_handler is None:
        return True
    args: dict[str, str] = {}
    for a in cmd.args:
        k, _, v = a.partition("=")
        args[k.strip()] = v.strip()
    try:
        result = node._command_handler(cmd.command, args)
    except Exception as exc:  # a bad command must not take the service down
        result = (False, f"{cmd.command} failed: {exc}")
    if result is None:
        return True
    accepted, message = result
    if node._results_pub is None:
        node._results_pub = node.publisher(COMMAND_RESULT)
    node._results_pub.publish(m.CommandResult(
        header=m.Header(stamp=node.stamp()), id=cmd.id, source=node.name, accepted=accepted,
        message=message))
    node.event("command." + ("accepted" if accepted else "refused"), message,
               level=20 if accepted else 30, command=cmd.command, id=cmd.id)
    return True

def apply_link_command(node: Node, cmd: m.GroundCommand) -> None:
    """Real time: each subscriber shapes its own links. (Lockstep: the master does.)"""
    if node.lockstep:
        return
    try:
        lc = parse_link_command(cmd.args)
        node.links.set(lc.topic, lc.subscriber, **lc.changes)
    except ValueError as exc:  # the supervisor answers the sender with the same reason
        node.log.warning("link command refused: %s", exc)

