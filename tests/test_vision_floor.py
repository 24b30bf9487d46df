"""The OpenCV floor of bench/vision_floor.py does the work it claims: its frames track (a floor that lost
its points would do less LK than the loop) and its real-time factor is the camera period over its frame time."""

from __future__ import annotations

import sys

from tests.conftest import ROOT

sys.path.insert(0, str(ROOT / "bench"))

import vision_floor


def test_the_floor_tracks_its_frames_and_reports_its_rate() -> None:
    res = vision_floor.floor(n_frames=20)
    assert res["tracked_fraction"] > 0.95, res
    assert res["frame_ms"] > 0.0
    assert abs(res["floor_rtf"] * vision_floor.RATE_HZ * res["frame_ms"] / 1e3 - 1.0) < 1e-9
