"""The rig's wire is rmw_zenoh's (issue 17): keys, attachment, liveliness tokens and the domain id.

Checked against the rmw_zenoh formats as an independent implementation reads them (zenoh-ros2-sdk's
attachment codec and liveliness parser, from PyPI) and on real Zenoh sessions on loopback; the ROS 2
peer driving a rig is in tests/test_ros2_drivers.py.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import pytest
import xxhash
import zenoh
from zenoh_ros2_sdk import discovery
from zenoh_ros2_sdk.attachment import Attachment

from protocol import codec
from protocol import messages as m
from protocol import ros2_names as rn
from protocol.topics import ALIVE, FLOW, LOCKSTEP_STEP, PARAM, TOPICS, VEHICLE_ODOM
from rig.config import ConfigError, defaults, load
from rig.runtime import wire
from rig.runtime.declared import ad_hoc
from rig.runtime.node import Node
from rig.runtime.ros2_graph import RIG_ENCLAVE, KeyMap, contract_type, rig_key, zenoh_key
from rig.runtime.transport import ZenohBus, open_bus, ros2_domain, zenoh_config
from rig.services import is_runtime_topic
from tests.conftest import endpoint, zenoh_router

WAIT = 10.0  # s, bound on every wait for the other side


# ---------------------------------------------------------------- keys
def test_every_contract_topic_has_its_rmw_zenoh_key_and_the_plumbing_keeps_its_own() -> None:
    keys = KeyMap(7)
    for t in TOPICS:
        z = keys.zenoh_key(t.key)
        if t.internal or t.key == "rig/rejected":
            assert z == t.key and contract_type(t.key) is None
            continue
        assert z == rn.data_key(7, "/" + t.key, t.type)
        assert z.startswith(f"7/{t.key}/") and z.endswith(rn.type_hash(t.type))
        assert keys.rig_key(z) == t.key == rig_key(z)
    assert keys.zenoh_key(LOCKSTEP_STEP.replace("*", "plant")) == "rig/lockstep/step/plant"
    assert keys.zenoh_key(PARAM + "controller") == "rig/param/controller"
    assert keys.patterns("rig/**") == ["rig/**", "7/rig/**"]
    assert keys.patterns("rig/vehicle/*") == ["rig/vehicle/*", "7/rig/vehicle/*/*/*"]
    assert keys.patterns(VEHICLE_ODOM) == [rn.data_key(7, "/rig/vehicle/odom", "nav_msgs/msg/Odometry")]


def test_the_domain_id_is_config_key_ros2_domain_id_else_ros_domain_id_else_0(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    cfg = defaults()
    assert cfg["ros2"]["domain_id"] == -1 and ros2_domain(cfg) == 0
    monkeypatch.setenv("ROS_DOMAIN_ID", "12")
    assert ros2_domain(cfg) == 12
    cfg["ros2"]["domain_id"] = 3
    assert ros2_domain(cfg) == 3
    bad = tmp_path / "bad.toml"
    bad.write_text("[ros2]\ndomain_id = -5\n")
    with pytest.raises(ConfigError, match=r"ros2\.domain_id"):
        load(bad)


# ---------------------------------------------------------------- attachment and GID
def test_the_attachment_is_rmw_zenohs_and_an_independent_codec_reads_it() -> None:
    att = wire.attach("vehicle-plant", VEHICLE_ODOM, 41, 1_765_000_000_123_456_789, wire.MANAGED)
    assert len(att) == rn.ATTACHMENT_SIZE == 33
    theirs = Attachment.from_bytes(att)
    assert (theirs.sequence_id, theirs.timestamp_ns, len(theirs.gid)) == (41, 1_765_000_000_123_456_789, 16)
    mine = rn.unpack_attachment(att)
    assert mine.gid == theirs.gid and mine.gid[:3] == b"rig"
    meta = wire.unpack(att, VEHICLE_ODOM)
    assert meta is not None
    assert (meta.src, meta.seq, meta.pub_ns, meta.managed) == ("vehicle-plant", 41, 1_765_000_000_123_456_789, True)
    # one GID per (publisher, topic): rmw_zenoh counts lost messages per GID
    assert wire.gid("vehicle-plant", VEHICLE_ODOM) != wire.gid("vehicle-plant", "rig/vehicle/imu")
    assert wire.gid("vehicle-plant", VEHICLE_ODOM)[4:12] == wire.gid("vehicle-plant", "rig/vehicle/imu")[4:12]
    assert not wire.unpack(wire.attach("operator", FLOW, 1, 0), FLOW).managed


def test_names_resolve_from_the_gid_foreign_ones_through_the_graph() -> None:
    h = bytes(range(8))
    unknown = wire.pack(b"rig\x00" + h + b"abcd", 1, 5)
    meta = wire.unpack(unknown)
    assert meta is not None and meta.src == "rig:" + h.hex() and meta.origin == h
    foreign_gid = bytes(range(100, 116))
    foreign = Attachment(sequence_id=3, timestamp_ns=7, gid=foreign_gid).to_bytes()
    saved = wire.foreign_resolver
    try:
        wire.foreign_resolver = None
        assert wire.unpack(foreign, FLOW).src == "ros2:" + foreign_gid[:4].hex()
        wire.foreign_resolver = lambda key, gid: "/flow_board" if key == FLOW and gid == foreign_gid else None
        meta = wire.unpack(foreign, FLOW)
        assert meta is not None and (meta.src, meta.seq, meta.pub_ns, meta.managed) == ("/flow_board", 3, 7, False)
    finally:
        wire.foreign_resolver = saved
    for bad in (b"", b"\x00" * 32, b"\x00" * 34, wire.attach("x", FLOW, 1, 1)[:16] + b"\x0f" + b"\x00" * 16):
        assert wire.unpack(bad) is None


# ---------------------------------------------------------------- on a real Zenoh session
def test_a_node_is_a_ros2_node_and_its_messages_travel_under_rmw_zenoh_keys() -> None:
    cfg = defaults()
    cfg["zenoh"]["endpoint"] = ep = endpoint()
    cfg["run"]["clock"] = "realtime"
    cfg["ros2"]["domain_id"] = 5
    got: list[tuple[str, bytes]] = []
    heard = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append((str(sample.key_expr), bytes(sample.attachment.to_bytes()) if sample.attachment else b""))
        heard.set()

    with zenoh_router(ep) as router:
        router.declare_subscriber(rn.data_key(5, "/rig/flow", "rig_msgs/msg/OpticalFlow"), on_sample)
        other_domain: list[str] = []
        router.declare_subscriber("0/rig/**", lambda s: other_domain.append(str(s.key_expr)))
        bus = open_bus(cfg)
        try:
            assert bus.keys.domain == 5
            node = Node("flow-board", cfg, bus, lockstep=False,
                        interface=ad_hoc("flow-board", inputs=("rig/vehicle/imu",), outputs=(FLOW,)))
            node.subscribe("rig/vehicle/imu", lambda msg: None)
            pub = node.publisher(FLOW)
            node.start()
            tokens = _tokens(router, 5, want={("NN", None), ("MP", "/rig/flow"), ("MS", "/rig/vehicle/imu")})
            deadline = time.monotonic() + WAIT
            while not heard.is_set():
                pub.publish(m.OpticalFlow(header=m.Header(), quality=1.0, source="test"))
                assert time.monotonic() < deadline, "nothing on rmw_zenoh's key"
                heard.wait(0.05)
        finally:
            bus.close()
    key, att = got[0]
    assert key == "5/rig/flow/rig_msgs::msg::dds_::OpticalFlow_/" + rn.type_hash("rig_msgs/msg/OpticalFlow")
    a = Attachment.from_bytes(att)
    assert abs(a.timestamp_ns - time.time_ns()) < 60e9 and a.sequence_id >= 1
    assert not other_domain
    kinds = {(e.kind, e.topic) for e in tokens}
    assert {("NN", None), ("MP", "/rig/flow"), ("MS", "/rig/vehicle/imu")} <= kinds
    for e in tokens:
        assert e.node.name == "flow_board" and e.node.enclave == RIG_ENCLAVE and e.node.domain_id == 5
        if e.kind != "NN":
            assert e.qos == rn.topic_qos(e.topic[1:]) and e.type_hash == rn.type_hash(e.type_name)
    # zenoh-ros2-sdk's own parser reads the endpoint tokens (what `ros2 topic list -t` shows)
    parsed = [discovery._parse_liveliness_keyexpr(t) for t in _token_keys(tokens)]
    endpoints = {(p["qualified_name"], p["node_name"], p["dds_type"]) for p in parsed if p}
    assert {("/rig/flow", "flow_board", "rig_msgs::msg::dds_::OpticalFlow_"),
            ("/rig/vehicle/imu", "flow_board", "sensor_msgs::msg::dds_::Imu_")} <= endpoints
    # besides, the runtime's own topics that the node publishes (its input counters)
    assert all(t in ("/rig/flow", "/rig/vehicle/imu") or is_runtime_topic(t[1:]) for t, _, _ in endpoints)


_TOKEN_KEYS: dict[int, str] = {}


def _tokens(session: zenoh.Session, domain: int, want: set[tuple[str, str | None]]) -> list[rn.Entity]:
    """The domain's liveliness tokens, asked again until they hold every (kind, topic) of `want`: the
    node's tokens reach the router one by one."""
    deadline = time.monotonic() + WAIT
    while True:
        replies = session.liveliness().get(rn.token_selector(domain), timeout=1.0)
        entities = []
        for r in replies:
            if r.ok is None:
                continue
            e = rn.parse_token(str(r.ok.key_expr))
            _TOKEN_KEYS[id(e)] = str(r.ok.key_expr)
            entities.append(e)
        if want <= {(e.kind, e.topic) for e in entities} or time.monotonic() > deadline:
            return entities


