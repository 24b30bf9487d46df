"""moving-deck logic: z_G(t) of eq 22, windows with C2 tapers, lateral motion, bounds for eq 26."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.moving_deck.motion import DeckMotion, Term, VelocitySegment

TWO_PI = 2.0 * math.pi

# The Fig 3 schedule: lateral motion from 0 to 100 s, vertical from 100 s on.
FIG3 = {
    "z0": 0.0,
    "vertical": [{"amplitude": 0.1, "frequency_hz": 0.3, "phase": -math.pi / 2, "start": 100.0, "ramp": 2.0}],
    "lateral": [
        {"axis": "y", "amplitude": 0.5, "frequency_hz": 0.05, "start": 0.0, "stop": 100.0, "ramp": 5.0},
        {"axis": "x", "velocity": 0.2, "start": 10.0, "stop": 20.0, "ramp": 1.0},
    ],
}


def _mixed() -> DeckMotion:
    return DeckMotion(
        vertical=[
            Term(0.1, 0.3, 0.4),
            Term(0.05, 0.7, -1.0, start=5.0, stop=15.0, ramp=1.5),
            VelocitySegment(-0.1, start=2.0, stop=6.0, ramp=1.0),
        ],
        lateral_x=[Term(0.2, 0.1, 0.0, start=1.0, ramp=2.0), VelocitySegment(0.3, start=3.0, ramp=0.5)],
        lateral_y=[Term(0.3, 0.2, 1.0, stop=9.0, ramp=3.0)],
        z0=-0.5,
        x0=1.0,
        y0=2.0,
    )


def test_fig1_sine_is_cosine_with_phase() -> None:
    deck = DeckMotion(vertical=[Term(0.1, 0.3, -math.pi / 2)])  # z_G = a_G sin(2 pi f_G t), Section V
    for t in (0.0, 0.4, 1.7, 3.3):
        p, v, a = deck.state(t)
        assert p[2] == pytest.approx(0.1 * math.sin(TWO_PI * 0.3 * t), abs=1e-15)
        assert v[2] == pytest.approx(0.1 * TWO_PI * 0.3 * math.cos(TWO_PI * 0.3 * t), abs=1e-15)
        assert a[2] == pytest.approx(-0.1 * (TWO_PI * 0.3) ** 2 * math.sin(TWO_PI * 0.3 * t), abs=1e-15)
        assert p[:2] == (0.0, 0.0)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_derivatives_match_finite_differences(axis: int) -> None:
    deck = _mixed()
    eps = 1e-5
    # Inside ramps, plateaus, and outside windows; off the window edges, where z''' jumps.
    for t in np.linspace(-1.0, 20.0, 211) + 0.0137:
        _, v, a = deck.state(float(t))
        pm, vm, _ = deck.state(float(t) - eps)
        pp, vp, _ = deck.state(float(t) + eps)
        assert v[axis] == pytest.approx((pp[axis] - pm[axis]) / (2 * eps), abs=1e-8)
        assert a[axis] == pytest.approx((vp[axis] - vm[axis]) / (2 * eps), abs=1e-7)


def test_window_taper_is_c2() -> None:
    deck = _mixed()
    edges = [5.0, 6.5, 13.5, 15.0, 2.0, 3.0, 5.0, 6.0]  # vertical term and segment edges
    for edge in edges:
        for eps in (1e-4, 1e-6):
            lo, hi = deck.state(edge - eps), deck.state(edge + eps)
            for k in range(3):  # position, velocity and acceleration are all continuous
                assert abs(hi[k][2] - lo[k][2]) < 50.0 * eps
    # Outside a term's window it is exactly zero, inside the plateau exactly the cosine.
    term = Term(0.05, 0.7, -1.0, start=5.0, stop=15.0, ramp=1.5)
    assert term.evaluate(4.9) == (0.0, 0.0, 0.0)
    assert term.evaluate(15.0) == (0.0, 0.0, 0.0)
    assert term.evaluate(10.0)[0] == pytest.approx(0.05 * math.cos(TWO_PI * 0.7 * 10.0 - 1.0), abs=1e-15)


def test_velocity_segment_displacement() -> None:
    seg = VelocitySegment(0.2, start=10.0, stop=20.0, ramp=1.0)
    assert seg.evaluate(9.0) == (0.0, 0.0, 0.0)
    assert seg.evaluate(15.0)[1] == pytest.approx(0.2)
    assert seg.evaluate(25.0)[0] == pytest.approx(0.2 * (20.0 - 10.0 - 1.0))
    assert seg.evaluate(25.0)[1] == 0.0
    endless = VelocitySegment(-0.5, start=0.0, ramp=2.0)
    assert endless.evaluate(12.0)[0] == pytest.approx(-0.5 * (12.0 - 1.0))


def test_bounds_closed_form_without_windows() -> None:
    terms = [Term(0.1, 0.3, 0.0), Term(0.04, 1.1, 2.0), Term(-0.02, 0.05, 1.0)]
    b = DeckMotion(vertical=terms).bounds()
    assert b.max_acceleration == sum(abs(t.amplitude) * (TWO_PI * t.frequency_hz) ** 2 for t in terms)
    assert b.max_velocity == sum(abs(t.amplitude) * TWO_PI * t.frequency_hz for t in terms)
    assert b.max_displacement == pytest.approx(0.16)
    # One term: the bound is reached.
    one = DeckMotion(vertical=[Term(0.1, 0.3, -math.pi / 2)])
    _, _, acc = one.vertical_arrays(np.linspace(0.0, 10.0, 100_001))
    assert one.bounds().max_acceleration == pytest.approx(float(np.max(np.abs(acc))), rel=1e-8)


def test_bounds_with_windows_are_safe_and_tight() -> None:
    deck = _mixed()
    b = deck.bounds()
    t = np.linspace(-50.0, 80.0, 1_300_001)
    pos, vel, acc = deck.vertical_arrays(t)
    for bound, x in zip(b, (acc, vel, pos), strict=True):
        true_max = float(np.max(np.abs(x)))
        assert true_max <= bound <= 1.02 * true_max
    # The ramps make the windowed term's acceleration exceed its plateau value a w^2.
    taper = DeckMotion(vertical=[Term(0.1, 0.3, 0.0, start=0.0, ramp=2.0)]).bounds()
    assert taper.max_acceleration > 0.1 * (TWO_PI * 0.3) ** 2


def test_bounds_endless_vertical_segment() -> None:
    b = DeckMotion(vertical=[VelocitySegment(0.1, start=0.0, ramp=1.0)]).bounds()
    assert b.max_displacement == math.inf
    assert b.max_velocity == pytest.approx(0.1, rel=1e-3)


def test_fig3_schedule_from_config() -> None:
    deck = DeckMotion.from_config(FIG3)
    for t in (0.0, 30.0, 60.0, 99.0):
        assert deck.state(t).position[2] == 0.0  # no heave before 100 s
    assert deck.state(30.0).position[1] == pytest.approx(-0.5)  # 0.5 cos(2 pi 0.05 30)
    assert deck.state(25.0).position[0] == pytest.approx(0.2 * 9.0)
    for t in (100.0, 120.0, 150.0):
        s = deck.state(t)
        assert s.position[1] == 0.0 and s.velocity[1] == 0.0  # lateral motion over
    assert deck.state(120.0).position[2] == pytest.approx(0.1 * math.sin(TWO_PI * 0.3 * 120.0))
    b = deck.bounds()
    assert b.max_displacement == pytest.approx(0.1, rel=1e-3)
    assert b.max_acceleration >= 0.1 * (TWO_PI * 0.3) ** 2


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="unknown"):
        DeckMotion.from_config({"vertical": [{"amplitude": 0.1, "frequency": 0.3}]})
    with pytest.raises(ValueError, match="axis"):
        DeckMotion.from_config({"lateral": [{"amplitude": 0.1, "frequency_hz": 0.3}]})
    with pytest.raises(ValueError, match="shorter"):
        Term(0.1, 0.3, start=0.0, stop=3.0, ramp=2.0)
    with pytest.raises(ValueError, match="start"):
        VelocitySegment(0.1, stop=5.0, ramp=1.0)


def test_hard_switch_as_in_the_default_config() -> None:
    # The config default: the Fig 1 sine switched on at t = 0 without a ramp.
    cfg = {"amplitude": 0.1, "frequency_hz": 0.3, "phase": -math.pi / 2, "start": 0.0, "stop": math.inf}
    deck = DeckMotion.from_config({"vertical": [{**cfg, "ramp": 0.0}]})
    assert deck.state(-0.5).position[2] == 0.0
    assert deck.state(2.0).position[2] == pytest.approx(0.1 * math.sin(TWO_PI * 0.3 * 2.0))
    assert deck.bounds() == DeckMotion(vertical=[Term(0.1, 0.3, -math.pi / 2)]).bounds()
    # A hard stop where the term is large: both sides of the jump count, the impulse does not.
    stop = 1.0 / 0.3 * 2.0  # cos = 1 there
    boxed = DeckMotion(vertical=[Term(0.1, 0.3, 0.0, start=0.4, stop=stop, ramp=0.0)])
    assert boxed.state(stop).position[2] == 0.0
    assert boxed.state(stop - 1e-9).position[2] == pytest.approx(0.1)
    b = boxed.bounds()
    assert 0.1 <= b.max_displacement <= 0.1 * 1.001
    assert b.max_acceleration == pytest.approx(0.1 * (TWO_PI * 0.3) ** 2, rel=1e-3)
    seg = VelocitySegment(0.5, start=1.0, stop=3.0)
    assert seg.evaluate(2.0) == (0.5, 0.5, 0.0)
    assert seg.evaluate(4.0) == (1.0, 0.0, 0.0)
