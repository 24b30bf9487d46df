"""The rig's names on a ROS 2 graph in rmw_zenoh's wire format (issue 17).

Type hashes (REP 2016, "RIHS01_<sha256 hex>") of the protocol/msg definitions, computed by rosbags
(protocol/generate.py checks them in as protocol/type_hashes.py);
rmw_zenoh's data key expressions, liveliness tokens, QoS strings and the 33-byte attachment;
ROS 2 node and topic names of services and rig keys; the domain id.

The formats are rmw_zenoh_cpp's (github.com/ros2/rmw_zenoh): docs/design.md, sections "Topic and
Service name mapping to Zenoh key expressions", "Graph Cache" and "Publishers", and
rmw_zenoh_cpp/src/detail/liveliness_utils.cpp. Line numbers below are those of liveliness_utils.cpp
at ros2/rmw_zenoh@bfc065f; the same code is unchanged in later versions.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from types import MappingProxyType
from typing import TYPE_CHECKING, Literal, NamedTuple

from protocol.definitions import full_name, registry
from protocol.type_hashes import HASHES

if TYPE_CHECKING:
    from rosbags.typesys import Stores
    from rosbags.typesys.store import Typestore

# --- type hashes -------------------------------------------------------------------------------


def _store(texts: Mapping[str, str], base: Stores) -> Typestore:
    from rosbags.interfaces.typing import Typesdict
    from rosbags.typesys import get_types_from_msg, get_typestore

    store = get_typestore(base)
    types: Typesdict = {}
    for name, text in texts.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def hashes_of(texts: Mapping[str, str]) -> dict[str, str]:
    """RIHS01 hash of each type of `texts` ("pkg/msg/Type" -> .msg text, closed under dependencies)."""
    from rosbags.typesys import Stores

    store = _store({full_name(k): v for k, v in texts.items()}, Stores.EMPTY)
    return {full_name(name): store.hash_rihs01(full_name(name)) for name in texts}


def computed_hashes() -> dict[str, str]:
    """Every packaged type's hash as rosbags computes it now (what protocol/type_hashes.py holds)."""
    # An empty store: every hash comes from protocol/msg's own text, none from rosbags' built-in types.
    return hashes_of({name: mdef.text for name, mdef in registry().items()})


_HASHES: Mapping[str, str] = MappingProxyType(HASHES)


def type_hashes() -> Mapping[str, str]:
    """RIHS01 hash of every packaged type, by "pkg/msg/Type" (read-only; protocol/type_hashes.py)."""
    return _HASHES


def type_hash(type_name: str) -> str:
    """RIHS01 hash of a packaged type ("pkg/msg/Type" or "pkg/Type")."""
    name = full_name(type_name)
    try:
        return _HASHES[name]
    except KeyError:
        raise KeyError(f"unknown message type {type_name!r}") from None


def jazzy_typestore() -> Typestore:
    """rosbags' ROS 2 Jazzy store with protocol/msg registered into it.

    rosbags refuses a type that is already in the store with other fields, so this raises
    (rosbags.typesys.TypesysError) when a standard definition of protocol/msg drifts from Jazzy's.
    """
    from rosbags.typesys import Stores

    return _store({name: mdef.text for name, mdef in registry().items()}, Stores.ROS2_JAZZY)


def dds_type_name(type_name: str) -> str:
    """"pkg/msg/Type" -> "pkg::msg::dds_::Type_", the type name rmw_zenoh puts in keys and tokens."""
    pkg, kind, short = full_name(type_name).split("/")
    return f"{pkg}::{kind}::dds_::{short}_"


def ros_type_name(dds_name: str) -> str:
    """"pkg::msg::dds_::Type_" -> "pkg/msg/Type"."""
    match = re.fullmatch(r"([A-Za-z][A-Za-z0-9_]*)::(msg|srv)::dds_::([A-Za-z][A-Za-z0-9_]*)_", dds_name)
    if not match:
        raise ValueError(f"not a DDS type name: {dds_name!r}")
    return f"{match[1]}/{match[2]}/{match[3]}"


# --- ROS 2 names of the rig --------------------------------------------------------------------

_TOKEN_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*$")


def node_name(service: str) -> str:
    """The ROS 2 node name of a rig service ("camera-renderer" -> "camera_renderer")."""
    name = service.replace("-", "_")
    if not _TOKEN_RE.match(name):
        raise ValueError(f"service {service!r} gives no valid ROS 2 node name ({name!r})")
    return name


def topic_name(key: str) -> str:
    """The ROS 2 topic name of a rig key ("rig/vehicle/odom" -> "/rig/vehicle/odom")."""
    tokens = key.split("/")
    if not all(_TOKEN_RE.match(t) for t in tokens):
        raise ValueError(f"rig key {key!r} gives no valid ROS 2 topic name")
    return "/" + key


