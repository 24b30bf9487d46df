"""Soak (issue 8): a real-time rig with every service, hovering for 10 minutes.

    .venv/bin/python bench/soak.py [--seconds 600] [--out runs/bench-soak]

Checks, from the recording and from the processes:
- no sequence gaps: per (topic, publisher) the recorded seq numbers are consecutive (loopback,
  reliable delivery; the publisher of a shared topic from the payload: Event.source,
  InputStats.service, LinkState.owner);
- no memory growth beyond 10 %: RSS of every service process (/proc/PID/status) every 10 s, the
  sample after the first minute (warm-up; a third of a shorter soak) against the last;
- no latency growth: publication -> arrival at a subscriber (this bench's own Zenoh session, wire
  header publication time) per topic, and the control loop's flow age (ControllerStatus.flow_age:
  exposure of the image the command used -> command), first minute against last minute;
- the controller hovers throughout and no service died.
Writes OUT/soak.json and prints the figures of docs/reliability.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.rigrun import RigRun
from protocol import codec
from protocol import messages as m
from protocol.topics import BY_KEY
from rig.record.channel_names import channel_key
from rig.runtime import wire
from rig.runtime.ros2_graph import rig_key, zenoh_keys
from rig.services import publishers_of

SHARED_SOURCE = {"rig/events": (m.Event, "source"), "rig/diagnostics": (m.InputStats, "service"),
                 "rig/links": (m.LinkState, "owner"), "rig/ground/command_result": (m.CommandResult, "source")}


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


class LatencyProbe:
    """Publication -> arrival here, per topic, with the arrival time (monotonic s since start)."""

    def __init__(self, session: Any) -> None:
        self.t0 = time.monotonic()
        self.samples: dict[str, list[tuple[float, float]]] = defaultdict(list)
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(k, self._on) for k in zenoh_keys("rig/**")]

    def _on(self, sample: Any) -> None:
        now = time.time_ns()
        key = rig_key(str(sample.key_expr))
        if key.startswith("rig/lockstep"):
            return
        att = sample.attachment
        meta = wire.unpack(att.to_bytes() if att is not None else None, key)
        if meta is None or meta.managed:
            return
        with self._lock:
            self.samples[key].append((time.monotonic() - self.t0, (now - meta.pub_ns) / 1e6))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def seq_gaps(mcap: Path) -> dict[str, Any]:
    from mcap.reader import make_reader

    seqs: dict[tuple[str, str], list[int]] = defaultdict(list)
    with open(mcap, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            topic = channel_key(channel.topic)
            if topic in SHARED_SOURCE:
                cls, attr = SHARED_SOURCE[topic]
                try:
                    src = getattr(codec.decode(cls, msg.data), attr)
                except codec.DecodeError:
                    src = "?"
            else:
                declared = publishers_of(topic) if topic in BY_KEY else frozenset()
                src = next(iter(declared)) if len(declared) == 1 else "?"
            seqs[(topic, src)].append(msg.sequence)
    streams = {}
    for (topic, src), s in sorted(seqs.items()):
        arr = np.sort(np.array(s, dtype=np.int64))
        d = np.diff(arr)
        streams[f"{topic} from {src}"] = {"messages": len(arr), "first": int(arr[0]), "last": int(arr[-1]),
                                         "gaps": int((d > 1).sum()), "missing": int((d[d > 1] - 1).sum()),
                                         "repeated": int((d == 0).sum())}
    return streams


def stats_ms(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=float)
    a = a[np.isfinite(a)]  # flow_age is NaN before the first flow sample
    if len(a) == 0:
        return {"n": 0}
    return {"n": len(a), "median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--out", default="runs/bench-soak")
    args = ap.parse_args()
    out = Path(args.out)
    run = out / "rig"
    # auto_resume: a vision frame whose tracking fails sends the controller to failsafe (a single
    # frame is enough); it comes back by itself and the episodes are counted, not fatal to the soak.
    rig = RigRun(run, "--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", str(args.seconds + 120),
                 "--set", "controller.failsafe.auto_resume=true", "--set", "scenario.stop_after_touchdown=-1")
    rss: dict[str, list[tuple[float, int]]] = defaultdict(list)
    try:
        rig.wait_ready()
        pids = rig.pids()
        probe = LatencyProbe(rig.session())
        t_start = time.monotonic()
        next_sample = t_start
        while time.monotonic() - t_start < args.seconds:
            now = time.monotonic()
            if now >= next_sample:
                for name, pid in pids.items():
                    kb = rss_kb(pid)
                    if kb is not None:
                        rss[name].append((round(now - t_start, 1), kb))
                next_sample += 10.0
                print(f"t = {now - t_start:5.0f} s  " + "  ".join(f"{n} {v[-1][1] / 1024:.0f}M" for n, v in rss.items()
                                                            if v), flush=True)
            time.sleep(max(0.0, min(1.0, next_sample - time.monotonic())))  # the soak is about time
        probe.close()
        pids_end = rig.pids()
    finally:
        code = rig.close(timeout=120)
    span = args.seconds
    latency = {}
    for topic, samples in sorted(probe.samples.items()):
        first = [x for t, x in samples if t - (t_start - probe.t0) < 60.0]
        last = [x for t, x in samples if t - (t_start - probe.t0) >= span - 60.0]
        latency[topic] = {"first_minute": stats_ms(first), "last_minute": stats_ms(last)}
    memory = {}
    for name, samples in rss.items():
        # After the first minute, or the first third of a shorter soak (the ground station opens Rerun
        # after it is up: its first samples are from before).
        warm = next((kb for t, kb in samples if t >= min(60.0, span / 3)), samples[0][1])
        memory[name] = {"start_kb": samples[0][1], "after_1_min_kb": warm, "end_kb": samples[-1][1],
                        "growth_after_warmup": round(samples[-1][1] / warm - 1.0, 4),
                        "max_kb": max(kb for _, kb in samples)}
    from rig.record.analysis import messages

    mcap = run / "rig.mcap"
    status = messages(mcap, "rig/controller/status")
    epoch = json.loads((run / "config.resolved.json").read_text())["run"]["epoch_ns"] / 1e9
    ts = np.array([s.header.stamp.sec + s.header.stamp.nanosec * 1e-9 - epoch for s in status])
    ages = np.array([s.flow_age * 1e3 for s in status])
    hover = ts[[s.phase == "hover" for s in status]]
    t_hover = float(hover[0]) if len(hover) else float("nan")
    flow_age = {"first_minute": stats_ms(list(ages[(ts >= t_hover) & (ts < t_hover + 60)])),
                "last_minute": stats_ms(list(ages[ts >= ts[-1] - 60]))}
    phases_after_hover = sorted({s.phase for s, t in zip(status, ts, strict=True) if t >= t_hover})
    episodes: list[dict[str, Any]] = []
    prev = None
    for s, t in zip(status, ts, strict=True):
        if s.phase == "failsafe" and prev != "failsafe":
            episodes.append({"t": round(float(t), 2), "alarm": s.alarm, "statuses": 0})
        if s.phase == "failsafe":
            episodes[-1]["statuses"] += 1
        prev = s.phase
    events = [e for e in messages(mcap, "rig/events") if e.code.startswith("service.")]
    gaps = seq_gaps(mcap)
    problems = []
    for stream, g in gaps.items():
        if g["gaps"] or g["repeated"]:
            problems.append(f"{stream}: {g['gaps']} gaps ({g['missing']} missing), {g['repeated']} repeated")
    for name, mem in memory.items():
        if mem["growth_after_warmup"] > 0.10:
            problems.append(f"{name}: RSS grew {100 * mem['growth_after_warmup']:.1f} % after warm-up")
    for topic, lat in latency.items():
        a, b = lat["first_minute"], lat["last_minute"]
        if a.get("n") and b.get("n") and b["median"] > 1.5 * a["median"] + 1.0:
            problems.append(f"{topic}: median latency {a['median']} -> {b['median']} ms")
    if flow_age["last_minute"].get("median", 0) > 1.5 * flow_age["first_minute"].get("median", 0) + 5:
        problems.append(f"flow age grew: {flow_age}")
    if set(phases_after_hover) - {"hover", "failsafe"}:
        problems.append(f"controller phases after the first hover: {phases_after_hover}")
    if events or pids_end != pids:
        problems.append(f"service events {[e.code for e in events]}, pids {pids} -> {pids_end}")
    if code != 0:
        problems.append(f"rig exit code {code}")
    report = {"ok": not problems, "problems": problems, "seconds": span, "command": " ".join(sys.argv),
              "memory": memory, "rss_samples": rss, "latency_ms": latency, "flow_age_ms": flow_age,
              "sequence": gaps, "messages": sum(g["messages"] for g in gaps.values()),
              "status_messages": len(status), "phases_after_hover": phases_after_hover,
              "failsafe_episodes": episodes, "rig_exit_code": code}
    (out / "soak.json").write_text(json.dumps(report, indent=2))
    print(f"\nsoak {span:.0f} s: {report['messages']} messages recorded, "
          f"{sum(g['gaps'] for g in gaps.values())} sequence gaps in {len(gaps)} streams")
    print("| service | RSS start | after warm-up | end | growth after warm-up |\n|---|---|---|---|---|")
    for name, mem in sorted(memory.items()):
        print(f"| {name} | {mem['start_kb'] / 1024:.0f} MB | {mem['after_1_min_kb'] / 1024:.0f} MB | "
              f"{mem['end_kb'] / 1024:.0f} MB | {100 * mem['growth_after_warmup']:+.1f} % |")
    print("| topic | latency first minute (median / p99 ms) | last minute |\n|---|---|---|")
    for topic, lat in latency.items():
        a, b = lat["first_minute"], lat["last_minute"]
        if a.get("n") and b.get("n"):
            print(f"| `{topic}` | {a['median']} / {a['p99']} | {b['median']} / {b['p99']} |")
    print(f"flow age (image exposure -> command): {flow_age}")
    print(f"controller phases after the first hover {phases_after_hover}; failsafe episodes {len(episodes)}: "
          f"{episodes}")
    print(f"ok {report['ok']}: {problems}")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
