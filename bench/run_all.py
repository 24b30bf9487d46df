"""The benchmark suite: `make bench`. Writes bench/results.json and docs/performance.md.

Every comparison is a ratio measured side by side in the same run (the machines are shared and
noisy): typed Zenoh round trip vs raw zenoh-python, our CDR codec vs mcap_ros2, distributed
lockstep vs in-process, injected latency vs its target, vision cost per frame, recorder throughput.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def machine() -> dict[str, Any]:
    import numpy as np
    import zenoh  # noqa: F401

    from rig.record.recorder import versions

    t0 = time.perf_counter()
    sum(range(3 * 10**7))  # the brief's yardstick of a machine's speed: absolute figures scale with it
    yardstick = time.perf_counter() - t0
    return {"sum_range_3e7_s": round(yardstick, 3), "python": platform.python_version(),
            "platform": platform.platform(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(), "numpy": np.__version__,
            "load_average": os.getloadavg(), "versions": versions(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def run(quick: bool) -> dict[str, Any]:
    import bench_codec
    import chain_latency
    import flood
    import links_realtime
    import lockstep_rtf
    import recorder_throughput
    import roundtrip
    import sweep_time
    import vision_floor

    from rig.experiments import flow_accuracy

    res: dict[str, Any] = {"machine": machine()}
    print("round trip ...", file=sys.stderr)
    res["roundtrip"] = roundtrip.run(500 if quick else 2000)
    print("codec ...", file=sys.stderr)
    res["codec"] = bench_codec.run()
    print("lockstep real-time factor ...", file=sys.stderr)
    res["lockstep"] = lockstep_rtf.run(1 if quick else 2)
    print("vision loop against its OpenCV floor ...", file=sys.stderr)
    res["vision_floor"] = vision_floor.run(1 if quick else 3)
    print("latency sweep ...", file=sys.stderr)
    try:  # side by side with the code before the issue-18 work, when this is a git checkout holding it
        res["sweep"] = sweep_time.compare(sweep_time.BEFORE_REV, 1 if quick else 2)
    except (subprocess.CalledProcessError, FileNotFoundError) as exc:
        print(f"  latency sweep: {sweep_time.BEFORE_REV} not at hand ({exc}); against its recorded time",
              file=sys.stderr)
        res["sweep"] = sweep_time.run()
    print("real-time link shaping ...", file=sys.stderr)
    res["links_realtime"] = links_realtime.run(10.0 if quick else 30.0)
    print("real-time chain latency ...", file=sys.stderr)
    res["chain_latency"] = chain_latency.run(10.0 if quick else 20.0, ROOT / "runs" / "bench-chain")
    print("vision cost ...", file=sys.stderr)
    fa = flow_accuracy.run(ROOT / "runs" / "bench_flow_accuracy", quick=True)
    res["vision"] = {"render": fa["timing"]["render"], "track_fit": fa["timing"]["track_fit"]}
    print("recorder ...", file=sys.stderr)
    res["recorder"] = recorder_throughput.run(3.0 if quick else 5.0)
    print("flood ...", file=sys.stderr)
    res["flood"] = flood.run(4.0 if quick else 8.0, 2)
    return res


def table(r: dict[str, Any]) -> str:
    rt, ls, lk, vi, rc = r["roundtrip"], r["lockstep"], r["links_realtime"], r["vision"], r["recorder"]
    ch = r["chain_latency"]
    vf = r["vision_floor"]
    imu = r["codec"]["types"].get("sensor_msgs/msg/Imu", {})
    img = next((v for k, v in r["codec"]["types"].items() if k.startswith("sensor_msgs/msg/Image")), {})
    rows = [
        ("typed round trip, small message (rig/flow)",
         f"{rt['small']['typed_us']:.0f} µs vs raw {rt['small']['raw_us']:.0f} µs", f"{rt['small']['ratio']:.2f}x",
         "<= 1.15x"),
        ("typed round trip, 320x240 image",
         f"{rt['image']['typed_us']:.0f} µs vs raw {rt['image']['raw_us']:.0f} µs", f"{rt['image']['ratio']:.2f}x",
         "<= 1.15x"),
        ("runtime's own work per hop, no transport (small / image)",
         f"hot {rt['small']['runtime_hop_hot_us']:.1f} / {rt['image']['runtime_hop_hot_us']:.1f} µs, cache-cold "
         f"{rt['small']['runtime_hop_cold_us']:.1f} / {rt['image']['runtime_hop_cold_us']:.1f} µs", "", ""),
        ("codec Imu encode+decode", f"{imu.get('ours_us', float('nan')):.1f} µs vs mcap_ros2 "
         f"{imu.get('mcap_ros2_us', float('nan')):.1f} µs", f"{imu.get('speedup', float('nan')):.1f}x faster",
         "<= 10 µs"),
        ("codec 320x240 Image encode+decode", f"{img.get('ours_us', float('nan')):.1f} µs", "", "<= 30 µs"),
        ("lockstep RTF, oracle flow", f"distributed {ls['oracle']['distributed_rtf']:.1f}x, in-process "
         f"{ls['oracle']['in_process_rtf']:.1f}x", f"{ls['oracle']['ratio']:.2f}", ">= 0.8, >= 20x"),
        ("lockstep RTF, vision", f"distributed {ls['vision']['distributed_rtf']:.1f}x, in-process "
         f"{ls['vision']['in_process_rtf']:.1f}x", f"{ls['vision']['ratio']:.2f}", ">= 0.8, >= 5x"),
        ("in-process vision loop against its OpenCV floor (render + LK + fit alone, bench/vision_floor.py)",
         f"loop {vf['loop_rtf_median']:.1f}x, floor {vf['floor_rtf_median']:.1f}x real time "
         f"({statistics.median(vf['floor_frame_ms']):.2f} ms a frame); without the sinks (recorder, ground station) "
         f"{statistics.median(vf['loop_without_sinks_rtf']):.1f}x, {vf['ratio_without_sinks']:.2f}",
         f"{vf['ratio']:.2f}",
         f">= 0.6; machine: sum(range(3e7)) {r['machine']['sum_range_3e7_s']:.2f} s"),
        ("`rig up` overhead beyond the loop, oracle (in-process / distributed)",
         f"{ls['oracle']['in_process_overhead_s']:.2f} / {ls['oracle']['distributed_overhead_s']:.2f} s",
         f"machine: sum(range(3e7)) {r['machine']['sum_range_3e7_s']:.2f} s", "<= 1.0 / 1.5 s"),
        ("`rig experiment latency-sweep --latency 0,33,66,100,150 --runs 3 --jobs 2` (oracle, 15 runs)",
         f"{r['sweep']['wall_s']:.1f} s (loops {r['sweep']['loops_wall_s']:.1f} s summed)",
         f"{r['sweep']['ratio_to_before']:.2f} of {r['sweep']['before_s']:.1f} s (0660d85, "
         + (f"timed side by side; CPU {r['sweep']['cpu_ratio_to_before']:.2f})" if r['sweep'].get('side_by_side')
            else "as recorded, sum 0.48-0.55 s)"),
         "<= 0.4"),
        ("real-time 50 ms injection on 15 Hz",
         f"median {lk['median_error_ms']:.3f} ms, p99 {lk['p99_error_ms']:.3f} ms",
         f"rate {lk['rate_error_pct']:+.3f} %", "<= 0.5 / 2 ms, 0.5 %"),
        ("real time: rig-added latency, exposure -> thrust at the plant (timers + 3 hops, no compute)",
         f"median {ch['rig_added_median_ms']:.2f} ms (p99s summed {ch['rig_added_p99_sum_ms']:.1f} ms)",
         f"flow age {ch['flow_age_median_ms']:.1f} ms", ""),
        ("vision track + fit (one core)", f"{vi['track_fit']['cpu_ms_mean']:.2f} ms",
         f"{vi['track_fit']['fps_cpu_mean']:.0f} frames/s", ">= 300 frames/s"),
        ("render 320x240", f"{vi['render']['cpu_ms_mean']:.2f} ms", f"{vi['render']['fps_cpu_mean']:.0f} frames/s", ""),
        ("recorder, 640x480 images", f"{rc['frames_per_s']:.0f} frames/s", f"{rc['margin']:.0f}x of 30 Hz", "keeps up"),
    ]
    if "flood" in r:
        fl = r["flood"]
        rate = max(p["flood_puts_per_s"] for p in fl["phases"])
        rows.append(("real time: flood on rig/flow (malformed + valid-looking foreign, bench/flood.py), genuine "
                     "publication -> callback", f"p99 {fl['quiet_p99_ms']:.2f} ms quiet, {fl['flood_p99_ms']:.2f} ms "
                     f"flooded ({rate:.0f} puts/s)", f"+{fl['added_p99_ms']:.2f} ms", "<= +5 ms"))
    out = ["| measurement | value | ratio | goal |", "|---|---|---|---|"]
    out += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    out += ["", "Lockstep, where the wall time goes (one more run of each, every step timed by `rig up "
            "--trace-steps`; sums over the run in ms, phases in sequence, see rig/runtime/lockstep_profile.py):", ""]
    from rig.runtime.lockstep_profile import PHASES

    out += ["| run | wall (ms) | " + " | ".join(PHASES) + " |", "|---|---|" + "---|" * len(PHASES)]
    for mode in ("oracle", "vision"):
        for label, prof in ls[mode].get("profile", {}).items():
            tot = prof["total_ms"]
            out.append(f"| {mode}, {label.replace('_', '-')} | {prof['wall_s'] * 1e3:.0f} | "
                       + " | ".join(f"{tot[k]:.0f}" if k in tot else "" for k in PHASES) + " |")
    out += ["", "Chain latency hops (real-time hover with vision, every service; publication -> callback, "
            "timer due -> fired; the producer's work, its trigger -> its put, is compute and not the rig's):", "",
            "| service | what | n | median (µs) | p99 (µs) | producer's work, median (µs) | rig (µs) |",
            "|---|---|---|---|---|---|---|"]
    out += [f"| {h['service']} | {h['what']} | {h['n']} | {h.get('median_us', float('nan')):.0f} | "
            f"{h.get('p99_us', float('nan')):.0f} | {h.get('producer_work_median_us', float('nan')):.0f} | "
            f"{h['rig_us']:.0f} |" for h in ch["hops"]]
    out += ["", "Codec, every message type (encode + decode of a typical message, median):", "",
            "| type | ours (µs) | mcap_ros2 (µs) | speed-up |", "|---|---|---|---|"]
    for name, c in sorted(r["codec"]["types"].items()):
        out.append(f"| {name} | {c.get('ours_us', float('nan')):.1f} | {c.get('mcap_ros2_us', float('nan')):.1f} | "
                   f"{c.get('speedup', float('nan')):.1f}x |")
    return "\n".join(out)


MARKER = "<!-- analysis: kept by bench/run_all.py -->"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer samples (a few minutes)")
    args = ap.parse_args()
    res = run(args.quick)
    (ROOT / "bench" / "results.json").write_text(json.dumps(res, indent=2, default=str))
    mach = res["machine"]
    doc = ["# Performance", "", "Measured by `make bench` (`.venv/bin/python bench/run_all.py"
           + (" --quick" if args.quick else "") + "`); raw numbers in `bench/results.json`.", "",
           f"Machine: {mach['cpus']} cores, {mach['processor']}, Python {mach['python']}, {mach['platform']}; "
           f"load average at start {mach['load_average'][0]:.1f}; {mach['date']}.", "",
           "Ratios are measured side by side in the same run; absolute times on a shared machine vary.", "",
           table(res), ""]
    path = ROOT / "docs" / "performance.md"
    # The analysis below the marker is written by hand and kept; everything above it is this run's.
    old = path.read_text() if path.exists() else ""
    tail = old[old.index(MARKER):] if MARKER in old else MARKER + "\n"
    path.write_text("\n".join(doc) + "\n" + tail)
    print("\n".join(doc))


if __name__ == "__main__":
    main()
