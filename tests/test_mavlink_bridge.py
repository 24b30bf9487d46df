"""MAVLink bridge (rig adapter mavlink) against a scripted autopilot and flow sensor on loopback UDP.

1. Both directions, field by field: the autopilot streams what the bridge requests and the test
   compares rig/vehicle/imu and rig/flow with the autopilot's truth (w = v / h in world NED from a
   derotated, tilted PX4Flow reading and the range rate); the test publishes thrust commands on
   rig/control/thrust and the autopilot checks each SET_ATTITUDE_TARGET, then the offboard rules:
   engage only after > 1 s of set-points, stop on a mode change, on disarm and on lost heartbeats.
2. The real configuration of a drone with a PX4Flow-type sensor: `rig up --clock realtime --without
   vehicle-plant,camera-renderer,flow-estimator` plus the bridge; the vehicle exists only on the
   MAVLink side (eq 5 integrated by the scripted autopilot) and the rig's controller lands it.
"""

from __future__ import annotations

import itertools
import json
import math
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from protocol import codec, frames
from protocol import messages as m
from protocol.stamps import to_ns, to_time
from rig.adapters import mavlink_codec as mc
from rig.adapters.mavlink_offboard import OFFBOARD, PRIMING, STOPPED, WAITING, Offboard, OffboardConfig
from rig.record.analysis import messages
from rig.runtime import wire
from rig.runtime.ros2_graph import zenoh_key
from tests.conftest import ROOT, RigProcess, endpoint, rig_cmd, rig_env, summary
from tests.mavlink_peer import OFFBOARD as AP_OFFBOARD
from tests.mavlink_peer import POSCTL, Kinematic, ScriptedAutopilot, euler_quat

RATES = {"HIGHRES_IMU": 100.0, "ATTITUDE_QUATERNION": 50.0, "OPTICAL_FLOW_RAD": 25.0, "DISTANCE_SENSOR": 50.0,
         "EXTENDED_SYS_STATE": 5.0}
RATE_SETS = ["mavlink.imu_rate_hz=100", "mavlink.attitude_rate_hz=50", "mavlink.flow_rate_hz=25",
             "mavlink.distance_rate_hz=50"]
MAX_THRUST = 20.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sets(*items: str) -> list[str]:
    return [a for s in items for a in ("--set", s)]


# ------------------------------------------------------------------ pure logic
def test_codec_conventions() -> None:
    q = mc.euler_to_quaternion(0.1, -0.2, 0.7)
    assert q == pytest.approx(euler_quat(0.1, -0.2, 0.7), abs=1e-12)
    assert mc.yaw_of(q) == pytest.approx(0.7)
    assert mc.xyzw_to_wxyz(mc.wxyz_to_xyzw((1.0, 2.0, 3.0, 4.0))) == (1.0, 2.0, 3.0, 4.0)
    gyro, acc = mc.scaled_imu(0, 0, -1000, 100, -200, 300)
    assert gyro == (0.1, -0.2, 0.3) and acc == pytest.approx((0.0, 0.0, -9.80665))
    assert mc.px4_main_mode(mc.px4_custom_mode(6)) == 6
    assert mc.is_offboard(1, 6 << 16) and not mc.is_offboard(0, 6 << 16)
    assert mc.is_armed(128 | 1) and not mc.is_armed(1)
    # Level, moving +x at 1 m/s, 2 m up: PX4Flow integrated_y = +v_x/d dt (plus the rotation it also saw).
    f = mc.FlowRad(50_000, 0.01 + 0.0, 0.025 + 0.02, 0.01, 0.02, 255, 2.0)
    vd = mc.derotated_velocity_over_distance(f)
    assert vd == pytest.approx((0.5, 0.0, 0.0))
    w, wb = mc.world_flow(vd, (0.0, 0.0, 0.0, 1.0), 0.1)
    assert w == pytest.approx((0.5, 0.0, 0.1)) and wb == pytest.approx((0.5, 0.0, 0.1))
    rot = mc.derotated_velocity_over_distance(f, math.pi / 2)  # sensor x along body y
    assert rot == pytest.approx((0.0, 0.5, 0.0), abs=1e-12)
    assert mc.world_flow((0.1, 0.0, 0.0), euler_quat(0.0, math.radians(80), 0.0), None) is None
    rr = mc.RangeRate(0.2)
    for i in range(21):
        rr.add(i * 0.01, 2.0 - 0.5 * i * 0.01)
    h, hdot = rr.estimate(0.2)
    assert h == pytest.approx(1.9) and hdot == pytest.approx(-0.5)
    assert rr.estimate(1.0) is None  # stale
    cm = mc.ClockMap()
    assert cm.to_unix(1_000_000, 5_000_000) == 5_000_000
    assert cm.to_unix(2_000_000, 6_500_000) == 6_000_300  # later arrival: the smallest latency (+ drift) wins
    assert cm.to_unix(3_000_000, 6_900_000) == 6_900_000  # earlier one lowers the offset
    assert cm.to_unix(10**18 + 5, 0) == 10**18 + 5  # already Unix
    u = (1.0, -0.5, 8.0)
    q_w, thrust = mc.attitude_target(u, math.sqrt(65.25), (0, 0, 0, 1), MAX_THRUST, math.radians(30))
    t, q_ref = frames.thrust_to_attitude(u, math.radians(30))
    assert q_w == pytest.approx(mc.xyzw_to_wxyz(q_ref)) and thrust == pytest.approx(t / MAX_THRUST)
    r = frames.quaternion_to_rotation(mc.wxyz_to_xyzw(q_w))
    assert (r[0][2], r[1][2], r[2][2]) == pytest.approx(tuple(c / t for c in u))  # thrust direction kept


