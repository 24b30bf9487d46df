"""Phase machine, failsafe, abort, commands and status of the controller service (no messaging)."""

from __future__ import annotations

import math

import pytest

from services.controller.commands import parse_key_values
from services.controller.config import ControllerConfig
from services.controller.controller import Controller
from services.controller.flow_gate import FlowGateConfig
from services.controller.gain_condition import FIG1_DECK_ACCEL
from services.controller.outputs import WARN
from services.controller.phases import STATUS_DEGRADED, STATUS_FAILED, Phase, PhaseMachine, failsafe_command
from tests.controller_bench import bench_config

G = 9.81
M = 0.85
P = 1.0 / 15.0  # controller period at the default 15 Hz


def healthy(c: Controller, t: float, w: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    c.on_flow(t, w, quality=1.0, status=0, stamp=t)


def started(**kw: object) -> Controller:
    c = Controller(bench_config(**kw))  # type: ignore[arg-type]
    healthy(c, 0.0)
    assert c.command("start", t=0.0)[0]
    c.step(0.0)
    return c


class Plant:
    """Translational eq 5 over a static deck at z = 0; exact for the zero-order-held command."""

    def __init__(self, h0: float, mass: float = M, disturbance: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        self.m = mass
        self.p = [0.0, 0.0, -h0]
        self.v = [0.0, 0.0, 0.0]
        self.d = disturbance

    @property
    def h(self) -> float:
        return -self.p[2]

    def flow(self) -> tuple[float, float, float]:
        h = self.h
        return (self.v[0] / h, self.v[1] / h, self.v[2] / h)  # eq 7 / eq 23

    def advance(self, u: tuple[float, float, float], duration: float, sub: int = 67) -> None:
        a = [(-u[i] + self.d[i]) / self.m for i in range(3)]
        a[2] += G  # eq 5
        dt = duration / sub
        for _ in range(sub):
            for i in range(3):
                self.p[i] += self.v[i] * dt + 0.5 * a[i] * dt * dt
                self.v[i] += a[i] * dt


def run(c: Controller, plant: Plant, t0: float, t1: float, hooks: dict[int, object] | None = None) -> list:
    """Closed loop at 15 Hz from t0 to t1; returns [(t, h, StepOutput)]."""
    out = []
    n0, n1 = round(t0 * 15), round(t1 * 15)
    for n in range(n0, n1):
        t = n * P
        c.on_flow(t, plant.flow(), stamp=t)
        if hooks and n in hooks:
            hook = hooks[n]
            assert callable(hook)
            hook(t)
        o = c.step(t)
        out.append((t, plant.h, o))
        plant.advance(o.u, P)
    return out


# -- transitions ----------------------------------------------------------------------------------------


def test_refusals_in_idle_name_the_phase() -> None:
    c = Controller(bench_config())
    assert c.phase is Phase.IDLE
    assert c.command("land") == (False, "land refused: phase is idle")
    assert c.command("hover") == (False, "hover refused: phase is idle")
    assert c.command("resume") == (False, "resume refused: phase is idle")
    assert c.command("abort") == (False, "abort refused: phase is idle")
    assert c.on_contact(0.0) == (False, "contact refused: phase is idle")
    ok, msg = c.command("start", t=0.0)
    assert not ok and msg == "start refused: flow unhealthy (no flow received)"
    assert c.transitions == ()
    o = c.step(0.0)
    assert o.phase is Phase.IDLE and o.u == pytest.approx((0.0, 0.0, M * G))  # open-loop feed-forward


def test_nominal_sequence_and_event_records() -> None:
    c = Controller(bench_config())
    healthy(c, 0.0)
    assert c.command("start", t=0.0) == (True, "start: idle -> hover (operator start)")
    assert c.step(0.0).events[0].code == "phase.hover"
    healthy(c, P)
    assert c.command("land", t=P)[0]
    assert c.command("land", t=P) == (False, "land refused: phase is landing")
    assert c.command("start", t=P) == (False, "start refused: phase is landing")
    assert c.command("hover", t=2 * P)[0]
    assert c.command("land", t=3 * P)[0]
    o = c.step(3 * P)
    assert o.status.w_setpoint == (0.0, 0.0, 0.5)
    assert [e.code for e in o.events] == ["phase.landing", "phase.hover", "phase.landing"]
    assert c.on_contact(4 * P)[0]
    assert c.phase is Phase.TOUCHDOWN
    assert c.command("abort") == (False, "abort refused: phase is touchdown")
    assert c.command("resume") == (False, "resume refused: phase is touchdown")
    o = c.step(5 * P)
    assert o.u == (0.0, 0.0, 0.0) and o.thrust == 0.0 and o.attitude == (0.0, 0.0, 0.0, 1.0)
    got = [(r.time, str(r.from_phase), str(r.to_phase), r.reason) for r in c.transitions]
    assert got == [
        (0.0, "idle", "hover", "operator start"),
        (P, "hover", "landing", "operator land"),
        (2 * P, "landing", "hover", "operator hover"),
        (3 * P, "hover", "landing", "operator land"),
        (4 * P, "landing", "touchdown", "contact reported in phase landing"),
    ]
    ev = o.events[0]
    assert ev.code == "phase.touchdown" and ev.data == {"from": "landing", "to": "touchdown",
                                                        "reason": "contact reported in phase landing"}


def test_phase_machine_table_directly() -> None:
    pm = PhaseMachine()
    assert pm.fire("land", 0.0) == (False, "land refused: phase is idle")
    assert pm.fire("start", 0.0, flow_problem="no flow received")[0] is False
    assert pm.fire("start", 1.0)[0] and pm.phase is Phase.HOVER and pm.entered_at == 1.0
    assert pm.fire("bogus", 1.0) == (False, "unknown event 'bogus'")
    assert pm.fire("failsafe", 2.0, "flow stale")[0] and pm.phase is Phase.FAILSAFE
    assert pm.fire("failsafe", 2.1) == (False, "failsafe refused: phase is failsafe")
    assert pm.fire("resume", 3.0, flow_problem="flow status failed") == (
        False, "resume refused: flow unhealthy (flow status failed)")
    assert pm.fire("abort", 3.0)[0] and pm.phase is Phase.ABORT
    assert pm.fire("abort_done", 5.0)[0] and pm.phase is Phase.HOVER
    assert [str(r.to_phase) for r in pm.transitions] == ["hover", "failsafe", "abort", "hover"]


# -- failsafe -----------------------------------------------------------------------------------------


def test_failsafe_after_stale_periods_without_flow_then_resume() -> None:
    c = started(behaviour="descend", auto_resume=False)
    healthy(c, P, (0.05, 0.0, 0.0))
    c.step(P)
    last = c.step(P).u
    for k in range(2, 7):  # no new sample for 1..5 periods: still hover
        assert c.step(k * P).phase is Phase.HOVER
    o = c.step(7 * P)  # 6 periods > stale_periods = 5
    assert o.phase is Phase.FAILSAFE
    assert "flow stale" in o.status.alarm
    assert o.events[0].code == "phase.failsafe" and o.events[0].level == WARN
    # descend (open loop): last lateral command held, u_z = m g (1 - 0.05), integral frozen
    assert o.u[:2] == pytest.approx(last[:2])
    assert o.u[2] == pytest.approx(M * G * 0.95)
    held = c.hover_law.integral
    assert c.hover_law.frozen == (True, True, True)
    ok, msg = c.command("resume", t=8 * P)
    assert not ok and msg.startswith("resume refused: flow unhealthy (flow stale")
    healthy(c, 9 * P)
    assert c.command("resume", t=9 * P) == (True, "resume: failsafe -> hover (operator resume)")
    o = c.step(9 * P)
    assert o.phase is Phase.HOVER and c.hover_law.integral == held and o.status.alarm == ""


@pytest.mark.parametrize(("quality", "status", "reason"), [
    (0.1, 0, "flow quality 0.10 below 0.20"),
    (0.9, STATUS_FAILED, "flow status failed"),
])
def test_failsafe_on_low_quality_and_failed_status(quality: float, status: int, reason: str) -> None:
    c = started()
    c.on_flow(P, (0.0, 0.0, 0.0), quality=quality, status=status, stamp=P)
    o = c.step(P)
    assert o.phase is Phase.FAILSAFE and o.status.alarm.startswith(reason + "; failsafe hold at 0.00 m/s")
    assert c.transitions[-1].reason == reason


def test_degraded_flow_above_min_quality_is_used() -> None:
    c = started()
    c.on_flow(P, (0.0, 0.0, 0.0), quality=0.5, status=STATUS_DEGRADED, stamp=P)
    assert c.step(P).phase is Phase.HOVER


def test_failsafe_from_landing_hold_and_climb_behaviours() -> None:
    for behaviour, uz in (("hold", None), ("climb", M * G * 1.05)):
        c = started(behaviour=behaviour)
        healthy(c, P, (0.0, 0.0, 0.3))
        c.command("land", t=P)
        last = c.step(P).u
        c.on_flow(2 * P, (0.0, 0.0, 0.3), quality=0.0, stamp=2 * P)
        o = c.step(2 * P)
        assert o.phase is Phase.FAILSAFE
        assert o.u == pytest.approx(last if uz is None else (last[0], last[1], uz))


def test_failsafe_command_function() -> None:
    lim = ControllerConfig().limits
    assert failsafe_command("descend", None, M, G, lim, 0.05) == pytest.approx((0.0, 0.0, M * G * 0.95))
    assert failsafe_command("descend", (1.0, -1.0, 9.0), M, G, lim, 0.99)[2] == lim.min_thrust_z  # clipped
    with pytest.raises(ValueError):
        failsafe_command("panic", None, M, G, lim)


def test_auto_resume_after_resume_samples_consistent_samples() -> None:
    c = started(resume_samples=3)
    c.on_flow(P, (0.0, 0.0, 0.0), quality=0.0, stamp=P)
    assert c.step(P).phase is Phase.FAILSAFE
    for k in (2, 3):  # 1 and 2 healthy samples: not yet
        healthy(c, k * P)
        assert c.step(k * P).phase is Phase.FAILSAFE
    healthy(c, 4 * P)
    o = c.step(4 * P)
    assert o.phase is Phase.HOVER
    assert c.transitions[-1].reason == "flow healthy again (3 consistent samples, auto-resume)"


def test_auto_resume_off_stays_in_failsafe() -> None:
    c = started(auto_resume=False)
    c.on_flow(P, (0.0, 0.0, 0.0), quality=0.0, stamp=P)
    assert c.step(P).phase is Phase.FAILSAFE
    for k in range(2, 12):
        healthy(c, k * P)
        assert c.step(k * P).phase is Phase.FAILSAFE


# -- closed loops through the Controller -------------------------------------------------------------------


def test_land_then_abort_climbs_then_hovers() -> None:
    c = Controller(bench_config(abort_omega=0.5, abort_duration=2.0))
    plant = Plant(h0=1.5)
    hooks = {0: lambda t: c.command("start", t=t), 30: lambda t: c.command("land", t=t),
             60: lambda t: c.command("abort", t=t)}
    res = run(c, plant, 0.0, 12.0, hooks)
    h = {round(t * 15): hh for t, hh, _ in res}
    assert h[30] == pytest.approx(1.5, abs=1e-3)  # hover held the height
    assert h[60] < 0.75 * h[30]  # landing descended
    assert h[90] > 1.8 * h[60]  # climb-away: about exp(0.5 * 2)
    assert all(h[n + 1] > h[n] for n in range(63, 90))  # h increases during the abort
    phases = [o.phase for _, _, o in res]
    assert phases[59] is Phase.LANDING and phases[60] is Phase.ABORT and phases[89] is Phase.ABORT
    assert phases[90] is Phase.HOVER
    assert res[61][2].status.w_setpoint == (0.0, 0.0, -0.5)
    assert c.transitions[-1].reason == "climb-away lasted 2 s"
    assert abs(res[-1][2].status.w_measured[2]) < 0.05  # hovering again


def test_abort_resume_returns_to_hover_early() -> None:
    c = started()
    healthy(c, P)
    assert c.command("abort", t=P)[0]
    assert c.command("resume", t=2 * P) == (True, "resume: abort -> hover (operator resume)")


def test_scenario_autostart_and_land_at() -> None:
    c = Controller(bench_config(autostart=True, land_at=1.0))
    assert c.step(0.0).phase is Phase.IDLE  # no flow yet: autostart waits
    plant = Plant(h0=2.0)
    res = run(c, plant, P, 3.0)
    assert res[0][2].phase is Phase.HOVER
    assert c.transitions[0].reason == "scenario autostart"
    assert c.transitions[1].reason == "scenario land_at=1 s" and c.transitions[1].time == pytest.approx(1.0)
    assert res[-1][1] < 1.6
    assert c.command("hover")[0]
    c.step(3.0 + P)
    assert c.phase is Phase.HOVER  # land_at fired once only


def test_status_record_during_landing() -> None:
    c = Controller(bench_config(h0=2.0, xi0=(0.0, 0.0, -2.0)))
    plant = Plant(h0=2.0, disturbance=(0.1, 0.0, 0.0))
    hooks = {0: lambda t: c.command("start", t=t), 45: lambda t: c.command("land", t=t)}
    res = run(c, plant, 0.0, 6.0, hooks)
    t, h, o = res[-1]
    s = o.status
    assert s.phase == "landing" and s.stamp == t and s.input_stamp == t and s.flow_age == 0.0
    assert s.w_setpoint == (0.0, 0.0, 0.5) and s.w_measured == pytest.approx(plant.flow(), abs=0.05)
    assert s.u == o.u and o.thrust == pytest.approx(math.sqrt(sum(x * x for x in o.u)))
    assert s.gamma * 2.0 == pytest.approx(h, rel=0.02)  # γ h0 estimates h (eq 35)
    assert s.position_estimate[2] == pytest.approx(-h, rel=0.02)
    assert s.position_estimate[0] == pytest.approx(plant.p[0], abs=0.02)  # eq 34
    assert (s.kp, s.ki, s.k, s.omega_star) == (3.0, 1.5, 10.0, 0.5)
    assert s.k_min == pytest.approx(2.828259, abs=1e-6) and s.gain_margin == pytest.approx(3.5357, abs=1e-4)
    assert s.alarm == "" and s.oscillation_metric == 0.0 and not s.oscillation_detected
    assert s.integral[0] > 0.0  # the lateral integral compensates Δx
    assert o.attitude != (0.0, 0.0, 0.0, 1.0) and o.yaw == 0.0


def test_final_approach_is_entered_only_while_descending() -> None:
    # Gate off: the synthetic flow below jumps (3.0 -> -0.3) as no vehicle can.
    c = started(h0=2.0, xi0=(0.0, 0.0, -2.0), final_height=0.5, gate=FlowGateConfig(gate=math.inf))
    t = P
    healthy(c, t)
    c.step(t)
    assert c.command("land", t=t)[0]

    def tick(w_a: float, w_b: float) -> list[str]:
        # Two flow samples per controller period (30 Hz camera, 15 Hz controller), as in the rig.
        nonlocal t
        t += P
        healthy(c, t - P / 2, (0.0, 0.0, w_a))
        healthy(c, t, (0.0, 0.0, w_b))
        return [e.code for e in c.step(t).events]

    while c.estimator.height > 0.52:  # descending at w_z = 0.3 (eq 23: w_z = -hdot/h)
        assert "landing.final_approach" not in tick(0.3, 0.3) and t < 30.0
    # The bottom of an oscillation: below final_height, but the latest sample already rises.
    assert "landing.final_approach" not in tick(3.0, -0.3)
    assert c.estimator.height < 0.5 and c.phase is Phase.LANDING
    assert "landing.final_approach" in tick(0.3, 0.3)  # descending again: the final approach


def test_vertical_integral_frozen_in_landing_and_kept_for_hover() -> None:
    c = Controller(bench_config())
    plant = Plant(h0=2.0, disturbance=(0.0, 0.0, 0.4))
    hooks = {0: lambda t: c.command("start", t=t)}
    run(c, plant, 0.0, 40.0, hooks)
    iz = c.hover_law.integral[2]
    assert c.hover_law.integral_term[2] == pytest.approx(0.4, abs=1e-3)
    run(c, plant, 40.0, 42.0, {600: lambda t: c.command("land", t=t)})
    assert c.hover_law.frozen == (False, False, True)
    assert c.hover_law.integral[2] == iz
    run(c, plant, 42.0, 42.5, {630: lambda t: c.command("hover", t=t)})
    assert c.hover_law.frozen == (False, False, False)


def test_oscillation_detector_flags_self_induced_oscillation() -> None:
    """De Croon 2016: at 15 Hz with k = 10 the constant-divergence loop becomes unstable near the deck."""
    c = Controller(bench_config(oscillation_enabled=True))
    plant = Plant(h0=2.0)
    hooks = {0: lambda t: c.command("start", t=t), 30: lambda t: c.command("land", t=t)}
    res = run(c, plant, 0.0, 12.0, hooks)
    high = [o.status.oscillation_detected for _, h, o in res if h > 0.3]
    assert not any(high)
    low = [o for _, h, o in res if h < 0.2]
    assert any(o.status.oscillation_detected for o in low)
    first = next(o for o in low if o.status.oscillation_detected)
    assert "self-induced oscillation" in first.status.alarm and first.status.oscillation_metric >= 1.0


# -- commands, gain condition -------------------------------------------------------------------------


def test_set_validation_names_the_key() -> None:
    c = started()
    assert c.command("set", {"kp": "4", "foo": "1", "bar": "2"}) == (
        False, "set refused: unknown key(s) bar, foo (allowed: k, ki, kp, omega_star)")
    assert c.command("set", {}) == (False, "set refused: no KEY=VALUE given (allowed: k, ki, kp, omega_star)")
    assert c.command("set", {"ki": "abc"}) == (False, "set refused: ki='abc' is not a number")
    assert c.command("set", {"k": "-1"}) == (False, "set refused: k must be positive and finite, got '-1'")
    assert c.command("set", {"omega_star": "inf"})[1] == (
        "set refused: omega_star must be positive and finite, got 'inf'")
    assert c.command("set", {"kp": "nan"})[1].startswith("set refused: kp must be positive")
    assert c.command("set", {"kp": "0"})[1].startswith("set refused: kp must be positive")
    assert c.gains == {"kp": 3.0, "ki": 1.5, "k": 10.0, "omega_star": 0.5}  # nothing applied
    ok, msg = c.command("set", {"kp": "2.5", "omega_star": "0.3"})
    assert ok and msg.startswith("set kp=2.5 omega_star=0.3; eq 26: k_min=4.71")
    assert c.gains == {"kp": 2.5, "ki": 1.5, "k": 10.0, "omega_star": 0.3}
    assert c.step(P).status.omega_star == 0.3


def test_unknown_command_and_unexpected_arguments() -> None:
    c = Controller(bench_config())
    assert c.command("fly") == (False, "unknown command 'fly' (expected one of: start, land, hover, abort, "
                                       "resume, set)")
    healthy(c, 0.0)
    assert c.command("start", {"now": "1"}) == (False, "start refused: unexpected argument(s) now "
                                                       "(start takes none)")


def test_set_ki_is_bumpless() -> None:
    c = Controller(bench_config())
    plant = Plant(h0=2.0, disturbance=(0.2, 0.0, 0.3))
    run(c, plant, 0.0, 10.0, {0: lambda t: c.command("start", t=t)})
    t = 10.0
    c.on_flow(t, plant.flow(), stamp=t - P)  # same stamp as the last used sample: no integration
    u0 = c.step(t).u
    assert c.command("set", {"ki": "3.0"})[0]
    assert c.step(t).u == pytest.approx(u0)


def test_gain_condition_warning_and_recovery() -> None:
    c = started()
    assert c.gain_condition.ok
    cond = c.set_deck_bound(5.0, t=1.0)  # k_min = (0.9 + 0.85 * 5) / 0.425 = 12.12
    assert not cond.ok and cond.k_min == pytest.approx((0.9 + 0.85 * 5.0) / 0.425)
    healthy(c, 1.0)
    o = c.step(1.0)
    assert "eq 26 violated" in o.status.alarm and o.status.gain_margin < 1.0
    warn = [e for e in o.events if e.code == "gain.condition"]
    assert len(warn) == 1 and warn[0].level == WARN
    c.set_deck_bound(5.0, t=1.1)  # repeated DeckInfo: no new warning
    healthy(c, 1.1)
    assert not [e for e in c.step(1.1).events if e.code == "gain.condition"]
    ok, msg = c.command("set", {"k": "15"}, t=1.2)
    assert ok and "WARNING" not in msg
    healthy(c, 1.2)
    o = c.step(1.2)
    assert o.status.alarm == "" and [e.text for e in o.events if e.code == "gain.condition"] == [
        "landing gain condition eq 26 holds again (margin 1.24)"]
    ok, msg = c.command("set", {"omega_star": "0.1"}, t=1.3)
    assert ok and "WARNING landing gain condition eq 26 violated" in msg
    with pytest.raises(ValueError):
        c.set_deck_bound(-1.0)


def test_initial_config_violating_eq26_warns_at_first_step() -> None:
    c = Controller(bench_config(omega_star=0.1))
    o = c.step(0.0)
    assert [e.code for e in o.events] == ["gain.condition"] and "k_min=14.1" in o.status.alarm


# -- configuration, helpers -------------------------------------------------------------------------


def test_config_defaults_and_validation() -> None:
    cfg = ControllerConfig()
    assert (cfg.mass, cfg.rate_hz, cfg.k, cfg.omega_star, cfg.stale_periods, cfg.min_quality) == (
        0.85, 15.0, 6.0, 0.3, 5, 0.2)
    assert cfg.deck_accel_bound == 0.0 and cfg.behaviour == "land" and cfg.autostart
    bench = bench_config()
    assert (bench.k, bench.omega_star, bench.disturbance_bound, bench.final_height) == (10.0, 0.5, 0.9, 0.0)
    assert bench.deck_accel_bound == pytest.approx(FIG1_DECK_ACCEL)
    with pytest.raises(ValueError, match="kp"):
        ControllerConfig(kp=-1.0)
    with pytest.raises(ValueError, match="behaviour"):
        ControllerConfig(behaviour="panic")
    with pytest.raises(ValueError, match="stale_periods"):
        ControllerConfig(stale_periods=0)
    with pytest.raises(ValueError, match="hover thrust"):
        ControllerConfig(max_thrust=5.0)
    with pytest.raises(ValueError, match="unknown controller config key"):
        ControllerConfig.from_mapping({"kp": 2.0, "kq": 1.0})
    assert ControllerConfig.from_mapping({"xi0": [1, 2, -3], "h0": 3.0}).xi0 == (1.0, 2.0, -3.0)


def test_parse_key_values() -> None:
    assert parse_key_values(["kp=2", " ki = 1.5 "]) == {"kp": "2", "ki": "1.5"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_key_values(["kp"])


def test_old_flow_samples_are_ignored_and_flow_age_reported() -> None:
    c = started()
    c.on_flow(0.5, (0.0, 0.0, 0.0), stamp=0.45)
    c.on_flow(0.55, (1.0, 1.0, 1.0), stamp=0.40)  # older exposure: ignored
    s = c.step(0.5).status
    assert s.input_stamp == 0.45 and s.flow_age == pytest.approx(0.05) and s.w_measured == (0.0, 0.0, 0.0)
