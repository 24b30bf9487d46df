"""Wall time of the issue-18 latency sweep: `rig experiment latency-sweep --latency 0,33,66,100,150
--runs 3 --jobs 2` (15 lockstep runs, oracle flow, in-process, two workers), with the machine's
sum(range(3e7)) time before and after it.

    .venv/bin/python bench/sweep_time.py [--root DIR]   (DIR: another checkout, to time its code side by side)
Goal (issue 18): at most 0.4 of the time it took before (37.4 s at 0660d85, sum(range(3e7)) 0.48-0.55 s).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--latency", "0,33,66,100,150", "--runs", "3", "--jobs", "2"]
BEFORE_S = 37.4  # 0660d85, measured once before the issue-18 work on this kind of machine


def yardstick() -> float:
    t0 = time.perf_counter()
    sum(range(3 * 10**7))
    return time.perf_counter() - t0


def run(root: Path = ROOT) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        before = yardstick()
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "rig.cli", "experiment", "latency-sweep", "--out", tmp, *ARGS],
                              capture_output=True, text=True, cwd=root, timeout=1800)
        wall = time.monotonic() - t0
        if proc.returncode != 0:
            raise RuntimeError(proc.stdout[-2000:] + proc.stderr[-2000:])
        rows = json.loads((Path(tmp) / "sweep.json").read_text())["rows"]
        loops = [json.loads((Path(tmp) / r["dir"] / "summary.json").read_text())["run"]["wall_s"] for r in rows]
    return {"wall_s": wall, "runs": len(rows), "loops_wall_s": sum(loops), "before_s": BEFORE_S,
            "ratio_to_before": wall / BEFORE_S, "sum_range_3e7_s": [before, yardstick()]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=ROOT)
    print(json.dumps(run(ap.parse_args().root), indent=2))


if __name__ == "__main__":
    main()
