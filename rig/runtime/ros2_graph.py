"""The rig's side of the ROS 2 graph on one Zenoh session (issue 17).

- Keys: a contract topic (protocol.topics, not internal) travels under rmw_zenoh's data key
  `<domain>/rig/vehicle/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_<hash>`; the runtime's private
  plumbing (lockstep, parameters, liveliness, recorder flush) keeps its plain keys.
- Tokens: each node is a ROS 2 node (dashes become underscores) with rmw_zenoh liveliness tokens for
  itself and for each of its publishers and subscriptions.
- Names: the rig's own liveliness tokens (rig/alive/<service>, rig/name/<publisher>) name the rig's
  publishers (rig.runtime.wire); the ROS 2 tokens name the foreign ones.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from collections.abc import Iterable
from typing import Any

import zenoh

from protocol import ros2_names as rn
from protocol.topics import ALIVE, BY_KEY, REJECTED
from rig.runtime import wire

NAME = "rig/name/"  # a publisher that is not a node announces its name here (liveliness)
RIG_NAME_TOKENS = (f"{ALIVE}*", f"{NAME}*")


def contract_type(key: str) -> str | None:
    """The ROS 2 type of a contract topic, or None for the runtime's private keys."""
    t = BY_KEY.get(key)
    if t is None or t.internal or key == REJECTED:
        return None
    return t.type


class KeyMap:
    """Rig key <-> Zenoh key on one domain (cached both ways)."""

    def __init__(self, domain: int) -> None:
        self.domain = domain
        self.prefix = f"{domain}/"
        self._out: dict[str, str] = {}
        self._in: dict[str, str] = {}

    def zenoh_key(self, key: str) -> str:
        z = self._out.get(key)
        if z is None:
            type_name = contract_type(key)
            z = key if type_name is None else rn.data_key(self.domain, "/" + key, type_name)
            self._out[key] = z
            self._in[z] = key
        return z

    def patterns(self, pattern: str) -> list[str]:
        """The Zenoh key expressions of a rig subscription: an exact contract topic its data key; a
        wildcard both the private keys and every type's data keys under it."""
        if "*" not in pattern:
            return [self.zenoh_key(pattern)]
        # A trailing '**' covers the type and hash chunks as well (and '**/*' is not canonical).
        data = f"{self.prefix}{pattern}" if pattern.endswith("**") else f"{self.prefix}{pattern}/*/*"
        return [pattern, data]

    def rig_key(self, zkey: str) -> str:
        k = self._in.get(zkey)
        if k is None:
            k = zkey[len(self.prefix):].rsplit("/", 2)[0] if zkey.startswith(self.prefix) else zkey
            if len(self._in) < 4096:
                self._in[zkey] = k
        return k


