"""Real-time landing through a flood of bad payloads and a kill -9 of the flow estimator (issue 15).

    .venv/bin/python bench/rt_flood_landing.py [--runs 5] [--per-topic 2000] [--hogs 0] [--out runs/rt-flood]

Each run is `rig up --clock realtime --set scenario.land_at=5` (vision in the loop) on its own
loopback endpoint. At scenario time --flood-at (6 s) one Zenoh client puts --per-topic payloads on
every contract topic (the table of protocol/topics.py but rig/clock and the lockstep plumbing), as
fast as it can: each a valid message of the topic with one thing broken (rig.tools.fuzz_payloads.Mutator:
truncated, a count past the end, random bytes, NaN/inf, a value beyond its bound, a stale or future
stamp, a duplicate header), interleaved across topics, under a wire header, none, or a random one.
Right after the flood the flow estimator gets a kill -9; the supervisor restarts it.

Per run: touchdown relative speed (bench/rt_landing.analyse), failsafe episodes, how long the flood
took to send, the restart, whether every typed message of rig.mcap decodes with mcap_ros2, and how
many payloads the recorder kept raw in rig/rejected. Passes when every touchdown is <= 0.3 m/s.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.hogs import cpu_hogs
from bench.rigrun import RigRun
from bench.rt_landing import SAFE_SPEED, analyse, epoch_s, fmt
from rig.record.channel_names import channel_key
from rig.runtime.ros2_graph import zenoh_key

SKIP = ("rig/clock",)


def flood_topics() -> list[str]:
    from protocol.topics import TOPICS

    return [t.key for t in TOPICS if not t.internal and "*" not in t.key and t.key not in SKIP]


def build_flood(per_topic: int, seed: int) -> list[tuple[str, bytes, bytes | None]]:
    """(topic, payload, attachment) for every topic, interleaved; stamps are refreshed at send time
    only through the attachment (the payloads' own stamps are a few ms before build time, which the
    flood makes stale or current: both are payloads a subscriber must refuse or ignore)."""
    from protocol import codec
    from rig.config import defaults
    from rig.runtime import wire
    from rig.runtime.validation import limits_from_config
    from rig.tools.fuzz_payloads import Mutator, built_seed

    lim = limits_from_config(defaults())
    rng = random.Random(seed)
    now = time.time_ns()
    per: dict[str, list[tuple[str, bytes, bytes | None]]] = {}
    for topic in flood_topics():
        mut = Mutator(topic, codec.encode(built_seed(topic, now)), lim, rng, streaming=True)
        sent: list[tuple[int, int]] = []
        rows = []
        for i in range(per_topic):
            p = mut.next(now, sent)
            style = i % 3
            if style == 0:
                att: bytes | None = wire.attach("flood", topic, i + 1, now)
                sent.append((i + 1, now))
            elif style == 1:
                att = None
            else:
                att = rng.randbytes(rng.randrange(0, 40))
            rows.append((topic, p.data, att))
        per[topic] = rows
    out = []
    for i in range(per_topic):
        out.extend(rows[i] for rows in per.values())
    return out


def flood(session: Any, payloads: list[tuple[str, bytes, bytes | None]]) -> float:
    """Put every payload as fast as one client can; returns the seconds it took."""
    pubs = {t: session.declare_publisher(zenoh_key(t)) for t in {p[0] for p in payloads}}
    t0 = time.monotonic()
    for topic, data, att in payloads:
        if att is None:
            pubs[topic].put(data)
        else:
            pubs[topic].put(data, attachment=att)
    dt = time.monotonic() - t0
    for p in pubs.values():
        p.undeclare()
    return dt


def typed_decode_check(mcap_path: Path) -> dict[str, Any]:
    """Decode every message of every channel with mcap_ros2's decoder (the reference, not ours)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    n = bad = rejected = 0
    first_error = ""
    with open(mcap_path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is None:
                continue
            dec = decoders.get(schema.id)
            if dec is None:
                dec = decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
            try:
                dec(message.data)
            except Exception as exc:  # any failure of the reference decoder is a corrupt channel
                bad += 1
                first_error = first_error or f"{channel.topic}: {exc!r}"[:200]
                continue
            n += 1
            rejected += channel_key(channel.topic) == "rig/rejected"
    return {"decoded": n, "undecodable": bad, "rejected_raw": rejected, "first_error": first_error}


def one_run(out: Path, args: argparse.Namespace, payloads: list[tuple[str, bytes, bytes | None]]) -> dict[str, Any]:
    extra = ["--set", "scenario.land_at=5.0", "--set", f"run.startup_timeout={args.startup_timeout}"]
    with cpu_hogs(args.hogs):
        rig = RigRun(out, "--clock", "realtime", "--duration", str(args.duration), *extra)
        try:
            rig.wait_ready()
            epoch = epoch_s(out)
            time.sleep(max(epoch + args.flood_at - time.time(), 0.0))
            t_flood = time.time() - epoch
            flood_s = flood(rig.session(), payloads)
            pid = rig.pids()["flow-estimator"]
            t_kill = time.time() - epoch
            os.kill(pid, signal.SIGKILL)
            rig.proc.wait(timeout=args.duration + 60)
        finally:
            rig.close()
    res = analyse(out)
    res.update({"flood_start_s": round(t_flood, 2), "flood_send_s": round(flood_s, 2), "kill_s": round(t_kill, 2),
                "payloads": len(payloads), "mcap": typed_decode_check(out / "rig.mcap")})
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--per-topic", type=int, default=2000)
    ap.add_argument("--hogs", type=int, default=0, help="busy-loop CPU hogs beside the rig")
    ap.add_argument("--flood-at", type=float, default=6.0, help="scenario time of the flood (s)")
    ap.add_argument("--duration", type=float, default=75.0)
    ap.add_argument("--startup-timeout", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="runs/rt-flood")
    args = ap.parse_args(argv)
    payloads = build_flood(args.per_topic, args.seed)
    print(f"{len(payloads)} payloads on {len(flood_topics())} topics", flush=True)
    out = Path(args.out)
    results = []
    for i in range(1, args.runs + 1):
        r = one_run(out / f"run{i}", args, payloads)
        results.append(r)
        fs = "; ".join(f"{f['t']:.1f}s {f['reason']}" for f in r["failsafes"]) or "none"
        mc = r["mcap"]
        print(f"  run {i}: touchdown {fmt(r['touchdown_speed'])} m/s | flood at {r['flood_start_s']} s, sent in "
              f"{r['flood_send_s']} s, kill -9 at {r['kill_s']} s | failsafe: {fs} | mcap: {mc['decoded']} decoded, "
              f"{mc['undecodable']} undecodable, {mc['rejected_raw']} in rig/rejected", flush=True)
    speeds = [r["touchdown_speed"] for r in results]
    good = sum(1 for s in speeds if s is not None and s <= SAFE_SPEED)
    clean = all(r["mcap"]["undecodable"] == 0 for r in results)
    print(f"touchdown <= {SAFE_SPEED} m/s: {good}/{len(results)}; speeds {[fmt(s) for s in speeds]}; "
          f"every typed message decodes: {clean}")
    (out / "results.json").write_text(json.dumps({"command": " ".join(sys.argv), "runs": results}, indent=2))
    return 0 if good == len(results) and clean else 1


if __name__ == "__main__":
    sys.exit(main())
