"""Input validation: every reason of rig.runtime.validation through the node runtime, the duplicate filter,
the input counters on rig/diagnostics, and hypothesis fuzzing of every service's subscriptions in
process (payloads that pass validation reach the real callbacks: nothing may raise, nothing
non-finite may reach the vehicle)."""

from __future__ import annotations

import math
import random
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import codec
from protocol import messages as m
from protocol.definitions import INT_RANGES
from protocol.stamps import to_time
from protocol.topics import BY_KEY
from rig.config import defaults
from rig.runtime import wire
from rig.runtime.lockstep import InlineStepper, Master
from rig.runtime.node import Node
from rig.runtime.transport import MemoryBus, MemoryHub
from rig.runtime.validation import REASONS, DuplicateFilter, Limits, content_reason, limits_from_config, nonfinite_field
from rig.services import lockstep_order
from rig.services import setup_function as service_setup
from rig.tools.fuzz_payloads import KINDS, Mutator, built_seed, flip_bits, layout, numeric_slots
from tests.conftest import declared, inline_nodes


def realtime_cfg(tmp: Path | None = None, **flow: Any) -> dict[str, Any]:
    cfg = defaults()
    cfg["run"]["clock"] = "realtime"
    cfg["run"]["epoch_ns"] = time.time_ns()
    cfg["run"]["out"] = str(tmp or ".")
    cfg["flow"].update(flow)
    return cfg


class Harness:
    """A service's node on an in-memory bus, its executor not running: the test delivers by hand."""

    def __init__(self, service: str, cfg: dict[str, Any]) -> None:
        self.hub = MemoryHub()
        self.node = Node(service, cfg, MemoryBus(self.hub), lockstep=False)
        self.published: list[tuple[str, bytes]] = []
        MemoryBus(self.hub).subscribe("rig/**", lambda k, p, a: self.published.append((k, p)))
        service_setup(service)(self.node)
        self.node.start()
        self.seq = 0

    def deliver(self, topic: str, payload: bytes, src: str = "peer", seq: int | None = None,
                pub_ns: int | None = None) -> None:
        if seq is None:
            self.seq += 1
            seq = self.seq
        meta = wire.Meta(src, seq, pub_ns if pub_ns is not None else time.time_ns())
        self.node._now = max(self.node._now, time.time_ns())
        self.node._deliver(topic, payload, meta)

    def stats(self, topic: str) -> Any:
        return self.node.stats_for(topic)


def flow_msg(stamp_ns: int, **kw: Any) -> Any:
    fields = {"w": m.Vector3(z=0.1), "quality": 0.9, "status": 0, "source": "test",
              "stamp_prev": to_time(stamp_ns - 33_000_000)}
    fields.update(kw)
    return m.OpticalFlow(header=m.Header(stamp=to_time(stamp_ns)), **fields)


def thrust_msg(stamp_ns: int, u: tuple[float, float, float] = (0.0, 0.0, -8.3), **kw: Any) -> Any:
    fields = {"u": m.Vector3(x=u[0], y=u[1], z=u[2]), "thrust": math.hypot(*u), "attitude": m.Quaternion()}
    fields.update(kw)
    return m.ThrustCommand(header=m.Header(stamp=to_time(stamp_ns)), **fields)


