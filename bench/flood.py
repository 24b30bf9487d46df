"""A flood on a topic against the genuine stream: how much later do genuine messages reach the callback?

Four processes on loopback Zenoh, as in a rig: the bench's router (the supervisor's place), a
subscriber node (the controller's place: rig/flow plus a 15 Hz timer), the genuine publisher (the
flow estimator's place: rig/flow at 30 Hz, stamped at publication), both with the real-time settings
rig/supervise/runner.py gives those services (rig/runtime/realtime.py), and, in the flood phases, a
client that puts on rig/flow as fast as it can: random bytes, empty payloads, truncated CDR, huge
string lengths, NaN-laden bodies and valid-looking foreign messages with current stamps, under 10
publisher names. Quiet and flood phases alternate in one run. Measured in the subscriber:
publication (header stamp) -> the callback for every genuine message, p50 / p99 per phase, the
genuine messages delivered against those published, and the lateness of the 15 Hz timer.

    .venv/bin/python bench/flood.py [--phase-seconds 8] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import math
import random
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol.topics import FLOW  # noqa: E402  (after the path set-up)

TOPIC = FLOW
TARGET_P99_DELAY_MS = 5.0


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cfg(endpoint: str) -> dict[str, Any]:
    from rig.config import defaults

    cfg = defaults()
    cfg["run"]["clock"] = "realtime"
    cfg["zenoh"]["endpoint"] = endpoint
    return cfg


def _flow(stamp_ns: int, source: str) -> Any:
    from protocol import messages as m
    from protocol.stamps import to_time

    return m.OpticalFlow(header=m.Header(stamp=to_time(stamp_ns), frame_id="world_ned"), w=m.Vector3(z=0.1),
                         quality=0.9, status=0, source=source, stamp_prev=to_time(stamp_ns - 33_333_333))


def _as_the_rig_runs(service: str, cfg: dict[str, Any]) -> Any:
    """The real-time settings rig/supervise/runner.py gives `service` (switch interval, scheduling, gc)."""
    from rig.runtime import realtime

    sys.setswitchinterval(float(cfg["run"]["switch_interval_ms"]) / 1e3)
    return realtime.apply(service, cfg)


def _run_until_stdin_closes(node: Any, applied: Any) -> None:
    """Start the node's real-time executor with the rig's settings, say ready, run until stdin closes."""
    node.start()
    node.idle_hook = applied.keep_gc_off_the_hot_path()
    stop = threading.Event()
    loop = threading.Thread(target=node.run_realtime, args=(stop,), daemon=True)
    loop.start()
    print("ready", flush=True)
    sys.stdin.read()
    stop.set()
    loop.join(5.0)


def subscriber(endpoint: str) -> None:
    """The node under test; prints its samples as JSON when its stdin closes."""
    from protocol.stamps import to_ns
    from rig.runtime.declared import ad_hoc
    from rig.runtime.node import Node
    from rig.runtime.transport import open_bus

    cfg = _cfg(endpoint)
    applied = _as_the_rig_runs("controller", cfg)
    node = Node("controller", cfg, open_bus(cfg, service="controller"), lockstep=False,
                interface=ad_hoc("controller", inputs=(TOPIC,), timers={"step": 15.0}))
    genuine: list[tuple[int, int, int]] = []  # (callback time, publication -> callback, stamp) ns
    foreign = [0]
    ticks: list[tuple[int, int]] = []  # (due, lateness) ns

    def on_flow(msg: Any) -> None:
        now = time.time_ns()
        if msg.source == "genuine":
            stamp = to_ns(msg.header.stamp)
            genuine.append((now, now - stamp, stamp))
        else:
            foreign[0] += 1

    timer = node.timer("step", lambda: ticks.append((timer.next_ns, time.time_ns() - timer.next_ns)))
    node.subscribe(TOPIC, on_flow)
    node.on_params(lambda: {"genuine": len(genuine), "foreign": foreign[0], "ticks": len(ticks)})
    _run_until_stdin_closes(node, applied)
    st = node.stats_for(TOPIC)
    adm = getattr(node, "_admission", None)  # (absent before rig.runtime.admission: the bench runs on older code too)
    pending = adm.pending_by_source(TOPIC) if adm is not None else {}
    print(json.dumps({"genuine": genuine, "ticks": ticks, "foreign_delivered": foreign[0],
                      "received": st.received, "delivered": st.delivered, "rejected": st.rejected,
                      "by_source": st.by_source, "pending": pending,
                      "process": applied.report(),
                      "rejected_by_source": {k: dict(v) for k, v in getattr(st, "rejected_by_source", {}).items()}}),
          flush=True)
    node.bus.close()


def publisher(endpoint: str) -> None:
    """The genuine publisher: rig/flow at 30 Hz under the topic's declared name; prints its count at the end."""
    from rig.runtime.declared import ad_hoc
    from rig.runtime.node import Node
    from rig.runtime.transport import open_bus

    cfg = _cfg(endpoint)
    applied = _as_the_rig_runs("flow-estimator", cfg)
    node = Node("flow-estimator", cfg, open_bus(cfg, service="flow-estimator"), lockstep=False,
                interface=ad_hoc("flow-estimator", outputs=(TOPIC,), timers={"flow": 30.0}))
    pub = node.publisher(TOPIC)
    sent: list[tuple[int, int]] = []  # (stamp, put done) ns

    def tick() -> None:
        pub.publish(_flow(node.now_ns(), "genuine"))
        sent.append((node.now_ns(), time.time_ns()))

    node.timer("flow", tick)
    _run_until_stdin_closes(node, applied)
    print(json.dumps({"sent": sent}), flush=True)
    node.bus.close()