def test_touchdown_velocity_does_not_depend_on_how_late_the_land_detector_reports() -> None:
    # 25 Hz flow: a descent at 0.2 m/s onto a deck at h = 0.05 m (touchdown at t = 2.0), then on the
    # ground with range noise of a few mm and the flow's w h jittering around zero.
    hist = []
    for i in range(150):
        t = i / 25
        if t < 2.0:
            h, v = 0.05 + 0.2 * (2.0 - t), (0.0, 0.01, 0.2)
        else:
            h, v = 0.05 + 0.004 * math.sin(7 * t), (0.0, 0.0, 0.02 * math.sin(11 * t))
        hist.append((t, v, h))
    for delay in (0.1, 0.6, 2.5):  # PX4's land detector: 0.3-2 s, later on a busy link
        report = 2.0 + delay
        seen = [x for x in hist if x[0] <= report]
        assert mc.touchdown_velocity(seen, report) == (0.0, 0.01, 0.2), delay
    # No sample above the settled height (the report came after a hop on the ground): the last 0.5 s.
    ground = [x for x in hist if x[0] >= 2.0]
    assert mc.touchdown_velocity(ground, 5.96)[2] == max(v[2] for t, v, _ in ground if t >= 5.46)
    assert mc.touchdown_velocity([], 1.0) == (0.0, 0.0, 0.0)


def test_offboard_state_machine() -> None:
    ob = Offboard(OffboardConfig(prime_s=1.2, request_offboard=True, arm=True))
    assert not ob.may_send(0.0, 0.0) and ob.state == WAITING
    ob.heartbeat(0.0, armed=False, offboard=False, mode="POSCTL")
    assert ob.state == PRIMING and ob.may_send(0.1, 0.0) and not ob.may_send(1.0, 0.0)  # stale command
    for i in range(24):
        ob.mark_sent(i * 0.05)
        assert ob.tick(i * 0.05) == []  # not before 1.2 s of stream
    assert ob.tick(1.25) == ["arm"] and ob.tick(1.3) == []  # retried once a second at most
    ob.heartbeat(1.3, armed=True, offboard=False, mode="POSCTL")
    for i in range(26, 46):
        ob.mark_sent(i * 0.05)
    assert ob.tick(2.3) == ["offboard"]
    ob.heartbeat(2.4, armed=True, offboard=True, mode="OFFBOARD")
    assert ob.state == OFFBOARD
    ob.heartbeat(2.9, armed=True, offboard=False, mode="POSCTL")
    assert ob.state == STOPPED and "POSCTL" in ob.reason and not ob.may_send(2.9, 2.9)
    assert ob.tick(10.0) == []  # never re-requested by itself
    assert ob.engage(3.0) == (True, "re-engaged: priming")
    ob.heartbeat(3.1, armed=False, offboard=False, mode="POSCTL")
    assert ob.state == STOPPED and ob.reason == "vehicle disarmed"
    ob.engage(3.2)
    ob.heartbeat(3.3, armed=True, offboard=True, mode="OFFBOARD")
    assert ob.state == OFFBOARD
    ob.tick(4.7)
    assert ob.state == OFFBOARD
    ob.tick(4.9)
    assert ob.state == STOPPED and "heartbeat lost" in ob.reason
    codes = [e[0] for e in ob.pop_events()]
    assert codes.count("mavlink.stopped") == 3 and codes[0] == "mavlink.priming"
    gap = Offboard(OffboardConfig(prime_s=1.0, request_offboard=True))
    gap.heartbeat(0.0, armed=True, offboard=False, mode="POSCTL")
    for t in (0.0, 0.2, 0.4, 1.0, 1.2, 1.4):  # a 0.6 s pause: PX4 would not count this as > 2 Hz
        gap.mark_sent(t)
        assert gap.tick(t) == []
    assert gap.stream_since == 1.0


