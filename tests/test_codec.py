"""protocol.codec against the two reference implementations (mcap_ros2's serializer and decoder,
rosbags' deserializer), for every packaged type and for test-only types that cover every primitive,
array kind and alignment case."""

from __future__ import annotations

import io
import math
import struct
from functools import cache
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from protocol import codec, definitions, messages
from protocol.codec import decode, encode
from protocol.definitions import FIXED, INT_RANGES, FieldDef
from protocol.messages import (
    CameraInfo,
    Delivery,
    Event,
    GroundCommand,
    Header,
    Image,
    Imu,
    KeyValue,
    LinkState,
    LinkStatus,
    LockstepAck,
    LockstepStep,
    Odometry,
    OpticalFlow,
    Published,
    Quaternion,
    RegionOfInterest,
    Time,
    Vector3,
    Wrench,
    WrenchStamped,
    message_class,
)

# Test-only types: every primitive, every array kind, bounded types, empty messages, and
# alignment after empty / non-empty sequences of 8-byte elements.
TEST_MSGS = {
    "rig_test_msgs/Empty": "",
    "rig_test_msgs/AllPrimitives": """
bool b
byte by
int8 i8
uint8 u8
int16 i16
uint16 u16
int32 i32
uint32 u32
int64 i64
uint64 u64
float32 f32
float64 f64
string s
""",
    "rig_test_msgs/Arrays": """
uint8 lead
bool[3] b3
bool[] bs
byte[2] by2
byte[] bys
int8[2] i8f
int8[] i8s
uint8[3] u8f
uint8[] u8s
int16[3] i16f
int16[] i16s
uint16[1] u16f
uint16[] u16s
int32[2] i32f
int32[] i32s
uint32[2] u32f
uint32[] u32s
int64[1] i64f
int64[] i64s
uint64[2] u64f
uint64[] u64s
float32[3] f32f
float32[] f32s
float64[1] f64one
float64[] f64s
string[2] sf
string[] ss
int32[<=3] bounded
string<=5 short
string<=4[<=2] shorts
""",
    "rig_test_msgs/Align": """
uint8 a
float64[] d
uint8 b
int64[] q
uint16 c
bool[] bs
float64 z
string s
uint64[] u
float32 tail
""",
    "rig_test_msgs/Nested": """
uint8 lead
geometry_msgs/Point[2] points
AllPrimitives[] prims
Empty e
Empty[2] es
Empty[] el
Header header
Align[] aligns
Arrays[<=2] arrays
uint8 tail
""",
    "rig_test_msgs/Chars": """
char c
char[] cs
char[3] cf
""",
    "rig_test_msgs/Defaults": """
int32 X=-3
string NAME="it's # not a comment"
float64 PI=3.14159
bool YES=true
int32 a 5
string s "hello # world"
string t plain
float64[3] v [1.0, 2.5, -3]
bool f true
uint8[] u [1, 2]
string[] ss ["a", "b,c"]
int8 neg -0x10
""",
}
TEST_DEFS = {
    definitions.full_name(name): definitions.parse_msg(text, name) for name, text in TEST_MSGS.items()
}
ALL_DEFS = {**definitions.registry(), **TEST_DEFS}
definitions.check_closed(ALL_DEFS)
TEST_CLASSES = messages.make_classes(TEST_DEFS)
CLASSES: dict[str, type] = {name: message_class(name) for name in definitions.all_types()}
CLASSES.update(TEST_CLASSES)
# mcap_ros2 reads `char` as int8 (ROS 2 and rosbags: uint8) and its serializer rejects array
# default values: it is no reference for these two.
MCAP_REFERENCE = [n for n in CLASSES if n not in ("rig_test_msgs/msg/Chars", "rig_test_msgs/msg/Defaults")]


# --- references ----------------------------------------------------------------------------------


@cache
def mcap_encoder(name: str):
    return serialize_dynamic(name, definitions.schema_text(name, ALL_DEFS))[name]


@cache
def rosbags_store():
    store = get_typestore(Stores.EMPTY)
    for name in CLASSES:
        store.register(get_types_from_msg(definitions.schema_text(name, ALL_DEFS), name))
    return store


