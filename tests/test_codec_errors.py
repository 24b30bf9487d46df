"""Malformed payloads always raise DecodeError (quickly, without large allocations); values that
do not fit raise EncodeError naming the field."""

from __future__ import annotations

import contextlib
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import definitions, messages
from protocol.codec import HEADER, DecodeError, EncodeError, decode, encode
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
    Time,
    Vector3,
)

FIXED_TEXT = """
uint8[4] raw
string<=3 short
int32[<=2] few
geometry_msgs/Point[2] points
bool[] flags
"""
FIXED_DEF = definitions.parse_msg(FIXED_TEXT, "rig_test_msgs/Fixed")
Fixed = messages.make_classes({FIXED_DEF.name: FIXED_DEF})[FIXED_DEF.name]

SAMPLES = [
    Header(Time(1, 2), "world_ned"),
    Imu(header=Header(Time(3, 4), "body_frd"), angular_velocity=Vector3(1.0, 2.0, 3.0)),
    Image(header=Header(Time(5, 6), "camera_optical"), height=2, width=3, encoding="mono8", step=3,
          data=bytes(range(6))),
    CameraInfo(header=Header(Time(7, 8), "c"), distortion_model="plumb_bob", d=[0.1, 0.2, 0.3]),
    Odometry(header=Header(Time(9, 0), "world_ned"), child_frame_id="body_frd"),
    OpticalFlow(header=Header(Time(1, 1), "w"), status=2, source="oracle", quality=0.5),
    Event(header=Header(Time(2, 2), "x"), source="s", level=20, code="c", text="t",
          data=[KeyValue("k", "v"), KeyValue("kk", "")]),
    GroundCommand(id=4, source="s", command="set", args=["a=1", "b=2"]),
    LinkState(owner="o", links=[LinkStatus("/t", "*", 1.0, 2.0, 0.5, 3.0, "hold", 1, 2, 3)]),
    LockstepStep(step=1, time_ns=2, services=["a", "b"], deliveries=[Delivery("t", "/x", "s", 3, 4)], stop=True),
    LockstepAck(step=1, service="s", next_timer_ns=-1, published=[Published("/x", 1, 2)]),
    Fixed(raw=b"abcd", short="ab", few=[1, 2], flags=[True, False, True]),
]
IDS = [type(m).__name__ for m in SAMPLES]
QUICK = settings(max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


def decode_or_error(cls: type, data: bytes) -> None:
    """Decoding must succeed or raise DecodeError, fast."""
    start = time.perf_counter()
    with contextlib.suppress(DecodeError):
        decode(cls, data)
    assert time.perf_counter() - start < 0.5  # generous: catches hangs, not scheduler hiccups


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_every_truncation_is_rejected(msg):
    data = encode(msg)
    for cut in range(len(data)):
        with pytest.raises(DecodeError):
            decode(type(msg), data[:cut])


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_trailing_bytes_are_ignored(msg):
    data = encode(msg)
    for tail in (b"\x00", b"\x00\x00\x00", b"garbage"):
        assert decode(type(msg), data + tail) == msg


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_huge_lengths_at_every_offset(msg):
    data = bytearray(encode(msg))
    for pos in range(4, len(data) - 3, 4):
        for value in (0xFFFFFFFF, 0x80000000, 0x7FFFFFFF, len(data)):
            patched = bytearray(data)
            struct.pack_into("<I", patched, pos, value)
            decode_or_error(type(msg), bytes(patched))


def test_huge_string_and_sequence_lengths():
    header = HEADER + struct.pack("<iiI", 0, 0, 0xFFFFFFFF) + b"abc\x00"
    with pytest.raises(DecodeError):
        decode(Header, header)
    # GroundCommand: header(stamp, frame_id ""), id, source "", command "", args count
    body = struct.pack("<iiI", 0, 0, 1) + b"\x00" + b"\x00" * 3 + struct.pack("<II", 4, 1) + b"\x00\x00\x00\x00"
    body += struct.pack("<I", 1) + b"\x00" + b"\x00" * 3
    ok = HEADER + body + struct.pack("<I", 0)
    assert decode(GroundCommand, ok) == GroundCommand(id=4)
    for count in (0xFFFFFFFF, 10**6):
        with pytest.raises(DecodeError):
            decode(GroundCommand, HEADER + body + struct.pack("<I", count))


@pytest.mark.parametrize(
    "data",
    [b"", b"\x00", b"\x00\x01", b"\x00\x01\x00", b"\x00\x00\x00\x00" + encode(SAMPLES[0])[4:],
     b"\x01\x01\x00\x00" + encode(SAMPLES[0])[4:], b"\x00\x03\x00\x00" + encode(SAMPLES[0])[4:]],
)
def test_bad_header(data):
    with pytest.raises(DecodeError):
        decode(Header, data)


def test_header_options_are_ignored():
    data = b"\x00\x01\x00\x03" + encode(SAMPLES[0])[4:]
    assert decode(Header, data) == SAMPLES[0]


def test_bad_strings():
    good = encode(Header(Time(0, 0), "ab"))
    assert good.endswith(b"ab\x00")
    with pytest.raises(DecodeError, match="NUL"):
        decode(Header, good[:-1] + b"x")
    with pytest.raises(DecodeError):
        decode(Header, good[:-3] + b"\xff\xfe\x00")
    # some writers encode an empty string with length 0 (no NUL)
    assert decode(Header, HEADER + struct.pack("<iiI", 1, 2, 0)) == Header(Time(1, 2), "")


def test_bad_input_types():
    for data in (5, 10**12, "text", None, 1.5):
        with pytest.raises(DecodeError):
            decode(Imu, data)


@pytest.mark.parametrize("cls", [type(m) for m in SAMPLES], ids=IDS)
@QUICK
@given(data=st.one_of(st.binary(max_size=300), st.binary(max_size=300).map(lambda b: HEADER + b)))
def test_random_bytes(cls, data):
    decode_or_error(cls, data)


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
@QUICK
@given(edits=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=4))
def test_mutated_payloads(msg, edits):
    data = bytearray(encode(msg))
    for pos, byte in edits:
        data[pos % len(data)] = byte
    decode_or_error(type(msg), bytes(data))