def test_pymavlink_round_trip_of_the_bridge_messages() -> None:
    """What the bridge sends, encoded and parsed by pymavlink (MAVLink 2, common dialect)."""
    from rig.adapters.mavlink import ML

    enc = ML.MAVLink(None, srcSystem=1, srcComponent=191)
    q_w, thrust = mc.attitude_target((0.3, 0.0, 8.0), 8.0056, (0, 0, 0, 1), MAX_THRUST, 0.0)
    msg = enc.set_attitude_target_encode(1234, 1, 1, mc.TYPE_MASK_ATTITUDE_THRUST, list(q_w), 0, 0, 0, thrust)
    buf = msg.pack(enc)
    dec = ML.MAVLink(None)
    got = dec.parse_char(buf)
    assert got.get_type() == "SET_ATTITUDE_TARGET" and buf[0] == 0xFD  # MAVLink 2
    assert list(got.q) == pytest.approx(list(q_w), abs=1e-7) and got.type_mask == 7
    scaled = enc.scaled_imu_encode(10, 12, -5, -998, 15, -7, 3, 0, 0, 0, 2500)
    back = dec.parse_char(scaled.pack(enc))
    gyro, acc = mc.scaled_imu(back.xacc, back.yacc, back.zacc, back.xgyro, back.ygyro, back.zgyro)
    assert gyro == (0.015, -0.007, 0.003) and acc == pytest.approx((0.1176798, -0.04903325, -9.78703670))


# ------------------------------------------------------------------ both directions, field by field
class ZenohSide:
    """The rig side for the bridge: a listening session, subscriptions kept in lists."""

    def __init__(self) -> None:
        self.endpoint = endpoint()
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.cv = threading.Condition()
        self.got: dict[str, list] = {"rig/vehicle/imu": [], "rig/flow": [], "rig/events": []}
        self.subs = [self.session.declare_subscriber(zenoh_key(k), lambda s, k=k: self._on(k, s)) for k in self.got]
        self.thrust = self.session.declare_publisher(zenoh_key("rig/control/thrust"))
        self.seq = 0

    def _on(self, key: str, sample: zenoh.Sample) -> None:
        from protocol.topics import topic_for

        msg = codec.decode(m.message_class(topic_for(key).type), sample.payload.to_bytes())
        with self.cv:
            self.got[key].append((time.time_ns(), msg))
            self.cv.notify_all()

    def publish_thrust(self, u: tuple[float, float, float], attitude: tuple[float, ...]) -> None:
        self.seq += 1
        now = time.time_ns()
        cmd = m.ThrustCommand(header=m.Header(stamp=to_time(now), frame_id=frames.WORLD), input_stamp=to_time(now),
                              u=m.Vector3(x=u[0], y=u[1], z=u[2]), thrust=math.sqrt(sum(c * c for c in u)),
                              attitude=m.Quaternion(x=attitude[0], y=attitude[1], z=attitude[2], w=attitude[3]),
                              yaw=0.0)
        self.thrust.put(codec.encode(cmd), attachment=wire.attach("controller", "rig/control/thrust", self.seq, now))

    def wait_event(self, code: str, after: int, timeout: float) -> m.Event:
        deadline = time.monotonic() + timeout
        with self.cv:
            while True:
                for t, ev in self.got["rig/events"]:
                    if t > after and ev.code == code:
                        return ev
                left = deadline - time.monotonic()
                assert left > 0, f"no {code} event within {timeout} s: {[e.code for _, e in self.got['rig/events']]}"
                self.cv.wait(min(left, 0.05))

    def param(self, name: str, payload: dict | None = None) -> dict:
        kwargs = {"payload": json.dumps(payload).encode()} if payload else {}
        # A wait for an answer, not a figure: 3 s was not enough on a loaded 2-core machine.
        for r in self.session.get(f"rig/param/{name}", timeout=15.0, **kwargs):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        raise AssertionError(f"no answer from rig/param/{name}")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


