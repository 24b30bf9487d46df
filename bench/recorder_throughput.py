"""Recorder throughput: how many 640x480 mono8 images per second McapRecorder writes (zstd chunks,
bounded in time), against the 30 Hz a camera would need.

    .venv/bin/python bench/recorder_throughput.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from protocol import codec
from protocol import messages as m
from rig.config import load
from rig.record.recorder import McapRecorder
from rig.runtime import wire


def run(seconds: float = 5.0, width: int = 640, height: int = 480) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    # Sensor-noise-like frames (poorly compressible), 100 distinct ones so chunks cannot dedupe them.
    frames = [codec.encode(m.Image(header=m.Header(frame_id="camera_optical"), height=height, width=width,
                                   encoding="mono8", step=width,
                                   data=(rng.normal(128, 20, (height, width)).clip(0, 255).astype(np.uint8)
                                         .tobytes())))
              for _ in range(100)]
    with tempfile.TemporaryDirectory() as tmp:
        rec = McapRecorder(Path(tmp) / "rig.mcap", load())
        n = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            att = wire.attach("camera-renderer", "rig/camera/image", n + 1, n * 33_333_333, wire.MANAGED)
            rec.write("rig/camera/image", frames[n % len(frames)], att, time.time_ns())
            n += 1
            rec.tick()
        rec.close()
        elapsed = time.perf_counter() - t0
        size = (Path(tmp) / "rig.mcap").stat().st_size
    fps = n / elapsed
    return {"width": width, "height": height, "frames": n, "frames_per_s": fps, "needed_fps": 30.0,
            "keeps_up": fps >= 30.0, "margin": fps / 30.0, "mb_per_s_in": fps * width * height / 1e6,
            "compression_ratio": n * width * height / size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    print(json.dumps(run(ap.parse_args().seconds), indent=2))


if __name__ == "__main__":
    main()
