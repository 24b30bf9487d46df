"""protocol.definitions (parsing), protocol.messages (generated classes), protocol.stamps."""

from __future__ import annotations

import dataclasses
import pickle

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import definitions, messages
from protocol.definitions import FIXED, SEQUENCE, FieldDef
from protocol.messages import (
    CameraInfo,
    Clock,
    Duration,
    Event,
    Header,
    Image,
    Imu,
    LockstepStep,
    OpticalFlow,
    Quaternion,
    Time,
    message_class,
)
from protocol.stamps import to_ns, to_sec, to_time

EXPECTED = {
    "builtin_interfaces": ["Duration", "Time"],
    "geometry_msgs": ["Point", "Pose", "PoseWithCovariance", "Quaternion", "Twist", "TwistWithCovariance",
                      "Vector3", "Wrench", "WrenchStamped"],
    "nav_msgs": ["Odometry"],
    "rosgraph_msgs": ["Clock"],
    "sensor_msgs": ["CameraInfo", "Image", "Imu", "RegionOfInterest"],
    "std_msgs": ["Header"],
    "rig_msgs": ["CommandResult", "Contact", "ControllerStatus", "DeckInfo", "Delivery", "Event",
                 "GroundCommand", "KeyValue", "LinkState", "LinkStatus", "LockstepAck", "LockstepStep",
                 "OpticalFlow", "Published", "ThrustCommand"],
}


def test_all_types():
    names = definitions.all_types()
    assert names == sorted(names)
    for pkg, types in EXPECTED.items():
        for t in types:
            assert f"{pkg}/msg/{t}" in names


def test_definition_lookup():
    imu = definitions.definition("sensor_msgs/Imu")
    assert imu is definitions.definition("sensor_msgs/msg/Imu")
    assert imu.package == "sensor_msgs" and imu.short_name == "Imu"
    assert imu.fields[0] == FieldDef("header", "std_msgs/msg/Header")
    assert imu.fields[2] == FieldDef("orientation_covariance", "float64", FIXED, 9)
    assert imu.dependencies == ("std_msgs/msg/Header", "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Vector3")
    image = definitions.definition("sensor_msgs/msg/Image")
    assert image.fields[-1] == FieldDef("data", "uint8", SEQUENCE) and image.fields[-1].is_bytes
    pose = definitions.definition("geometry_msgs/Pose")
    assert [f.type for f in pose.fields] == ["geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion"]
    assert [f.default for f in definitions.definition("geometry_msgs/Quaternion").fields] == [0.0, 0.0, 0.0, 1.0]
    flow = definitions.definition("rig_msgs/OpticalFlow")
    assert [(c.name, c.type, c.value) for c in flow.constants] == [
        ("STATUS_OK", "uint8", 0), ("STATUS_DEGRADED", "uint8", 1), ("STATUS_FAILED", "uint8", 2)
    ]
    with pytest.raises(KeyError):
        definitions.definition("sensor_msgs/msg/Nope")
    with pytest.raises(ValueError):
        definitions.definition("Imu")


def test_parse_details():
    mdef = definitions.parse_msg(
        "Header h  # comment\nPoint[] pts\nstring<=8[<=3] names\nint64[4] q [1, 2, 3, 4]\n"
        "string S='x#y'  # trailing\nuint8 U=0xff\n",
        "my_pkg/Thing",
    )
    assert mdef.name == "my_pkg/msg/Thing"
    assert [f.type for f in mdef.fields] == ["std_msgs/msg/Header", "my_pkg/msg/Point", "string", "int64"]
    assert mdef.fields[2] == FieldDef("names", "string", SEQUENCE, 3, 8)
    assert mdef.fields[3].default == (1, 2, 3, 4)
    assert [(c.name, c.value) for c in mdef.constants] == [("S", "x#y"), ("U", 255)]


@pytest.mark.parametrize(
    "text",
    ["wstring w", "int32 a b c", "uint8 x 256", "bool b maybe", "float64[2] v [1.0]", "int32 a\nint32 a",
     "int32 9bad", "Foo<=3 x", "int32[0] z", "geometry_msgs/Point p 1", "int8 C=200"],
)
def test_parse_errors(text):
    with pytest.raises(ValueError):
        definitions.parse_msg(text, "my_pkg/Bad")


def test_check_closed():
    a = definitions.parse_msg("B b", "p/A")
    b = definitions.parse_msg("A[] a", "p/B")
    with pytest.raises(ValueError, match="recursive"):
        definitions.check_closed({a.name: a, b.name: b})
    with pytest.raises(ValueError, match="unknown"):
        definitions.check_closed({a.name: a})


def test_classes_and_defaults():
    assert Imu.__msgtype__ == "sensor_msgs/msg/Imu" and Time.__msgtype__ == "builtin_interfaces/msg/Time"
    assert message_class("sensor_msgs/msg/Imu") is Imu is message_class("sensor_msgs/Imu")
    imu = Imu()
    assert imu.orientation == Quaternion(0.0, 0.0, 0.0, 1.0)
    assert imu.orientation_covariance == (0.0,) * 9
    assert imu.header == Header(Time(0, 0), "")
    assert Imu().header is not imu.header
    assert Image().data == b"" and CameraInfo().d == [] and len(CameraInfo().p) == 12
    assert Event().data == [] and Event().data is not Event().data
    assert LockstepStep().services == [] and LockstepStep().stop is False
    assert Clock().clock == Time() and Duration(1, 2).nanosec == 2
    assert OpticalFlow.STATUS_FAILED == 2 and Event.WARN == 30
    assert [f.name for f in dataclasses.fields(Time)] == ["sec", "nanosec"]
    with pytest.raises(AttributeError):
        imu.not_a_field = 1  # slots
    assert pickle.loads(pickle.dumps(imu)) == imu


def test_every_type_is_exported():
    for name in definitions.all_types():
        cls = message_class(name)
        assert getattr(messages, cls.__name__) is cls
        assert cls.__name__ in messages.__all__
        cls()


def test_short_name_clash_is_refused():
    defs = {d.name: d for d in (definitions.parse_msg("int32 a", "pkg_a/Same"),
                                definitions.parse_msg("int32 b", "pkg_b/Same"))}
    with pytest.raises(ImportError, match="Same"):
        messages.short_names(messages.make_classes(defs))


def test_stamps():
    assert to_time(0) == Time(0, 0)
    assert to_time(-1) == Time(-1, 999_999_999)
    assert to_time(1_500_000_000) == Time(1, 500_000_000)
    assert to_ns(Time(-1, 999_999_999)) == -1
    assert to_sec(Time(2, 250_000_000)) == 2.25


@settings(database=None)
@given(st.integers(-(2**31) * 10**9, (2**31 - 1) * 10**9 + 999_999_999))
def test_stamps_round_trip(ns):
    t = to_time(ns)
    assert 0 <= t.nanosec < 10**9 and to_ns(t) == ns
