"""The default landing closed on rendered images (issue 4): decay rate, touchdown, images recorded."""

from __future__ import annotations

from pathlib import Path

from rig.record.analysis import messages
from tests.conftest import run_rig, summary


def test_default_landing_closes_the_loop_on_rendered_images(tmp_path: Path) -> None:
    out = tmp_path / "vision"
    proc = run_rig(out, "--in-process", "--duration", "30")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = summary(out)
    assert s["run"]["stop_reason"] == "touchdown"
    landing = s["landing"]
    assert abs(landing["decay_rate"] - landing["alpha_predicted"]) / landing["alpha_predicted"] < 0.05, landing
    assert 0.0 < s["touchdown"]["vertical_speed"] < 0.5 and s["touchdown"]["lateral_speed"] < 0.1
    flows = messages(out / "rig.mcap", "rig/flow")
    assert {f.source for f in flows} == {"vision"}
    # Nearly every frame pair gives a valid fit, with most of the ~210 points as inliers.
    ok = [f for f in flows if f.status == 0]
    assert len(ok) > 0.95 * len(flows)
    assert sorted(f.n_points for f in ok)[len(ok) // 2] > 150
    images = messages(out / "rig.mcap", "rig/camera/image")
    assert len(images) >= len(flows) and images[0].encoding == "mono8" and len(images[0].data) == 320 * 240
