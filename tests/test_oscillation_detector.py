"""Offline oscillation-onset detector (rig.experiments.oscillation), the delay-margin prediction
(rig.experiments.theory, docs/theory.md) and the controller's online detector option trigger_final."""

from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np
import pytest

from rig.config import load
from rig.experiments.fig3 import rebounds, y_disturbance
from rig.experiments.oscillation import DetectorSettings, detect_onset
from rig.experiments.theory import (
    critical_loop_gain,
    discrete_onset_height,
    low_height_decay_rate,
    predicted_onset_height,
    predicted_oscillation_hz,
    total_delay,
)
from services.controller.controller import Controller, ControllerConfig
from services.controller.node import controller_config
from tests.controller_bench import bench_config

FS = 120.0  # (Hz) odom rate of the rig


def descent(duration: float, h0: float = 1.5, alpha: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, duration, 1.0 / FS)
    return t, h0 * np.exp(-alpha * t)


# -- detector on synthetic signals -----------------------------------------------------------------------


def test_detects_a_growing_oscillation_where_it_crosses_the_threshold() -> None:
    rng = np.random.default_rng(3)
    t, h = descent(25.0)
    sigma, f0, growth, t_grow, a0 = 0.01, 2.0, 1.5, 10.0, 1e-3
    amp = np.where(t >= t_grow, np.minimum(a0 * np.exp(growth * (t - t_grow)), 1.0), 0.0)
    w = 0.1 + sigma * rng.standard_normal(len(t)) + amp * np.sin(2 * np.pi * f0 * t)
    s = DetectorSettings(height_exponent=0.0)  # white noise of constant level: no height scaling
    on = detect_onset(t, h, w, s)
    assert on.detected
    # White noise of std sigma through the trend removal leaves an RMS close to sigma: the threshold
    # is crossed where the sinusoid's RMS amp / sqrt(2) brings the total to factor x floor.
    assert on.noise_floor == pytest.approx(sigma, rel=0.1)
    a_cross = math.sqrt(2.0 * (s.factor**2 - 1.0)) * on.noise_floor
    t_cross = t_grow + math.log(a_cross / a0) / growth
    assert on.time == pytest.approx(t_cross, abs=0.4)  # the centred window leads a little
    assert on.height == pytest.approx(1.5 * math.exp(-0.1 * t_cross), rel=0.05)
    assert on.frequency_hz == pytest.approx(f0, rel=0.03)
    assert on.zero_crossing_hz == pytest.approx(f0, rel=0.1)


def test_no_onset_in_noise_and_slow_deck_motion() -> None:
    """Stable loop: noise growing as 1 / sqrt(h) (the loop's bandwidth k / h, T11) and a large
    0.2 Hz deck-induced component; nothing to detect. A real onset on the same signal is found."""
    rng = np.random.default_rng(5)
    t, h = descent(25.0)
    base = 0.1 + 0.01 * rng.standard_normal(len(t)) * np.sqrt(1.5 / h) + 0.05 * np.sin(2 * np.pi * 0.2 * t)
    on = detect_onset(t, h, base)
    assert not on.detected and on.time is None and on.height is None
    assert on.peak_envelope < on.threshold
    grown = base + np.where(t > 15.0, 0.002 * np.exp(2.0 * (t - 15.0)), 0.0).clip(max=0.5) * np.sin(
        2 * np.pi * 3.0 * t)
    assert detect_onset(t, h, grown).detected


def test_without_height_scaling_the_rising_noise_floor_is_taken_for_an_onset() -> None:
    """Why the residual is scaled by sqrt(h): a strongly rising noise floor alone crosses x8."""
    rng = np.random.default_rng(7)
    t, h = descent(30.0)
    w = 0.1 + 0.01 * rng.standard_normal(len(t)) * (1.5 / h)  # grows x20 over the run
    assert detect_onset(t, h, w, DetectorSettings(height_exponent=0.0)).detected
    assert not detect_onset(t, h, w, DetectorSettings(height_exponent=1.0)).detected


