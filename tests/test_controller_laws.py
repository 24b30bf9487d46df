"""Control laws of the controller service against simple simulated plants (eq 5).

Plant: m v' = -u + m g e3 + Δ (eq 5), world NED, deck at z_G(t) below the vehicle, h = z_G - z.
The plant is integrated at ~1 kHz (exact for the piecewise-constant force, i.e. what RK4 gives),
the controller is sampled at its own rate with zero-order hold of u and no flow latency.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import pytest

from services.controller.gain_condition import check_gain, gain_warning, k_min, sine_deck_accel_bound
from services.controller.hover import HoverPI, ThrustLimits
from services.controller.landing import LandingLaw, height_rate, vertical_thrust
from services.controller.position_estimate import PositionEstimator

G = 9.81
Vec = tuple[float, float, float]
WIDE = ThrustLimits(max_thrust=1e3, min_thrust_z=1e-3, max_tilt=math.radians(89.0))


def _static(t: float) -> tuple[float, float]:
    return 0.0, 0.0


def simulate(
    law: Callable[[float, Vec], Vec],
    *,
    mass: float,
    h0: float,
    t_end: float,
    ctrl_hz: float,
    plant_hz: float = 1000.0,
    disturbance: Vec = (0.0, 0.0, 0.0),
    deck: Callable[[float], tuple[float, float]] = _static,
    v0: Vec = (0.0, 0.0, 0.0),
    stop_h: float = 0.0,
) -> list[tuple[float, float, float, Vec]]:
    """Closed loop; returns samples (t, h, hdot, v) at every controller step.

    deck(t) -> (z_G, z_G'). The vehicle starts at h0 above the deck at t = 0.
    """
    sub = max(1, round(plant_hz / ctrl_hz))
    dt = 1.0 / (ctrl_hz * sub)
    zg0, _ = deck(0.0)
    p = [0.0, 0.0, zg0 - h0]
    v = list(v0)
    out = []
    n = round(t_end * ctrl_hz)
    for k in range(n + 1):
        t = k / ctrl_hz
        zg, vzg = deck(t)
        h = zg - p[2]
        if h <= stop_h:
            break
        hdot = vzg - v[2]
        w = (v[0] / h, v[1] / h, (v[2] - vzg) / h)  # eq 23: w = (v - zG' e3)/h
        out.append((t, h, hdot, (v[0], v[1], v[2])))
        u = law(t, w)
        a = [(-u[i] + disturbance[i]) / mass for i in range(3)]
        a[2] += G  # eq 5
        for _ in range(sub):
            for i in range(3):
                p[i] += v[i] * dt + 0.5 * a[i] * dt * dt
                v[i] += a[i] * dt
    return out


def hover_law(pi: HoverPI) -> Callable[[float, Vec], Vec]:
    return lambda t, w: pi.update(w, t).u


# -- hover, eq 8 - 11 ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mass", "ki", "dz"),
    [(0.85, 1.5, 0.5), (0.85, 1.5, -0.5), (1.5, 3.0, 1.0), (0.5, 0.8, -0.3), (0.85, 1.0, 0.8)],
)
def test_hover_settles_at_closed_form_height(mass: float, ki: float, dz: float) -> None:
    """Eq 10-11 in NED with η = e3, d = h: m d'' = -kP d'/d - kI ln(d/d0) - Δz, so
    d_inf = d0 exp(-Δz/kI): a downward disturbance (Δz > 0) makes the vehicle settle lower."""
    d0 = 2.0
    pi = HoverPI(mass, G, kp=3.0, ki=ki, integral_bound=5.0)
    res = simulate(hover_law(pi), mass=mass, h0=d0, t_end=90.0, ctrl_hz=15.0,
                   disturbance=(0.2, -0.1, dz))
    d_inf = d0 * math.exp(-dz / ki)  # eq 11
    _, h, hdot, v = res[-1]
    assert h == pytest.approx(d_inf, rel=0.01)
    assert (h < d0) == (dz > 0.0)
    assert abs(hdot) < 1e-3
    assert math.hypot(v[0], v[1]) < 1e-3  # horizontal speed -> 0 (Theorem 3.1, part 2)
    # the integral term converged to the disturbance (equilibrium of eq 9 and eq 17)
    assert pi.integral_term == pytest.approx((0.2, -0.1, dz), abs=1e-3)


def test_hover_d_positive_from_a_fast_descent() -> None:
    """Theorem 3.1 part 1: d stays positive even from a strong initial descent."""
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=5.0, limits=WIDE)
    res = simulate(hover_law(pi), mass=0.85, h0=2.0, t_end=30.0, ctrl_hz=200.0, v0=(0.0, 0.0, 1.5))
    assert min(h for _, h, _, _ in res) > 0.3
    assert abs(res[-1][2]) < 1e-3


# -- hover PI internals ------------------------------------------------------------------------------------


def test_trapezoid_integration_uses_sample_interval() -> None:
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=5.0)
    pi.update((0.1, 0.0, 0.0), 0.0)  # anchors, no integration
    assert pi.integral == (0.0, 0.0, 0.0)
    pi.update((0.3, 0.0, 0.0), 0.1)
    assert pi.integral[0] == pytest.approx(0.5 * (0.1 + 0.3) * 0.1)
    pi.update((0.3, 0.0, 0.0), 0.1)  # same sample reused: no double counting
    assert pi.integral[0] == pytest.approx(0.02)
    pi.update((0.5, 0.0, 0.0), 0.05)  # out of order: ignored
    assert pi.integral[0] == pytest.approx(0.02)
    pi.update((0.3, 0.0, 0.0), 0.4)  # actual interval 0.3 s
    assert pi.integral[0] == pytest.approx(0.02 + 0.3 * 0.3)


def test_output_is_eq8() -> None:
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=5.0)
    pi.reset((0.1, -0.2, 0.3))
    out = pi.update((0.2, 0.1, -0.1), 0.0)
    assert out.u == pytest.approx((3.0 * 0.2 + 1.5 * 0.1, 3.0 * 0.1 - 1.5 * 0.2, -0.3 + 0.45 + 0.85 * G))
    assert not out.saturated


def test_gap_longer_than_max_gap_is_not_integrated() -> None:
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=5.0, max_gap=0.3)
    pi.update((1.0, 0.0, 0.0), 0.0)
    pi.update((1.0, 0.0, 0.0), 1.0)
    assert pi.integral[0] == 0.0
    pi.update((1.0, 0.0, 0.0), 1.1)
    assert pi.integral[0] == pytest.approx(0.1)


def test_anti_windup_clamp_bounds_the_integral_term() -> None:
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=3.0, limits=WIDE)
    for k in range(15 * 100):
        out = pi.update((0.5, -0.5, 0.0), k / 15.0)
        assert not out.saturated
    assert pi.integral_term == pytest.approx((3.0, -3.0, 0.0))
    # unwinding starts at once when the flow changes sign (trapezoid: after one interval)
    pi.update((-0.5, 0.5, 0.0), 100.0)
    pi.update((-0.5, 0.5, 0.0), 100.0 + 1 / 15)
    assert pi.integral_term[0] == pytest.approx(3.0 - 1.5 * 0.5 / 15)
    assert pi.integral_term[1] == pytest.approx(-3.0 + 1.5 * 0.5 / 15)


def test_conditional_integration_stops_at_the_tilt_limit_and_unwinds() -> None:
    lim = ThrustLimits(max_thrust=18.0, min_thrust_z=1.0, max_tilt=math.radians(30.0))
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=10.0, limits=lim)
    h_max = 0.85 * G * math.tan(math.radians(30.0))
    for k in range(15 * 20):
        out = pi.update((1.0, 0.0, 0.0), k / 15.0)
    # integration stops within one increment (kI w dt = 0.1 N) of the limit, far below the clamp
    assert h_max - 0.1 - 1e-9 <= out.u[0] <= h_max
    assert pi.integral_term[0] <= h_max - 3.0 + 1e-9
    held = pi.integral[0]
    out = pi.update((1.5, 0.0, 0.0), 20.0 + 1 / 15)  # larger flow: output saturates, no integration
    assert out.saturated and out.u[0] == pytest.approx(h_max) and out.u_raw[0] > h_max
    assert pi.integral[0] == held
    pi.update((-0.2, 0.0, 0.0), 20.0 + 2 / 15)
    i_prev = pi.integral[0]
    for k in range(3, 10):
        pi.update((-0.2, 0.0, 0.0), 20.0 + k / 15)
        assert pi.integral[0] < i_prev  # unwinds at every step
        i_prev = pi.integral[0]
    assert pi.integral[0] < held


def test_conditional_integration_at_min_vertical_thrust() -> None:
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=10.0)
    for k in range(15 * 10):
        out = pi.update((0.0, 0.0, -3.0), k / 15.0)  # strong climb flow: wants u_z < min
    assert out.u[2] == pytest.approx(pi.limits.min_thrust_z)
    assert out.u_raw[2] < pi.limits.min_thrust_z
    assert pi.integral_term[2] > -10.0 + 1e-6


def test_limits_vertical_priority() -> None:
    lim = ThrustLimits(max_thrust=10.0, min_thrust_z=1.0, max_tilt=math.radians(30.0))
    assert lim.apply((0.0, 0.0, -5.0)) == (0.0, 0.0, 1.0)
    assert lim.apply((0.0, 0.0, 50.0)) == (0.0, 0.0, 10.0)
    ux, uy, uz = lim.apply((30.0, 40.0, 8.0))
    assert uz == 8.0
    assert math.hypot(ux, uy) == pytest.approx(min(8.0 * math.tan(math.radians(30.0)), 6.0))
    assert ux / uy == pytest.approx(0.75)
    ux, uy, uz = lim.apply((30.0, 0.0, 9.5))
    assert math.sqrt(ux * ux + uz * uz) == pytest.approx(10.0)


def test_freeze_reset_and_bumpless_gain_change() -> None:
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=5.0)
    pi.freeze("z")
    pi.update((0.1, 0.1, 0.1), 0.0)
    pi.update((0.1, 0.1, 0.1), 1.0)
    assert pi.integral == pytest.approx((0.1, 0.1, 0.0))
    assert pi.frozen == (False, False, True)
    before = pi.update((0.1, 0.1, 0.1), 1.0).u
    pi.set_gains(ki=3.0)
    after = pi.update((0.1, 0.1, 0.1), 1.0).u
    assert after == pytest.approx(before)
    assert pi.integral == pytest.approx((0.05, 0.05, 0.0))
    pi.reset()
    assert pi.integral == (0.0, 0.0, 0.0)
    pi.update((0.1, 0.1, 0.1), 2.0)  # first sample after reset anchors only
    assert pi.integral == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="ki"):
        pi.set_gains(ki=-1.0)


# -- landing, eq 25 - 29 -----------------------------------------------------------------------------------


def landing(mass: float, k: float, omega_star: float, limits: ThrustLimits = WIDE) -> LandingLaw:
    pi = HoverPI(mass, G, kp=3.0, ki=1.5, integral_bound=5.0, limits=limits)
    return LandingLaw(pi, k=k, omega_star=omega_star)


def test_vertical_thrust_is_eq25() -> None:
    assert vertical_thrust(0.3, 0.5, 10.0, 0.85, G) == pytest.approx(0.85 * 10 * (0.3 - 0.5) + 0.85 * G)


@pytest.mark.parametrize("dz", [-0.9, 0.0, 0.5])
def test_landing_height_decays_at_rate_alpha(dz: float) -> None:
    """Eq 29 with a static deck: ζ = h exp(h'/k) obeys ζ' = -α ζ (eq 31), α = ω* + Δz/(m k);
    h decays with the same asymptotic rate and w_z stays > 0 after the start."""
    m, k, ws, h0 = 0.85, 10.0, 0.5, 2.0
    law = landing(m, k, ws)
    res = simulate(lambda t, w: law.update(w, t).u, mass=m, h0=h0, t_end=9.0, ctrl_hz=1000.0,
                   disturbance=(0.0, 0.0, dz))
    alpha = height_rate(ws, k, m, dz)  # eq 29
    assert alpha == pytest.approx(ws + dz / (m * k))
    for t, h, hdot, _ in res[::250]:
        zeta = h * math.exp(hdot / k)  # eq 30
        assert zeta == pytest.approx(h0 * math.exp(-alpha * t), rel=0.01)  # eq 31
        if t > 0.05:
            assert -hdot / h > 0.0  # w_z > 0
    (t1, h1, _, _), (t2, h2, _, _) = res[6000], res[-1]
    assert -math.log(h2 / h1) / (t2 - t1) == pytest.approx(alpha, rel=0.02)


def test_landing_fig1_moving_deck() -> None:
    """The paper's Fig 1: m = 0.85, k = 10, Δz = -0.9, zG = 0.1 sin(2π 0.3 t), ω* = 0.5."""
    m, k, ws, dz, a, f, h0 = 0.85, 10.0, 0.5, -0.9, 0.1, 0.3, 2.0
    om = 2 * math.pi * f

    def deck(t: float) -> tuple[float, float]:
        return a * math.sin(om * t), a * om * math.cos(om * t)

    law = landing(m, k, ws)
    res = simulate(lambda t, w: law.update(w, t).u, mass=m, h0=h0, t_end=12.0, ctrl_hz=1000.0,
                   disturbance=(0.0, 0.0, dz), deck=deck, v0=(0.0, 0.0, a * om))
    cond = check_gain(k, ws, m, abs(dz), sine_deck_accel_bound(a, f))
    assert cond.ok
    lo = ws + dz / (m * k) - a * om * om / k  # α_min for this Δz (eq 29)
    hi = ws + dz / (m * k) + a * om * om / k
    for t, h, hdot, _ in res[50::100]:
        assert -hdot / h > 0.0  # w_z stays positive (Fig 1)
        zeta = h * math.exp(hdot / k)  # eq 30
        assert h0 * math.exp(-hi * t) * 0.999 < zeta < h0 * math.exp(-lo * t) * 1.001
    assert res[-1][1] < 0.05 * h0


def test_landing_keeps_lateral_hover_law_and_freezes_vertical_integral() -> None:
    """Remark 4.2: u_x, u_y of eq 8 with the same integral; eq 25 has no integral (z frozen)."""
    pi = HoverPI(0.85, G, kp=3.0, ki=1.5, integral_bound=5.0)
    pi.reset((0.05, -0.02, 0.1))
    pi.update((0.02, 0.01, 0.0), 0.0)
    twin = copy.deepcopy(pi)
    law = LandingLaw(pi, k=10.0, omega_star=0.5)
    w = (0.03, -0.01, 0.2)
    u_land = law.update(w, 1 / 15).u
    u_hover = twin.update(w, 1 / 15).u
    assert u_land[:2] == pytest.approx(u_hover[:2])  # continuity of the lateral command
    assert u_land[2] == pytest.approx(vertical_thrust(0.2, 0.5, 10.0, 0.85, G))
    assert pi.integral[2] == 0.1  # vertical integral untouched
    assert pi.integral[:2] == pytest.approx(twin.integral[:2])


def test_abort_negative_setpoint_climbs() -> None:
    m, k, h0 = 0.85, 10.0, 0.5
    law = landing(m, k, 0.5)
    res = simulate(lambda t, w: law.update(w, t, omega_star=-0.5).u, mass=m, h0=h0, t_end=3.0,
                   ctrl_hz=1000.0)
    t, h, hdot, _ = res[-1]
    zeta = h * math.exp(hdot / k)
    assert zeta == pytest.approx(h0 * math.exp(0.5 * t), rel=0.01)
    assert h > 2.0 * h0


# -- gain condition, eq 26 ---------------------------------------------------------------------------------


def test_eq26_fig1_numbers() -> None:
    """By hand: |zG''|max = 0.1 (0.6 π)^2 = 0.355306; m |zG''| = 0.302010; + 0.9 = 1.202010;
    / (m ω*) = 1.202010 / 0.425 = 2.828259; margin 10 / 2.828259 = 3.5357."""
    acc = sine_deck_accel_bound(0.1, 0.3)
    assert acc == pytest.approx(0.355306, abs=1e-6)
    cond = check_gain(10.0, 0.5, 0.85, 0.9, acc)
    assert cond.k_min == pytest.approx(2.828259, abs=1e-6)
    assert cond.margin == pytest.approx(3.535744, abs=1e-6)
    assert cond.ok
    assert cond.alpha_min == pytest.approx(0.5 - (0.9 / 8.5 + 0.0355306), abs=1e-6)
    assert gain_warning(cond) == ""


def test_eq26_experiment_setpoint_fails_with_k10() -> None:
    """ω* = 0.1 of the experiment: k_min = 1.202010 / 0.085 = 14.14 > 10 (Section VI's oscillation)."""
    cond = check_gain(10.0, 0.1, 0.85, 0.9, sine_deck_accel_bound(0.1, 0.3))
    assert cond.k_min == pytest.approx(14.14129, abs=1e-4)
    assert not cond.ok
    assert cond.alpha_min < 0.0
    text = gain_warning(cond, 0.1)
    assert "eq 26" in text and "k_min=14.1" in text and "k=10" in text


def test_eq26_edge_cases() -> None:
    assert k_min(0.5, 0.85, 0.0, 0.0) == 0.0
    assert check_gain(1.0, 0.5, 0.85, 0.0, 0.0).margin == math.inf
    assert not check_gain(2.0, 1.0, 1.0, 1.0, 1.0).ok  # k = k_min: strict inequality fails
    with pytest.raises(ValueError):
        k_min(0.0, 0.85, 0.9, 0.3)


# -- position estimate, eq 34 - 35 --------------------------------------------------------------------------


def _truth(t: float, h0: float) -> tuple[Vec, Vec, float]:
    """Relative trajectory: returns (ξ~ - ξ~0, w, h)."""
    e = math.exp(-0.3 * t)
    s = 1.0 + 0.2 * math.sin(1.3 * t)
    h = h0 * s * e
    hdot = h0 * (0.26 * math.cos(1.3 * t) * e - 0.3 * s * e)
    vx, vy = 0.4 * math.cos(0.7 * t), -0.2 * math.sin(1.1 * t)
    disp = (0.4 / 0.7 * math.sin(0.7 * t), 0.2 / 1.1 * (math.cos(1.1 * t) - 1.0), h0 - h)
    return disp, (vx / h, vy / h, -hdot / h), h


def _estimate_error(dt: float, h0: float = 2.0, t_end: float = 8.0) -> tuple[float, float]:
    xi0 = (1.0, -0.5, -h0)
    est = PositionEstimator(xi0, h0)
    n = round(t_end / dt)
    for k in range(n + 1):
        _, w, _ = _truth(k * dt, h0)
        est.update(k * dt, w)
    disp, _, h = _truth(n * dt, h0)
    truth = tuple(xi0[i] + disp[i] for i in range(3))
    err = math.dist(est.position, truth)
    assert est.position[2] == pytest.approx(-est.height, abs=5 * err + 1e-12)  # ξ~_z = -γ h0
    return err, abs(est.height - h)


def test_position_estimate_matches_truth_and_converges_second_order() -> None:
    errs = [_estimate_error(dt) for dt in (0.1, 0.05, 0.025, 1e-3)]
    pos = [e[0] for e in errs]
    hgt = [e[1] for e in errs]
    assert pos[0] > pos[1] > pos[2] > pos[3]
    assert pos[0] / pos[1] > 3.0 and pos[1] / pos[2] > 3.0  # trapezoid: second order
    assert hgt[0] / hgt[1] > 3.0
    assert pos[3] < 1e-5 and hgt[3] < 1e-5  # "exact" for continuous flow
    assert _estimate_error(1 / 15)[0] < 5e-3  # at the controller rate


def test_position_estimate_gamma_and_reset() -> None:
    est = PositionEstimator((0.0, 0.0, -2.0), 2.0)
    assert not est.started and est.gamma == 1.0 and est.position == (0.0, 0.0, -2.0)
    for k in range(1001):
        est.update(k * 1e-3, (0.0, 0.0, 0.5))  # h = h0 exp(-0.5 t)
    assert est.gamma == pytest.approx(math.exp(-0.5), rel=1e-9)  # eq 35
    assert est.height == pytest.approx(2.0 * math.exp(-0.5), rel=1e-9)
    assert est.position[2] == pytest.approx(-2.0 * math.exp(-0.5), rel=1e-6)
    est.update(0.5, (9.0, 9.0, 9.0))  # old stamp ignored
    assert est.gamma == pytest.approx(math.exp(-0.5), rel=1e-9)
    est.reset(h0=1.0, xi0=(0.0, 0.0, -1.0))
    assert est.gamma == 1.0 and est.height == 1.0 and not est.started
    with pytest.raises(ValueError):
        est.reset(h0=0.0)
