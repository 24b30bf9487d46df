"""Velocity estimate (IMU + flow), closed-loop land failsafe and the flow spike gate (no messaging).

The loops run against eq 5 (translational, exact for the zero-order-held command) over a deck
z_G = A sin(2 pi f t), with flow (v - v_G) / h at 30 Hz (eq 7, 23), an ideal level IMU at 240 Hz
and the controller at 15 Hz, as in the rig.
"""

from __future__ import annotations

import math

import pytest

from protocol.frames import quaternion_to_rotation
from services.controller.controller import Controller
from services.controller.flow_gate import FlowGate, FlowGateConfig
from services.controller.hover import ThrustLimits
from services.controller.land_failsafe import LandFailsafe, LandFailsafeConfig
from services.controller.phases import Phase
from services.controller.position_estimate import PositionEstimator
from services.controller.velocity_estimate import VelocityConfig, VelocityEstimator, world_acceleration
from tests.controller_bench import bench_config

G = 9.81
M = 0.85
SEA = (0.1, 0.3)  # the default sea state: 0.1 m at 0.3 Hz (0.19 m/s peak)


class Sim:
    """eq 5 at 960 Hz; every 4th tick an IMU sample, every 32nd a flow sample, every 64th a step."""

    def __init__(self, h0: float = 3.2, deck: tuple[float, float] = (0.0, 0.3),
                 disturbance: tuple[float, float, float] = (0.0, 0.0, 0.0), report_delay: float = 0.0,
                 impact_imu: bool = False, **cfg: object) -> None:
        self.amp, self.freq = deck
        self.p = [0.0, 0.0, -h0]
        self.v = [0.0, 0.0, 0.0]
        self.d = disturbance
        self.c = Controller(bench_config(h0=h0, xi0=(0.0, 0.0, -h0), autostart=True,  # type: ignore[arg-type]
                                             k=6.0, omega_star=0.3, final_height=0.25, **cfg))
        self.n = 0
        self.u = (0.0, 0.0, M * G)
        self.contact: tuple[float, float] | None = None  # (t, vertical speed relative to the deck)
        self.steps: list[tuple[float, float, Phase, tuple[float, float, float]]] = []  # (t, h, phase, u)
        self.flows: list[tuple[float, float]] = []  # (t, w_z) given to the controller
        self.alarms: list[tuple[float, str]] = []  # (t, ControllerStatus.alarm)
        self.events: list[str] = []  # codes of the controller's events
        # A land detector reports the contact report_delay after the gear touched (PX4: 0.3-2 s); until
        # then the vehicle rests on the deck while the command presses it down, and lifts off when not.
        self.report_delay = report_delay
        self.touched: tuple[float, float] | None = None  # (t, vertical speed relative to the deck)
        self.on_deck = False
        self.lift = 0.0  # (m) highest gear height above the deck after the first touch
        # impact_imu: the IMU sample after a touch carries its velocity change (the mean specific
        # force over the sample's interval, as a real IMU's filtered and integrated output does).
        self.impact_imu = impact_imu
        self._impact = [0.0, 0.0, 0.0]  # (m/s) velocity change not yet in an IMU sample

    @property
    def t(self) -> float:
        return self.n / 960.0

    def deck(self, t: float) -> tuple[float, float]:
        w = 2 * math.pi * self.freq
        return self.amp * math.sin(w * t), self.amp * w * math.cos(w * t)

    def deck_accel(self, t: float) -> float:
        w = 2 * math.pi * self.freq
        return -self.amp * w * w * math.sin(w * t)

    def height(self) -> float:
        return self.deck(self.t)[0] - self.p[2]

    def accel(self) -> list[float]:
        a = [(self.d[i] - self.u[i]) / M for i in range(3)]
        a[2] += G  # eq 5
        return a

    def actual_accel(self, t: float) -> list[float]:
        a, a_deck = self.accel(), self.deck_accel(t)
        if self.on_deck and a[2] >= a_deck:  # pressed onto the deck: it carries the vehicle
            return [0.0, 0.0, a_deck]
        self.on_deck = False
        return a

    def run(self, t_end: float, cut: tuple[float, float] | None = None,
            spike: tuple[int, tuple[float, float, float]] | None = None) -> tuple[float, float] | None:
        """Until t_end or contact. cut: no flow for t in [start, stop). spike: (flow sample number,
        w) replaces that sample."""
        dt = 1.0 / 960.0
        while self.t < t_end - 1e-9 and self.contact is None:
            t = self.t
            if self.n % 4 == 0:  # the IMU feels the deck's support, not the impact (a sample misses it)
                a = self.actual_accel(t)
                if self.impact_imu:
                    a = [a[i] + self._impact[i] * (960.0 / 4) for i in range(3)]  # over the IMU's interval
                    self._impact = [0.0, 0.0, 0.0]
                self.c.on_imu(t, t, (a[0], a[1], a[2] - G), (0.0, 0.0, 0.0, 1.0))  # specific force, level
            if self.n % 32 == 0 and not (cut and cut[0] <= t < cut[1]):
                zg, vg = self.deck(t)
                h = zg - self.p[2]
                w = (self.v[0] / h, self.v[1] / h, (self.v[2] - vg) / h)  # eq 7, 23
                if spike is not None and self.n // 32 == spike[0]:
                    w = spike[1]
                self.flows.append((t, w[2]))
                self.c.on_flow(t, w, stamp=t)
            if self.n % 64 == 0:
                o = self.c.step(t)
                self.u = o.u
                self.steps.append((t, self.height(), o.phase, o.u))
                self.alarms.append((t, o.status.alarm))
                self.events.extend(e.code for e in o.events)
            a = self.actual_accel(t)
            for i in range(3):
                self.p[i] += self.v[i] * dt + 0.5 * a[i] * dt * dt
                self.v[i] += a[i] * dt
            self.n += 1
            zg, vg = self.deck(self.t)
            if self.touched is not None:
                self.lift = max(self.lift, self.height() - 0.05)
            if self.height() <= 0.05:  # the gear touches
                if self.touched is None:
                    self.touched = (self.t, self.v[2] - vg)
                self.on_deck = True
                v = [0.0, 0.0, vg]  # rests on the deck (friction: no sliding)
                self._impact = [self._impact[i] + v[i] - self.v[i] for i in range(3)]
                self.p[2], self.v = zg - 0.05, v
            if self.on_deck and self.touched is not None and self.t >= self.touched[0] + self.report_delay:
                self.contact = self.touched
                self.c.on_contact(self.t)
        return self.contact


