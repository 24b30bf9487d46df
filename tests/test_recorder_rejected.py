"""The recorder keeps the typed channels decodable and loses nothing: payloads that do not decode with
their topic's schema go raw into rig/rejected; messages with equal log times are written in the same
order whatever their arrival order."""

from __future__ import annotations

import random
import struct
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_time
from rig.config import defaults
from rig.record.channel_names import channel_key
from rig.record.recorder import McapRecorder
from rig.runtime import wire

S = 1_000_000_000


def cfg(clock: str = "lockstep", **recorder: Any) -> dict[str, Any]:
    c = defaults()
    c["run"]["clock"] = clock
    c["recorder"].update(recorder)
    return c


def att(src: str, seq: int, pub_ns: int) -> bytes:
    return wire.attach(src, "rig/test", seq, pub_ns)


def imu(t_ns: int, **kw: Any) -> bytes:
    return codec.encode(m.Imu(header=m.Header(stamp=to_time(t_ns), frame_id="body_frd"),
                              orientation=m.Quaternion(), **kw))


def event(t_ns: int, text: str, source: str = "svc") -> bytes:
    return codec.encode(m.Event(header=m.Header(stamp=to_time(t_ns)), source=source, level=20, code="x",
                                text=text))


def read_file_order(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out[channel_key(channel.topic)].append((message.log_time, message.data))
    return out


def decode_all(path: Path) -> dict[str, list[Any]]:
    """Every message through mcap_ros2 and rosbags (both must decode it); mcap_ros2's objects per topic."""
    store = get_typestore(Stores.EMPTY)
    out: dict[str, list[Any]] = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        for schema in summary.schemas.values():
            store.register(get_types_from_msg(schema.data.decode(), schema.name))
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            store.deserialize_cdr(message.data, schema.name)
            out[channel_key(channel.topic)].append(decoded)
    return out


def test_payloads_that_do_not_decode_go_raw_to_rig_rejected(tmp_path: Path) -> None:
    t = 5 * S
    good = imu(t)
    valid_event = event(t, "ab")
    rng = random.Random(3)
    # Each bad payload is broken by construction, with the reason it must get.
    huge_len = bytearray(valid_event)
    frame_len_at = 4 + 8  # after the encapsulation header and the stamp: header.frame_id's length word
    assert struct.unpack_from("<I", huge_len, frame_len_at)[0] == 1  # "" is a length-1 string (its NUL)
    struct.pack_into("<I", huge_len, frame_len_at, 0x7FFFFFF0)
    not_utf8 = valid_event.replace(b"ab\x00", b"\xff\xfe\x00")
    assert not_utf8 != valid_event
    bad: list[tuple[str, bytes, str]] = [
        ("rig/vehicle/imu", b"", "decode"),
        ("rig/vehicle/imu", b"\xff" + bytes(rng.randrange(256) for _ in range(200)), "decode"),  # not CDR_LE
        ("rig/vehicle/imu", good[: len(good) // 2], "decode"),  # truncated
        ("rig/events", bytes(huge_len), "decode"),
        ("rig/events", not_utf8, "decode"),  # what made mcap_ros2 raise UnicodeDecodeError
        ("rig/vehicle/imu", good + bytes(16), "size"),  # rosbags refuses more than 3 bytes after a message
        ("rig/vehicle/imu", b"\x00\x00" + good[2:], "decode"),  # big-endian CDR: not what the rig speaks
        ("rig/not/a/topic", good, "unknown-topic"),
    ]
    nan_body = imu(t + 1, angular_velocity=m.Vector3(x=float("nan")))  # decodes: a typed message
    path = tmp_path / "rig.mcap"
    rec = McapRecorder(path, cfg())
    rec.write("rig/vehicle/imu", good, att("vehicle-plant", 1, t), 0)
    rec.write("rig/events", valid_event, att("controller", 1, t), 0)
    for i, (topic, payload, _reason) in enumerate(bad):
        rec.write(topic, payload, att("flooder", i + 1, t + 10 + i), 0)
    rec.write("rig/vehicle/imu", nan_body, att("flooder", 100, t + 1), 0)
    rec.write("rig/vehicle/imu", good[:10], None, 7 * S)  # no runtime header: arrival time, no publisher
    rec.close()

    decoded = decode_all(path)
    assert len(decoded["rig/vehicle/imu"]) == 2 and len(decoded["rig/events"]) == 1
    assert decoded["rig/events"][0].text == "ab"
    rejected = [codec.decode(m.Rejected, data) for _t, data in read_file_order(path)["rig/rejected"]]
    assert len(rejected) == len(bad) + 1 == len(decoded["rig/rejected"])
    by_payload = {r.data: r for r in rejected}
    for i, (topic, payload, reason) in enumerate(bad):
        r = by_payload[payload]  # kept byte for byte
        assert (r.topic, r.reason, r.publisher, r.seq) == (topic, reason, "flooder", i + 1), (r, reason)
        assert r.header.stamp == to_time(t + 10 + i)
        assert r.type == ("" if topic == "rig/not/a/topic" else
                          {"rig/vehicle/imu": "sensor_msgs/msg/Imu", "rig/events": "rig_msgs/msg/Event"}[topic])
        if reason == "decode":
            assert r.detail
    headless = by_payload[good[:10]]
    assert (headless.publisher, headless.seq, headless.header.stamp) == ("", 0, to_time(7 * S))
    assert rec.rejected[("rig/vehicle/imu", "decode")] == 4 + 1 and rec.rejected[("rig/events", "decode")] == 2


def test_equal_log_times_are_written_in_the_same_order_whatever_the_arrival_order(tmp_path: Path) -> None:
    # What a lockstep run does: five services publish rig/diagnostics at the same sim instants; their
    # messages arrive in any order, less than a window apart, among the other streams.
    services = ["controller", "flow-estimator", "camera-renderer", "vehicle-plant", "moving-deck"]
    msgs: list[tuple[str, bytes, bytes, float]] = []  # topic, payload, attachment, arrival key
    rng = random.Random(1)
    for k in range(1, 6):
        for svc in services:
            pub = k * S
            arrival = pub + rng.random() * 0.4 * S
            msgs.append(("rig/events", event(pub, f"{svc} at {k}", svc), att(svc, k, pub), arrival))
        for i in range(10):
            pub = k * S + i * S // 10
            msgs.append(("rig/vehicle/imu", imu(pub), att("vehicle-plant", k * 10 + i, pub), pub))
    files = []
    for trial in range(3):
        # Trials 1 and 2 arrive out of order, by less than the hold (2 x lockstep.window = 1 s of sim
        # time): at most 0.4 + 0.55 s later than their log time.
        order = sorted(msgs, key=lambda x: x[3] + (rng.uniform(0, 0.55) * S if trial else 0))
        path = tmp_path / f"rig{trial}.mcap"
        rec = McapRecorder(path, cfg())
        for topic, payload, a, _ in order:
            rec.write(topic, payload, a, 0)
        rec.close()
        files.append(read_file_order(path))
    assert files[0] == files[1] == files[2]
    events = [codec.decode(m.Event, d) for _t, d in files[0]["rig/events"]]
    # Equal times in publisher order; times nondecreasing.
    assert [e.source for e in events[:5]] == sorted(services)
    assert [t for t, _ in files[0]["rig/events"]] == sorted(t for t, _ in files[0]["rig/events"])


def test_a_held_message_is_written_within_the_wall_clock_bound(tmp_path: Path) -> None:
    # Real time, a long reorder hold: nothing newer arrives, the wall-clock bound (chunk_seconds) writes it.
    rec = McapRecorder(tmp_path / "rig.mcap", cfg("realtime", reorder_seconds=10.0, chunk_seconds=0.05))
    now = time.time_ns()
    rec.write("rig/vehicle/imu", imu(now), att("vehicle-plant", 1, now), now)
    assert rec.counts == {}  # held: the newest log time is not 10 s past it
    t0 = time.monotonic()
    while not rec.counts and time.monotonic() - t0 < 30.0:
        rec.tick()
        time.sleep(0.01)  # the recorder's own timer ticks at 10 Hz; this polls it faster
    waited = time.monotonic() - t0
    rec.close()
    assert rec.counts == {"rig/vehicle/imu": 1}
    assert waited >= 0.05 * 0.5  # released by the wall-clock bound, not at once
    assert len(decode_all(tmp_path / "rig.mcap")["rig/vehicle/imu"]) == 1
