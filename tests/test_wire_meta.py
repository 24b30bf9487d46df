"""rig.runtime.wire.unpack: the last attachment's metadata is reused for the same object only, and a
publisher name learnt later is seen at once."""

from __future__ import annotations

from rig.runtime import wire


def test_the_same_attachment_gives_the_same_metadata_and_a_new_one_its_own() -> None:
    a = wire.attach("vehicle-plant", "rig/vehicle/imu", 7, 1234, wire.MANAGED)
    first = wire.unpack(a, "rig/vehicle/imu")
    assert first is not None and (first.src, first.seq, first.pub_ns, first.managed) == ("vehicle-plant", 7, 1234, True)
    assert wire.unpack(a, "rig/vehicle/imu") == first
    b = wire.attach("vehicle-plant", "rig/vehicle/imu", 8, 1300, wire.MANAGED)
    assert wire.unpack(b, "rig/vehicle/imu").seq == 8  # type: ignore[union-attr]
    assert wire.unpack(bytes(a), "rig/vehicle/imu") == first  # an equal copy decodes alike
    assert wire.unpack(None, "rig/vehicle/imu") is None
    assert wire.unpack(a[:-1], "rig/vehicle/imu") is None


def test_a_name_learnt_after_the_first_unpack_is_resolved_on_the_next() -> None:
    name = "late-joiner-7f3a"
    g = wire.RIG_GID + bytes((0,)) + wire.name_hash(name) + bytes(4)
    att = wire.pack(g[: wire.GID_SIZE], 1, 5)
    before = wire.unpack(att, "rig/flow")
    assert before is not None and before.src.startswith(wire.UNRESOLVED)
    wire.learn(name)
    after = wire.unpack(att, "rig/flow")
    assert after is not None and after.src == name