# ---------------------------------------------------------------- every reason through the runtime
def test_each_reason_is_counted_and_the_callback_never_sees_the_message() -> None:
    h = Harness("controller", realtime_cfg(mode="oracle"))
    now = time.time_ns()
    cases = [
        ("decode", b"\x00\x01\x00\x00garbage"),
        ("non-finite", codec.encode(flow_msg(now, w=m.Vector3(x=math.nan)))),
        ("non-finite", codec.encode(flow_msg(now, residual=math.inf))),
        ("out-of-range", codec.encode(flow_msg(now, quality=1.5))),
        ("out-of-range", codec.encode(flow_msg(now, quality=-0.1))),
        ("out-of-range", codec.encode(flow_msg(now, w=m.Vector3(z=1e6)))),
        ("out-of-range", codec.encode(flow_msg(now, status=9))),
        ("out-of-range", codec.encode(flow_msg(now, stamp_prev=to_time(now + 10**9)))),
        ("future-stamp", codec.encode(flow_msg(now + 10 * 10**9))),
    ]
    for _reason, payload in cases:
        h.deliver("rig/flow", payload)
    st_ = h.stats("rig/flow")
    want: dict[str, int] = {}
    for reason, _ in cases:
        want[reason] = want.get(reason, 0) + 1
    assert st_.rejected == want
    assert st_.delivered == 0 and st_.received == len(cases)
    good = codec.encode(flow_msg(now))
    h.deliver("rig/flow", good)
    assert st_.delivered == 1
    # Older than what was accepted: out of order.
    h.deliver("rig/flow", codec.encode(flow_msg(now - 10**9)))
    assert st_.rejected["out-of-order"] == 1 and st_.delivered == 1
    # The same wire header again: a duplicate, refused before decoding.
    h.deliver("rig/flow", good, seq=500, pub_ns=123)
    h.deliver("rig/flow", good, seq=500, pub_ns=123)
    assert st_.rejected["duplicate"] == 1
    assert set(st_.rejected) <= set(REASONS)


def test_plant_refuses_absurd_thrust_nan_and_non_unit_attitude_and_keeps_its_command() -> None:
    h = Harness("vehicle-plant", realtime_cfg())
    now = time.time_ns()
    h.deliver("rig/control/thrust", codec.encode(thrust_msg(now)))
    applied = h.node._param_getter()["commands"]
    bad = [thrust_msg(now + 1, u=(0.0, 0.0, -1e4)), thrust_msg(now + 2, u=(math.nan, 0.0, -8.0)),
           thrust_msg(now + 3, attitude=m.Quaternion(x=0.5, w=0.5)), thrust_msg(now + 4, thrust=-1.0),
           thrust_msg(now + 5, yaw=math.inf)]
    for msg in bad:
        h.deliver("rig/control/thrust", codec.encode(msg))
    st_ = h.stats("rig/control/thrust")
    assert st_.rejected == {"out-of-range": 2, "non-finite": 2, "not-unit": 1}
    assert h.node._param_getter()["commands"] == applied == 1


