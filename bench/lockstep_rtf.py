"""Lockstep real-time factor of the default landing: distributed (`rig up`) against in-process
(`rig up --in-process`), with oracle flow and with vision, measured alternately in one run; and the
command's overhead beyond its loop (the whole `rig up` wall time minus the loop's `wall_s`).

    .venv/bin/python bench/lockstep_rtf.py [--repeat 2]
Goals (issue 9): distributed >= 0.8 x in-process; >= 5x real time with vision, >= 20x with oracle.
Goals (issue 18): overhead <= 1.0 s in-process and <= 1.5 s distributed on the reference machine.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one(mode: str, in_process: bool, out: Path, trace: bool = False, extra: Sequence[str] = ()) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "rig.cli", "up", "--out", str(out), "--set", f"flow.mode={mode}",
           "--set", f'zenoh.endpoint="tcp/127.0.0.1:{_port()}"', "--duration", "30"]
    if in_process:
        cmd.append("--in-process")
    if trace:
        cmd.append("--trace-steps")
    cmd += extra
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)
    total = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stdout[-2000:] + proc.stderr[-2000:])
    run = json.loads((out / "summary.json").read_text())["run"]
    res = {"rtf": run["real_time_factor"], "steps": run["steps"], "sim_s": run["sim_end_s"], "wall_s": run["wall_s"],
           "total_s": total, "overhead_s": total - run["wall_s"]}
    if trace:
        res["profile"] = json.loads((out / "lockstep_profile.json").read_text())
    return res


def run(repeat: int = 2) -> dict[str, Any]:
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("oracle", "vision"):
            rtf: dict[str, list[float]] = {"distributed": [], "in_process": []}
            overhead: dict[str, list[float]] = {"distributed": [], "in_process": []}
            steps = 0
            for i in range(repeat):
                for label, inproc in (("distributed", False), ("in_process", True)) if i % 2 == 0 else \
                        (("in_process", True), ("distributed", False)):
                    r = one(mode, inproc, Path(tmp) / f"{mode}-{label}-{i}")
                    rtf[label].append(r["rtf"])
                    overhead[label].append(r["overhead_s"])
                    steps = r["steps"]
            d, p = statistics.median(rtf["distributed"]), statistics.median(rtf["in_process"])
            # Where the time goes: one more run of each with every step timed (lockstep_profile.py).
            profiles = {label: one(mode, inproc, Path(tmp) / f"{mode}-{label}-trace", trace=True)["profile"]
                        for label, inproc in (("distributed", False), ("in_process", True))}
            results[mode] = {"distributed_rtf": d, "in_process_rtf": p, "ratio": d / p,
                             "distributed_overhead_s": statistics.median(overhead["distributed"]),
                             "in_process_overhead_s": statistics.median(overhead["in_process"]),
                             "steps_per_run": steps, "runs": rtf, "profile": profiles}
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=2)
    print(json.dumps(run(ap.parse_args().repeat), indent=2))


if __name__ == "__main__":
    main()