def _token_keys(entities: list[rn.Entity]) -> list[str]:
    return [_TOKEN_KEYS[id(e)] for e in entities]


@contextlib.contextmanager
def _flow_listener() -> Iterator[tuple[zenoh.Session, ZenohBus, _FlowHeard]]:
    """A Zenoh router on a free loopback port and a rig bus on it that listens to rig/flow."""
    cfg = defaults()
    cfg["zenoh"]["endpoint"] = ep = endpoint()
    with zenoh_router(ep) as router:
        bus = ZenohBus(zenoh_config(cfg), domain=0)
        try:
            yield router, bus, _FlowHeard(bus)
        finally:
            bus.close()


class _FlowHeard:
    """What a rig bus hears on rig/flow: each message's metadata as the runtime names its publisher."""

    def __init__(self, bus: ZenohBus) -> None:
        self.seen: list[wire.Meta | None] = []
        self._arrived = threading.Event()
        bus.subscribe(FLOW, self._on_data)

    def _on_data(self, key: str, payload: bytes, att: bytes | None) -> None:
        self.seen.append(wire.unpack(att, key))
        self._arrived.set()

    def wait_for(self, n: int) -> None:
        while len(self.seen) < n:
            assert self._arrived.wait(WAIT)
            self._arrived.clear()