# -- velocity estimate -----------------------------------------------------------------------------------


def test_world_acceleration_matches_the_rotation_of_the_contract() -> None:
    assert world_acceleration((0.0, 0.0, -G), (0.0, 0.0, 0.0, 1.0), G) == pytest.approx((0.0, 0.0, 0.0))
    q = (0.1, -0.2, 0.3, math.sqrt(1 - 0.14))
    f = (0.4, -1.1, -9.0)
    r = quaternion_to_rotation(q)
    want = tuple(sum(r[i][j] * f[j] for j in range(3)) + (G if i == 2 else 0.0) for i in range(3))
    assert world_acceleration(f, q, G) == pytest.approx(want, abs=1e-12)


def feed(est: VelocityEstimator, t_end: float, accel, y, bias: float = 0.0, lag: float = 0.0) -> None:
    """IMU at 240 Hz reading accel(t) + bias on z; flow at 30 Hz giving y(t - lag) at stamp t - lag."""
    n = 0
    while n / 240.0 <= t_end:
        t = n / 240.0
        a = accel(t)
        est.propagate(t, (a[0], a[1], a[2] + bias))
        if n % 8 == 0 and t - lag >= 0.0:
            est.correct(t - lag, y(t - lag))
        n += 1


def test_bias_is_learnt_over_a_still_deck() -> None:
    est = VelocityEstimator()
    feed(est, 120.0, lambda t: (0.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0), bias=0.2)
    assert est.bias[2] == pytest.approx(0.2, rel=0.02)
    assert abs(est.velocity[2]) < 0.005