class ThrustStream(threading.Thread):
    """The controller's stand-in: thrust commands at 20 Hz (the wall-clock pacing is the stream rate)."""

    def __init__(self, side: ZenohSide, u: tuple[float, float, float]) -> None:
        super().__init__(daemon=True)
        self.side, self.u = side, u
        self.attitude = frames.thrust_to_attitude(u, 0.0)[1]
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.05):
            self.side.publish_thrust(self.u, self.attitude)


def wz_sd(h: float) -> float:
    """Noise model of the bridge's w_z = -hdot/h: DISTANCE_SENSOR ranges in whole cm (a uniform error, sd
    1 cm / sqrt(12)) at 50 Hz and OPTICAL_FLOW_RAD's float distance at 25 Hz, a least-squares line over
    0.2 s of them: sd(hdot) = sd_cm sqrt(S_cm) / S, S = sum (t - tbar)^2 over the readings, S_cm over the
    cm ones (about 0.011 m/s); divided by h."""
    t_cm, t_flow = np.arange(0.0, 0.2, 1 / 50), np.arange(0.0, 0.2, 1 / 25)
    tbar = np.concatenate([t_cm, t_flow]).mean()
    s_all = ((np.concatenate([t_cm, t_flow]) - tbar) ** 2).sum()
    s_cm = ((t_cm - tbar) ** 2).sum()
    return 0.01 / math.sqrt(12.0) * math.sqrt(s_cm) / s_all / h


