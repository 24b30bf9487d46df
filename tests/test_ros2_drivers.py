"""The real-time rig as a ROS 2 graph, seen and driven by an independent rmw_zenoh implementation (issue 17).

The peer is zenoh-ros2-sdk (PyPI): its own keys, liveliness tokens, type hashes, attachment codec and
CDR (rosbags). It connects to the router of a real `rig up --clock realtime` (explicit
tcp/127.0.0.1 endpoint, multicast scouting off) and:

- lists the rig's topics with their types (its discovery of the rig's liveliness tokens);
- receives odometry, IMU and images with rmw_zenoh attachments;
- stands in for a service left out with `--without` as a ROS 2 driver (tests/ros2_peer_drivers.py):
  a camera driver for camera-renderer, a flow sensor for flow-estimator, a flight controller for
  controller; the rest of the rig flies on what it publishes.

Each flight: still deck, 1.2 m up, omega* = 0.5 (about 5 s of landing), the run ending 0.5 s after
touchdown. Bounds hold on a machine 3x slower, or beside a CPU hog: every wait is bounded, and what is
asserted is what the loop does (touchdown speeds, which flow the controller used, how the height
decays), not its timing to the millisecond.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from zenoh_ros2_sdk import discovery, get_registry
from zenoh_ros2_sdk.utils import get_type_hash, load_dependencies_recursive

from protocol.interface import applies
from protocol.topics import (
    CAMERA_IMAGE,
    CAMERA_INFO,
    CONTROL_THRUST,
    CONTROLLER_STATUS,
    DECK_ODOM,
    DIAGNOSTICS,
    EVENTS,
    FLOW,
    VEHICLE_CONTACT,
    VEHICLE_IMU,
    VEHICLE_ODOM,
    topic,
)
from rig.config import load
from rig.record.analysis import fit_decay_rate, height_series, messages, odom_series, stamp_s
from rig.services import interface
from tests.conftest import RigProcess, summary
from tests.ros2_peer_drivers import (
    WAIT,
    CameraDriver,
    FlightController,
    FlowSensor,
    Received,
    Recording,
    message_tree,
    ns_of,
    ros2_name,
    ros2_peer,
    type_of,
)

STARTUP = 120.0  # s, bound on the rig coming up (a few seconds here)
FLIGHT = 120.0  # s, bound on a landing's run ending (about 8 s here)
FIRST = 30.0  # s, bound on the first output of the rig fed by a peer driver (under a second here)
GRAPH = 60.0  # s, bound on the peer's graph holding every publisher of the rig (half a second here)
QUERY = 5.0  # s, bound on one liveliness query of the peer
# Still deck, 1.2 m up, a brisk landing: ln(1.2 / 0.25) / 0.5 = 3.1 s of eq 25, then the final approach.
LANDING = ("deck.vertical=[]", "vehicle.initial_position=[0, 0, -1.2]", "controller.landing.omega_star=0.5",
           "scenario.stop_after_touchdown=0.5")
SOFT = 0.3  # (m/s) touchdown speed: the final approach settles at 0.15 m/s (test_supervisor.py)
# ns, bound on publication -> the peer's callback: a few ms here, seconds for a peer starved beside a CPU hog
# (its backlog), far from any other clock (sim time, a monotonic clock) all the same
LATENCY = 10_000_000_000
STAMPED = 1_000_000_000  # ns, bound on the rig's stamp of a message -> its publication (the attachment's time)


def rig_args(without: str, *sets: str) -> list[str]:
    return ["--clock", "realtime", "--duration", "60", "--without", without,
            *[a for s in sets for a in ("--set", s)]]


def rig_config(*sets: str) -> dict[str, Any]:
    """The config the rig runs with (rig.config.load of the same --set items)."""
    return load(sets=['run.clock="realtime"', *sets])


def port_of(rig: RigProcess) -> int:
    return int(rig.endpoint.rsplit(":", 1)[1])


def events(out: Path) -> list[Any]:
    return messages(out / "rig.mcap", EVENTS)


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return message_tree(tmp_path_factory.mktemp("msgs"))


def sdk_type_hash(type_name: str) -> str:
    """The SDK's own REP 2016 hash of a type, from the .msg texts of its registry (as its publishers do)."""
    registry = get_registry()
    path = registry.get_msg_file_path(type_name)
    assert path is not None
    text = path.read_text()
    return get_type_hash(type_name, msg_definition=text,
                         dependencies=load_dependencies_recursive(type_name, text, registry))