def flood_payloads(seed: int = 1) -> list[tuple[str, bytes]]:
    """(kind, payload) of every kind the flooder sends; "foreign" ones get a current stamp at each put."""
    from protocol import codec

    rng = random.Random(seed)
    valid = codec.encode(_flow(time.time_ns(), "foreign"))
    src_len_at = valid.index(b"foreign\x00") - 4
    out: list[tuple[str, bytes]] = []
    for _ in range(50):
        # Random bytes that cannot start like CDR_LE (00 01): the runtime refuses them unread.
        noise = bytes(rng.randrange(256) for _ in range(rng.randrange(300)))
        out.append(("random", bytes([rng.randrange(2, 256)]) + noise))
        out.append(("empty", b""))
        out.append(("truncated", valid[: rng.randrange(4, len(valid) - 1)]))
        huge = bytearray(valid)
        struct.pack_into("<I", huge, src_len_at, rng.choice([0x7FFFFFF0, 0xFFFFFFFF, 1 << 20]))
        out.append(("huge-string", bytes(huge)))
        nan = _flow(time.time_ns(), "foreign")
        nan.quality = float("nan")
        out.append(("nan", codec.encode(nan)))
        out.append(("foreign", valid))
    return out


def stamp_prev_offset() -> int:
    """Where OpticalFlow.stamp_prev sits in the payload (found by encoding a known value)."""
    from protocol import codec
    from protocol.stamps import to_time

    msg = _flow(10**18, "foreign")
    msg.stamp_prev = to_time(123_456_789_987_654_321)
    at = codec.encode(msg).index(struct.pack("<iI", 123_456_789, 987_654_321))
    assert at > 4
    return at