def test_bridge_both_directions_and_offboard_rules(tmp_path: Path) -> None:
    port = free_udp_port()
    kin = Kinematic()
    peer = ScriptedAutopilot(f"udpin:127.0.0.1:{port}", kinematic=kin, height=1.5, rates=RATES)
    side = ZenohSide()
    u = (0.6, -0.4, 8.2)
    stream = ThrustStream(side, u)
    bridge = subprocess.Popen(
        rig_cmd("adapter", "mavlink", "--connect", f"udpout:127.0.0.1:{port}",
                *sets(f'zenoh.endpoint="{side.endpoint}"', "mavlink.request_offboard=true",
                      "mavlink.offboard_prime=1.2", f"mavlink.max_thrust={MAX_THRUST}", *RATE_SETS)),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=rig_env(), cwd=ROOT)
    try:
        peer.start()
        stream.start()
        # ---- engage: streams requested, set-points streamed > 1 s, then offboard
        peer.wait_for(lambda: peer.mode == AP_OFFBOARD, 20.0, "offboard")
        assert set(peer.intervals) == {ML_ID[n] for n in RATES}
        t_engaged = peer.offboard_entries[0]
        first_sp = peer.setpoints[0].arrival
        assert t_engaged - first_sp > 1.0
        peer.wait_for(lambda: len([f for f in peer.flow_truth]) > 40, 10.0, "flow samples")
        with side.cv:
            side.cv.wait_for(lambda: len(side.got["rig/flow"]) > 30, 10.0)
        # ---- autopilot -> rig: IMU
        with side.cv:
            imus = [msg for _, msg in side.got["rig/vehicle/imu"]]
            flows = [msg for _, msg in side.got["rig/flow"]]
        assert len(imus) > 50
        q_true = euler_quat(kin.roll, kin.pitch, kin.yaw)
        for imu in imus:
            o, g, a = imu.orientation, imu.angular_velocity, imu.linear_acceleration
            assert (o.x, o.y, o.z, o.w) == pytest.approx(q_true, abs=1e-6)
            assert (g.x, g.y, g.z) == pytest.approx(kin.omega, abs=1e-6)
            assert (a.x, a.y, a.z) == pytest.approx(kin.accel, abs=1e-5)
            assert imu.header.frame_id == "body_frd"
        imu_ns = [to_ns(i.header.stamp) for i in imus]
        assert all(b > a for a, b in itertools.pairwise(imu_ns))
        assert abs(imu_ns[-1] - time.time_ns()) < 1e9
        # ---- flow: w = v / h, world NED, from the tilted, rotating sensor and the range rate
        truth = list(peer.flow_truth)
        checked = 0
        wz_err: list[tuple[float, float, float]] = []  # (stamp s, w_z error, height)
        for f in flows:
            assert f.source == "mavlink" and f.header.frame_id == "world_ned"
            # The sensor's sample at this stamp: samples are 40 ms apart, the mapping of its boot clock
            # onto Unix time is off by at most the smallest delivery latency seen so far.
            t = to_ns(f.header.stamp)
            ft = min(truth, key=lambda x: abs(x.unix_ns - t))
            assert abs(ft.unix_ns - t) < 15e6, f"flow stamp {t} matches no sample of the sensor"
            assert to_ns(f.header.stamp) - to_ns(f.stamp_prev) == ft.integration_us * 1000
            if f.status != m.OpticalFlow.STATUS_OK:
                continue  # the first samples, before the range rate is known
            checked += 1
            assert (f.w.x, f.w.y) == pytest.approx(ft.w[:2], abs=3e-3)  # w_z error x tilt
            h = kin.velocity[2] / ft.w[2]  # w_z = v_z / h
            assert abs(f.w.z - ft.w[2]) < 4.0 * wz_sd(h), (f.w.z, ft.w[2], wz_sd(h))
            wz_err.append((t / 1e9, f.w.z - ft.w[2], h))
            r = frames.quaternion_to_rotation(q_true)
            wb = (f.w_body.x, f.w_body.y, f.w_body.z)
            assert tuple(sum(r[i][j] * wb[j] for j in range(3)) for i in range(3)) == pytest.approx(
                (f.w.x, f.w.y, f.w.z), abs=1e-6)
            assert f.quality == 1.0
        assert checked > 25 and sum(f.status == 0 for f in flows) > 0.8 * len(flows)
        # The errors of w_z average out: fits 0.2 s apart share no reading, so the mean over the span has the
        # sd of one fit over sqrt(span / 0.2 s). A w_z off by 15% or more (half of it, 0, its negative) fails.
        ts, errs, hs = (np.array(c) for c in zip(*wz_err, strict=True))
        independent = max((ts[-1] - ts[0]) / 0.2, 1.0)
        assert abs(errs.mean()) < 4.0 * wz_sd(float(hs.mean())) / math.sqrt(independent), (errs.mean(), independent)
        # ---- rig -> autopilot: each set-point, with the yaw held at the vehicle's heading
        t_ref, q_ref = frames.thrust_to_attitude(u, kin.yaw)
        sps = list(peer.setpoints)
        assert len(sps) > 30
        for sp in sps:
            assert sp.q == pytest.approx(mc.xyzw_to_wxyz(q_ref), abs=1e-6)
            assert sp.thrust == pytest.approx(t_ref / MAX_THRUST, abs=1e-6)
        gaps = [b.arrival - a.arrival for a, b in itertools.pairwise(sps)]
        assert max(gaps) < 0.3  # the controller's stream (20 Hz here), > 2 Hz
        assert peer.bridge_heartbeats >= 2
        # ---- mode change away from offboard (pilot takes over): the bridge stops and stays stopped
        t0 = time.time_ns()
        peer.set_mode(POSCTL)
        t_switch = time.monotonic()
        side.wait_event("mavlink.stopped", t0, 3.0)
        n_stop = len(peer.setpoints)
        assert peer.setpoints[-1].arrival - t_switch < 0.7
        assert side.param("mavlink-adapter")["params"]["state"] == "stopped"
        peer.wait_for(lambda: time.monotonic() > t_switch + 2.0, 3.0, "2 s")
        # no stream (a set-point in flight at the stop may still land within the 0.7 s), no offboard request
        assert all(sp.arrival < t_switch + 0.7 for sp in peer.setpoints) and peer.mode == POSCTL
        # ---- the operator re-engages: stream, then offboard again
        ans = side.param("mavlink-adapter", {"set": {"engage": "1"}})
        assert ans["accepted"], ans
        peer.wait_for(lambda: peer.mode == AP_OFFBOARD and len(peer.offboard_entries) == 2, 10.0, "offboard again")
        assert peer.offboard_entries[1] - peer.setpoints[n_stop].arrival > 1.0
        # ---- disarm: stop
        t0 = time.time_ns()
        peer.set_armed(False)
        t_disarm = time.monotonic()
        assert "disarmed" in side.wait_event("mavlink.stopped", t0, 3.0).text
        n_stop = len(peer.setpoints)
        assert peer.setpoints[-1].arrival - t_disarm < 0.7
        peer.set_armed(True)  # the pilot arms again: still nothing until re-engaged
        peer.wait_for(lambda: time.monotonic() > t_disarm + 1.5, 3.0, "1.5 s")
        assert all(sp.arrival < t_disarm + 0.7 for sp in peer.setpoints)  # at most one in flight at the stop
        t0 = time.time_ns()
        assert side.param("mavlink-adapter", {"set": {"engage": "1"}})["accepted"]
        side.wait_event("mavlink.offboard", t0, 10.0)
        assert len(peer.offboard_entries) == 3
        # ---- lost autopilot heartbeat: stop after 1.5 s
        t0 = time.time_ns()
        last_hb = peer.heartbeats(False)
        assert "heartbeat lost" in side.wait_event("mavlink.stopped", t0, 4.0).text
        lag = peer.setpoints[-1].arrival - last_hb
        assert 1.4 < lag < 1.8, lag
        params = side.param("mavlink-adapter")["params"]
        assert params["state"] == "stopped" and params["published"]["imu"] > 100
        assert params["stream_requests"] == {n: 1 for n in RATES}  # each stream once: it then arrived
    finally:
        stream.stop.set()
        bridge.terminate()
        try:
            out, _ = bridge.communicate(timeout=20)
        finally:  # the Zenoh session's callback threads would keep pytest from exiting
            if bridge.poll() is None:
                bridge.kill()
            peer.close()
            side.close()
    assert bridge.returncode == 0, out[-3000:]
    assert peer.violations == []