# ------------------------------------------------------------------ the rig in hover, watched by the peer
HOVER_SETS = ("scenario.land_at=-1",)


@pytest.fixture(scope="class")
def hovering(tree: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[RigProcess, int]]:
    rig = RigProcess(tmp_path_factory.mktemp("hover") / "run", *rig_args("ground-station", *HOVER_SETS))
    try:
        rig.wait_ready(timeout=STARTUP)
        with ros2_peer(tree, port_of(rig)):
            yield rig, port_of(rig)
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]


class TestHoveringRig:
    """One real-time rig in hover (vision flow: every service of the landing loop runs) and one peer."""

    def test_peer_lists_every_declared_stream_with_its_type(self, hovering: tuple[RigProcess, int]) -> None:
        rig, port = hovering
        cfg = rig_config(*HOVER_SETS)
        running = sorted(rig.pids())
        assert {"vehicle-plant", "moving-deck", "camera-renderer", "flow-estimator", "controller"} <= set(running)
        # Every continuous stream a running service declares it publishes (the table's rate > 0), by
        # its publishers' ROS 2 node names (the service's, '-' -> '_').
        streams: dict[str, set[str]] = {}
        for name in running:
            for out in interface(name).outputs:
                if applies(out.when, cfg) and topic(out.topic).rate_hz > 0:
                    streams.setdefault(out.topic, set()).add(name.replace("-", "_"))
        assert {VEHICLE_ODOM, VEHICLE_IMU, CAMERA_IMAGE, CAMERA_INFO, FLOW, CONTROL_THRUST} <= set(streams)

        def publishers(info: Any) -> set[str]:
            return {p.node_name for p in info.publishers} if info is not None else set()

        def subscribers(info: Any) -> set[str]:
            return {s.node_name for s in info.subscribers} if info is not None else set()

        # The subscribers' side too: every declared input of a running service (the flow estimator reads
        # the images, the controller the flow, ...), and the recorder every stream (its raw rig/** input).
        readers: dict[str, set[str]] = {}
        for name in running:
            for i in interface(name).inputs:
                if not i.raw and applies(i.when, cfg) and i.topic in streams:
                    readers.setdefault(i.topic, set()).add(name.replace("-", "_"))
        for key in streams:
            readers.setdefault(key, set()).add("recorder")
        assert {"flow_estimator"} <= readers[CAMERA_IMAGE] and {"controller"} <= readers[FLOW], readers
        deadline = time.monotonic() + GRAPH
        # A peer's first liveliness queries, in its first half second, get part of the graph (0 to 7 of 32
        # tokens here): asked again until the graph has every endpoint, bounded.
        while True:
            listed = dict(discovery.get_topic_names_and_types(router_port=port, timeout=QUERY))
            infos = {key: discovery.get_topic_info(ros2_name(key), router_port=port, timeout=QUERY, verbose=True)
                     for key in streams}
            complete = (all(publishers(infos[k]) == nodes and ros2_name(k) in listed for k, nodes in streams.items())
                        and all(subscribers(infos[k]) == nodes for k, nodes in readers.items()))
            if complete or time.monotonic() > deadline:
                break
        for key, nodes in readers.items():
            assert subscribers(infos[key]) == nodes, (key, infos[key])
        for key, nodes in streams.items():
            assert listed.get(ros2_name(key)) == [type_of(key)], (key, listed.get(ros2_name(key)))
            assert publishers(infos[key]) == nodes, (key, infos[key])
            assert {p.type_hash for p in infos[key].publishers} == {sdk_type_hash(type_of(key))}, key
        # Nothing of the rig's listed under another type: every /rig/ topic has its table type, alone.
        rig_topics = {name: types for name, types in listed.items() if name.startswith("/rig/")}
        assert all(types == [type_of(name[1:])] for name, types in rig_topics.items()), rig_topics

    def test_peer_receives_odometry_imu_and_images_with_rmw_zenoh_attachments(
            self, hovering: tuple[RigProcess, int]) -> None:
        _rig, port = hovering
        want = {VEHICLE_ODOM: 40, VEHICLE_IMU: 80, CAMERA_IMAGE: 10}  # a third of a second of each
        subs = {key: Recording(ros2_name(key), type_of(key), port) for key in want}
        try:
            got = {key: subs[key].take(n, FIRST) for key, n in want.items()}
        finally:
            for sub in subs.values():
                sub.close()
        gids = {}
        for key, items in got.items():
            check_stream(key, items)
            gids[key] = items[0].attachment.gid
        assert len(set(gids.values())) == len(gids), gids  # one publisher each, each its own GID

        odom = [r.msg for r in got[VEHICLE_ODOM]]
        assert {(o.header.frame_id, o.child_frame_id) for o in odom} == {("world_ned", "body_frd")}
        assert all(-2.5 < o.pose.pose.position.z < -1.5 for o in odom)  # hovering about 2 m up (NED)
        q = odom[-1].pose.pose.orientation
        assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1.0) < 1e-6
        imu = [r.msg for r in got[VEHICLE_IMU]]
        assert {i.header.frame_id for i in imu} == {"body_frd"}
        assert all(-11.0 < i.linear_acceleration.z < -8.5 for i in imu)  # specific force -g in hover (FRD)
        images = [r.msg for r in got[CAMERA_IMAGE]]
        cfg = rig_config(*HOVER_SETS)["camera"]
        assert {(i.width, i.height, i.encoding, i.step) for i in images} == {
            (cfg["width"], cfg["height"], "mono8", cfg["width"])}
        assert all(i.data.size == cfg["width"] * cfg["height"] and i.data.std() > 5.0 for i in images)  # textured