def test_deck_motion_is_averaged_out_as_the_filter_predicts() -> None:
    """Vehicle at rest over the default sea state: v and b see the deck's velocity through the
    error dynamics s^2 + L1 s + L2; the gains (not the code) give the expected amplitudes."""
    cfg = VelocityConfig()
    amp, freq = SEA
    w = 2 * math.pi * freq
    est = VelocityEstimator(cfg)
    peak_v, peak_b = 0.0, 0.0

    def y(t: float) -> tuple[float, float, float]:
        return (0.0, 0.0, -amp * w * math.cos(w * t))  # relative velocity = -v_G

    feed(est, 120.0, lambda t: (0.0, 0.0, 0.0), y)
    for k in range(int(2 / freq * 240)):  # two more deck periods, watching the amplitudes
        t = 120.0 + k / 240.0
        est.propagate(t, (0.0, 0.0, 0.0))
        if k % 8 == 0:
            est.correct(t, y(t))
        peak_v, peak_b = max(peak_v, abs(est.velocity[2])), max(peak_b, abs(est.bias[2]))
    s = complex(0.0, w)
    den = abs(s * s + cfg.velocity_gain * s + cfg.bias_gain)
    expect_v = abs(cfg.velocity_gain * s + cfg.bias_gain) / den * amp * w
    expect_b = cfg.bias_gain * w / den * amp * w
    assert expect_v < 0.2 * amp * w  # the point of the low gains
    assert peak_v == pytest.approx(expect_v, rel=0.1)
    assert peak_b == pytest.approx(expect_b, rel=0.1)
    # r follows the deck within a sample: it predicts the next flow sample for the gate
    assert est.relative[2] == pytest.approx(y(t)[2], abs=0.02)


def test_late_flow_is_compared_with_the_state_at_its_stamp() -> None:
    """Accelerating at 1 m/s^2, flow arriving 0.1 s late: no bias learnt, no velocity error."""
    est = VelocityEstimator()
    feed(est, 20.0, lambda t: (0.0, 0.0, 1.0), lambda t: (0.0, 0.0, t), lag=0.1)
    assert est.velocity[2] == pytest.approx(20.0, abs=1e-3)
    assert abs(est.bias[2]) < 1e-4


def test_position_estimate_coasts_and_resumes() -> None:
    est = PositionEstimator((0.0, 0.0, -2.0), 2.0)
    for k in range(31):  # 1 s at w_z = 0.1, eq 35: h = 2 exp(-0.1)
        est.update(k / 30.0, (0.0, 0.0, 0.1))
    h1 = est.height
    assert h1 == pytest.approx(2.0 * math.exp(-0.1), rel=1e-6)
    est.coast(3.0, lambda t0, t1: (0.1 * (t1 - t0), 0.0, 0.2 * (t1 - t0)))  # 2 s at 0.2 m/s down
    assert est.height == pytest.approx(h1 - 0.4, rel=1e-9)
    assert est.position[0] == pytest.approx(0.2, rel=1e-9)
    est.update(3.5, (0.0, 0.0, 0.1))  # the gap is not bridged by the flow: the sample anchors
    assert est.height == pytest.approx(h1 - 0.4, rel=1e-9)
    est.update(3.5 + 1 / 30, (0.0, 0.0, 0.1))
    assert est.height == pytest.approx((h1 - 0.4) * math.exp(-0.1 / 30), rel=1e-6)


# -- the land failsafe law -----------------------------------------------------------------------------


