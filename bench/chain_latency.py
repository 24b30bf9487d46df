"""Real time: the latency the rig adds from camera exposure to the thrust command reaching the plant,
beyond the compute itself (issue 9).

A real-time hover with vision in the loop (every service, the recorder and the ground station), no
injected latency. Every node measures, for each subscription, publication (wire header) -> the
start of the callback, and for its timers, due time -> firing (the rig's own costs: transport,
queueing, executor); the bench reads them from `rig/param/<service>` at the end:

    exposure (camera timer due)  --timer lateness-->  render (compute)  --image hop-->
    flow estimator (compute)  --flow hop-->  controller, waits for its 15 Hz tick (the loop's design)
    --timer lateness--> control law (compute)  --thrust hop-->  plant

The header's publication time is the producer's trigger (its timer's due time, or the arrival of
the input it answers), so a hop also holds the producer's own work up to its put; every publisher
measures that (publish lag, the compute) and the bench takes its median off the hop's:

rig-added = camera timer lateness + controller timer lateness
            + sum over the image, flow and thrust hops of (hop median - producer's work median).
The end-to-end age of the flow a command uses (ControllerStatus.flow_age, recorded) is printed
next to it: it also holds the compute and the wait for the controller's tick.

    .venv/bin/python bench/chain_latency.py [--seconds 20] [--out runs/bench-chain] [--hogs 1]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.hogs import cpu_hogs
from bench.rigrun import RigRun

HOPS = (("camera-renderer", None), ("flow-estimator", "rig/camera/image"), ("controller", "rig/flow"),
        ("controller", None), ("vehicle-plant", "rig/control/thrust"))
PRODUCER = {"rig/camera/image": "camera-renderer", "rig/flow": "flow-estimator", "rig/control/thrust": "controller"}


def params(rig: RigRun, service: str, attempts: int = 3) -> dict[str, Any]:
    for _ in range(attempts):  # a loaded machine may miss one 5 s query
        for r in rig.session().get(f"rig/param/{service}", timeout=5.0):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
    raise RuntimeError(f"no answer from rig/param/{service}")


def flow_ages(mcap: Path) -> list[float]:
    from rig.analysis import messages

    ages = [msg.flow_age * 1e3 for msg in messages(mcap, "rig/controller/status")
            if msg.phase == "hover" and math.isfinite(msg.flow_age)]
    return sorted(ages)


def run(seconds: float = 20.0, out: Path | None = None, without: str = "") -> dict[str, Any]:
    out = out or Path("runs/bench-chain")
    rig = RigRun(out, "--clock", "realtime", *(["--without", without] if without else []),
                 "--set", "scenario.land_at=-1", "--duration", str(seconds + 60),
                 "--set", "run.startup_timeout=60",
                 "--set", "controller.failsafe.auto_resume=true", "--set", "scenario.stop_after_touchdown=-1")
    try:
        rig.wait_ready()
        time.sleep(seconds)  # the rig runs on its own: the bench only samples its counters at the end
        stats = {svc: params(rig, svc) for svc in {s for s, _ in HOPS} | set(PRODUCER.values())}
    finally:
        rig.close()
    hops = []
    for svc, topic in HOPS:
        p = stats[svc]
        if topic is None:
            hops.append({"service": svc, "what": "timer lateness", **p["timer_lateness"],
                         "rig_us": p["timer_lateness"].get("median_us", math.nan)})
            continue
        row = p["stats"].get(topic, {}).get("latency", {"n": 0})
        # The header's publication time is the producer's trigger (its timer or its input): the hop
        # holds the producer's own work until its put; that is compute, measured there and taken off.
        lag = stats[PRODUCER[topic]]["stats"].get(topic, {}).get("publish_lag", {"n": 0})
        hops.append({"service": svc, "what": topic, **row, "producer_work_median_us": lag.get("median_us", math.nan),
                     "rig_us": row.get("median_us", math.nan) - lag.get("median_us", math.nan)})
    ok = all(h["n"] > 0 for h in hops)
    ages = flow_ages(out / "rig.mcap")
    res = {
        "seconds": seconds,
        "hops": hops,
        "rig_added_median_ms": sum(h["rig_us"] for h in hops) / 1e3 if ok else math.nan,
        "rig_added_p99_sum_ms": sum(h.get("p99_us", math.nan) for h in hops) / 1e3 if ok else math.nan,
        "flow_age_median_ms": ages[len(ages) // 2] if ages else math.nan,
        "flow_age_n": len(ages),
    }
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=Path("runs/bench-chain"))
    ap.add_argument("--hogs", type=int, default=0, help="busy-loop CPU hogs beside the rig (bench/hogs.py)")
    ap.add_argument("--without", default="", metavar="SERVICE,...", help="rig up --without (e.g. ground-station)")
    args = ap.parse_args()
    with cpu_hogs(args.hogs):
        res = run(args.seconds, args.out, args.without)
    res["hogs"] = args.hogs
    for h in res["hops"]:
        print(f"{h['service']:16s} {h['what']:22s} n={h['n']:5d} median {h.get('median_us', math.nan):8.1f} µs "
              f"p99 {h.get('p99_us', math.nan):8.1f} µs, producer's work "
              f"{h.get('producer_work_median_us', 0):8.1f} µs, "
              f"rig {h['rig_us']:8.1f} µs")
    print(f"rig-added, exposure -> thrust at the plant: median {res['rig_added_median_ms']:.2f} ms "
          f"(sum of p99s {res['rig_added_p99_sum_ms']:.2f} ms); flow age of the commands "
          f"(with compute and the 15 Hz tick): median {res['flow_age_median_ms']:.1f} ms")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