def plain(value: Any) -> Any:
    """Our message -> dicts / lists / bytes / scalars (the input mcap_ros2's serializer takes)."""
    if hasattr(value, "__msgdef__"):
        return {fd.name: plain(getattr(value, fd.name)) for fd in value.__msgdef__.fields}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def foreign_plain(obj: Any, cls: type) -> Any:
    """A rosbags or mcap_ros2 decoded message -> the same shape as plain()."""
    out = {}
    for fd in cls.__msgdef__.fields:
        value = getattr(obj, fd.name)
        if fd.is_message:
            dep = cls.__msgdeps__[fd.type]
            value = foreign_plain(value, dep) if fd.array is None else [foreign_plain(v, dep) for v in value]
        elif fd.is_bytes:
            value = value.tobytes() if isinstance(value, np.ndarray) else bytes(value)
        elif fd.array is not None:
            value = value.tolist() if isinstance(value, np.ndarray) else list(value)
        elif isinstance(value, np.generic):
            value = value.item()
        if fd.type == "byte" and fd.array is None:
            value &= 0xFF  # rosbags reads byte as int8 (ROS 1); ROS 2 byte is an octet
        out[fd.name] = value
    return out


def same(a: Any, b: Any, strict: bool = True) -> bool:
    """Equality with NaN == NaN and -0.0 != 0.0; strict also compares container types."""
    if isinstance(a, float) or isinstance(b, float):
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b)):
            return False
        a, b = float(a), float(b)
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b and math.copysign(1, a) == math.copysign(1, b)
    if strict and type(a) is not type(b):
        return False
    if hasattr(a, "__msgdef__"):
        return all(same(getattr(a, f.name), getattr(b, f.name), strict) for f in a.__msgdef__.fields)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k], strict) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y, strict) for x, y in zip(a, b, strict=True))
    return a == b


def check_against_references(msg: Any) -> bytes:
    name, cls = msg.__msgtype__, type(msg)
    data = encode(msg)
    if name in MCAP_REFERENCE:
        assert data == mcap_encoder(name)(plain(msg)), name
    back = decode(cls, data)
    assert same(back, msg), (back, msg)
    theirs = rosbags_store().deserialize_cdr(data, name)
    assert same(foreign_plain(theirs, cls), plain(msg), strict=False), (theirs, msg)
    return data


# --- strategies ----------------------------------------------------------------------------------

FLOAT64_EDGES = [math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, -1.7976931348623157e308]
FLOAT32_EDGES = [math.nan, math.inf, -math.inf, -0.0, 1.401298464324817e-45, 3.4028234663852886e38]
TEXT = st.one_of(st.sampled_from(["", "καμερα/📷", "x" * 257]), st.text(max_size=10))