def rig_key(topic: str) -> str:
    """The rig key of a ROS 2 topic name ("/rig/vehicle/odom" -> "rig/vehicle/odom")."""
    if not topic.startswith("/"):
        raise ValueError(f"not a fully qualified topic name: {topic!r}")
    key = topic[1:]
    topic_name(key)  # validates
    return key


def domain_id(env: Mapping[str, str], configured: int | None = None) -> int:
    """The ROS 2 domain id: config key ros2.domain_id when set, else ROS_DOMAIN_ID, else 0."""
    if configured is not None:
        if isinstance(configured, bool) or configured < 0:
            raise ValueError(f"ros2.domain_id must be a non-negative integer, got {configured!r}")
        return configured
    text = env.get("ROS_DOMAIN_ID", "").strip()
    if not text:  # rcl treats an empty ROS_DOMAIN_ID as unset
        return 0
    if not text.isdigit():
        raise ValueError(f"ROS_DOMAIN_ID must be a non-negative integer, got {text!r}")
    return int(text)


# --- data key expressions ----------------------------------------------------------------------


def _strip_slashes(name: str) -> str:
    # One leading and one trailing '/' only (liveliness_utils.cpp L59-71, strip_slashes).
    start = 1 if name.startswith("/") else 0
    end = len(name) - 1 if name.endswith("/") and len(name) > start else len(name)
    return name[start:end]


def data_key(domain: int, topic: str, type_name: str, hash_: str | None = None) -> str:
    """`<domain>/<topic without its leading and trailing '/'>/<pkg>::msg::dds_::<Type>_/RIHS01_<hex>`.

    The topic's key (liveliness_utils.cpp L85-91, TopicInfo); the hash defaults to the packaged type's.
    """
    digest = type_hash(type_name) if hash_ is None else hash_
    return f"{domain}/{_strip_slashes(topic)}/{dds_type_name(type_name)}/{digest}"


# --- QoS ---------------------------------------------------------------------------------------


class Reliability(IntEnum):  # rmw_qos_reliability_policy_e (rmw/types.h)
    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2
    UNKNOWN = 3
    BEST_AVAILABLE = 4


class Durability(IntEnum):  # rmw_qos_durability_policy_e
    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2
    UNKNOWN = 3
    BEST_AVAILABLE = 4


class History(IntEnum):  # rmw_qos_history_policy_e
    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2
    UNKNOWN = 3


class Liveliness(IntEnum):  # rmw_qos_liveliness_policy_e
    SYSTEM_DEFAULT = 0
    AUTOMATIC = 1
    MANUAL_BY_TOPIC = 3
    UNKNOWN = 4
    BEST_AVAILABLE = 5


# RMW_DURATION_INFINITE: {sec, nsec} = {INT64_MAX / 1e9, INT64_MAX % 1e9} (rmw/time.h).
INFINITE: tuple[int, int] = (9223372036, 854775807)


@dataclass(frozen=True, slots=True)
class Qos:
    """A resolved QoS profile. The defaults are rmw_zenoh's, which its QoS string leaves empty.

    rmw_zenoh_cpp/src/detail/qos.cpp L18-33 (ros2/rmw_zenoh@1322545): KEEP_LAST, depth 42, RELIABLE,
    VOLATILE (TRANSIENT_LOCAL at bfc065f; docs/design.md's examples, such as "::,7:,:,:,," for the
    talker's reliable volatile depth-7 publisher, are of the VOLATILE default), infinite deadline,
    lifespan and lease, AUTOMATIC liveliness.
    """

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = INFINITE
    lifespan: tuple[int, int] = INFINITE
    liveliness: Liveliness = Liveliness.AUTOMATIC
    lease: tuple[int, int] = INFINITE


DEFAULT_QOS = Qos()
# rmw_qos_profile_sensor_data (rmw/qos_profiles.h): best effort, volatile, keep last 5.
SENSOR_DATA_QOS = Qos(reliability=Reliability.BEST_EFFORT, depth=5)
# rmw_qos_profile_default as rmw_zenoh resolves it: reliable, volatile, keep last 10.
ROS_DEFAULT_QOS = Qos(depth=10)


