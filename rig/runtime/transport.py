"""Transports: a Zenoh session per process, or an in-memory bus for `rig up --in-process`.

Both offer the same small surface (put, subscribe, liveliness token, queryable) so that the node
runtime does not care which one carries its messages: both speak rig keys ("rig/vehicle/odom").
Payloads are CDR bytes; the attachment is rmw_zenoh's, with the rig's metadata in its GID (see
rig.runtime.wire). On Zenoh, the contract topics travel under rmw_zenoh's keys and the nodes are in
the ROS 2 graph (rig.runtime.ros2_graph).
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import zenoh

from protocol import ros2_names as rn
from protocol.topics import LOCKSTEP_ALL
from rig.runtime import wire
from rig.runtime.ros2_graph import Graph, KeyMap

EXPRESS_PREFIX = LOCKSTEP_ALL[:-2]

DataCallback = Callable[[str, bytes, bytes | None], None]
QueryHandler = Callable[[str, bytes | None], bytes]


def zenoh_config(cfg: dict[str, Any], *, listen: bool = False, endpoint: str | None = None,
                 service: str | None = None, tool: bool = False) -> zenoh.Config:
    """The Zenoh config of one rig process: explicit endpoints, multicast scouting off.

    listen=True: this process listens on zenoh.endpoint (the supervisor); otherwise it connects
    there. A deployment config file (services.SERVICE.zenoh_config, else zenoh.config) is the base
    when given.

    tool=True (rig cmd, rig echo, rig top: short-lived processes): a Zenoh client, whatever
    zenoh.mode, so that the router forwards its puts to every subscriber. A new peer's puts reach only
    the peers it is linked with, and gossip links it with the rig's peers some time after it opened:
    an operator command reached the supervisor (the router) but not the services or the recorder."""
    zcfg = cfg["zenoh"]
    own = cfg.get("services", {}).get(service, {}).get("zenoh_config", "") if service else ""
    path = own or zcfg.get("config") or ""
    conf = zenoh.Config.from_file(path) if path else zenoh.Config()
    ep = endpoint or zcfg["endpoint"]
    mode = "router" if listen else "client" if tool else zcfg["mode"]
    if not path:
        conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    lease = int(zcfg.get("lease_ms") or 0)
    if lease > 0:
        # A frozen or cut-off peer loses its links (and its liveliness tokens) after one lease.
        conf.insert_json5("transport/link/tx/lease", str(lease))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([ep]))
    else:
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        if not path and mode == "peer":
            # Peers listen on an ephemeral loopback port so that gossip can link them directly.
            host = ep.split("/", 1)[1].rsplit(":", 1)[0] if "/" in ep else "127.0.0.1"
            conf.insert_json5("listen/endpoints", json.dumps([f"tcp/{host}:0"]))
        # Keep retrying the rig endpoint at start: services may come up before the supervisor listens
        # (lockstep forks them before its router opens); without a deployment file, every 50 ms at
        # first instead of Zenoh's 1 s (a late first link held the start-up back by half a second).
        conf.insert_json5("connect/timeout_ms", "-1")
        if not path:
            conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 50, "period_max_ms": 1000,
                                                            "period_increase_factor": 2}))
    return conf


def ros2_domain(cfg: dict[str, Any]) -> int:
    """The ROS 2 domain id of a config (ros2.domain_id; -1 or absent: ROS_DOMAIN_ID, else 0)."""
    configured = int((cfg.get("ros2") or {}).get("domain_id", -1))
    return rn.domain_id(os.environ, None if configured < 0 else configured)


def open_bus(cfg: dict[str, Any], **kwargs: Any) -> ZenohBus:
    """The Zenoh bus of one rig process (zenoh_config's keywords) on the config's ROS 2 domain."""
    return ZenohBus(zenoh_config(cfg, **kwargs), domain=ros2_domain(cfg))


class ZenohBus:
    # Subscriber callbacks run on Zenoh's threads, which hold no node's lock: a node may run a due
    # delivery right there (see Node._on_data).
    direct_delivery = True
    in_memory = False  # payloads cross a process boundary (see MemoryBus)

    def __init__(self, conf: zenoh.Config, domain: int | None = None) -> None:
        """domain: the ROS 2 domain id of the contract topics' keys (rig.runtime.ros2_graph); None:
        ROS_DOMAIN_ID, else 0."""
        self.session = zenoh.open(conf)
        self.keys = KeyMap(rn.domain_id(os.environ) if domain is None else domain)
        self.graph = Graph(self.session, self.keys)
        wire.foreign_resolver = self.graph.foreign_publisher
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._keep: list[Any] = []
        self._lock = threading.Lock()

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._declare(key)
                    self._pubs[key] = pub
            self.graph.announce(attachment)
        pub.put(payload, attachment=attachment)

    def _declare(self, key: str) -> zenoh.Publisher:
        # Lockstep steps and acknowledgements are on the critical path of every simulated period:
        # sent at once (express), never waiting to be batched with other messages.
        return self.session.declare_publisher(
            self.keys.zenoh_key(key), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, express=key.startswith(EXPRESS_PREFIX))

    def wait_matching(self, key: str, timeout: float) -> bool:
        """Declare the publisher of `key` and wait until a subscriber matches it: a put made before the
        session has learnt of the subscribers' interest can be lost."""
        self.put_publisher(key)
        pub = self._pubs[key]
        deadline = time.monotonic() + timeout
        # (zenoh's stub types matching_status as bool; at run time it is a MatchingStatus)
        while not pub.matching_status.matching:  # type: ignore[attr-defined]
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)  # polling a status flag: Zenoh has no blocking wait for it here
        return True

    def put_publisher(self, key: str) -> None:
        if key not in self._pubs:
            with self._lock:
                if key not in self._pubs:
                    self._pubs[key] = self._declare(key)

    def subscribe(self, key_expr: str, callback: DataCallback) -> None:
        """Deliver (rig key, payload, attachment) of every message on `key_expr` (a rig key expression)."""
        keys = self.keys
        if "*" not in key_expr:
            def on_sample(sample: zenoh.Sample) -> None:
                att = sample.attachment
                callback(key_expr, sample.payload.to_bytes(), att.to_bytes() if att is not None else None)
        else:
            def on_sample(sample: zenoh.Sample) -> None:
                att = sample.attachment
                callback(keys.rig_key(str(sample.key_expr)), sample.payload.to_bytes(),
                         att.to_bytes() if att is not None else None)

        for zkey in keys.patterns(key_expr):
            self._keep.append(self.session.declare_subscriber(zkey, on_sample))

    def liveliness_token(self, key: str) -> None:
        self._keep.append(self.session.liveliness().declare_token(key))

    def ros2_node(self, name: str, publishes: Iterable[str], subscribes: Iterable[str]) -> None:
        """Show a rig node in the ROS 2 graph (rmw_zenoh's liveliness tokens)."""
        self.graph.declare_node(name, publishes, subscribes)

    def queryable(self, key: str, handler: QueryHandler) -> None:
        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                reply = handler(str(query.selector.parameters), payload)
            except Exception as exc:  # the asker gets the reason, the service keeps running
                reply = json.dumps({"ok": False, "error": str(exc)}).encode()
            query.reply(query.key_expr, reply)

        self._keep.append(self.session.declare_queryable(key, on_query))

    def alive(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        replies = self.session.liveliness().get(key_expr, timeout=timeout)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    def close(self) -> None:
        for obj in self._keep:
            with contextlib.suppress(Exception):
                obj.undeclare()
        self._keep.clear()
        self.graph.close()
        if wire.foreign_resolver == self.graph.foreign_publisher:
            wire.foreign_resolver = None
        self.session.close()


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression match for the forms the rig uses: exact, `*` (one chunk), `**`."""
    if pattern == key:
        return True
    if "*" not in pattern:
        return False
    p_parts, k_parts = pattern.split("/"), key.split("/")
    return _match_parts(p_parts, k_parts)


def _match_parts(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_match_parts(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return fnmatch.fnmatchcase(k[0], p[0]) and _match_parts(p[1:], k[1:])


class MemoryHub:
    """The shared medium of the in-process mode: every MemoryBus attached to one hub sees the
    others' puts, synchronously, in the publisher's thread."""

    def __init__(self) -> None:
        self.subs: list[tuple[str, DataCallback]] = []
        self.queryables: dict[str, QueryHandler] = {}
        self.tokens: set[str] = set()
        self.lock = threading.Lock()
        self._cache: dict[str, list[DataCallback]] = {}

    def targets(self, key: str) -> list[DataCallback]:
        cbs = self._cache.get(key)
        if cbs is None:
            cbs = [cb for pat, cb in self.subs if key_matches(pat, key)]
            self._cache[key] = cbs
        return cbs


class MemoryBus:
    # put() calls subscribers in the publisher's thread, inside the publisher's own callback: running
    # them there would take two nodes' locks in either order. Deliveries go through the executor.
    direct_delivery = False
    # Payloads stay in this process: a publisher marks what it encoded from a typed message
    # (rig.runtime.wire.Encoded) and the in-process recorder trusts those.
    in_memory = True

    def __init__(self, hub: MemoryHub) -> None:
        self.hub = hub

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        for cb in self.hub.targets(key):
            cb(key, payload, attachment)

    def subscribe(self, key_expr: str, callback: DataCallback) -> None:
        with self.hub.lock:
            self.hub.subs.append((key_expr, callback))
            self.hub._cache.clear()

    def liveliness_token(self, key: str) -> None:
        self.hub.tokens.add(key)

    def ros2_node(self, name: str, publishes: Iterable[str], subscribes: Iterable[str]) -> None:
        pass  # in-process: no ROS 2 peer can see the bus

    def queryable(self, key: str, handler: QueryHandler) -> None:
        self.hub.queryables[key] = handler

    def alive(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        return [t for t in self.hub.tokens if key_matches(key_expr, t)]

    def close(self) -> None:
        pass


def read_json_file(path: str | Path) -> Any:
    return json.loads(Path(path).read_text())
