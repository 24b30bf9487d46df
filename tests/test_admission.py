"""rig.runtime.admission without a transport: who is delivered directly, bounded newest-wins queues, budgets,
publishers with a record of valid messages first."""

from __future__ import annotations

from rig.runtime.admission import Admission, cdr_header_ok


def payloads(src: str, n: int, size: int = 10) -> list[bytes]:
    return [f"{src}:{i}:".encode().ljust(size, b".") for i in range(n)]


def test_own_publishers_are_the_declared_ones_rig_services_and_adapters() -> None:
    adm = Admission()
    assert adm.own("rig/flow", "flow-estimator") and not adm.own("rig/flow", "controller")
    assert not adm.own("rig/flow", "intruder") and not adm.own("rig/flow", "?")
    assert adm.own("rig/events", "controller") and adm.own("rig/events", "supervisor")  # "*" topics
    assert not adm.own("rig/events", "intruder")
    assert adm.own("rig/camera/image", "camera-adapter") and adm.own("rig/vehicle/imu", "replay")
    assert not cdr_header_ok(b"") and not cdr_header_ok(b"\x00\x01\x00") and not cdr_header_ok(b"\x01\x00\x00\x00")
    assert cdr_header_ok(b"\x00\x01\x00\x00")


def test_the_queue_keeps_the_newest_and_counts_what_it_drops() -> None:
    adm = Admission(queue=8, untrusted_hz=1e4, untrusted_total_hz=1e4)  # budgets that hold all 8 at once
    sent = payloads("x", 100)
    dropped = 0
    schedules = 0
    for p in sent:
        d, schedule = adm.offer("rig/flow", "x", p, None)
        dropped += d
        schedules += schedule
    assert dropped == 92 and adm.pending_by_source("rig/flow") == {"x": 8}
    assert schedules == 1  # one drain scheduled until the queue is taken empty
    out, delay = adm.take(100)
    assert [p for _t, _s, p, _m in out] == sent[-8:] and delay is None
    assert adm.offer("rig/flow", "x", b"again", None) == (0, True)


def test_a_full_untrusted_queue_is_saturated_a_known_one_is_not() -> None:
    # Saturated: the receiving thread refuses the next payload unread (Node._on_data), instead of
    # pushing out a queued one; a publisher with a record of valid messages keeps newest-wins.
    adm = Admission(queue=4)
    assert not adm.saturated("rig/flow", "x")  # never heard
    for p in payloads("x", 4):
        adm.offer("rig/flow", "x", p, None)
    assert adm.saturated("rig/flow", "x") and not adm.saturated("rig/odom", "x")
    adm.take(1)
    assert not adm.saturated("rig/flow", "x")
    adm.offer("rig/flow", "x", b"x:again", None)
    adm.verdict("rig/flow", "x", True)
    assert not adm.saturated("rig/flow", "x")


def test_the_byte_bound_covers_every_queue_of_the_node() -> None:
    adm = Admission(queue=100, max_bytes=1000)
    a, b = payloads("a", 2, 400), payloads("b", 2, 400)
    assert adm.offer("rig/flow", "a", a[0], None)[0] == 0
    assert adm.offer("rig/flow", "a", a[1], None)[0] == 0
    assert adm.offer("rig/flow", "b", b[0], None)[0] == 1  # b has nothing queued to drop: its new one is refused
    assert adm.pending_by_source("rig/flow") == {"a": 2}
    assert adm.offer("rig/flow", "a", payloads("a", 3, 400)[2], None)[0] == 1  # a's oldest makes room
    assert adm.pending_by_source("rig/flow") == {"a": 2}


def test_budgets_bound_the_decoding_of_untrusted_publishers() -> None:
    # One token per publisher (1/s, the bucket holds at least one); the total budget holds one as well.
    adm = Admission(untrusted_hz=1.0, untrusted_total_hz=1.0, queue=10)
    for src in ("a", "b"):
        for p in payloads(src, 5):
            adm.offer("rig/flow", src, p, None)
    out, delay = adm.take(100)
    assert len(out) == 1 and delay is not None and 0.0 < delay <= 1.0
    out2, _ = adm.take(100)
    assert out2 == []  # nothing more before the buckets refill (a second away)


def test_a_publisher_with_valid_messages_is_served_first_and_loses_that_by_sending_garbage() -> None:
    adm = Admission(untrusted_hz=1.0, untrusted_total_hz=1.0, known_hz=1000.0, queue=10)
    adm.verdict("rig/flow", "good", True)
    for src in ("bad", "good"):
        for p in payloads(src, 5):
            adm.offer("rig/flow", src, p, None)
    out, _ = adm.take(6)
    assert [s for _t, s, _p, _m in out[:5]] == ["good"] * 5 and out[5][1] == "bad"
    adm.verdict("rig/flow", "good", False)  # one rejected message: -5, below zero again
    for p in payloads("good", 3):
        adm.offer("rig/flow", "good", p, None)
    out, _ = adm.take(10)
    assert len(out) == 0  # now under the untrusted budgets, which "bad" has used up this second
