"""rig.supervise.sink_process's pipe: what the parent marked as encoded by its runtime arrives marked in
the observers' child (its recorder trusts it, as the parent's would); everything else arrives as plain
bytes and is checked. Through a real pipe, in frames larger than one read."""

from __future__ import annotations

import os
import threading

import pytest

from protocol import codec
from protocol import messages as m
from rig.runtime import wire
from rig.runtime.transport import MemoryBus, MemoryHub
from rig.supervise.sink_process import ENCODED, _read_feed, encode_frame


def test_the_mark_of_a_runtime_encoded_payload_crosses_the_pipe_and_a_plain_one_stays_plain() -> None:
    image = codec.encode(m.Image(height=240, width=320, encoding="mono8", step=320, data=bytes(320 * 240)))
    sent = []
    for i in range(40):  # 3 MB: frames split across the reader's 1 MB reads
        att = wire.attach("camera-renderer", "rig/camera/image", i + 1, i * 33_000_000)
        sent.append(("rig/camera/image", wire.Encoded(image) if i % 2 else image, att if i % 3 else None))
    sent.append(("rig/flow", b"\x00\x01 not a message", None))  # what publish_raw or a fuzzer puts
    got: list[tuple[str, type, bytes, bytes | None]] = []
    hub = MemoryHub()
    bus = MemoryBus(hub)
    bus.subscribe("rig/**", lambda k, p, a: got.append((k, type(p), bytes(p), a)))
    rfd, wfd = os.pipe()

    def write() -> None:
        with os.fdopen(wfd, "wb") as f:
            for key, payload, att in sent:
                f.write(encode_frame(key, payload, att))

    writer = threading.Thread(target=write)
    writer.start()
    _read_feed(rfd, bus)
    writer.join()
    assert [(k, bytes(p), a) for k, p, a in sent] == [(k, p, a) for k, _t, p, a in got]
    assert [type(p) for _k, p, _a in sent] == [t for _k, t, _p, _a in got]
    assert got[1][1] is wire.Encoded and got[0][1] is bytes and got[-1][1] is bytes


def test_a_key_too_long_for_the_frame_is_refused_not_marked() -> None:
    with pytest.raises(ValueError, match="at most"):
        encode_frame("k" * ENCODED, b"", None)