def test_a_foreign_publisher_is_named_by_its_ros2_node_and_a_rig_publisher_by_its_token() -> None:
    """The receiving side: a ROS 2 node's GID is not the rig's; the graph names it."""
    with _flow_listener() as (router, bus, heard):
        node = rn.NodeId(0, str(router.info.zid()), 1, "flow_board", "/lab")
        keep = [router.liveliness().declare_token(rn.node_token(node)),
                router.liveliness().declare_token(rn.endpoint_token(node, 2, "MP", "/rig/flow",
                                                                    "rig_msgs/msg/OpticalFlow"))]
        deadline = time.monotonic() + WAIT
        while bus.graph.foreign_publisher(FLOW, b"") is None:
            assert time.monotonic() < deadline, "the graph never saw the ROS 2 publisher"
            time.sleep(0.01)  # polling the graph's view; it has no wait
        gid = bytes(range(16))
        payload = codec.encode(m.OpticalFlow(header=m.Header(), quality=1.0, source="board"))
        # an ad hoc rig publisher, announced by its own bus
        keep.append(router.liveliness().declare_token(ALIVE + "flow-bench"))
        while not wire.known(wire.name_hash("flow-bench")):
            assert time.monotonic() < deadline, "the rig's token never named the publisher"
            time.sleep(0.01)
        for i in range(1, 4):
            router.put(zenoh_key(FLOW), payload,
                       attachment=Attachment(sequence_id=i, timestamp_ns=time.time_ns(), gid=gid).to_bytes())
        router.put(zenoh_key(FLOW), payload, attachment=wire.attach("flow-bench", FLOW, 1, 0))
        heard.wait_for(4)
    assert [(s.src, s.seq) for s in heard.seen if s is not None] == [
        ("/lab/flow_board", 1), ("/lab/flow_board", 2), ("/lab/flow_board", 3), ("flow-bench", 1)]