# --- encode errors -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("msg", "where"),
    [
        (OpticalFlow(status=256), "status"),
        (OpticalFlow(status=-1), "status"),
        (OpticalFlow(n_points=1.5), "n_points"),
        (OpticalFlow(quality=1e39), "quality"),
        (OpticalFlow(quality="x"), "quality"),
        (OpticalFlow(source=None), "source"),
        (Imu(header=Header(Time(2**31, 0))), "header.stamp.sec"),
        (Time(0, -1), "nanosec"),
        (Time(0, 2**32), "nanosec"),
        (LockstepStep(step=2**64), "step"),
        (LockstepStep(time_ns=-(2**63) - 1), "time_ns"),
        (Header(frame_id=b"bytes"), "frame_id"),
        (Header(frame_id="\ud800"), "frame_id"),
        (Imu(header=None), "header"),
        (Imu(orientation_covariance=(0.0,) * 8), "orientation_covariance"),
        (Imu(orientation_covariance=(0.0,) * 8, angular_velocity_covariance=(0.0,) * 10), "orientation_covariance"),
        (Imu(linear_acceleration_covariance=(0.0,) * 10), "linear_acceleration_covariance"),
        (Imu(angular_velocity_covariance=None), "angular_velocity_covariance"),
        (GroundCommand(args=["a", 5]), "args[1]"),
        (GroundCommand(args="ab"), "args"),
        (Event(data=[KeyValue("k", 3)]), "data[0].value"),
        (Event(data=[None]), "data[0]"),
        (LockstepStep(deliveries=[Delivery(seq=-1)]), "deliveries[0].seq"),
        (Image(data=5), "data"),
        (Image(data="abc"), "data"),
        (Image(data=[1, 256]), "data"),
        (CameraInfo(d=[0.0, "x"]), "d[1]"),
        (Fixed(raw=b"abc"), "raw"),
        (Fixed(raw=b"abcde"), "raw"),
        (Fixed(short="abcd"), "short"),
        (Fixed(few=[1, 2, 3]), "few"),
        (Fixed(points=(Fixed.__msgdeps__["geometry_msgs/msg/Point"](),)), "points"),
        (Fixed(flags=None), "flags"),
    ],
    ids=lambda v: v if isinstance(v, str) else type(v).__name__,
)
def test_encode_errors_name_the_field(msg, where):
    with pytest.raises(EncodeError) as info:
        encode(msg)
    assert str(info.value).startswith(where + ":"), str(info.value)


def test_encode_rejects_non_messages():
    for value in (object(), {"sec": 1}, None, Time):
        with pytest.raises(EncodeError):
            encode(value)


def test_errors_are_value_errors():
    assert issubclass(EncodeError, ValueError) and issubclass(DecodeError, ValueError)


def test_lenient_sequence_inputs():
    # any sequence works for fixed arrays, numpy arrays included
    odo = Odometry()
    odo.pose.covariance = [1.0] * 36
    assert decode(Odometry, encode(odo)).pose.covariance == (1.0,) * 36
    odo.pose.covariance = np.ones(36)
    assert decode(Odometry, encode(odo)).pose.covariance == (1.0,) * 36
    fixed = Fixed(raw=np.frombuffer(b"wxyz", dtype=np.uint8), few=(1,), flags=(True,))
    assert decode(Fixed, encode(fixed)) == Fixed(raw=b"wxyz", few=[1], flags=[True])