def delayed_landing(k: float, tau: float, omega: float = 0.1, h0: float = 1.5, duration: float = 25.0,
                    noise: float = 0.02, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq 29 with the flow seen tau late: h'' = k (w_m(t - tau) - omega*), w_m = -h'/h + noise held at
    30 Hz (Euler, 1 ms). Returns t, h, true w_z at 120 Hz."""
    dt = 1e-3
    n = int(duration / dt)
    lag = round(tau / dt)
    rng = np.random.default_rng(seed)
    h, v = h0, -omega * h0
    past: deque[float] = deque([omega] * (lag + 1), maxlen=lag + 1)
    held = 0.0
    ts, hs, ws = [], [], []
    for i in range(n):
        if i % 33 == 0:
            held = noise * rng.standard_normal()
        past.append(-v / h + held)
        a = k * (past[0] - omega)  # eq 25 in eq 28 with Delta_z = 0, a static deck
        v += a * dt
        h += v * dt
        if h <= 0.02:
            break
        if i % round(1.0 / (FS * dt)) == 0:
            ts.append(i * dt)
            hs.append(h)
            ws.append(-v / h)
    return np.array(ts), np.array(hs), np.array(ws)


@pytest.mark.parametrize("tau", [0.1, 0.15])
def test_delayed_landing_oscillates_near_the_delay_margin(tau: float) -> None:
    k = 6.0
    t, h, w = delayed_landing(k, tau)
    on = detect_onset(t, h, w)
    h_star = 2.0 * k * tau / math.pi  # T5
    assert on.detected
    assert 0.6 * h_star < on.height < 1.05 * h_star
    assert on.frequency_hz == pytest.approx(1.0 / (4.0 * tau), rel=0.15)  # T6


def test_delayed_landing_with_a_short_delay_shows_no_onset_above_its_margin() -> None:
    k, tau = 6.0, 0.01
    t, h, w = delayed_landing(k, tau, duration=22.0)
    on = detect_onset(t, h, w)
    assert h.min() < 0.2  # flown well below the 0.1 s case's onset ...
    assert not on.detected or on.height < 2.0 * k * tau / math.pi * 1.05  # ... without oscillating


# -- theory --------------------------------------------------------------------------------------------------


def test_prediction_terms() -> None:
    assert total_delay(0.1, 15.0) == pytest.approx(0.1 + 1 / 30)
    assert total_delay(0.1, 15.0, 30.0) == pytest.approx(0.1 + 1 / 30 + 1 / 60)
    assert predicted_onset_height(6.0, 0.1, 15.0) == pytest.approx(2 * 6.0 * (0.1 + 1 / 30) / math.pi)
    assert predicted_oscillation_hz(0.1, 15.0) == pytest.approx(1.0 / (4 * (0.1 + 1 / 30)))
    assert predicted_onset_height(12.0, 0.1, 15.0) == pytest.approx(2 * predicted_onset_height(6.0, 0.1, 15.0))
    with pytest.raises(ValueError):
        predicted_onset_height(6.0, -0.1, 15.0)


def simulate_discrete(g: float, age_s: float, rate_hz: float, steps: int = 3000) -> float:
    """|v| growth of the sampled loop T8 over `steps` periods (from an impulse)."""
    period = 1.0 / rate_hz
    n = math.floor(age_s / period + 1e-9)
    f = age_s / period - n
    v = [0.0] * (n + 2) + [1.0]
    for _ in range(steps):
        v.append(v[-1] - g * ((1 - f) * v[-1 - n] + f * v[-2 - n]))
    return max(abs(x) for x in v[-50:])


@pytest.mark.parametrize("age", [0.0, 1 / 30, 1 / 15, 0.1, 0.15, 1 / 6])
def test_exact_sampled_limit_separates_decay_from_growth(age: float) -> None:
    g, f = critical_loop_gain(age, 15.0)
    assert simulate_discrete(0.97 * g, age, 15.0) < 1e-3
    assert simulate_discrete(1.03 * g, age, 15.0) > 1e3
    assert 0.0 < f <= 7.5 + 1e-9


def test_exact_and_continuous_limits() -> None:
    assert critical_loop_gain(0.0, 15.0) == pytest.approx((2.0, 7.5))  # n = 0: pole at -1, Nyquist
    assert discrete_onset_height(6.0, 0.0, 15.0) == pytest.approx(6.0 / 15.0 / 2.0)
    # The T/2 approximation is within 5% once the delay is a period or more (T9 vs T5).
    for n in (1, 2, 3, 6):
        exact = discrete_onset_height(6.0, n / 15.0, 15.0)
        assert predicted_onset_height(6.0, n / 15.0, 15.0) == pytest.approx(exact, rel=0.05)


def test_low_height_decay_rate_matches_eq_29() -> None:
    """Without delay eq 29 descends at beta = alpha (1 + alpha h / k + ...) (T3), not alpha."""
    k, alpha = 10.0, 0.5
    dt, h, v = 1e-4, 3.0, -0.5 * 3.0
    rates = {}
    for _ in range(int(12.0 / dt)):
        v += -k * (v / h + alpha) * dt  # eq 29
        h += v * dt
        for mark in (1.0, 0.5, 0.2):
            if mark not in rates and h <= mark:
                rates[mark] = -v / h
    assert len(rates) == 3
    for mark, rate in rates.items():
        e0 = abs(alpha - rate)
        e1 = abs(low_height_decay_rate(alpha, k, mark) - rate)
        e2 = abs(low_height_decay_rate(alpha, k, mark, order=2) - rate)
        assert e2 < e1 < e0
        assert e1 < 0.01 * rate
    assert rates[1.0] > 1.04 * alpha  # the correction is not negligible at alpha h / k = 0.05


# -- controller: online detector and the final-approach trigger ------------------------------------------


def closed_loop(cfg: ControllerConfig, latency: float, h0: float = 1.0, duration: float = 25.0) -> list:
    """Controller at 15 Hz on a translational vertical plant, flow delivered `latency` s late."""
    c = Controller(cfg)
    period = 1.0 / cfg.rate_hz
    h, v = h0, 0.0  # v = h'
    queue: deque[tuple[float, float]] = deque()
    rng = np.random.default_rng(2)
    out = []
    for n in range(int(duration / period)):
        t = n * period
        queue.append((t, -v / h + 0.02 * rng.standard_normal()))
        while queue and queue[0][0] <= t - latency + 1e-9:
            stamp, wz = queue.popleft()
            c.on_flow(t, (0.0, 0.0, wz), stamp=stamp)
        o = c.step(t)
        out.append((t, h, o))
        a = (o.u[2] - cfg.mass * cfg.gravity) / cfg.mass  # h'' = (u_z - m g) / m on a static deck
        sub = 20
        for _ in range(sub):
            v += a * period / sub
            h += v * period / sub
        if h <= 0.02:
            break
    return out


def test_online_detector_reports_in_status_and_triggers_the_final_approach() -> None:
    base = {"k": 6.0, "omega_star": 0.1, "oscillation_enabled": True, "h0": 1.0, "xi0": (0.0, 0.0, -1.0),
            "autostart": True, "land_at": 0.5, "deck_accel_bound": 0.0, "disturbance_bound": 0.5}
    plain = closed_loop(bench_config(**base), latency=0.1)  # type: ignore[arg-type]
    detected = [(t, h, o) for t, h, o in plain if o.status.oscillation_detected]
    assert detected, "the 100 ms loop oscillates below h* = 0.51 m"
    t_det, h_det, o_det = detected[0]
    assert h_det < predicted_onset_height(6.0, 0.1, 15.0) and o_det.status.oscillation_metric >= 1.0
    assert "self-induced oscillation" in o_det.status.alarm
    assert not any("final approach" in o.status.alarm for _, _, o in plain)
    trig = closed_loop(bench_config(**base, oscillation_trigger_final=True), latency=0.1)  # type: ignore[arg-type]
    final = [(t, o) for t, _, o in trig if "final approach" in o.status.alarm]
    # Same loop up to the first detection; the final approach starts at the next step.
    assert final and final[0][0] == pytest.approx(t_det + 1.0 / 15.0)
    # Final approach thrust: the deficit m g f less the speed term m k_f w_z h_est (h_est = gamma h0, eq 35).
    m, f, k_f = 0.85, 0.06, 4.0
    assert all(o.u[2] == pytest.approx(m * (9.81 * (1 - f) + k_f * o.status.w_measured[2] * o.status.gamma * 1.0))
               for _, o in final)
    assert any(o.u[2] > m * 9.81 for _, o in final)  # it brakes a fast phase of the oscillation
    # It went down to the deck (the loop stops at h <= 0.02) instead of oscillating for 25 s.
    assert len(trig) < len(plain) and trig[-1][1] < 0.1 and min(h for _, h, _ in plain) > 0.2


def test_final_approach_speed_loop_settles_where_the_open_loop_keeps_accelerating() -> None:
    """Below final_height = 0.5 m with 100 ms of flow latency (the loop oscillates there): the speed
    loop on w_z h_est brakes the fast phases and settles at g f / k_f; gain 0 (open loop) keeps
    the entry speed and adds g f of acceleration all the way down."""
    base = {"k": 6.0, "omega_star": 0.3, "h0": 1.0, "xi0": (0.0, 0.0, -1.0), "autostart": True, "land_at": 0.5,
            "deck_accel_bound": 0.0, "disturbance_bound": 0.5, "final_height": 0.5}

    def touchdown_speed(gain: float) -> tuple[float, float]:
        run = closed_loop(bench_config(**base, final_speed_gain=gain), latency=0.1)  # type: ignore[arg-type]
        entry = next(i for i, (_, _, o) in enumerate(run) if "final approach" in o.status.alarm)
        hs = [h for _, h, _ in run[entry:]]
        assert all(b < a for a, b in itertools.pairwise(hs))  # never climbs back
        return (hs[-2] - hs[-1]) * 15.0, (hs[0] - hs[1]) * 15.0

    closed, closed_entry = touchdown_speed(4.0)
    open_, open_entry = touchdown_speed(0.0)
    settled = 9.81 * 0.06 / 4.0
    assert closed == pytest.approx(settled, rel=0.2) and closed < closed_entry
    assert open_ > 1.5 * closed and open_ > 2.0 * open_entry


def test_trigger_final_config_key_reaches_the_controller() -> None:
    on = load(None, ["controller.oscillation.enabled=true", "controller.oscillation.trigger_final=true"])
    off = load(None, ["controller.oscillation.enabled=true"])
    assert controller_config(on).oscillation_trigger_final and controller_config(on).oscillation_enabled
    assert not controller_config(off).oscillation_trigger_final


# -- fig3 helpers --------------------------------------------------------------------------------------------


def test_rebounds_count_climbs_of_h() -> None:
    t, h = descent(20.0)
    assert rebounds(t, h) == (0, 0.0)
    bumps = h + sum(0.1 * np.exp(-((t - c) ** 2) / 0.1) for c in (5.0, 10.0, 15.0))
    n, climb = rebounds(t, bumps)
    assert n == 3 and 0.02 < climb < 0.1


def test_y_bias_disturbance_leaves_the_offset_eq_18() -> None:
    # k_I int w_y = Delta_y with int w_y = dy / h: dy = h Delta_y / k_I.
    d = y_disturbance(1.5, 1.0, 2.0)
    assert d == pytest.approx(-0.75) and 2.0 * d / 1.5 == pytest.approx(-1.0)