def scalar_strategy(fd: FieldDef, deps: dict[str, type]) -> st.SearchStrategy:
    if fd.is_message:
        return message_strategy(deps[fd.type])
    if fd.type == "string":
        if fd.string_bound is not None:
            return st.text(alphabet="abcé", max_size=fd.string_bound).filter(
                lambda s: len(s.encode()) <= fd.string_bound
            )
        return TEXT
    if fd.type == "bool":
        return st.booleans()
    if fd.type == "float64":
        return st.one_of(st.sampled_from(FLOAT64_EDGES), st.floats())
    if fd.type == "float32":
        return st.one_of(st.sampled_from(FLOAT32_EDGES), st.floats(width=32))
    lo, hi = INT_RANGES[fd.type]
    return st.one_of(st.sampled_from(sorted({lo, hi, 0, 1, hi // 2})), st.integers(lo, hi))


def field_strategy(fd: FieldDef, deps: dict[str, type]) -> st.SearchStrategy:
    if fd.array is None:
        return scalar_strategy(fd, deps)
    if fd.is_bytes:
        if fd.array == FIXED:
            return st.binary(min_size=fd.size, max_size=fd.size)
        if fd.size is not None:
            return st.binary(max_size=fd.size)
        return st.one_of(st.binary(max_size=9), st.binary(min_size=1000, max_size=5000))
    elem = scalar_strategy(fd, deps)
    if fd.array == FIXED:
        return st.lists(elem, min_size=fd.size, max_size=fd.size).map(tuple)
    if fd.size is not None:
        return st.lists(elem, max_size=fd.size)
    if fd.is_message or fd.type == "string":
        return st.lists(elem, max_size=3)
    return st.one_of(st.lists(elem, max_size=4), st.lists(elem, min_size=60, max_size=120))


@cache
def message_strategy(cls: type) -> st.SearchStrategy:
    deps = cls.__msgdeps__
    return st.builds(cls, **{fd.name: field_strategy(fd, deps) for fd in cls.__msgdef__.fields})


def filled(cls: type, seed: int = 3) -> Any:
    """A deterministic instance with no default values left."""
    values = {}
    for i, fd in enumerate(cls.__msgdef__.fields):
        k = seed + i

        def scalar(j: int, fd: FieldDef = fd) -> Any:
            if fd.is_message:
                return filled(cls.__msgdeps__[fd.type], j)
            if fd.type == "string":
                return (f"s{j}" * (j % 4))[: fd.string_bound]
            if fd.type == "bool":
                return j % 2 == 1
            if fd.type.startswith("float"):
                return j + 0.5
            return j % 100

        if fd.array is None:
            values[fd.name] = scalar(k)
        elif fd.is_bytes:
            values[fd.name] = bytes(range(k % 7 + 1 if fd.array != FIXED else fd.size))
        else:
            n = fd.size if fd.array == FIXED else min(k % 4 + 1, fd.size or 9)
            items = [scalar(k + j) for j in range(n)]
            values[fd.name] = tuple(items) if fd.array == FIXED else items
    return cls(**values)


HAND_BUILT = [
    Imu(
        header=Header(Time(1_700_000_000, 999_999_999), "body_frd"),
        orientation=Quaternion(0.1, -0.2, 0.3, 0.927),
        orientation_covariance=(-1.0, *[0.0] * 8),
        angular_velocity=Vector3(0.01, -0.02, 0.03),
        angular_velocity_covariance=tuple(float(i) for i in range(9)),
        linear_acceleration=Vector3(0.0, 0.0, -9.81),
        linear_acceleration_covariance=(math.nan, math.inf, -math.inf, -0.0, 0, 1, 2, 3, 4),
    ),
    Image(
        header=Header(Time(-1, 5), "camera_optical"),
        height=4, width=3, encoding="mono8", is_bigendian=0, step=3, data=bytes(range(12)),
    ),
    CameraInfo(
        header=Header(Time(2, 3), "camera_optical"), height=240, width=320,
        distortion_model="plumb_bob", d=[0.1, -0.2, 0.0, 0.0, 0.01],
        k=(300.0, 0, 160, 0, 300, 120, 0, 0, 1), r=(1.0, 0, 0, 0, 1, 0, 0, 0, 1),
        p=(300.0, 0, 160, 0, 0, 300, 120, 0, 0, 0, 1, 0), binning_x=1, binning_y=2,
        roi=RegionOfInterest(1, 2, 3, 4, True),
    ),
    Odometry(header=Header(Time(5, 6), "world_ned"), child_frame_id="body_frd"),
    OpticalFlow(
        header=Header(Time(7, 8), "world_ned"), stamp_prev=Time(7, 0), w=Vector3(0.1, 0.2, -0.3),
        n_points=42, n_tracked=50, quality=0.75, residual=0.125,
        status=OpticalFlow.STATUS_DEGRADED, source="vision",
    ),
    Event(
        header=Header(Time(9, 10), "καμερα/📷"), source="controller", level=Event.WARN,
        code="phase.landing", text="", data=[KeyValue("k", "v"), KeyValue("", "ü")],
    ),
    GroundCommand(header=Header(Time(1, 1), "ground"), id=7, source="rig cmd", command="set",
                  args=["a=1", "", "b=β"]),
    LinkState(owner="lockstep", links=[LinkStatus("/imu", "*", 5.0, 1.0, 0.1, 100.0, "hold", 1, 2, 3)]),
    LockstepStep(step=2**64 - 1, time_ns=-(2**63), services=["a", "bb"],
                 deliveries=[Delivery("svc", "/t", "src", 1, 2), Delivery("", "", "", 0, -1)], stop=True),
    LockstepAck(step=3, service="s", next_timer_ns=-1, published=[Published("/x", 1, 2)]),
    WrenchStamped(header=Header(Time(12, 500_000_000), "world_ned"),
                  wrench=Wrench(Vector3(0.25, -0.5, 0.9), Vector3(0.0, -0.0, 1e-300))),
]


# --- tests ---------------------------------------------------------------------------------------


def test_golden_bytes():
    # hand-computed: header, sec, nanosec, len("ab")+1, "ab\0"
    assert encode(Header(Time(1, 2), "ab")) == bytes.fromhex("00010000 01000000 02000000 03000000 616200")
    # relative offsets: a@0, count(d)@4 (empty: no alignment), b@8, count(q)@12, q[0]@16, c@24,
    # count(bs)@28, bs[0]@32, z@40, len(s)@48 + NUL@52, count(u)@56, tail@60
    align = TEST_CLASSES["rig_test_msgs/msg/Align"](
        a=1, d=[], b=2, q=[7], c=3, bs=[True], z=0.5, s="", u=[], tail=1.0
    )
    expected = (
        "00010000" "01000000" "00000000" "02000000" "01000000" "0700000000000000" "03000000"
        "01000000" "0100000000000000" "000000000000e03f" "01000000" "00000000" "00000000" "0000803f"
    )
    assert encode(align).hex() == expected
    assert encode(align) == mcap_encoder(align.__msgtype__)(plain(align))


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_defaults_and_filled_match_references(name):
    cls = CLASSES[name]
    for msg in (cls(), filled(cls), filled(cls, 8)):
        check_against_references(msg)


@pytest.mark.parametrize("msg", HAND_BUILT, ids=lambda m: type(m).__name__)
def test_hand_built_match_references(msg):
    check_against_references(msg)


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_hypothesis_matches_references(name):
    @settings(
        max_examples=40, deadline=None, database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.large_base_example],
    )
    @given(message_strategy(CLASSES[name]))
    def check(msg):
        check_against_references(msg)

    check()


def test_extreme_integers_round_trip():
    prims = TEST_CLASSES["rig_test_msgs/msg/AllPrimitives"]
    for pick in (0, 1):
        values = {fd.name: INT_RANGES[fd.type][pick] for fd in prims.__msgdef__.fields if fd.type in INT_RANGES}
        check_against_references(prims(**values, b=bool(pick), f32=-0.0, f64=math.nan, s="\x00ü"))


def test_chars_are_uint8():
    chars = TEST_CLASSES["rig_test_msgs/msg/Chars"]
    msg = chars(c=255, cs=b"\x00\xff", cf=b"abc")
    assert encode(msg) == bytes.fromhex("00010000 ff 000000 02000000 00ff 616263".replace(" ", ""))
    check_against_references(msg)


def test_bytes_like_inputs():
    data = np.arange(12, dtype=np.uint8).reshape(4, 3)
    ref = encode(HAND_BUILT[1])
    for value in (bytes(data), bytearray(data.tobytes()), memoryview(data.tobytes()), data, data.T.copy().T,
                  list(range(12))):
        assert encode(Image(header=Header(Time(-1, 5), "camera_optical"), height=4, width=3, encoding="mono8",
                            step=3, data=value)) == ref
    imu = HAND_BUILT[0]
    cov = np.array(imu.angular_velocity_covariance)
    as_numpy = Imu(**{**{f.name: getattr(imu, f.name) for f in Imu.__msgdef__.fields},
                      "angular_velocity_covariance": cov})
    assert encode(as_numpy) == encode(imu)
    arrays = TEST_CLASSES["rig_test_msgs/msg/Arrays"]
    assert decode(arrays, encode(arrays(u8f=bytearray(b"abc")))).u8f == b"abc"


def test_decode_accepts_buffers_and_names():
    data = encode(HAND_BUILT[0])
    for buf in (data, bytearray(data), memoryview(data), data + b"\x00\x00\x00"):
        assert same(decode(Imu, buf), HAND_BUILT[0])
    assert same(decode("sensor_msgs/msg/Imu", data), HAND_BUILT[0])
    assert same(decode("sensor_msgs/Imu", data), HAND_BUILT[0])
    assert codec.decoder(Imu) is codec.decoder("sensor_msgs/msg/Imu")


def test_defaults_of_msg_files():
    defaults = TEST_CLASSES["rig_test_msgs/msg/Defaults"]
    msg = defaults()
    assert (msg.a, msg.s, msg.t, msg.v, msg.f, msg.u, msg.ss, msg.neg) == (
        5, "hello # world", "plain", (1.0, 2.5, -3.0), True, b"\x01\x02", ["a", "b,c"], -16
    )
    assert (defaults.X, defaults.NAME, defaults.PI, defaults.YES) == (-3, "it's # not a comment", 3.14159, True)
    assert defaults().ss is not msg.ss
    check_against_references(msg)


# --- schema texts --------------------------------------------------------------------------------


def _depends_on_header(name: str) -> bool:
    return "std_msgs/msg/Header" in definitions.dependencies(name)


@pytest.mark.parametrize("name", definitions.all_types())
def test_schema_text(name):
    text = definitions.schema_text(name)
    deps = definitions.dependencies(name)
    assert text.startswith(definitions.definition(name).text)
    for dep in deps:
        assert text.count(f"\nMSG: {definitions.ros1_name(dep)}\n") == 1
    assert text.count("=" * 80 + "\n") == len(deps)
    if _depends_on_header(name):
        assert "MSG: builtin_interfaces/Time\n" in text
    assert definitions.schema_text(definitions.ros1_name(name)) == text


def test_header_dependency_is_found():
    for name in ("sensor_msgs/msg/Imu", "nav_msgs/msg/Odometry", "rig_msgs/msg/Event", "rig_msgs/msg/LinkState"):
        assert _depends_on_header(name)
    assert not _depends_on_header("rig_msgs/msg/LockstepStep")


def _mcap_round_trip(msgs: list[Any]) -> list[Any]:
    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start()
    for i, msg in enumerate(msgs):
        name = msg.__msgtype__
        schema = writer.register_schema(name, "ros2msg", definitions.schema_text(name, ALL_DEFS).encode())
        channel = writer.register_channel(f"/t{i}", "cdr", schema)
        writer.add_message(channel, log_time=i, data=encode(msg), publish_time=i)
    writer.finish()
    buf.seek(0)
    reader = make_reader(buf, decoder_factories=[DecoderFactory()])
    return [decoded for _, _, _, decoded in reader.iter_decoded_messages(log_time_order=True)]


def test_mcap_decoder_reads_our_payloads_with_our_schemas():
    msgs = [*HAND_BUILT, *(filled(CLASSES[name]) for name in MCAP_REFERENCE)]
    for msg, theirs in zip(msgs, _mcap_round_trip(msgs), strict=True):
        assert same(foreign_plain(theirs, type(msg)), plain(msg), strict=False), (msg, theirs)


def test_mcap_decoder_reads_negative_time():
    # mcap_ros2's built-in Time is uint32 sec: only our MSG: builtin_interfaces/Time fixes that
    (theirs,) = _mcap_round_trip([Header(Time(-2, 3), "x")])
    assert (theirs.stamp.sec, theirs.stamp.nanosec) == (-2, 3)


def test_standard_definitions_match_ros2():
    ours = rosbags_store()
    for name, ref in (get_typestore(Stores.ROS2_HUMBLE).fielddefs.items()):
        if name in definitions.registry():
            assert ours.fielddefs[name] == ref, name


def test_float32_rounding_matches_struct():
    msg = OpticalFlow(quality=0.1)
    assert decode(OpticalFlow, encode(msg)).quality == struct.unpack("<f", struct.pack("<f", 0.1))[0]