def test_image_sizes_encodings_and_camera_mismatch(tmp_path: Path) -> None:
    h = Harness("flow-estimator", realtime_cfg(tmp_path, mode="vision"))
    now = time.time_ns()
    # Intrinsics the estimator cannot work with (30 deg aperture of a 32 px image: too few pixels for
    # flow.n_points) are refused, not a crash of the service.
    tiny = m.CameraInfo(header=m.Header(stamp=to_time(now)), width=32, height=24,
                        k=(40.0, 0.0, 16.0, 0.0, 40.0, 12.0, 0.0, 0.0, 1.0))
    h.deliver("rig/camera/info", codec.encode(tiny))
    assert h.stats("rig/camera/info").rejected == {"out-of-range": 1}
    info = m.CameraInfo(header=m.Header(stamp=to_time(now)), width=320, height=240,
                        k=(600.0, 0.0, 160.0, 0.0, 600.0, 120.0, 0.0, 0.0, 1.0))
    h.deliver("rig/camera/info", codec.encode(info))
    assert h.stats("rig/camera/info").delivered == 1
    w, ht = 320, 240

    def image(**kw: Any) -> bytes:
        fields = {"height": ht, "width": w, "encoding": "mono8", "step": w, "data": bytes(w * ht)}
        fields.update(kw)
        return codec.encode(m.Image(header=m.Header(stamp=to_time(now)), **fields))

    h.deliver("rig/camera/image", image(data=bytes(w * ht - 1)))  # data shorter than step * height
    h.deliver("rig/camera/image", image(data=bytes(w * ht + 1)))  # longer
    h.deliver("rig/camera/image", image(step=w // 2, data=bytes(w // 2 * ht)))  # step < width
    h.deliver("rig/camera/image", image(width=0, step=0, data=b""))
    h.deliver("rig/camera/image", image(encoding="yuv422"))
    h.deliver("rig/camera/image", image(encoding="rgb8", step=3 * w, data=bytes(3 * w * ht)))  # valid, not for LK
    h.deliver("rig/camera/image", image(width=16, step=16, data=bytes(16 * ht)))  # not this camera
    assert h.stats("rig/camera/image").rejected == {"size": 4, "encoding": 2, "mismatch": 1}
    h.deliver("rig/camera/image", image())
    assert h.stats("rig/camera/image").delivered == 1
    bad_info = m.CameraInfo(header=m.Header(stamp=to_time(now)), width=w, height=ht, k=(0.0,) * 9)
    h.deliver("rig/camera/info", codec.encode(bad_info))
    assert h.stats("rig/camera/info").rejected == {"out-of-range": 2}


def test_odometry_quaternion_imu_contact_and_deck_bounds() -> None:
    lim = Limits()
    odom = m.Odometry(header=m.Header(stamp=to_time(1)))
    assert content_reason("rig/vehicle/odom", odom, lim) is None
    odom.pose.pose.orientation = m.Quaternion(w=0.9)
    assert content_reason("rig/vehicle/odom", odom, lim) == "not-unit"
    odom.pose.pose.orientation = m.Quaternion()
    odom.pose.covariance = (0.0,) * 35 + (math.nan,)
    assert content_reason("rig/vehicle/odom", odom, lim) == "non-finite"
    imu = m.Imu(orientation=m.Quaternion(w=0.0))
    assert content_reason("rig/vehicle/imu", imu, lim) == "not-unit"
    imu.orientation_covariance = (-1.0,) + (0.0,) * 8  # ROS: no orientation estimate
    assert content_reason("rig/vehicle/imu", imu, lim) is None
    assert content_reason("rig/vehicle/contact", m.Contact(height=-5.0), lim) == "out-of-range"
    assert content_reason("rig/vehicle/contact", m.Contact(height=0.05), lim) is None
    assert content_reason("rig/deck/info", m.DeckInfo(max_vertical_acceleration=-1.0), lim) == "out-of-range"
    assert content_reason("rig/deck/info", m.DeckInfo(max_vertical_acceleration=1e9), lim) == "out-of-range"
    # Controller status may carry NaN (flow_age before the first sample): not refused for it.
    assert content_reason("rig/controller/status", m.ControllerStatus(flow_age=math.nan), lim) is None
    assert nonfinite_field(m.ControllerStatus(flow_age=math.nan)) == "flow_age"


def test_config_limits_follow_the_thrust_limits() -> None:
    cfg = defaults()
    cfg["vehicle"]["thrust_max"] = 40.0
    lim = limits_from_config(cfg)
    assert lim.max_thrust == pytest.approx(1.5 * 40.0)
    assert content_reason("rig/control/thrust", thrust_msg(0, u=(0.0, 0.0, -50.0)), lim) is None
    assert content_reason("rig/control/thrust", thrust_msg(0, u=(0.0, 0.0, -61.0)), lim) == "out-of-range"


def test_a_validator_or_callback_that_raises_is_counted_not_fatal() -> None:
    hub = MemoryHub()
    node = Node("t", realtime_cfg(), MemoryBus(hub), lockstep=False,
                interface=declared(inputs=("rig/deck/info", "rig/vehicle/contact"), own_check=("rig/deck/info",)))
    calls: list[Any] = []

    def boom(msg: Any) -> str | None:
        raise ZeroDivisionError

    def cb(msg: Any) -> None:
        calls.append(msg)
        raise RuntimeError("service bug")

    node.subscribe("rig/deck/info", lambda msg: None, validate=boom)
    node.subscribe("rig/vehicle/contact", cb)
    node.start()
    now = time.time_ns()
    node._deliver("rig/deck/info", codec.encode(m.DeckInfo(header=m.Header(stamp=to_time(now)))))
    node._deliver("rig/vehicle/contact", codec.encode(m.Contact(header=m.Header(stamp=to_time(now)))))
    assert node.stats_for("rig/deck/info").rejected == {"invalid": 1}
    assert node.stats_for("rig/vehicle/contact").rejected == {"callback-error": 1}
    assert len(calls) == 1 and node.stats_for("rig/vehicle/contact").delivered == 0


# ---------------------------------------------------------------- duplicates
def test_duplicate_filter_window_restart_and_bounded_sources() -> None:
    f = DuplicateFilter(window=4, max_sources=2)
    assert not f.seen("k", "a", 1, 100)
    assert f.seen("k", "a", 1, 100)
    assert not f.seen("k", "a", 1, 900)  # the publisher restarted: seq 1 again, a new publication time
    assert not f.seen("k2", "a", 1, 100)  # per topic
    for s in range(2, 8):
        assert not f.seen("k", "a", s, 100 + s)
    assert not f.seen("k", "a", 1, 100)  # fell out of the window of 4
    assert not f.seen("k", "b", 1, 1) and not f.seen("k", "c", 1, 1)
    assert len(f._seen) == 2  # the least recently active publisher is forgotten


def test_arrivals_per_publisher_are_counted_in_a_bounded_table() -> None:
    from rig.runtime.node import MAX_SOURCES, OTHER_SOURCES

    h = Harness("controller", realtime_cfg())
    payload = codec.encode(flow_msg(time.time_ns()))
    names = [f"peer{i}" for i in range(MAX_SOURCES + 50)]
    for i, name in enumerate(names):
        h.node._on_data("rig/flow", payload, wire.attach(name, "rig/flow", i + 1, time.time_ns()))
    counts = h.stats("rig/flow").by_source
    assert len(counts) == MAX_SOURCES + 1
    assert counts[OTHER_SOURCES] == 50 and counts["peer0"] == 1
    assert sum(counts.values()) == len(names)


def test_delivery_latency_is_measured_from_the_publication_time_in_the_header() -> None:
    import json

    h = Harness("controller", realtime_cfg())
    for i in range(10):
        pub_ns = time.time_ns() - (5 + i) * 1_000_000  # published 5..14 ms ago
        h.deliver("rig/flow", codec.encode(flow_msg(pub_ns)), pub_ns=pub_ns)
    lat = json.loads(h.node._on_param_query("", None))["stats"]["rig/flow"]["latency"]
    assert lat["n"] == 10
    assert 10_000 <= lat["median_us"] < 1_000_000 and lat["p99_us"] >= 14_000
    # The publisher side: its time (the executor's, 3 ms ago) -> the put.
    h.node._now = time.time_ns() - 3_000_000
    h.node.publisher("rig/controller/status").publish(m.ControllerStatus())
    lag = json.loads(h.node._on_param_query("", None))["stats"]["rig/controller/status"]["publish_lag"]
    assert lag["n"] == 1 and 3_000 <= lag["median_us"] < 1_000_000


def test_lockstep_deliveries_are_not_filtered_for_duplicates() -> None:
    cfg = defaults()
    node = Node("t", cfg, MemoryBus(MemoryHub()), lockstep=True, interface=declared(inputs=("rig/events",)))
    got: list[Any] = []
    node.subscribe("rig/events", got.append)
    node.start()
    ev = codec.encode(m.Event(code="x"))
    node._deliver("rig/events", ev)  # lockstep deliveries carry no header: the master made them once
    node._deliver("rig/events", ev)
    assert len(got) == 2


# ---------------------------------------------------------------- counters on rig/diagnostics
def test_input_stats_message_and_diagnostics_in_a_lockstep_run() -> None:
    cfg = defaults()
    cfg["flow"]["mode"] = "oracle"
    order = lockstep_order(cfg)
    assert order == ["moving-deck", "vehicle-plant", "flow-estimator", "controller"]  # no camera with oracle flow
    hub = MemoryHub()
    diag: list[Any] = []
    MemoryBus(hub).subscribe("rig/diagnostics", lambda k, p, a: diag.append(codec.decode(m.InputStats, p)))
    nodes = inline_nodes(cfg, hub, order)
    master = Master(cfg, list(nodes), InlineStepper(nodes), MemoryBus(hub))
    master.run(2.5)
    by_service = {d.service: d for d in diag}
    assert set(by_service) == {"vehicle-plant", "flow-estimator", "controller"}  # the deck subscribes to nothing
    assert len([d for d in diag if d.service == "controller"]) == 3  # t = 0, 1, 2 s at 1 Hz
    ctl = {t.topic: t for t in by_service["controller"].topics}
    assert set(ctl) == {"rig/flow", "rig/deck/info", "rig/vehicle/contact", "rig/vehicle/imu"}  # imu: the failsafe
    assert ctl["rig/flow"].received > 50 and ctl["rig/flow"].delivered == ctl["rig/flow"].received
    assert ctl["rig/flow"].rejected == 0 and ctl["rig/flow"].reasons == []
    # and the same counters as the queryable
    node = nodes["controller"]
    node.reject("rig/flow", "decode")
    stats = node.input_stats()
    row = next(t for t in stats.topics if t.topic == "rig/flow")
    assert row.rejected == 1 and [(r.reason, r.count) for r in row.reasons] == [("decode", 1)]


# ---------------------------------------------------------------- the fuzzer's payloads, in process
def _seed(topic: str, stamp_ns: int) -> Any:
    seed = built_seed(topic, stamp_ns)
    if topic == "rig/camera/image":  # the size of the camera info the flow estimator was built from
        seed = m.Image(header=seed.header, width=320, height=240, encoding="mono8", step=320, data=bytes(320 * 240))
    return seed


def test_fuzz_payloads_are_refused_for_what_was_broken_in_them(tmp_path: Path) -> None:
    """Every subscribed topic of every service, through the node runtime: the plausible seed is accepted,
    and each payload the generator built with one thing broken is refused for that thing (the
    generator's account of what it broke, not rig.runtime.validation's), kind by kind."""
    rng = random.Random(3)
    kinds_seen: set[str] = set()
    reasons_seen: set[str] = set()
    for name, flow in SERVICES.items():
        cfg = realtime_cfg(tmp_path / name, **flow)
        h = Harness(name, cfg)
        lim = limits_from_config(cfg)
        for topic in sorted(h.node._subs):
            now = time.time_ns()
            seed = codec.encode(_seed(topic, now - 50_000_000))
            st_ = h.stats(topic)
            h.deliver(topic, seed)  # the live stream's last accepted stamp
            assert st_.delivered == 1 and not st_.rejected, (name, topic, st_.rejected)
            mut = Mutator(topic, seed, lim, rng, streaming=True)
            want: dict[str, dict[str, int]] = {}
            sent: list[tuple[int, int]] = []
            for i in range(150):
                t = time.time_ns()
                p = mut.next(t, sent)
                if p.header is not None:
                    seq, pub = p.header
                else:
                    seq, pub = 10_000 + i, t
                    sent.append((seq, pub))
                before = dict(st_.rejected)
                h.deliver(topic, p.data, src="fuzz", seq=seq, pub_ns=pub)
                got = {r: n - before.get(r, 0) for r, n in st_.rejected.items() if n != before.get(r, 0)}
                if topic == "rig/ground/command":  # commands that decode are refused by the handlers
                    assert got == ({"decode": 1} if p.reason == "decode" else {}), (p.kind, got)
                else:
                    assert got == {p.reason: 1}, (name, topic, p.kind, p.reason, got)
                want.setdefault(p.kind, {}).setdefault(p.reason, 0)
                want[p.kind][p.reason] += 1
                reasons_seen.add(p.reason)
            assert st_.delivered == 1, (name, topic)  # nothing the fuzzer built got through
            kinds_seen |= set(want)
    assert kinds_seen == set(KINDS)
    assert {"decode", "duplicate", "non-finite", "out-of-range", "not-unit", "size", "encoding", "future-stamp",
            "out-of-order"} <= reasons_seen


def test_the_fuzzers_layout_of_every_message_agrees_with_the_codec() -> None:
    """rig.tools.fuzz_payloads finds counts and floats in a payload from the .msg definitions alone: its size of every
    message type (with strings and sequences filled) equals the codec's, and its float offsets hold
    the message's floats."""
    import struct

    now = time.time_ns()
    topics = [t for t in sorted(BY_KEY)
              if "header" in {f.name for f in m.message_class(BY_KEY[t].type).__msgdef__.fields}]
    assert len(topics) >= 15
    for topic in topics:
        msg = _seed(topic, now)
        data = codec.encode(msg)
        lay = layout(msg)
        assert lay.size == len(data), topic
        values = [struct.unpack_from("<d" if n == 8 else "<f", data, off)[0] for off, n in lay.floats]
        assert values == [s.get() for s in numeric_slots(codec.decode(type(msg), data), floats_only=True)], topic
        for i in lay.lengths:  # a count beyond the end of the payload
            bad = bytearray(data)
            struct.pack_into("<I", bad, i, len(data))
            with pytest.raises(codec.DecodeError):
                codec.decode(type(msg), bytes(bad))


# ---------------------------------------------------------------- hypothesis, in process, every service
SERVICES = {
    "controller": {"mode": "oracle"},
    "vehicle-plant": {"mode": "oracle"},
    "camera-renderer": {"mode": "vision"},
    "flow-estimator": {"mode": "vision"},
}


@pytest.fixture(scope="module")
def harnesses(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Harness]:
    out = {}
    for name, flow in SERVICES.items():
        out[name] = Harness(name, realtime_cfg(tmp_path_factory.mktemp(name), **flow))
    # A realistic starting state: one valid message on every input.
    now = time.time_ns()
    for h in out.values():
        for topic in sorted(h.node._subs):
            seed = built_seed(topic, now)
            if topic == "rig/camera/image":
                seed = m.Image(header=seed.header, width=320, height=240, encoding="mono8", step=320,
                               data=bytes(320 * 240))
            h.deliver(topic, codec.encode(seed))
    return out


def _message_values(draw: Any, msg: Any) -> Any:
    """Overwrite some numbers of a valid message with hypothesis floats/ints (any value, NaN included)."""
    slots = [s for s in numeric_slots(msg) if s.obj is not msg.header.stamp]
    for slot in draw(st.lists(st.sampled_from(slots), max_size=6)) if slots else []:
        if slot.type in ("float32", "float64"):
            slot.set(draw(st.floats(width=32 if slot.type == "float32" else 64)))
        else:
            lo, hi = INT_RANGES[slot.type]
            slot.set(draw(st.integers(lo, hi)))
    return msg


@st.composite
def payloads(draw: Any, topic: str) -> bytes:
    now = time.time_ns()
    kind = draw(st.sampled_from(("bytes", "values", "mutant")))
    if kind == "bytes":
        return draw(st.binary(max_size=600))
    msg = built_seed(topic, now + draw(st.integers(-2 * 10**9, 2 * 10**9)))
    if kind == "values":
        return codec.encode(_message_values(draw, msg))
    mut = Mutator(topic, codec.encode(msg), Limits(), random.Random(draw(st.integers(0, 2**32))), streaming=False)
    return mut.next(now, []).data


def _check_no_crash(h: Harness, topic: str, data: bytes) -> None:
    st_ = h.stats(topic)
    before = (st_.received, st_.delivered, sum(st_.rejected.values()))
    h.deliver(topic, data)
    after = (st_.received, st_.delivered, sum(st_.rejected.values()))
    assert after[0] == before[0] + 1
    assert after[1] + after[2] == before[1] + before[2] + 1  # delivered or rejected, exactly once
    assert st_.rejected.get("callback-error", 0) == 0 and st_.rejected.get("invalid", 0) == 0


FUZZ_SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                                 HealthCheck.too_slow])