ML_ID = {"HIGHRES_IMU": 105, "ATTITUDE_QUATERNION": 31, "OPTICAL_FLOW_RAD": 106, "DISTANCE_SENSOR": 132,
         "EXTENDED_SYS_STATE": 245}


# ------------------------------------------------------------------ the rig flies a MAVLink vehicle
def test_rig_controller_lands_a_vehicle_that_exists_only_on_the_mavlink_side(tmp_path: Path) -> None:
    port = free_udp_port()
    height = 1.2
    peer = ScriptedAutopilot(f"udpout:127.0.0.1:{port}", height=height, rates=RATES)
    config = ["deck.vertical=[]", f"vehicle.initial_position=[0, 0, {-height}]", "scenario.land_at=-1",
              "scenario.stop_after_touchdown=0.5", "controller.landing.omega_star=0.5"]
    rig = RigProcess(tmp_path / "rig", "--clock", "realtime", "--duration", "60",
                     "--without", "vehicle-plant,camera-renderer,flow-estimator", *sets(*config))
    bridge = None
    try:
        rig.wait_ready()
        bridge = subprocess.Popen(
            rig_cmd("adapter", "mavlink", "--connect", f"udpin:127.0.0.1:{port}",
                    *sets(f'zenoh.endpoint="{rig.endpoint}"', "mavlink.request_offboard=true",
                          f"mavlink.max_thrust={MAX_THRUST}", *RATE_SETS, *config)),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=rig_env(), cwd=ROOT)
        peer.start()
        peer.wait_for(lambda: peer.mode == AP_OFFBOARD, 20.0, "offboard")
        peer.wait_for(lambda: time.monotonic() > peer.offboard_entries[0] + 1.0, 3.0, "1 s of hover")
        land = subprocess.run(rig_cmd("cmd", "land", "--set", f'zenoh.endpoint="{rig.endpoint}"'),
                              capture_output=True, text=True, timeout=30, env=rig_env(), cwd=ROOT)
        assert land.returncode == 0, land.stderr
        peer.wait_for(lambda: peer.disarmed_at is not None, 30.0, "touchdown and auto-disarm")
        t_disarm = peer.disarmed_at
        rig.proc.wait(30)  # the controller ends the run after touchdown
        log = rig.close()
    finally:
        if bridge is not None:
            bridge.terminate()
            bout, _ = bridge.communicate(timeout=10)
        peer.close()
        if rig.proc.poll() is None:
            rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    assert bridge.returncode == 0, bout[-3000:]
    assert peer.violations == []
    # The stream never stopped in flight; after the disarm the bridge stops and PX4's offboard loss follows.
    assert all(t > t_disarm for t in peer.offboard_losses)
    vx, vy, vz = peer.touchdown_velocity
    events = messages(tmp_path / "rig" / "rig.mcap", "rig/events")
    final = [e.text for e in events if e.code == "landing.final_approach"]
    print(f"touchdown velocity {peer.touchdown_velocity}, {peer.contacts} contacts, rebound "
          f"{peer.rebound_height:.5f} m, {final}")
    assert 0.0 < vz <= 0.3 and math.hypot(vx, vy) < 0.1, peer.touchdown_velocity  # the plant: test_supervisor.py
    # After contact the final approach's speed term (m k_f w_z h_est, w_z h_est still the descent rate
    # until the contact reaches the controller) lifts the vehicle at up to about k_f vz until the thrust
    # is cut: a hop of 1/2 k_f vz tau^2. tau: contact -> peer -> bridge -> rig -> controller -> thrust 0,
    # 0.1-0.15 s here (hops of 1-7 mm); the bound allows 0.4 s (a machine 3x slower) and fails a
    # controller that keeps pushing after touchdown.
    k_f = 4.0  # controller.landing.final_speed_gain
    assert peer.rebound_height < 0.5 * k_f * vz * 0.4**2, peer.rebound_height
    assert peer.max_height < height + 0.1
    assert all(sp.arrival < t_disarm + 0.7 for sp in peer.setpoints)  # disarm: the bridge stops
    s = summary(tmp_path / "rig")
    assert s["run"]["ok"] and s["run"]["stop_reason"] == "touchdown"
    assert s["counts"]["flow"] > 100
    td = s["touchdown"]  # the bridge's contact: the autopilot's land detector and the flow's w h
    assert td is not None and td["vertical_speed"] == pytest.approx(vz, abs=0.1) and td["lateral_speed"] < 0.1
    phases = [p["phase"] for p in s["phases"]]
    assert "hover" in phases and "landing" in phases and phases[-1] == "touchdown"