def flooder(endpoint: str, count: int = 0) -> None:
    """Puts on rig/flow as fast as it can, as one publisher per kind (intruder-<kind>), until its stdin
    closes or (count > 0) count payloads of each kind are out; prints what it sent."""
    import zenoh

    from rig.runtime import wire
    from rig.runtime.ros2_graph import NAME, zenoh_key

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    payloads = flood_payloads()
    prev_at = stamp_prev_offset()
    names = {kind: f"intruder-{kind}" for kind, _ in payloads}
    seqs = dict.fromkeys(names, 0)  # per kind
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(zenoh_key(TOPIC))
        # Each intruder under its name in the rig's counters: a rig GID names its publisher through these
        # tokens (rig.runtime.wire); an unannounced one would be counted as rig:<hash>.
        _tokens = [session.liveliness().declare_token(NAME + name) for name in names.values()]
        print("ready", flush=True)
        while not done.is_set() and not (count and min(seqs.values()) >= count):
            for kind, payload in payloads:
                if count and seqs[kind] >= count:
                    continue
                seqs[kind] += 1
                now = time.time_ns()
                if kind == "foreign":  # a current stamp (and stamp_prev a frame before)
                    body = bytearray(payload)
                    struct.pack_into("<iI", body, 4, now // 1_000_000_000, now % 1_000_000_000)
                    prev = now - 33_333_333
                    struct.pack_into("<iI", body, prev_at, prev // 1_000_000_000, prev % 1_000_000_000)
                    payload = bytes(body)
                pub.put(payload, attachment=wire.attach(names[kind], TOPIC, seqs[kind], now))
        print(json.dumps({"sent": seqs}), flush=True)
        done.wait()


def _child(role: str, endpoint: str, *args: str) -> subprocess.Popen[str]:
    p = subprocess.Popen([sys.executable, __file__, "--role", role, endpoint, *args], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout is not None
    line = p.stdout.readline().strip()
    if line != "ready":
        raise RuntimeError(f"{role} did not start: {line!r}")
    return p


def _finish(p: subprocess.Popen[str]) -> dict[str, Any]:
    out, _ = p.communicate("", timeout=60)
    return json.loads(out.strip().splitlines()[-1])


def _pct(xs: list[float], q: float) -> float:
    ys = sorted(xs)
    if not ys:
        return math.nan
    return ys[min(len(ys) - 1, max(0, math.ceil(q * len(ys)) - 1))]


def run(phase_seconds: float = 8.0, rounds: int = 2) -> dict[str, Any]:
    import zenoh

    from rig.runtime.transport import zenoh_config

    endpoint = f"tcp/127.0.0.1:{_port()}"
    t = time.perf_counter()
    sum(range(3 * 10**7))
    machine_s = time.perf_counter() - t
    phases: list[tuple[str, int, int, dict[str, Any]]] = []
    # The router at the supervisor's real-time priority, as `rig up --clock realtime` runs it (the
    # processes it starts begin at the normal policy: the flooder stays there).
    from rig.runtime import realtime

    router_sched = realtime.supervisor_policy(int(_cfg(endpoint)["realtime"]["supervisor_priority"])) or "fifo"
    with zenoh.open(zenoh_config(_cfg(endpoint), listen=True)):
        sub = _child("sub", endpoint)
        pub = _child("pub", endpoint)
        try:
            time.sleep(2.0)  # the genuine stream settles (sessions linked, first deliveries made)
            for _ in range(rounds):
                for name in ("quiet", "flood"):
                    fl = _child("flood", endpoint) if name == "flood" else None
                    t0 = time.time_ns()
                    time.sleep(phase_seconds)
                    t1 = time.time_ns()
                    sent = _finish(fl)["sent"] if fl is not None else {}
                    sent = {k.removeprefix("intruder-"): v for k, v in sent.items()}
                    phases.append((name, t0, t1, sent))
        finally:
            res_sub, res_pub = _finish(sub), _finish(pub)
    out: dict[str, Any] = {"machine_sum_range_s": machine_s, "phase_seconds": phase_seconds, "rounds": rounds,
                           "topic": TOPIC, "router_sched": router_sched, "phases": []}
    pooled: dict[str, list[float]] = {"quiet": [], "flood": []}
    put_done = dict(res_pub["sent"])
    pooled_put: dict[str, list[float]] = {"quiet": [], "flood": []}
    for name, t0, t1, sent in phases:
        lat = [d / 1e6 for at, d, _s in res_sub["genuine"] if t0 <= at < t1]
        pooled[name] += lat
        # put done -> callback: without the publisher's own delay (its timer, its encode, its put)
        after_put = [(at - put_done[s]) / 1e6 for at, _d, s in res_sub["genuine"] if t0 <= at < t1 and s in put_done]
        pooled_put[name] += after_put
        late = [d / 1e6 for due, d in res_sub["ticks"] if t0 <= due < t1]
        published = [s for s, _p in res_pub["sent"] if t0 <= s < t1 - 0.1e9]
        out["phases"].append({
            "phase": name, "flood_puts": sum(sent.values()), "flood_puts_per_s": sum(sent.values()) / phase_seconds,
            "flood_kinds": sent, "genuine_published": len(published), "genuine_delivered": len(lat),
            "delay_p50_ms": _pct(lat, 0.5), "delay_p99_ms": _pct(lat, 0.99), "delay_max_ms": max(lat, default=math.nan),
            "after_put_p50_ms": _pct(after_put, 0.5), "after_put_p99_ms": _pct(after_put, 0.99),
            "timer_ticks": len(late), "timer_late_p50_ms": _pct(late, 0.5), "timer_late_p99_ms": _pct(late, 0.99)})
    # Every genuine delivery of the quiet phases against every one of the flood phases.
    for name in ("quiet", "flood"):
        out[f"{name}_p50_ms"] = _pct(pooled[name], 0.5)
        out[f"{name}_p99_ms"] = _pct(pooled[name], 0.99)
        out[f"{name}_n"] = len(pooled[name])
        out[f"{name}_after_put_p99_ms"] = _pct(pooled_put[name], 0.99)
    out["added_p99_ms"] = out["flood_p99_ms"] - out["quiet_p99_ms"]
    out["target_added_p99_ms"] = TARGET_P99_DELAY_MS
    out["meets_target"] = out["added_p99_ms"] <= TARGET_P99_DELAY_MS
    out["subscriber"] = {k: res_sub[k] for k in ("received", "delivered", "rejected", "rejected_by_source",
                                                 "foreign_delivered")}
    out["subscriber_sched"] = res_sub["process"].get("sched", {})
    out["subscriber_gc"] = res_sub["process"].get("gc", {})
    out["late_genuine"] = sorted(((d / 1e6, (at - phases[0][1]) / 1e9) for at, d, _s in res_sub["genuine"]),
                                 reverse=True)[:8]  # (delay ms, s into the run) of the latest deliveries
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", choices=("sub", "pub", "flood"))
    ap.add_argument("endpoint", nargs="?")
    ap.add_argument("--phase-seconds", type=float, default=8.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--count", type=int, default=0, help="flooder: payloads of each kind, then stop (0: no end)")
    args = ap.parse_args()
    if args.role == "flood":
        flooder(args.endpoint, args.count)
        return
    if args.role:
        {"sub": subscriber, "pub": publisher}[args.role](args.endpoint)
        return
    res = run(args.phase_seconds, args.rounds)
    for p in res["phases"]:
        print(f"{p['phase']:5s}  flood {p['flood_puts_per_s']:8.0f}/s  genuine {p['genuine_delivered']:4d}/"
              f"{p['genuine_published']:<4d} delay p50 {p['delay_p50_ms']:6.2f} ms p99 {p['delay_p99_ms']:6.2f} ms "
              f"max {p['delay_max_ms']:6.2f} ms (after put p99 {p['after_put_p99_ms']:6.2f})  "
              f"timer late p99 {p['timer_late_p99_ms']:6.2f} ms", file=sys.stderr)
    print(f"pooled: quiet p50 {res['quiet_p50_ms']:.2f} p99 {res['quiet_p99_ms']:.2f} ms (n {res['quiet_n']}), "
          f"flood p50 {res['flood_p50_ms']:.2f} p99 {res['flood_p99_ms']:.2f} ms (n {res['flood_n']}); put -> callback "
          f"p99 {res['quiet_after_put_p99_ms']:.2f} vs {res['flood_after_put_p99_ms']:.2f} ms", file=sys.stderr)
    print(f"added p99 delay {res['added_p99_ms']:.2f} ms (target <= {TARGET_P99_DELAY_MS} ms); "
          f"sum(range(3*10**7)) {res['machine_sum_range_s']:.2f} s", file=sys.stderr)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