def check_stream(key: str, items: list[Received]) -> None:
    """rmw_zenoh's attachment on every sample of one publisher: a 16-byte GID, sequence numbers counting up
    by one (from 1 at the publisher's first sample), source timestamps on the wall clock, before the
    sample's arrival by at most LATENCY, and close to the message's own stamp."""
    att = [r.attachment for r in items]
    assert {len(a.gid) for a in att} == {16}, key
    assert len({a.gid for a in att}) == 1, key
    seqs = [a.sequence_id for a in att]
    assert seqs[0] >= 1 and seqs == list(range(seqs[0], seqs[0] + len(seqs))), (key, seqs)
    for r in items:
        assert r.arrival_ns - LATENCY < r.attachment.timestamp_ns <= r.arrival_ns, (key, r.attachment)
        # published at (or just after) its stamp: the sample time of the odometry, IMU, exposure
        assert abs(r.attachment.timestamp_ns - ns_of(r.msg.header.stamp)) < STAMPED, key
    stamps = [a.timestamp_ns for a in att]
    assert stamps == sorted(stamps), key


# ------------------------------------------------------------------ ROS 2 drivers in place of services
def landed(out: Path, log: str) -> dict[str, Any]:
    s = summary(out)
    assert s["run"]["ok"] and s["run"]["stop_reason"] == "touchdown", (s["run"], log[-3000:])
    td = s["touchdown"]
    assert td is not None and td["source"] == "contact" and 0.0 < td["vertical_speed"] <= SOFT, td
    phases = [p["phase"] for p in s["phases"]]
    assert "landing" in phases and phases[-1] == "touchdown", phases
    return s


