"""wind-gust in the rig: `rig up` with services.wind-gust.enabled=true. Lockstep: deterministic, and the
hover shifts as Theorem 3.1 predicts (tests/test_wind_gust.py derives the predictions); real time: the
gust reaches the plant."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rig.record.analysis import height_series, messages, relative_position
from tests.conftest import run_rig, topic_digests

GUST_TOPIC = "rig/disturbance/gust"
KI = 1.5  # controller.hover.ki default: k_I of eq 8, unscaled
HOVER = ["--set", "services.wind-gust.enabled=true", "--set", "scenario.land_at=-1", "--set", "deck.vertical=[]",
         "--set", "flow.mode=oracle", "--set", "flow.noise=0.0", "--set", "wind_gust.start=8.0",
         "--set", "wind_gust.rise_time=1.0"]


def _hover_run(out: Path, force: str, duration: float = 35.0) -> Path:
    proc = run_rig(out, *HOVER, "--set", f"wind_gust.force={force}", "--duration", str(duration))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out / "rig.mcap"


def _window_mean(t: np.ndarray, values: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return values[(t >= t0) & (t < t1)].mean(axis=0)


def test_lockstep_gust_is_deterministic_and_shifts_the_hover_laterally(tmp_path: Path) -> None:
    a = _hover_run(tmp_path / "a", "[0.5, 0.0, 0.0]")
    b = _hover_run(tmp_path / "b", "[0.5, 0.0, 0.0]")
    digests = topic_digests(a)
    assert GUST_TOPIC in digests and "rig/vehicle/odom" in digests
    assert digests == topic_digests(b)
    gusts = messages(a, GUST_TOPIC)
    assert gusts[-1].wrench.force.x == 0.5 and gusts[0].wrench.force.x == 0.0
    vehicle, deck = messages(a, "rig/vehicle/odom"), messages(a, "rig/deck/odom")
    rel = relative_position(vehicle, deck)
    h = height_series(vehicle, deck)
    d = float(_window_mean(h.t, h.values[:, 0], 3.0, 8.0))
    x0 = float(_window_mean(rel.t, rel.values[:, 0], 3.0, 8.0))
    x1 = float(_window_mean(rel.t, rel.values[:, 0], 30.0, 35.0))
    predicted = d * 0.5 / KI  # Theorem 3.1 part 2: kI int w_x = Delta_x at rest, int w_x = dx / d
    assert abs((x1 - x0) - predicted) < 5e-3 * predicted, (x1 - x0, predicted)


def test_lockstep_gust_shifts_the_hover_height_as_eq_11(tmp_path: Path) -> None:
    mcap = _hover_run(tmp_path, "[0.0, 0.0, 0.3]")
    h = height_series(messages(mcap, "rig/vehicle/odom"), messages(mcap, "rig/deck/odom"))
    d_before = float(_window_mean(h.t, h.values[:, 0], 3.0, 8.0))
    d_inf = float(_window_mean(h.t, h.values[:, 0], 30.0, 35.0))
    predicted = d_before * math.exp(-0.3 / KI)  # eq 11 from d_before: d_inf = d_before exp(-dF_z / kI)
    assert abs(d_inf - predicted) < 5e-3 * abs(d_before - predicted), (d_inf, predicted)


def test_realtime_gust_reaches_the_plant(tmp_path: Path) -> None:
    proc = run_rig(tmp_path, "--clock", "realtime", "--duration", "6", *HOVER, "--set", "wind_gust.start=0.0",
                   "--set", "wind_gust.rise_time=0.5", "--set", "wind_gust.force=[0.5, 0.0, 0.0]", timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    mcap = tmp_path / "rig.mcap"
    gusts = messages(mcap, GUST_TOPIC)
    assert len(gusts) > 100 and gusts[-1].wrench.force.x == 0.5  # 50 Hz for 6 s
    odom = messages(mcap, "rig/vehicle/odom")
    x = [o.pose.pose.position.x for o in odom]
    y = [o.pose.pose.position.y for o in odom]
    # Without the gust this hover does not move (no Delta, noiseless oracle flow). In real time the
    # services come up after the gust has risen, so the vehicle drifts before the hover starts too: only
    # the downwind motion is asserted, not Theorem 3.1's shift.
    assert x[-1] - x[0] > 0.3, (x[0], x[-1])
    assert max(abs(v) for v in y) < 1e-9