@FUZZ_SETTINGS
@given(data=st.data())
def test_hypothesis_controller_inputs(harnesses: dict[str, Harness], data: Any) -> None:
    h = harnesses["controller"]
    topic = data.draw(st.sampled_from(sorted(h.node._subs)))
    _check_no_crash(h, topic, data.draw(payloads(topic)))
    node = h.node
    # Whatever got through, the next command is finite and within the limits.
    node._now = time.time_ns()
    node._timers[0].callback()  # the control step (setup's only timer; the runtime's come after it)
    _k, p = next((k, p) for k, p in reversed(h.published) if k == "rig/control/thrust")
    cmd = codec.decode(m.ThrustCommand, p)
    assert all(math.isfinite(x) for x in (cmd.u.x, cmd.u.y, cmd.u.z, cmd.thrust))
    assert cmd.thrust <= node.cfg["controller"]["limits"]["max_thrust"] + 1e-9


@FUZZ_SETTINGS
@given(data=st.data())
def test_hypothesis_plant_inputs(harnesses: dict[str, Harness], data: Any) -> None:
    h = harnesses["vehicle-plant"]
    topic = data.draw(st.sampled_from(sorted(h.node._subs)))
    _check_no_crash(h, topic, data.draw(payloads(topic)))
    node = h.node
    for tm in node._timers:
        node._now = time.time_ns()
        tm.callback()
    _k, p = next((k, p) for k, p in reversed(h.published) if k == "rig/vehicle/odom")
    odom = codec.decode(m.Odometry, p)
    pos = odom.pose.pose.position
    assert all(math.isfinite(x) for x in (pos.x, pos.y, pos.z))