def test_a_ros2_camera_driver_drives_the_flow_estimator_and_the_landing(tree: Path, tmp_path: Path) -> None:
    """--without camera-renderer: the peer's sensor_msgs/Image (mono8) and CameraInfo, rendered from the
    odometry it subscribes to, are the only images; the vision flow from them lands the vehicle."""
    out = tmp_path / "run"
    sets = (*LANDING, "scenario.land_at=2.0")
    rig = RigProcess(out, *rig_args("camera-renderer,ground-station", *sets))
    camera = None
    try:
        rig.wait_ready(timeout=STARTUP)
        with ros2_peer(tree, port_of(rig)):
            camera = CameraDriver(rig_config(*sets), port_of(rig))
            echo = Recording(ros2_name(FLOW), type_of(FLOW), port_of(rig))  # `ros2 topic echo /rig/flow`
            try:
                camera.start()
                echo.first(lambda f: f.source == "vision" and f.status == 0, FIRST)  # from the peer's frames
                sources = {key: by_source(rig, "flow-estimator", key) for key in (CAMERA_IMAGE, CAMERA_INFO)}
                rig.proc.wait(timeout=FLIGHT)  # the controller ends the run after touchdown
            finally:
                echo.close()
                camera.close()
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    assert camera is not None and camera.timer is not None
    print(f"camera driver: {camera.sent[CAMERA_IMAGE]} frames, {camera.timer.late} late, {camera.skipped} skipped")
    landed(out, log)
    # The flow estimator took the peer's frames as from "/ros2_camera", the ROS 2 node that owns the GID.
    assert all(set(src) == {"/ros2_camera"} for src in sources.values()), sources
    mcap = out / "rig.mcap"
    validated(mcap, "flow-estimator", CAMERA_IMAGE)
    validated(mcap, "flow-estimator", CAMERA_INFO)
    images = messages(mcap, CAMERA_IMAGE)
    # The recorded images are the peer's, nearly all it sent while the rig ran (it goes on during the
    # shutdown, after the plant's last odometry). Not every one: the SDK's publishers put with Zenoh's
    # CongestionControl.DROP (as rmw_zenoh does for a keep-last history), so a frame meeting a full
    # transmission queue (a receiver starved on a busy machine) is dropped for that subscriber.
    sent = set(camera.stamps)
    until = recorded_until(mcap)
    during = {t for t in sent if t <= until}
    image_stamps = {ns_of(i.header.stamp) for i in images}
    assert image_stamps <= sent and len(image_stamps) >= 0.8 * len(during), (len(image_stamps), len(during))
    assert {ns_of(i.header.stamp) for i in messages(mcap, CAMERA_INFO)} <= sent
    flow = messages(mcap, FLOW)
    assert {f.source for f in flow} == {"vision"}
    ok = [f for f in flow if f.status == 0]
    # (a starved peer's frames come late and irregular: the estimator fails or degrades more of its pairs)
    assert len(ok) >= 0.5 * len(flow) and len(flow) >= 0.5 * len(during), (len(ok), len(flow), len(during))
    assert {ns_of(f.header.stamp) for f in flow} <= sent  # each flow from a pair of the peer's frames
    # What the estimator saw in the peer's frames is the truth: w_z = v_z / h of the odometry in the middle of
    # each frame pair, while descending above 0.3 m (a fraction of a percent here, beside a CPU hog too). The
    # descent itself is not checked against omega*: a slow loop starts the final approach higher (the delay
    # margin), and this asks only what the peer's frames show.
    vehicle, deck = odom_series(messages(mcap, VEHICLE_ODOM)), odom_series(messages(mcap, DECK_ODOM))
    t_land = landing_start(mcap)
    landing = [f for f in ok if stamp_s(f) > t_land]
    t = np.array([stamp_s(f) for f in landing]) - 0.5 / rig_config(*sets)["camera"]["rate_hz"]
    h = np.interp(t, deck.t, deck.values[:, 2]) - np.interp(t, vehicle.t, vehicle.values[:, 2])
    w_true = np.interp(t, vehicle.t, vehicle.values[:, 5]) / h
    err = np.array([f.w.z for f in landing]) - w_true
    above = h > 0.3
    assert above.sum() > 30 and np.median(w_true[above]) > 0.1  # descending
    assert np.median(np.abs(err[above])) < 0.05, np.median(np.abs(err[above]))


def recorded_until(mcap: Path) -> int:
    """(ns) the plant's last recorded odometry: the rig ran until then."""
    return max(ns_of(o.header.stamp) for o in messages(mcap, VEHICLE_ODOM))


def landing_start(mcap: Path) -> float:
    return next(stamp_s(s) for s in messages(mcap, CONTROLLER_STATUS) if s.phase == "landing")


BAD_EVERY = 25  # the flow sensor's glitches: one flow in 25 with a non-finite w_x


