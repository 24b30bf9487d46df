"""Delay-margin landing (services/controller/delay_margin.py): the measured loop delay, the final
approach above 2 k τ / π, the lateral gain below 2 k_P τ_lat / (π m); config auto = real time only."""

from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np
import pytest

from rig.config import load
from services.controller.controller import Controller, ControllerConfig
from services.controller.delay_margin import DelayMargin, quantile
from services.controller.node import controller_config
from tests.controller_bench import bench_config

P = 1.0 / 15.0
M, G = 0.85, 9.81


def test_quantile_interpolates_order_statistics() -> None:
    assert quantile([3.0, 1.0, 2.0], 0.5) == 2.0
    assert quantile([0.0, 10.0], 0.9) == pytest.approx(9.0)
    assert quantile([4.0], 0.9) == 4.0
    with pytest.raises(ValueError):
        quantile([], 0.5)


def test_tau_is_the_age_quantile_plus_half_period_plus_half_frame_interval() -> None:
    dm = DelayMargin(period=P, window=3.0, safety=1.0, attitude_lag=0.07)
    assert not dm.ready and math.isnan(dm.tau) and dm.final_height(6.0) == 0.0
    # 15 Hz steps using 30 Hz flow stamped 50 ms before each step: every other frame is used, so the
    # stamps the controller sees are 1/15 s apart (the frame interval it can observe).
    for n in range(60):
        t = n * P
        dm.observe(t, t - 0.05)
    tau = 0.05 + P / 2 + P / 2
    assert dm.tau == pytest.approx(tau)
    assert dm.final_height(6.0) == pytest.approx(2 * 6.0 * tau / math.pi)  # T5
    assert dm.lateral_height(3.0, M) == pytest.approx(2 * 3.0 * (tau + 0.07) / (math.pi * M))  # T12
    h_lat = dm.lateral_height(3.0, M)
    assert dm.lateral_scale(2 * h_lat, 3.0, M) == 1.0 and dm.lateral_scale(h_lat / 4, 3.0, M) == pytest.approx(0.25)


def test_age_quantile_ignores_one_late_frame_and_follows_a_busy_window() -> None:
    dm = DelayMargin(period=P, window=3.0, safety=1.0)
    for n in range(45):  # 3 s of 40 ms ages, one of 300 ms
        t = n * P
        dm.observe(t, t - (0.3 if n == 20 else 0.04))
    assert dm.flow_age == pytest.approx(0.04)
    for n in range(45, 90):  # 3 s of a loaded machine: 120 ms
        t = n * P
        dm.observe(t, t - 0.12)
    assert dm.flow_age == pytest.approx(0.12)  # the old window has slid out


def closed_loop(cfg: ControllerConfig, latency: float, h0: float, duration: float = 40.0) -> list:
    """Controller at 15 Hz on the translational vertical plant h'' = (u_z - m g) / m (static deck),
    flow w_z = -h'/h (eq 23) sampled at each step and delivered `latency` s late, with 0.02 noise."""
    c = Controller(cfg)
    h, v = h0, 0.0
    queue: deque[tuple[float, float]] = deque()
    rng = np.random.default_rng(2)
    out = []
    for n in range(int(duration / P)):
        t = n * P
        queue.append((t, -v / h + 0.02 * rng.standard_normal()))
        while queue and queue[0][0] <= t - latency + 1e-9:
            stamp, wz = queue.popleft()
            c.on_flow(t, (0.0, 0.0, wz), stamp=stamp)
        o = c.step(t)
        out.append((t, h, v, o))
        a = (o.u[2] - cfg.mass * cfg.gravity) / cfg.mass
        for _ in range(20):
            v += a * P / 20
            h += v * P / 20
        if h <= 0.02:
            break
    return out


BASE = {"k": 6.0, "omega_star": 0.3, "h0": 2.0, "xi0": (0.0, 0.0, -2.0), "autostart": True, "land_at": 0.5,
        "deck_accel_bound": 0.0, "disturbance_bound": 0.5, "final_height": 0.25, "oscillation_enabled": True}


def test_final_approach_begins_above_the_measured_delay_margin_height() -> None:
    """100 ms of flow latency: age at use 2/15 s on the 15 Hz grid, τ = 2/15 + 1/30 + 1/30 = 0.2 s and
    h* = 2 k τ / π = 0.76 m. The paper's law with a 0.25 m final height oscillates below h* (the
    detector fires) before it gets there; with the delay margin the final approach starts above
    1.5 h* and the descent is monotonic down to the deck, at the speed loop's g f / k_f."""
    plain = closed_loop(bench_config(**BASE), latency=0.1, h0=2.0)  # type: ignore[arg-type]
    assert any(o.status.oscillation_detected for *_, o in plain)
    margin = closed_loop(bench_config(**BASE, delay_margin=True), latency=0.1, h0=2.0)  # type: ignore[arg-type]
    tau = 2.0 / 15.0 + P / 2 + P / 2
    h_star = 2 * 6.0 * tau / math.pi
    entry = next(i for i, (*_, o) in enumerate(margin) if "landing.final_approach" in {e.code for e in o.events})
    ev = next(e for e in margin[entry][3].events if e.code == "landing.final_approach")
    assert float(ev.data["tau"]) == pytest.approx(tau, abs=1e-6)
    assert float(ev.data["margin_height"]) == pytest.approx(1.5 * h_star, abs=1e-4)
    h_entry = margin[entry][1]
    assert 1.5 * h_star * 0.9 < h_entry < 1.5 * h_star * 1.1  # h_est of eq 35 within 10 % of h here
    assert not any(o.status.oscillation_detected for *_, o in margin)
    hs = [h for _, h, _, _ in margin[entry:]]
    assert all(b < a for a, b in itertools.pairwise(hs))  # never climbs back
    assert len(margin) < 40.0 / P and hs[-1] < 0.05  # reached the deck (h <= 0.02 after the last step)
    assert -margin[-1][2] == pytest.approx(G * 0.06 / 4.0, rel=0.15)  # settles at g f / k_f = 0.147 m/s