def fly_law(law: LandFailsafe, v0: float, h0: float, dist: float, dist_est: float, t_end: float):
    """eq 5 (vertical and x) with the law's command at 15 Hz and the true velocity as its estimate."""
    lim = ThrustLimits()
    v, vx, h = v0, 0.3, h0
    law.start(0.0)
    out = []
    for n in range(int(t_end * 15)):
        t = n / 15.0
        u = law.command(t, (vx, 0.0, v), h, (0.0, 0.0, dist_est), M, G, lim)
        for _ in range(64):
            a = G + (dist - u[2]) / M  # eq 5
            h -= v / 960 + 0.5 * a / 960**2
            v += a / 960
            vx += -u[0] / M / 960
        out.append((t, v, vx, h))
    return out


def test_land_failsafe_holds_then_descends_at_the_set_speeds() -> None:
    cfg = LandFailsafeConfig()
    # entered at 0.6 m/s down with a disturbance estimate 0.3 N off (the integral takes it out)
    out = fly_law(LandFailsafe(cfg), 0.6, 3.0, 0.5, 0.2, 30.0)
    hold = [v for t, v, _, _ in out if 0.8 <= t < cfg.hold_time]
    assert max(abs(v) for v in hold) < 0.1  # height held
    assert min(v for _, v, _, _ in out) > -0.05  # it never climbs
    descent = [(v, h) for t, v, _, h in out if t > 6.0 and h > cfg.slow_height + 0.3]
    assert descent and all(v == pytest.approx(cfg.descent_speed, abs=0.01) for v, _ in descent)
    slow = [v for t, v, _, h in out if 0.0 < h < cfg.slow_height - 0.3]  # settled after the step down
    assert slow and all(v == pytest.approx(cfg.slow_speed, abs=0.01) for v in slow)
    assert abs(out[-1][2]) < 0.01  # lateral velocity held at zero


# -- closed loop through the Controller: flow cut ------------------------------------------------------


def crossing(sim: Sim, height: float) -> float:
    return next(t for t, h, phase, _ in sim.steps if phase is Phase.LANDING and h < height)


@pytest.mark.parametrize("deck", [(0.0, 0.3), SEA], ids=["still", "sea"])
def test_flow_cut_at_five_heights_lands_softly(deck: tuple[float, float]) -> None:
    uncut = Sim(deck=deck, land_at=5.0)
    assert uncut.run(40.0) is not None
    for height in (3.0, 2.0, 1.2, 0.6, 0.3):
        t_cut = crossing(uncut, height)
        sim = Sim(deck=deck, land_at=5.0)
        contact = sim.run(80.0, cut=(t_cut, math.inf))
        assert contact is not None, height
        assert 0.0 < contact[1] <= 0.5, (height, contact)
        after = [h for t, h, _, _ in sim.steps if t >= t_cut]
        assert max(after) < height + 2 * deck[0] + 0.02  # never climbs away
        phases = {p for t, _, p, _ in sim.steps if t > t_cut + 0.5}
        assert phases == {Phase.FAILSAFE}, (height, phases)


def test_landing_resumes_when_the_flow_returns_with_the_height_estimate_carried() -> None:
    sim = Sim(land_at=5.0)
    sim.run(40.0, cut=(6.0, 8.0))
    codes = [(str(r.from_phase), str(r.to_phase)) for r in sim.c.transitions]
    assert codes[-3:] == [("landing", "failsafe"), ("failsafe", "landing"), ("landing", "touchdown")]
    resumed = sim.c.transitions[-2]
    assert resumed.time < 8.0 + 0.25  # 3 samples at 30 Hz after the flow is back, then a step
    h_at = next(h for t, h, _, _ in sim.steps if t >= resumed.time)
    assert h_at > 0.3 and sim.contact is not None and sim.contact[1] < 0.3
    assert sim.c.estimator.height == pytest.approx(0.05, abs=0.02)  # eq 34 carried: right at touchdown


# -- the spike gate ------------------------------------------------------------------------------------