def test_a_ros2_flow_sensor_drives_the_controller(tree: Path, tmp_path: Path) -> None:
    """--without flow-estimator: the peer's rig_msgs/OpticalFlow (the oracle flow of the odometry it
    subscribes to) is the controller's only flow, and it lands on it. Its glitches (a non-finite w_x,
    one flow in BAD_EVERY) are refused by the controller's validation, counted against the ROS 2 node
    and recorded, like any publisher's."""
    out = tmp_path / "run"
    sets = (*LANDING, "scenario.land_at=2.0", 'flow.mode="oracle"')  # oracle: no camera needed
    rig = RigProcess(out, *rig_args("flow-estimator,ground-station", *sets))
    sensor = None
    try:
        rig.wait_ready(timeout=STARTUP)
        assert "camera-renderer" not in rig.pids()
        with ros2_peer(tree, port_of(rig)):
            sensor = FlowSensor(rig_config(*sets), port_of(rig), bad_every=BAD_EVERY)
            status = Recording(ros2_name(CONTROLLER_STATUS), type_of(CONTROLLER_STATUS), port_of(rig))
            try:
                sensor.start()
                status.first(lambda st: st.phase in ("hover", "landing"), FIRST)  # flying on the peer's flow
                sources = by_source(rig, "controller", FLOW, refused_ok=True)
                rig.proc.wait(timeout=FLIGHT)
            finally:
                status.close()
                sensor.close()
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    assert sensor is not None
    print(f"flow sensor: {sensor.sent[FLOW]} samples")
    landed(out, log)
    assert set(sources) == {"/ros2_flow"}, sources
    mcap = out / "rig.mcap"
    until = recorded_until(mcap)
    # The glitches: refused as non-finite, every one counted against the ROS 2 node, none delivered.
    bad = [t for t in sensor.bad_sent if t <= until]
    assert len(bad) >= 3, sensor.bad_sent
    last = [d for d in messages(mcap, DIAGNOSTICS) if d.service == "controller"][-1]
    stats = next(t for t in last.topics if t.topic == FLOW)
    assert {(r.reason, r.count) for r in stats.reasons} == {("non-finite", stats.rejected)}, stats
    assert 0.8 * len(bad) <= stats.rejected <= len(sensor.bad_sent), (stats, len(bad))
    # Recorded like any other: the good flows and the glitches, each as the peer sent it.
    flow = messages(mcap, FLOW)
    sent = dict(sensor.w_sent)
    glitch = [f for f in flow if math.isnan(f.w.x)]
    good = [f for f in flow if not math.isnan(f.w.x)]
    assert {ns_of(f.header.stamp) for f in glitch} <= set(sensor.bad_sent) and len(glitch) >= 0.8 * len(bad)
    during = [t for t in sent if t <= until]  # it goes on during the shutdown
    assert {f.source for f in flow} == {"oracle"} and 0.8 * len(during) <= len(good) <= len(sent)
    assert all(sent.get(ns_of(f.header.stamp)) == (f.w.x, f.w.y, f.w.z) for f in good)  # the peer's, unchanged
    used = [s for s in messages(mcap, CONTROLLER_STATUS) if s.phase in ("hover", "landing")]
    assert len(used) > 30
    values = set(sent.values())  # never a glitch's
    assert all((s.w_measured.x, s.w_measured.y, s.w_measured.z) in values for s in used)