def qos_string(qos: Qos) -> str:
    """rmw_zenoh's QoS string: `rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:live,lease_s,lease_ns`.

    Each value equal to rmw_zenoh's default is left empty (liveliness_utils.cpp L237-298, qos_to_keyexpr).
    """
    d = DEFAULT_QOS

    def part(value: int, default: int) -> str:
        return "" if value == default else str(int(value))

    return ":".join((
        part(qos.reliability, d.reliability),
        part(qos.durability, d.durability),
        f"{part(qos.history, d.history)},{part(qos.depth, d.depth)}",
        f"{part(qos.deadline[0], d.deadline[0])},{part(qos.deadline[1], d.deadline[1])}",
        f"{part(qos.lifespan[0], d.lifespan[0])},{part(qos.lifespan[1], d.lifespan[1])}",
        f"{part(qos.liveliness, d.liveliness)},{part(qos.lease[0], d.lease[0])},{part(qos.lease[1], d.lease[1])}",
    ))


def parse_qos(text: str) -> Qos:
    """The inverse of qos_string (liveliness_utils.cpp L301-372, keyexpr_to_qos)."""
    parts = text.split(":")
    if len(parts) != 6:
        raise ValueError(f"QoS string needs 6 ':'-separated parts: {text!r}")
    hist, deadline, lifespan, live = (p.split(",") for p in parts[2:])
    if (len(hist), len(deadline), len(lifespan), len(live)) != (2, 2, 2, 3):
        raise ValueError(f"bad QoS string {text!r}")
    d = DEFAULT_QOS

    def num(s: str, default: int) -> int:
        if not s:
            return default
        if not s.isdigit():
            raise ValueError(f"bad number {s!r} in QoS string {text!r}")
        return int(s)

    try:
        return Qos(
            reliability=Reliability(num(parts[0], d.reliability)),
            durability=Durability(num(parts[1], d.durability)),
            history=History(num(hist[0], d.history)),
            depth=num(hist[1], d.depth),
            deadline=(num(deadline[0], d.deadline[0]), num(deadline[1], d.deadline[1])),
            lifespan=(num(lifespan[0], d.lifespan[0]), num(lifespan[1], d.lifespan[1])),
            liveliness=Liveliness(num(live[0], d.liveliness)),
            lease=(num(live[1], d.lease[0]), num(live[2], d.lease[1])),
        )
    except ValueError as exc:
        raise ValueError(f"bad QoS string {text!r}: {exc}") from None


# --- liveliness tokens -------------------------------------------------------------------------

ADMIN_SPACE = "@ros2_lv"  # liveliness_utils.cpp L120
EntityKind = Literal["NN", "MP", "MS", "SS", "SC"]  # node, publisher, subscription, server, client
ENDPOINT_KINDS: frozenset[str] = frozenset({"MP", "MS", "SS", "SC"})


def mangle(name: str) -> str:
    """Each '/' -> '%' (liveliness_utils.cpp L656-667, mangle_name); an empty name -> '%'.

    rcl's root namespace and default enclave are "/", so they mangle to "%" as well; an empty part would
    leave an empty chunk in the key, which Zenoh refuses (the comment at L416-418).
    """
    return name.replace("/", "%") if name else "%"


def demangle(part: str) -> str:
    """Each '%' -> '/' (liveliness_utils.cpp L670-681, demangle_name)."""
    return part.replace("%", "/")


@dataclass(frozen=True, slots=True)
class NodeId:
    """A ROS 2 node as rmw_zenoh names it: its session's Zenoh id and its id in that session."""

    domain_id: int
    zid: str  # the session's Zenoh id as zenoh prints it: str(session.info.zid()), rmw_zenoh's zid.to_string()
    node_id: int
    name: str
    namespace: str = "/"
    enclave: str = "/"


def _node_chunks(node: NodeId, entity_id: int, kind: str) -> list[str]:
    # liveliness_utils.cpp L409-421: admin space, domain, zid, node id, entity id, kind, enclave,
    # namespace, node name; a node's own token repeats its id as the entity id (docs/design.md).
    return [ADMIN_SPACE, str(node.domain_id), node.zid, str(node.node_id), str(entity_id), kind,
            mangle(node.enclave), mangle(node.namespace), mangle(node.name)]


def _check_node(node: NodeId) -> None:
    if not _TOKEN_RE.match(node.name):
        raise ValueError(f"not a ROS 2 node name: {node.name!r}")


def node_token(node: NodeId) -> str:
    """`@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>`."""
    _check_node(node)
    return "/".join(_node_chunks(node, node.node_id, "NN"))


