"""In-process, the recorder trusts what the runtime encoded itself from a typed message of the topic's
class (rig.runtime.wire.Encoded) and checks everything else: raw publications, payloads from Zenoh."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from protocol import codec, definitions
from protocol import messages as m
from protocol.stamps import to_time
from rig.config import defaults
from rig.record.recorder import McapRecorder, check_payload
from rig.runtime import wire
from rig.runtime.node import Node
from rig.runtime.transport import MemoryBus, MemoryHub, ZenohBus
from tests.conftest import declared
from tests.test_recorder_rejected import decode_all, read_file_order

S = 1_000_000_000


def test_every_type_encoded_from_its_class_passes_the_check() -> None:
    # What the trust rests on: a payload the codec encoded from a message decodes to the same size.
    for name in definitions.all_types():
        payload = codec.encode(m.message_class(name)())
        assert check_payload(name, payload) is None, name


def test_typed_publications_are_marked_and_raw_ones_are_checked(tmp_path: Path) -> None:
    cfg = defaults()
    cfg["run"]["clock"] = "realtime"
    hub = MemoryHub()
    node = Node("t", cfg, MemoryBus(hub), lockstep=False, interface=declared(outputs=("rig/vehicle/imu",)))
    rec = McapRecorder(tmp_path / "rig.mcap", cfg)
    kinds: list[type] = []

    def on_data(key: str, payload: bytes, att: bytes | None) -> None:
        kinds.append(type(payload))
        rec.write(key, payload, att, 0)

    MemoryBus(hub).subscribe("rig/**", on_data)
    pub = node.publisher("rig/vehicle/imu")
    good = m.Imu(header=m.Header(stamp=to_time(5 * S), frame_id="body_frd"), orientation=m.Quaternion(w=1.0))
    pub.publish(good)
    encoded = codec.encode(good)
    pub.publish_raw(encoded[:20])  # raw bytes: checked, and refused
    pub.publish_raw(encoded + bytes(16))  # too long for rosbags: refused
    rec.close()
    assert kinds == [wire.Encoded, bytes, bytes]
    decoded = decode_all(tmp_path / "rig.mcap")
    assert len(decoded["rig/vehicle/imu"]) == 1
    assert [d for _t, d in read_file_order(tmp_path / "rig.mcap")["rig/vehicle/imu"]] == [encoded]
    assert rec.rejected == {("rig/vehicle/imu", "decode"): 1, ("rig/vehicle/imu", "size"): 1}


def test_nothing_is_marked_for_zenoh_or_for_another_class_of_the_same_name() -> None:
    assert ZenohBus.in_memory is False
    hub = MemoryHub()
    node = Node("t", defaults(), MemoryBus(hub), lockstep=False, interface=declared(outputs=("rig/vehicle/imu",)))
    got: list[Any] = []
    MemoryBus(hub).subscribe("rig/vehicle/imu", lambda k, p, a: got.append(type(p)))
    # A class made at run time from the same definition: the codec encodes it by its own fields.
    other = m.make_classes({"sensor_msgs/msg/Imu": definitions.definition("sensor_msgs/msg/Imu")})
    twin = other["sensor_msgs/msg/Imu"]
    assert twin is not m.Imu and twin.__msgtype__ == m.Imu.__msgtype__
    node.publisher("rig/vehicle/imu").publish(twin())
    node.publisher("rig/vehicle/imu").publish(m.Imu())
    assert got == [bytes, wire.Encoded]