def test_a_ros2_flight_controller_flies_the_plant(tree: Path, tmp_path: Path) -> None:
    """--without controller: the peer's rig_msgs/ThrustCommand, from the rig's controller laws run in the
    peer on the /rig/flow it subscribes to, is the plant's only command: it hovers, then descends at the
    commanded flow w_z = omega* and touches down softly."""
    out = tmp_path / "run"
    sets = (*LANDING, 'flow.mode="oracle"')
    rig = RigProcess(out, *rig_args("controller,ground-station", *sets))
    pilot = None
    try:
        rig.wait_ready(timeout=STARTUP)
        with ros2_peer(tree, port_of(rig)):
            pilot = FlightController(rig_config(*sets), port_of(rig), land_after=1.5)  # hover 1.5 s, then land
            try:
                pilot.start()
                assert pilot.wait_phase("touchdown", FLIGHT), pilot.phases
                plant = param(rig, "vehicle-plant")
                sources = by_source(rig, "vehicle-plant", CONTROL_THRUST)
            finally:
                pilot.close()
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    assert pilot is not None
    print(f"flight controller: {pilot.sent[CONTROL_THRUST]} commands, phases {pilot.phases}")
    phases = [p for _t, p in pilot.phases if p != "idle"]  # (idle until its first flow)
    # hover, landing, touchdown, with failsafe episodes (stale flow) allowed on a loaded machine: the
    # peer runs at nice 10, and a failsafe returns to the phase it interrupted
    assert set(phases) <= {"hover", "landing", "failsafe", "touchdown"}, phases
    flown = [p for p in phases if p != "failsafe"]
    assert [p for i, p in enumerate(flown) if i == 0 or flown[i - 1] != p] == ["hover", "landing", "touchdown"], phases
    s = summary(out)
    assert s["run"]["ok"] and s["run"]["stop_reason"] == "interrupted", s["run"]
    td = s["touchdown"]
    assert td is not None and td["source"] == "contact" and 0.0 < td["vertical_speed"] <= SOFT, td
    # The plant took the peer's commands, all of them, and never fell back on its own failsafe.
    assert plant["params"]["commands"] >= 0.8 * pilot.sent[CONTROL_THRUST], plant["params"]
    # Commands flowing when asked (a peer starved for over vehicle.command_timeout = 0.5 s beside a CPU hog
    # leaves the plant to its own failsafe for a while: the plant says so, with an event, and resumes).
    assert plant["params"]["failsafe"] is False, plant["params"]
    print(f"plant command timeouts: {sum(e.code == 'plant.command_timeout' for e in events(out))}")
    assert set(sources) == {"/ros2_controller"}, sources
    mcap = out / "rig.mcap"
    validated(mcap, "vehicle-plant", CONTROL_THRUST)
    thrust = messages(mcap, CONTROL_THRUST)
    assert 0.8 * pilot.sent[CONTROL_THRUST] <= len(thrust) <= pilot.sent[CONTROL_THRUST]
    # The height as commanded: held in hover, then the exponential decay of eq 25 at omega* = 0.5 until the
    # final approach (entered below 0.25 m estimated, or higher when the loop is slow: the delay margin) or
    # a failsafe (the peer's flow stale: it runs at nice 10 beside the rig). A plant on its own hold stays
    # at 1.2 m; one that ignored the landing would not decay at 0.5 1/s.
    h = height_series(messages(mcap, VEHICLE_ODOM), messages(mcap, DECK_ODOM))
    t, hh = h.t, h.values[:, 0]
    wall = pilot.epoch_ns / 1e9  # the peer's clock -> Unix time
    t_land = next(t0 for t0, p in pilot.phases if p == "landing") + wall
    hover = (t > t_land - 1.0) & (t < t_land)
    assert hover.any() and np.all(np.abs(hh[hover] - 1.2) < 0.15), hh[hover]
    t_end = min([t0 + wall for t0, code in pilot.events if code in ("landing.final_approach", "phase.failsafe")],
                default=math.inf)
    descent = (t > t_land + 0.5) & (t < t_end) & (hh > 0.3)
    # On a loaded machine the delay margin may leave eq 25 no time at all (its final approach begins above
    # 2 k tau / pi, near 1 m for tau = 0.25 s): then the final approach's settled speed is what is commanded.
    if descent.sum() >= 30:  # 120 Hz odometry: a quarter of a second of eq 25
        rate = fit_decay_rate(t[descent], hh[descent])
        print(f"height decay {rate:.3f} 1/s over {t[descent][-1] - t[descent][0]:.2f} s (omega* = 0.5)")
        assert 0.35 < rate < 0.65
    # The final approach's speed, g f / k_f = 9.81 * 0.06 / 4 = 0.15 m/s, at touchdown: neither a hold nor a fall.
    assert 0.08 < td["vertical_speed"] <= SOFT, td
    contact = next(c for c in messages(mcap, VEHICLE_CONTACT) if c.in_contact)
    assert stamp_s(contact) > t_land + 2.0  # ln(1.2 / 0.25) / 0.5 = 3.1 s of descent before the final approach


def by_source(rig: RigProcess, service: str, key: str, refused_ok: bool = False) -> dict[str, int]:
    """Who `service` received `key` from, by the publisher names the rig resolved from the GIDs; none
    refused, unless refused_ok (then only as non-finite)."""
    stats = param(rig, service)["stats"][key]
    assert set(stats["rejected"]) <= ({"non-finite"} if refused_ok else set()), stats
    return dict(stats["by_source"])


def validated(mcap: Path, service: str, key: str) -> int:
    """How many messages of `key` `service` delivered, from its last recorded rig/diagnostics; none refused."""
    last = [d for d in messages(mcap, DIAGNOSTICS) if d.service == service][-1]
    stats = next(t for t in last.topics if t.topic == key)
    assert stats.rejected == 0 and stats.delivered > 0, stats  # (received may be ahead: in the admission queue)
    return int(stats.delivered)


def param(rig: RigProcess, service: str) -> dict[str, Any]:
    replies = list(rig.session().get(f"rig/param/{service}", timeout=WAIT))
    return json.loads(next(r.ok.payload.to_bytes() for r in replies if r.ok is not None))