@FUZZ_SETTINGS
@given(data=st.data())
def test_hypothesis_camera_and_flow_inputs(harnesses: dict[str, Harness], data: Any) -> None:
    name = data.draw(st.sampled_from(("camera-renderer", "flow-estimator")))
    h = harnesses[name]
    topic = data.draw(st.sampled_from(sorted(h.node._subs)))
    _check_no_crash(h, topic, data.draw(payloads(topic)))
    if name == "camera-renderer":
        h.node._now = time.time_ns()
        h.node._timers[0].callback()  # render from whatever pose got through


@settings(max_examples=300, deadline=None)
@given(att=st.binary(max_size=64))
def test_wire_header_of_any_bytes_unpacks_or_is_none(att: bytes) -> None:
    meta = wire.unpack(att)
    assert meta is None or (isinstance(meta.src, str) and meta.seq >= 0)


def test_random_payloads_reach_the_callbacks_not_only_rejections(tmp_path: Path) -> None:
    """The same payload kinds as the hypothesis tests, from a seeded generator: valid-but-odd messages
    reach every service (the fuzzing exercises the callbacks, not only the checks)."""
    rng = random.Random(5)
    for name, flow in SERVICES.items():
        h = Harness(name, realtime_cfg(tmp_path / name, **flow))
        for i in range(300):
            topic = rng.choice(sorted(h.node._subs))
            msg = built_seed(topic, time.time_ns())  # in order: what is refused is the content
            if i % 3 == 0:
                slots = [s for s in numeric_slots(msg) if s.obj is not msg.header.stamp]
                for slot in rng.sample(slots, min(2, len(slots))):
                    lo, hi = INT_RANGES.get(slot.type, (-1e3, 1e3))
                    slot.set(rng.uniform(lo, hi) if slot.type.startswith("float") else rng.randint(int(lo), int(hi)))
                data = codec.encode(msg)
            elif i % 3 == 1:
                data = flip_bits(codec.encode(msg), rng)
            else:
                data = codec.encode(msg)
            _check_no_crash(h, topic, data)
        delivered = sum(h.stats(t).delivered for t in h.node._subs)
        rejected = sum(sum(h.stats(t).rejected.values()) for t in h.node._subs)
        assert delivered > 50 and rejected > 30, (name, delivered, rejected)