def test_one_spike_does_not_reach_the_thrust_command() -> None:
    """w_z = 6.18 in one sample of a landing at w_z ≈ 0.3. The gate bounds its effect on u_z by
    m k (bound + prediction error) if it passes and m k |w_k - w_(k-1)| (the sample held) if not;
    both from the clean run. Without the gate the same spike breaks that bound."""
    spike_n = 7 * 30  # 7 s in, the sample taken with a controller step (the one the step uses)
    clean = Sim(deck=SEA, land_at=5.0)
    clean.run(9.0)
    pred_err = 0.0
    c = Sim(deck=SEA, land_at=5.0)  # the clean run again, recording the innovations
    while c.t < 9.0:
        c.run(c.t + 1 / 30)
        pred_err = max(pred_err, c.c.gate.last_innovation) if c.t > 5.5 else pred_err
    w = [wz for _, wz in clean.flows]
    hold = max(abs(w[k] - w[k - 1]) for k in range(5 * 30, 9 * 30))
    k, m = 6.0, M
    bound = FlowGateConfig().gate
    x = m * k * max(bound + pred_err, hold)
    assert x < 0.5 * M * G  # a meaningful bound: well below the hover thrust

    def max_effect(**cfg: object) -> float:
        s = Sim(deck=SEA, land_at=5.0, **cfg)
        s.run(9.0, spike=(spike_n, (0.0, 0.0, 6.18)))
        assert len(s.steps) == len(clean.steps)
        return max(abs(a[3][2] - b[3][2]) for a, b in zip(s.steps, clean.steps, strict=True))

    effect = max_effect()
    assert effect <= x, (effect, x)
    assert max_effect(gate=FlowGateConfig(gate=math.inf)) > 3 * x  # the test can fail


def test_consecutive_rejections_are_a_flow_problem_and_a_real_change_is_not_locked_out() -> None:
    gate = FlowGate(FlowGateConfig(gate=0.5, gate_rejections=3))
    assert gate.check((0.0, 0.0, 0.3), (0.0, 0.0, 0.2)) and gate.problem == ""
    assert not gate.check((0.0, 0.0, 6.18), (0.0, 0.0, 0.3)) and gate.problem == ""
    assert not gate.check((0.0, 0.0, 6.18), (0.0, 0.0, 0.3))
    assert not gate.check((0.0, 0.0, 6.18), (0.0, 0.0, 0.3))
    assert gate.problem.startswith("flow rejected by the innovation gate: 3 samples in a row")

    # In the loop: the flow's x axis steps by 1 1/s for good (a real change the IMU did not see).
    sim = Sim(land_at=5.0, deck=(0.0, 0.3))
    sim.run(6.0)
    real_run = sim.run

    def shifted(t_end: float) -> None:
        on_flow = sim.c.on_flow
        sim.c.on_flow = lambda t, w, **kw: on_flow(t, (w[0] + 1.0, w[1], w[2]), **kw)  # type: ignore[method-assign]
        real_run(t_end)

    shifted(9.0)
    changes = [(str(r.from_phase), str(r.to_phase)) for r in sim.c.transitions]
    assert changes[-2:] == [("landing", "failsafe"), ("failsafe", "landing")]
    assert "innovation gate" in sim.c.transitions[-2].reason
    assert sim.c.phase is Phase.LANDING and sim.c.gate.consecutive == 0


def test_a_flow_that_comes_and_goes_does_not_stall_the_descent_in_holds() -> None:
    """Flow cut for 1.5 s in every 2 s: only the first failsafe holds the height; each later one
    (within 5 s of the last) descends at once, so the vehicle comes down."""
    sim = Sim(land_at=5.0)
    sim.run(6.0)
    t = 6.0
    while sim.contact is None and t < 60.0:
        sim.run(t + 2.0, cut=(t, t + 1.5))
        t += 2.0
    entries = [r.time for r in sim.c.transitions if r.to_phase is Phase.FAILSAFE]
    assert len(entries) >= 3 and sim.contact is not None and 0.0 < sim.contact[1] <= 0.5
    for k, t0 in enumerate(entries):
        stage = next(a for t, a in sim.alarms if t >= t0 and "failsafe" in a)
        assert ("failsafe hold" if k == 0 else "failsafe descent") in stage, (k, stage)


