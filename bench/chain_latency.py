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

Per command (the p99): the rig runs with realtime.trace, and every node answers the timing of its
last deliveries, publications and timer ticks (rig/param/NAME?trace). Each thrust command the plant
received is linked back through the chain, message by message: the controller's publication (seq),
its tick (the publication time is the tick's due time), the last flow delivered before that tick,
the flow estimator's publication of it (seq), the image whose arrival time is that flow's publication
time, the renderer's publication of the image (seq) and its tick. Its rig-added latency is

    (camera tick fired - due) + (image callback - image put done) + (flow callback - flow put done)
    + (controller tick fired - due) + (thrust callback at the plant - thrust put done)

and the bench prints the median, p99 and maximum over the linked commands.

    .venv/bin/python bench/chain_latency.py [--seconds 20] [--out runs/bench-chain] [--hogs 1]
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.hogs import cpu_hogs
from bench.rigrun import RigRun
from rig.tools.discovery import query_service

HOPS = (("camera-renderer", None), ("flow-estimator", "rig/camera/image"), ("controller", "rig/flow"),
        ("controller", None), ("vehicle-plant", "rig/control/thrust"))
TARGET_P99_MS = 5.0
PRODUCER = {"rig/camera/image": "camera-renderer", "rig/flow": "flow-estimator", "rig/control/thrust": "controller"}


def params(rig: RigRun, service: str, attempts: int = 3) -> dict[str, Any]:
    answer = query_service(rig.session(), service, 5.0, attempts)  # a loaded machine may miss one query
    if answer is None:
        raise RuntimeError(f"no answer from rig/param/{service}")
    return dict(answer)


def flow_ages(mcap: Path) -> list[float]:
    from rig.record.analysis import messages

    ages = [msg.flow_age * 1e3 for msg in messages(mcap, "rig/controller/status")
            if msg.phase == "hover" and math.isfinite(msg.flow_age)]
    return sorted(ages)


def traces(rig: RigRun, service: str, attempts: int = 3) -> dict[str, Any]:
    answer: dict[str, Any] | None = query_service(rig.session(), service, 5.0, attempts,  # type: ignore[assignment]
                                                  parameters="trace")  # (the trace answer is its own shape)
    if answer is None:
        raise RuntimeError(f"no trace from rig/param/{service}")
    if "trace" not in answer:
        raise RuntimeError(f"{service}: {answer.get('error', answer)}")
    return dict(answer["trace"])


def _pct(xs: list[float], q: float) -> float:
    ys = sorted(xs)
    return ys[min(len(ys) - 1, max(0, math.ceil(q * len(ys)) - 1))] if ys else math.nan


def linked_commands(tr: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Every thrust command the plant received, linked back to its image's exposure (see the module
    doc): the rig-added latency per command (ms) and its parts, and what could not be linked."""
    def ticks(svc: str) -> dict[int, int]:
        return {due: fired for ring in tr[svc]["timer"].values() for due, fired in ring}

    def tx(svc: str, topic: str) -> dict[int, tuple[int, int]]:
        return {seq: (pub, done) for seq, pub, done in tr[svc]["tx"].get(topic, [])}

    def put_done(sent: dict[int, tuple[int, int]], seq: int, pub: int) -> int | None:
        """When the publication `seq` stamped `pub` left its publisher (None: not in its ring)."""
        row = sent.get(seq)
        return row[1] if row is not None and row[0] == pub else None

    cam_ticks, ctl_ticks = ticks("camera-renderer"), ticks("controller")
    img_tx, flow_tx = tx("camera-renderer", "rig/camera/image"), tx("flow-estimator", "rig/flow")
    thr_tx = tx("controller", "rig/control/thrust")
    img_rx = {arr: (seq, pub, cb) for src, seq, pub, arr, cb in tr["flow-estimator"]["rx"].get("rig/camera/image", [])
              if src == "camera-renderer"}
    flow_rx = sorted((cb, seq, pub) for src, seq, pub, _arr, cb in tr["controller"]["rx"].get("rig/flow", [])
                     if src == "flow-estimator")
    flow_cb = [cb for cb, _s, _p in flow_rx]
    rows: list[dict[str, float]] = []
    unlinked: dict[str, int] = {}

    def miss(why: str) -> None:
        unlinked[why] = unlinked.get(why, 0) + 1

    for src, seq, pub, _arr, cb3 in tr["vehicle-plant"]["rx"].get("rig/control/thrust", []):
        put3 = put_done(thr_tx, seq, pub) if src == "controller" else None
        if put3 is None:
            miss("thrust publication")
            continue
        fired = ctl_ticks.get(pub)
        if fired is None:
            miss("controller tick")
            continue
        i = bisect.bisect_right(flow_cb, fired) - 1
        if i < 0:
            miss("flow before the tick")
            continue
        cb2, fseq, fpub = flow_rx[i]
        put2 = put_done(flow_tx, fseq, fpub)
        if put2 is None:
            miss("flow publication")
            continue
        img = img_rx.get(fpub)
        if img is None:
            miss("image of the flow")
            continue
        iseq, ipub, cb1 = img
        put1 = put_done(img_tx, iseq, ipub)
        if put1 is None:
            miss("image publication")
            continue
        cam_fired = cam_ticks.get(ipub)
        if cam_fired is None:
            miss("camera tick")
            continue
        parts = {"camera_tick": cam_fired - ipub, "image_hop": cb1 - put1, "flow_hop": cb2 - put2,
                 "controller_tick": fired - pub, "thrust_hop": cb3 - put3}
        rows.append({k: v / 1e6 for k, v in parts.items()} | {"total": sum(parts.values()) / 1e6})
    out: dict[str, Any] = {"linked": len(rows), "unlinked": unlinked}
    for k in ("total", "camera_tick", "image_hop", "flow_hop", "controller_tick", "thrust_hop"):
        xs = [r[k] for r in rows]
        out[k] = {"median_ms": _pct(xs, 0.5), "p99_ms": _pct(xs, 0.99), "max_ms": max(xs, default=math.nan)}
    return out


def run(seconds: float = 20.0, out: Path | None = None, without: str = "") -> dict[str, Any]:
    out = out or Path("runs/bench-chain")
    t = time.perf_counter()
    sum(range(3 * 10**7))  # (the hogs run already, the rig not yet)
    machine_s = time.perf_counter() - t
    rig = RigRun(out, "--clock", "realtime", *(["--without", without] if without else []),
                 "--set", "realtime.trace=true",
                 "--set", "scenario.land_at=-1", "--duration", str(seconds + 60),
                 "--set", "run.startup_timeout=60",
                 "--set", "controller.failsafe.auto_resume=true", "--set", "scenario.stop_after_touchdown=-1")
    try:
        rig.wait_ready()
        time.sleep(seconds)  # the rig runs on its own: the bench only samples its counters at the end
        stats = {svc: params(rig, svc) for svc in {s for s, _ in HOPS} | set(PRODUCER.values())}
        tr = {svc: traces(rig, svc) for svc in ("camera-renderer", "flow-estimator", "controller", "vehicle-plant")}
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
        "machine_sum_range_s": machine_s,
        "hops": hops,
        "rig_added_median_ms": sum(h["rig_us"] for h in hops) / 1e3 if ok else math.nan,
        "rig_added_p99_sum_ms": sum(h.get("p99_us", math.nan) for h in hops) / 1e3 if ok else math.nan,
        "flow_age_median_ms": ages[len(ages) // 2] if ages else math.nan,
        "flow_age_n": len(ages),
        "per_command": linked_commands(tr),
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
    pc = res["per_command"]
    print(f"per command, linked through the chain ({pc['linked']} commands, unlinked {pc['unlinked']}): "
          + ", ".join(f"{k} median {pc[k]['median_ms']:.2f} p99 {pc[k]['p99_ms']:.2f} max {pc[k]['max_ms']:.2f} ms"
                      for k in ("total", "camera_tick", "image_hop", "flow_hop", "controller_tick", "thrust_hop")))
    print(f"rig-added p99 per command {pc['total']['p99_ms']:.2f} ms (target <= {TARGET_P99_MS} ms); "
          f"sum(range(3*10**7)) {res['machine_sum_range_s']:.2f} s, hogs {args.hogs}")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