def lateral_landing(cfg: ControllerConfig, latency: float, h0: float = 0.6, lag: float = 0.07) -> list:
    """A landing from h0 on the translational eq 5 (static deck), the lateral thrust through a
    first-order lag `lag` (the attitude loop), flow w = (v - 0) / h (eq 7) delivered `latency` s late;
    a 0.15 N lateral gust from 1 s to 1.3 s (+5 cm/s). Returns [(h, v_x)] per step down to 5 cm."""
    c = Controller(cfg)
    h, vx, vz, ux_act = h0, 0.0, 0.0, 0.0
    queue: deque[tuple[float, tuple[float, float, float]]] = deque()
    out = []
    for n in range(int(30.0 / P)):
        t = n * P
        gust = 0.15 if 1.0 <= t < 1.3 else 0.0
        queue.append((t, (vx / h, 0.0, vz / h)))
        while queue and queue[0][0] <= t - latency + 1e-9:
            stamp, w = queue.popleft()
            c.on_flow(t, w, stamp=stamp)
        o = c.step(t)
        out.append((h, vx))
        for _ in range(20):
            ux_act += (o.u[0] - ux_act) * (P / 20) / lag
            vx += (gust - ux_act) / cfg.mass * P / 20  # eq 5, NED: the force -u_x
            vz += (cfg.mass * cfg.gravity - o.u[2]) / cfg.mass * P / 20  # vz = -h'
            h -= vz * P / 20
        if h <= 0.05:
            break
    return out


def test_lateral_gain_is_scaled_below_the_lateral_margin_height() -> None:
    """100 ms of latency and a 70 ms attitude lag: eq 8's lateral loop gain k_P/(m h) passes
    π/(2 τ_lat) below 2 k_P τ_lat/(π m) = 0.51 m, and a gust at 0.6 m grows into a lateral
    oscillation on the way down. With the k_P term scaled below 1.5 times that height it decays."""
    base = {**BASE, "h0": 0.6, "xi0": (0.0, 0.0, -0.6), "land_at": 0.0, "oscillation_enabled": False}
    plain = lateral_landing(bench_config(**base), latency=0.1)  # type: ignore[arg-type]
    scaled = lateral_landing(bench_config(**base, delay_margin=True), latency=0.1)  # type: ignore[arg-type]
    gust_peak = max(abs(v) for h, v in scaled)
    assert 0.03 < gust_peak < 0.08
    assert max(abs(v) for h, v in plain if h < 0.3) > 5 * gust_peak  # grew
    assert max(abs(v) for h, v in scaled if h < 0.2) < 0.25 * gust_peak  # decayed
    assert scaled[-1][0] < 0.1 and plain[-1][0] < 0.1  # both reached the deck


@pytest.mark.parametrize(("clock", "mode", "on"), [("realtime", "auto", True), ("lockstep", "auto", False),
                                                   ("lockstep", "on", True), ("realtime", "off", False)])
def test_delay_margin_auto_is_on_in_real_time_only(clock: str, mode: str, on: bool) -> None:
    cfg = load(None, [f'run.clock="{clock}"', f'controller.landing.delay_margin="{mode}"'])
    assert controller_config(cfg).delay_margin is on


def test_bad_delay_margin_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="delay_margin_safety"):
        ControllerConfig(delay_margin_safety=0.5)
    with pytest.raises(ValueError, match="attitude_lag"):
        ControllerConfig(attitude_lag=-0.1)
    with pytest.raises(ValueError, match="delay_margin"):
        load(None, ['controller.landing.delay_margin="sometimes"'])


def test_final_speed_gain_is_kept_within_its_own_delay_margin() -> None:
    """k_f = 4 1/s keeps phase margin π/2 - k_f τ only while τ < 0.39 s; with safety 1.5 the gain is
    capped at π / (3 τ) and the deficit f scaled alike, so g f / k_f (the settled speed) is unchanged."""
    dm = DelayMargin(period=P, window=3.0, safety=1.5)
    for n in range(30):
        dm.observe(n * P, n * P - 0.05)  # τ = 0.05 + 1/30 + 1/30 = 0.117 s: k_max = 9.0, no change
    assert dm.final_gains(0.06, 4.0) == (0.06, 4.0)
    for n in range(30, 90):
        dm.observe(n * P, n * P - 0.3)  # a loaded machine: τ = 0.367 s, k_max = 2.86 1/s
    tau = 0.3 + P
    f, k_f = dm.final_gains(0.06, 4.0)
    assert k_f == pytest.approx(math.pi / (3.0 * tau))
    assert G * f / k_f == pytest.approx(G * 0.06 / 4.0)
    assert dm.final_gains(0.06, 0.0) == (0.06, 0.0)  # open loop stays open loop