def test_rmw_zenoh_cpp_gids_are_xxh3_128_of_the_token_low_half_first() -> None:
    token = rn.endpoint_token(rn.NodeId(0, "a1b2", 1, "flow_board", "/lab"), 2, "MP", "/rig/flow",
                              "rig_msgs/msg/OpticalFlow")
    canonical = xxhash.xxh3_128_digest(token.encode())  # xxHash's canonical form: high 64 bits first, big-endian
    gid = rn.entity_gid(token)
    assert len(gid) == 16
    assert gid[:8] == canonical[8:][::-1] and gid[8:] == canonical[:8][::-1]  # memcpy of low64, high64 (LE)


def test_two_ros2_publishers_of_one_topic_are_each_named_by_their_gid() -> None:
    """With more than one ROS 2 node publishing a topic, a sample's GID (rmw_zenoh_cpp's: the hash of
    its publisher's token) names its node; a GID of no token falls back to ros2:<hex>."""
    with _flow_listener() as (router, bus, heard):
        zid = str(router.info.zid())
        boards = [rn.NodeId(0, zid, 1, "flow_board", "/lab"), rn.NodeId(0, zid, 3, "flow_bench", "/")]
        keep, gids = [], []
        for i, node in enumerate(boards):
            mp = rn.endpoint_token(node, 10 + i, "MP", "/rig/flow", "rig_msgs/msg/OpticalFlow")
            keep += [router.liveliness().declare_token(rn.node_token(node)), router.liveliness().declare_token(mp)]
            gids.append(rn.entity_gid(mp))
        deadline = time.monotonic() + WAIT
        while bus.graph.foreign_publisher(FLOW, gids[1]) != "/flow_bench":
            assert time.monotonic() < deadline, "the graph never saw both ROS 2 publishers"
            time.sleep(0.01)  # polling the graph's view; it has no wait
        assert bus.graph.foreign_publisher(FLOW, b"\x00" * 16) is None  # two candidates: no guess
        payload = codec.encode(m.OpticalFlow(header=m.Header(), quality=1.0, source="board"))
        unknown = b"\xee" * 16  # (wire caches names by GID in the process: one no other test uses)
        for seq, gid in ((1, gids[0]), (1, gids[1]), (2, gids[0]), (1, unknown)):
            router.put(zenoh_key(FLOW), payload,
                       attachment=Attachment(sequence_id=seq, timestamp_ns=time.time_ns(), gid=gid).to_bytes())
        heard.wait_for(4)
        del keep
    assert [(s.src, s.seq) for s in heard.seen if s is not None] == [
        ("/lab/flow_board", 1), ("/flow_bench", 1), ("/lab/flow_board", 2), ("ros2:" + "ee" * 4, 1)]