def test_serial_connection_string_over_a_pseudo_terminal() -> None:
    """`--connect DEVICE,BAUD` opens a pyserial port at that baud; MAVLink 2 frames cross it both ways
    (a pty stands in for the flight controller's USB port)."""
    import os

    from rig.adapters.mavlink import ML, connect

    master, slave = os.openpty()
    conn = connect(f"{os.ttyname(slave)},921600", 1, 191)
    try:
        assert type(conn).__name__ == "mavserial" and conn.baud == 921600
        conn.mav.heartbeat_send(ML.MAV_TYPE_ONBOARD_CONTROLLER, ML.MAV_AUTOPILOT_INVALID, 0, 0, ML.MAV_STATE_ACTIVE)
        data = b""
        while len(data) < 21:  # a MAVLink 2 HEARTBEAT frame: 12 header/checksum bytes + 9 payload bytes
            data += os.read(master, 256)
        out = ML.MAVLink(None).parse_buffer(data)
        assert [(x.get_type(), x.get_srcSystem(), x.get_srcComponent(), x.type) for x in out] == [
            ("HEARTBEAT", 1, 191, ML.MAV_TYPE_ONBOARD_CONTROLLER)]
        ap = ML.MAVLink(None, srcSystem=1, srcComponent=1)
        os.write(master, ap.heartbeat_encode(ML.MAV_TYPE_QUADROTOR, ML.MAV_AUTOPILOT_PX4, 129, 6 << 16,
                                             ML.MAV_STATE_ACTIVE).pack(ap))
        got = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert got is not None and mc.is_offboard(got.base_mode, got.custom_mode) and mc.is_armed(got.base_mode)
    finally:
        conn.close()
        os.close(master)