@pytest.mark.parametrize("deck", [(0.0, 0.3), SEA], ids=["still", "sea"])
def test_a_late_contact_report_finds_the_vehicle_still_on_the_deck(deck: tuple[float, float]) -> None:
    """A land detector reports the touchdown 1 s late (PX4: 0.3-2 s). The IMU never saw the impact, so
    its velocity estimate still descends and predicts a large w_z; the flow says the descent stopped.
    In the final approach that is the touchdown, not a bad sample: the vehicle stays pressed on the deck
    (the final approach's thrust deficit) until the report, with no failsafe (a failsafe there coasts
    h_est into the deck on the descending estimate and holds the height: it lifts the vehicle off)."""
    sim = Sim(deck=deck, land_at=5.0, report_delay=1.0)
    contact = sim.run(40.0)
    assert contact is not None and sim.touched is not None, "no touchdown reported"
    assert 0.0 < contact[1] <= 0.5, contact
    assert sim.lift < 0.01, sim.lift  # it never left the deck
    after = {p for t, _, p, _ in sim.steps if t >= sim.touched[0]}
    assert after == {Phase.LANDING}, after
    assert sim.c.gate.exempted >= 1  # the stopped samples the gate would have rejected
    assert sim.events.count("landing.deck_contact") == 1, sim.events
    reported = next(r for r in sim.c.transitions if r.to_phase is Phase.TOUCHDOWN)
    assert reported.time == pytest.approx(sim.touched[0] + 1.0, abs=2 / 960)


@pytest.mark.parametrize("delay", [0.05, 0.1, 0.3])
def test_the_deck_contact_is_told_once(delay: float) -> None:
    sim = Sim(land_at=5.0, report_delay=delay)
    assert sim.run(40.0) is not None
    for k in range(1, 10):  # resting on the deck after the report
        sim.c.on_flow(sim.t + k / 30, (0.0, 0.0, 0.0), stamp=sim.t + k / 30)
    sim.events.extend(e.code for e in sim.c.step(sim.t + 0.4).events)
    assert sim.events.count("landing.deck_contact") == 1, sim.events


def test_the_deck_exemption_covers_only_a_stopped_vertical_axis() -> None:
    gate = FlowGate(FlowGateConfig(gate=0.5))
    assert gate.check((0.0, 0.0, 0.0), (0.0, 0.0, 3.0), exempt_z=True) and gate.last_exempt
    assert not gate.check((6.0, 0.0, 0.0), (0.0, 0.0, 3.0), exempt_z=True)  # a lateral spike is not
    assert not gate.check((0.0, 0.0, 0.0), (0.0, 0.0, 3.0))
    assert gate.check((0.0, 0.0, 2.9), (0.0, 0.0, 3.0), exempt_z=True) and not gate.last_exempt
    assert (gate.exempted, gate.rejected) == (1, 2)


@pytest.mark.parametrize("deck", [(0.0, 0.3), SEA], ids=["still", "sea"])
def test_flow_cut_and_a_late_contact_report_the_vehicle_stays_on_the_deck(deck: tuple[float, float]) -> None:
    """The flow cut at five heights and the contact reported 1 s after the gear touched. The IMU's
    sample after the touchdown carries the impact (the plant's IMU does, services/vehicle_plant):
    the failsafe's velocity estimate stops with the vehicle, so it neither holds it off the deck nor
    climbs away (with a point sample that misses the impact it climbed 4-10 m over the sea deck)."""
    uncut = Sim(deck=deck, land_at=5.0)
    assert uncut.run(40.0) is not None
    for height in (3.0, 2.0, 1.2, 0.6, 0.3):
        sim = Sim(deck=deck, land_at=5.0, report_delay=1.0, impact_imu=True)
        contact = sim.run(80.0, cut=(crossing(uncut, height), math.inf))
        assert contact is not None, height  # on the deck for the whole second
        assert 0.0 < contact[1] <= 0.5, (height, contact)
        assert sim.lift < deck[0] + 0.01, (height, sim.lift)  # a hop below the deck's amplitude as it falls away