def endpoint_token(node: NodeId, entity_id: int, kind: EntityKind, topic: str, type_name: str,
                   qos: Qos = DEFAULT_QOS, hash_: str | None = None) -> str:
    """`@ros2_lv/<domain>/<zid>/<nid>/<eid>/<MP|MS|SS|SC>/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>`.

    `topic` is the fully qualified name ("/rig/vehicle/odom", mangled to "%rig%vehicle%odom").
    """
    if kind not in ENDPOINT_KINDS:
        raise ValueError(f"not an endpoint kind: {kind!r}")
    if not topic.startswith("/"):
        raise ValueError(f"not a fully qualified topic name: {topic!r}")
    _check_node(node)
    digest = type_hash(type_name) if hash_ is None else hash_
    # L423-428: topic, type and hash are mangled; the QoS string holds no '/'.
    chunks = _node_chunks(node, entity_id, kind)
    chunks += [mangle(topic), mangle(dds_type_name(type_name)), mangle(digest), qos_string(qos)]
    return "/".join(chunks)


@dataclass(frozen=True, slots=True)
class Entity:
    """A parsed liveliness token."""

    node: NodeId
    entity_id: int
    kind: str
    topic: str | None = None
    type_name: str | None = None  # "pkg/msg/Type"
    type_hash: str | None = None
    qos: Qos | None = None


def parse_token(key: str) -> Entity:
    """The entity of a liveliness token (liveliness_utils.cpp L495-578, Entity::make)."""
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or any(not p for p in parts):
        raise ValueError(f"not an rmw_zenoh liveliness token: {key!r}")
    kind = parts[5]
    if kind != "NN" and kind not in ENDPOINT_KINDS:
        raise ValueError(f"unknown entity kind {kind!r} in {key!r}")
    try:
        node = NodeId(int(parts[1]), parts[2], int(parts[3]), demangle(parts[8]), demangle(parts[7]),
                      demangle(parts[6]))
        entity_id = int(parts[4])
    except ValueError:
        raise ValueError(f"bad ids in liveliness token {key!r}") from None
    if kind == "NN":
        if len(parts) != 9:
            raise ValueError(f"node token with extra parts: {key!r}")
        return Entity(node, entity_id, kind)
    if len(parts) != 13:
        raise ValueError(f"endpoint token needs 13 parts: {key!r}")
    return Entity(node, entity_id, kind, demangle(parts[9]), ros_type_name(demangle(parts[10])),
                  demangle(parts[11]), parse_qos(parts[12]))


def token_selector(domain: int) -> str:
    """Every liveliness token of a domain (liveliness_utils.cpp L388-392, subscription_token)."""
    return f"{ADMIN_SPACE}/{domain}/**"


# --- attachment --------------------------------------------------------------------------------

GID_SIZE = 16  # RMW_GID_STORAGE_SIZE since Iron
# docs/design.md, "Publishers": int64 LE sequence number, int64 LE source timestamp (ns since the Unix
# epoch), then the GID as zenoh-ext serializes a std::array<uint8_t, 16> (AttachmentData::
# serialize_to_zbytes in attachment_helpers.cpp): a LEB128 length, one byte 16, and the 16 bytes.
_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")
ATTACHMENT_SIZE = _ATTACHMENT.size  # 33


class Attachment(NamedTuple):
    sequence_number: int  # from 1, per publisher
    source_timestamp_ns: int  # wall clock, ns since the Unix epoch
    # rmw_zenoh's own GIDs are XXH3-128 of the entity's liveliness key (liveliness_utils.cpp L446-452).
    # A subscription keys its lost-message count on it: a sequence step other than +1 from the same GID
    # raises MESSAGE_LOST (rmw_subscription_data.cpp L611-627), so it must be stable per publisher.
    gid: bytes  # 16 bytes


def entity_gid(token: str) -> bytes:
    """The GID rmw_zenoh_cpp gives the entity of liveliness token `token`: XXH3-128 of the key's
    text, its low then its high 64 bits, each in the machine's (little-endian) byte order
    (liveliness_utils.cpp, Entity::Entity)."""
    import xxhash

    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


def pack_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    if len(gid) != GID_SIZE:
        raise ValueError(f"GID must be {GID_SIZE} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, GID_SIZE, gid)


def unpack_attachment(data: bytes) -> Attachment:
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"rmw_zenoh attachment is {ATTACHMENT_SIZE} bytes, got {len(data)}")
    seq, stamp, size, gid = _ATTACHMENT.unpack(data)
    if size != GID_SIZE:
        raise ValueError(f"attachment GID length byte is {size}, not {GID_SIZE}")
    return Attachment(seq, stamp, gid)


# --- the rig's endpoints -----------------------------------------------------------------------

# Every contract topic is published reliably (the rig's Zenoh publishers block rather than drop) and
# read without history, as rclcpp's default profile: what the rig's liveliness tokens and its
# recordings' offered_qos_profiles announce.
RIG_QOS = ROS_DEFAULT_QOS


def topic_qos(key: str) -> Qos:
    """The QoS the rig offers on a contract topic (`key` is the rig key, "rig/vehicle/odom")."""
    return RIG_QOS