class Graph:
    """The liveliness side: the rig's names learnt, the foreign ROS 2 publishers by topic, this
    session's ROS 2 nodes declared."""

    def __init__(self, session: zenoh.Session, keys: KeyMap) -> None:
        self.session = session
        self.keys = keys
        self._lock = threading.Lock()
        self._tokens: dict[str, rn.Entity] = {}
        self._by_gid: dict[bytes, rn.Entity] = {}  # foreign publishers by rmw_zenoh_cpp's GID of their token
        self._keep: list[Any] = []
        self._next_id = 0
        self._zid = str(session.info.zid())
        self._announced: set[bytes] = set()
        for sel in RIG_NAME_TOKENS:
            self._keep.append(session.liveliness().declare_subscriber(sel, self._on_rig_token, history=True))
        self._keep.append(session.liveliness().declare_subscriber(
            rn.token_selector(keys.domain), self._on_ros_token, history=True))

    def _on_rig_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            wire.learn(str(sample.key_expr).rsplit("/", 1)[-1])

    def _on_ros_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                e = self._tokens.pop(key, None)
                if e is not None and e.kind == "MP":
                    self._by_gid.pop(rn.entity_gid(key), None)
                return
            with contextlib.suppress(ValueError):  # not an entity we understand: not one we can name
                e = self._tokens[key] = rn.parse_token(key)
                if e.kind == "MP" and not self._is_rig(e):
                    self._by_gid[rn.entity_gid(key)] = e

    def foreign_publisher(self, key: str, gid: bytes) -> str | None:
        """The fully qualified name of the ROS 2 node that publishes `key` with `gid`: the one whose
        publisher token hashes to it (rmw_zenoh_cpp's GIDs), else the single non-rig ROS 2 node
        publishing `key` (an implementation with GIDs of its own), else None."""
        topic = "/" + key
        with self._lock:
            e = self._by_gid.get(gid)
            if e is not None and e.topic == topic:
                return _qualified(e.node.namespace, e.node.name)
            nodes = {(e.node.namespace, e.node.name) for e in self._tokens.values()
                     if e.kind == "MP" and e.topic == topic and not self._is_rig(e)}
        if len(nodes) != 1:
            return None
        return _qualified(*nodes.pop())

    @staticmethod
    def _is_rig(e: rn.Entity) -> bool:
        return e.node.enclave == RIG_ENCLAVE

    def announce(self, att: bytes | None) -> None:
        """Make the name of a publisher of this process resolvable in the others (once per name)."""
        if att is None or len(att) != wire.SIZE or att[wire.GID_AT:wire.GID_AT + 3] != wire.RIG_GID:
            return
        h = att[wire.GID_AT + 4:wire.GID_AT + 12]
        if h in self._announced:
            return
        self._announced.add(h)
        name = wire.name_of(h)
        if name is not None and "/" not in name and "*" not in name:
            self._keep.append(self.session.liveliness().declare_token(NAME + name))

    def declare_node(self, service: str, publishes: Iterable[str], subscribes: Iterable[str]) -> None:
        """rmw_zenoh's tokens of one rig node: NN, then MP per publication and MS per subscription."""
        with self._lock:
            self._next_id += 1
            node = rn.NodeId(self.keys.domain, self._zid, self._next_id, rn.node_name(service),
                             enclave=RIG_ENCLAVE)
        tokens = [rn.node_token(node)]
        pairs: tuple[tuple[rn.EntityKind, Iterable[str]], ...] = (("MP", publishes), ("MS", subscribes))
        for kind, keys in pairs:
            for key in sorted(set(keys)):
                type_name = contract_type(key)
                if type_name is None:
                    continue
                with self._lock:
                    self._next_id += 1
                    eid = self._next_id
                tokens.append(rn.endpoint_token(node, eid, kind, "/" + key, type_name, rn.topic_qos(key)))
        for t in tokens:
            self._keep.append(self.session.liveliness().declare_token(t))

    def close(self) -> None:
        for obj in self._keep:
            with contextlib.suppress(Exception):  # the session may already be closing
                obj.undeclare()
        self._keep.clear()


def _qualified(namespace: str, name: str) -> str:
    return (namespace.rstrip("/") + "/" + name) if namespace != "/" else "/" + name


# The enclave of the rig's ROS 2 nodes: tells the rig's own endpoints from foreign ones in the graph
# (a ROS 2 node's enclave is "/" unless it runs with SROS 2 security enclaves).
RIG_ENCLAVE = "/flowdeck_rig"


@functools.cache
def _keymap(domain: int) -> KeyMap:
    return KeyMap(domain)


def _keys(domain: int | None) -> KeyMap:
    return _keymap(rn.domain_id(os.environ) if domain is None else domain)


def zenoh_key(key: str, domain: int | None = None) -> str:
    """The Zenoh key of a rig key, for a tool on a plain Zenoh session (a bus translates itself)."""
    return _keys(domain).zenoh_key(key)


def zenoh_keys(pattern: str, domain: int | None = None) -> list[str]:
    """The Zenoh key expressions of a rig key expression (see KeyMap.patterns)."""
    return _keys(domain).patterns(pattern)


def rig_key(zkey: str) -> str:
    """The rig key of a Zenoh key the rig's topics travel on ("0/rig/flow/rig_msgs::.../RIHS01_..")."""
    head, sep, rest = zkey.partition("/")
    if sep and head.isdigit() and rest.startswith("rig/"):
        return rest.rsplit("/", 2)[0]
    return zkey
