"""The vision loop against its OpenCV floor (issue 18), measured alternately in one run.

The floor is what one frame of the loop cannot do without, written with OpenCV and numpy alone: render
a 320x240 view of the default deck texture (one warpPerspective of the pyramid level for the height,
a Gaussian blur of sigma 1, Gaussian noise of std 1, the sum cast to uint8), track 210 grid points
into it from the previous frame with pyramidal Lucas-Kanade (17 px window, 4 levels, at most 30
iterations or 0.01 px, both pyramids built by calcOpticalFlowPyrLK) and fit the flow by least
squares. The frames follow a descent from 2 m towards 0.4 m with a lateral drift and a slow yaw, so that the
tracks move as in a landing. floor RTF = (1 / camera rate) / (time per frame).

The loop is `rig up --in-process --set flow.mode=vision` (the default landing, bench/lockstep_rtf.py),
its RTF the summary's. Goal: loop RTF / floor RTF >= 0.6 (a loop at most 1.7x the floor). The same
loop without its sinks (`--without recorder,ground-station`) is measured alongside: what the sinks cost.

    .venv/bin/python bench/vision_floor.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

WIDTH, HEIGHT, FOV_DEG, RATE_HZ, N_POINTS = 320, 240, 30.0, 30.0, 210
SINKS = "recorder,ground-station"  # off the loop's critical path in lockstep, but in its process


def floor(n_frames: int = 300) -> dict[str, Any]:
    """Time per frame of render + LK + fit, OpenCV alone (one thread)."""
    from services.camera_renderer.texture import default_texture
    from services.flow_estimator.camera import CameraModel
    from services.flow_estimator.grid import aperture_grid

    cv2.setNumThreads(1)
    tex = default_texture(1)
    cam = CameraModel.from_fov(WIDTH, HEIGHT, FOV_DEG)
    fx, k = cam.fx, cam.K
    pts = aperture_grid(cam, N_POINTS, FOV_DEG, 10.0).reshape(-1, 1, 2)  # (the points are input, not work)
    noise = np.empty((HEIGHT, WIDTH), np.float32)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)

    def frame(i: int) -> np.ndarray:
        t = i / RATE_HZ
        h = 0.4 + 1.6 * math.exp(-0.3 * t)
        x, y, yaw = 0.3 * t, 0.1 * t, 0.2 * t
        lvl = min(max(int(math.log2(h / fx / tex.metres_per_pixel)), 0), len(tex.levels) - 1)
        a = tex.texel_m(lvl)
        c, s = math.cos(yaw), math.sin(yaw)
        r_cw = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # looking straight down
        px, py = tex.period_m
        d = np.array([-(x % px), -(y % py), h])
        m = np.column_stack([[a, 0.0, 0.0], [0.0, a, 0.0], d])
        unpad = np.array([[1.0, 0.0, -tex.pad], [0.0, 1.0, -tex.pad], [0.0, 0.0, 1.0]])
        img = cv2.warpPerspective(tex.padded[lvl], k @ r_cw @ m @ unpad, (WIDTH, HEIGHT),
                                  flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
        cv2.randn(noise, 0.0, 1.0)  # type: ignore[call-overload]  # (floats are what it takes)
        return cv2.add(img, noise, dtype=cv2.CV_8U)

    prev = frame(0)
    design = np.column_stack([np.ones(len(pts)), pts.reshape(-1, 2) - pts.reshape(-1, 2).mean(axis=0)])
    t0 = time.perf_counter()
    c0 = time.process_time()
    n_ok = 0
    for i in range(1, n_frames + 1):
        img = frame(i)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, pts, None, winSize=(17, 17), maxLevel=3, criteria=criteria)
        ok = st.reshape(-1).astype(bool)
        flow = (p1 - pts).reshape(-1, 2)[ok]
        np.linalg.lstsq(design[ok], flow, rcond=None)  # translation + divergence/rotation terms
        n_ok += int(ok.sum())
        prev = img
    wall = (time.perf_counter() - t0) / n_frames
    cpu = (time.process_time() - c0) / n_frames
    return {"frame_ms": wall * 1e3, "frame_cpu_ms": cpu * 1e3, "floor_rtf": 1.0 / (RATE_HZ * wall),
            "tracked_fraction": n_ok / (n_frames * len(pts))}


def run(repeat: int = 3) -> dict[str, Any]:
    """Floor and in-process vision loop alternately, ``repeat`` times each."""
    import lockstep_rtf

    floors: list[dict[str, Any]] = []
    loops: list[dict[str, Any]] = []
    bare: list[dict[str, Any]] = []  # the loop without its sinks, to show what they cost
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeat):
            order = ("floor", "loop", "bare") if i % 2 == 0 else ("bare", "loop", "floor")
            for what in order:
                if what == "floor":
                    floors.append(floor())
                elif what == "loop":
                    loops.append(lockstep_rtf.one("vision", True, Path(tmp) / f"loop-{i}"))
                else:
                    bare.append(lockstep_rtf.one("vision", True, Path(tmp) / f"bare-{i}",
                                                 extra=["--without", SINKS]))
    ratios = [lp["rtf"] / fl["floor_rtf"] for fl, lp in zip(floors, loops, strict=True)]
    return {"floor_frame_ms": [round(f["frame_ms"], 3) for f in floors],
            "floor_rtf": [round(f["floor_rtf"], 2) for f in floors],
            "loop_rtf": [round(lp["rtf"], 2) for lp in loops],
            "loop_wall_s": [round(lp["wall_s"], 2) for lp in loops],
            "loop_without_sinks_rtf": [round(lp["rtf"], 2) for lp in bare],
            "ratio_without_sinks": statistics.median(lp["rtf"] / fl["floor_rtf"]
                                                     for fl, lp in zip(floors, bare, strict=True)),
            "ratios": [round(r, 3) for r in ratios], "ratio": statistics.median(ratios),
            "floor_rtf_median": statistics.median(f["floor_rtf"] for f in floors),
            "loop_rtf_median": statistics.median(lp["rtf"] for lp in loops)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--floor-only", action="store_true", help="only the floor, no rig")
    args = ap.parse_args()
    print(json.dumps(floor() if args.floor_only else run(args.repeat), indent=2))


if __name__ == "__main__":
    main()
