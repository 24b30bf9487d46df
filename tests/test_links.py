"""Link shaping semantics (the same class runs in the lockstep master and in real time)."""

from __future__ import annotations

import math

import pytest

from rig.runtime.links import LinkCommand, LinkSettings, LinkShaper, LinkTable, parse_link_args, parse_link_command

NS = 1_000_000_000


def stream(rate_hz: float, n: int) -> list[int]:
    return [k * NS // int(rate_hz) for k in range(n)]


def test_identity_delivers_at_publication() -> None:
    sh = LinkShaper("t", "s")
    assert [sh.offer(i, t).due for i, t in enumerate(stream(30, 5))] == stream(30, 5)


def test_latency_is_exact() -> None:
    sh = LinkShaper("t", "s", LinkSettings(latency_ms=50))
    for i, t in enumerate(stream(15, 20)):
        assert sh.offer(i, t).due == t + 50_000_000


def test_jitter_is_bounded_and_centred() -> None:
    sh = LinkShaper("t", "s", LinkSettings(latency_ms=40, jitter_ms=10), seed=3)
    delays = [(sh.offer(i, t).due - t) / 1e6 for i, t in enumerate(stream(100, 4000))]
    assert min(delays) >= 30.0 and max(delays) <= 50.0
    mean = sum(delays) / len(delays)
    # uniform on [30, 50]: std of the mean = (20 / sqrt(12)) / sqrt(n)
    assert abs(mean - 40.0) < 5 * (20 / math.sqrt(12)) / math.sqrt(len(delays))


def test_drop_rate_matches_the_probability() -> None:
    n, p = 20000, 0.1
    sh = LinkShaper("t", "s", LinkSettings(drop=p), seed=1)
    dropped = sum(sh.offer(i, i * 1000).due is None for i in range(n))
    assert abs(dropped - n * p) < 5 * math.sqrt(n * p * (1 - p))
    assert sh.dropped == dropped


def test_decisions_do_not_depend_on_who_computes_them() -> None:
    a = LinkShaper("rig/flow", "controller", LinkSettings(drop=0.3, jitter_ms=5, latency_ms=10), seed=9)
    b = LinkShaper("rig/flow", "controller", LinkSettings(drop=0.3, jitter_ms=5, latency_ms=10), seed=9)
    c = LinkShaper("rig/flow", "recorder", LinkSettings(drop=0.3, jitter_ms=5, latency_ms=10), seed=9)
    ta = [a.offer(i, t).due for i, t in enumerate(stream(30, 300))]
    assert ta == [b.offer(i, t).due for i, t in enumerate(stream(30, 300))]
    assert ta != [c.offer(i, t).due for i, t in enumerate(stream(30, 300))]


def test_decimate_30_to_15_keeps_every_other_message() -> None:
    sh = LinkShaper("t", "s", LinkSettings(rate_hz=15))
    kept = [i for i, t in enumerate(stream(30, 60)) if sh.offer(i, t).due is not None]
    assert kept == list(range(0, 60, 2))
    assert sh.limited == 30


def test_sample_and_hold_delivers_the_newest_at_each_instant() -> None:
    sh = LinkShaper("t", "s", LinkSettings(rate_hz=10, rate_mode="hold"))
    decisions = [sh.offer(i, t) for i, t in enumerate(stream(30, 31))]
    instants = sorted({d.due for d in decisions})
    assert all(d % (NS // 10) == 0 for d in instants)
    # Messages 1, 2, 3 fall in (0, 0.1]: 1 and 2 are superseded by 3 at instant 0.1 s.
    assert decisions[2].cancels == 1 and decisions[3].cancels == 2 and decisions[4].cancels is None
    assert decisions[3].due == NS // 10


def test_table_rules_per_subscriber_override_wildcards() -> None:
    table = LinkTable([{"topic": "rig/flow", "subscriber": "*", "latency_ms": 20},
                       {"topic": "rig/flow", "subscriber": "controller", "latency_ms": 80}], seed=0)
    assert table.shaper("rig/flow", "controller").settings.latency_ms == 80
    assert table.shaper("rig/flow", "recorder").settings.latency_ms == 20
    table.set("rig/flow", "*", latency_ms=5)
    assert table.shaper("rig/flow", "recorder").settings.latency_ms == 5
    assert table.shaper("rig/flow", "controller").settings.latency_ms == 80


def test_bad_settings_are_refused_with_the_key_named() -> None:
    with pytest.raises(ValueError, match="drop"):
        LinkSettings().updated(drop=2.0)
    with pytest.raises(ValueError, match="latency"):
        parse_link_args(["latency=5"])
    with pytest.raises(ValueError, match="latency_ms"):
        parse_link_args(["latency_ms=abc"])
    assert parse_link_args(["latency_ms=80", "rate_mode=hold"]) == {"latency_ms": 80.0, "rate_mode": "hold"}


def test_one_parser_for_the_link_command_with_the_offending_part_named() -> None:
    # The nodes, the lockstep master and the supervisor all parse `rig cmd link` with this.
    assert parse_link_command(["rig/flow", "drop=1.0", "subscriber=controller"]) == LinkCommand(
        "rig/flow", "controller", {"drop": 1.0})
    assert parse_link_command(["rig/flow", "subscriber=controller", "latency_ms=80"]).changes == {"latency_ms": 80.0}
    assert parse_link_command(["rig/vehicle/imu", "rate_hz=15"]).subscriber == "*"
    for args, why in ((["rig/nope", "drop=1"], "unknown topic 'rig/nope'"), ([], "expected TOPIC"),
                      (["drop=1"], "expected TOPIC"), (["rig/flow", "subscriber=nobody"], "unknown subscriber"),
                      (["rig/flow", "subscriber=controller", "subscriber=recorder"], "more than one"),
                      (["rig/flow", "latency_ms=abc"], "latency_ms")):
        with pytest.raises(ValueError, match=why):
            parse_link_command(args)


def test_a_time_window_shapes_only_messages_published_inside_it() -> None:
    """start/stop are scenario seconds: sim ns in lockstep (epoch 0), wall ns - run.epoch_ns in real time."""
    for epoch in (0, 1_700_000_000 * NS):
        table = LinkTable([{"topic": "rig/flow", "subscriber": "controller", "drop": 1.0, "start": 2.0,
                            "stop": 3.5}], seed=0, epoch_ns=epoch)
        sh = table.shaper("rig/flow", "controller")
        pubs = [epoch + t for t in stream(30, 150)]  # 5 s at 30 Hz
        kept = [(t - epoch) / NS for i, t in enumerate(pubs) if sh.offer(i, t).due is not None]
        assert kept == [t / NS for t in stream(30, 150) if not 2.0 <= t / NS < 3.5]
        assert sh.dropped == 45
    other = LinkTable([{"topic": "rig/flow", "subscriber": "controller", "drop": 1.0, "start": 2.0}], seed=0)
    assert other.shaper("rig/flow", "recorder").offer(0, 5 * NS).due == 5 * NS  # another subscriber
    assert other.shaper("rig/flow", "controller").offer(1, 100 * NS).due is None  # no stop: for good
    assert other.settings_for("rig/flow", "controller").windowed


def test_a_window_can_be_set_at_run_time_and_is_checked() -> None:
    assert parse_link_args(["drop=1.0", "start=4.5", "stop=6"]) == {"drop": 1.0, "start": 4.5, "stop": 6.0}
    with pytest.raises(ValueError, match="start"):
        LinkSettings().updated(start=-1.0)
